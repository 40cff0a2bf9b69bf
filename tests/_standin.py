"""A small stand-in for ``riskmm.models.RiskMM`` with the same interface (tests only).

It lets the training / evaluation plumbing be tested fast and independently of the networks:
``forward(batch, stage)``, ``loss(outputs, batch)`` (named terms + "total"; stage-2 terms only in
stage 2, whose parameters get no gradient in stage 1), ``detect(outputs)`` and
``interpret(batch)``. It reads only keys that every batch layout has (GT boxes, planner vehicles,
occupancy), uses dropout (so resuming must restore the RNG) and reports ``bits`` and
``mpc_failures``. ``slow`` sleeps per forward so a test can signal a run mid-way; ``pause_at``
makes the ``pause_at``-th training forward write ``<release>.waiting`` and wait until the file
``release`` exists (a test then signals a run at a known step, with no window a late poll could
miss).

Environment (read at construction / per forward, so torchrun's processes see it):

* ``RISKMM_STANDIN_EXACT=1``: float64, no dropout, every loss term a mean over samples of
  per-sample means (so two processes with batch b average to the loss of one process with batch
  2b), and each process's initial parameters shifted by ``0.01 × RANK`` (only the start-up
  broadcast makes the replicas equal);
* ``RISKMM_STANDIN_FAIL=RANK:N[:backward]``: the ``N``-th training forward of process ``RANK``
  raises (or its backward does), as a bug on one rank would.
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch
from torch import nn


class StandIn(nn.Module):
    PERCEPTION = ("encoder", "occ")  # what train.freeze_perception freezes, like RiskMM's
    slow: float = 0.0
    pause_at: int = 0  # the training forward (1-based, this process) that waits for `release`
    release: str = ""
    calls: int = 0  # training forwards so far in this process

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.data.bev_grid()
        self.exact = os.environ.get("RISKMM_STANDIN_EXACT") == "1"
        drop = 0.0 if self.exact else 0.1
        self.encoder = nn.Sequential(
            nn.Linear(7, 16), nn.ReLU(), nn.Dropout(drop), nn.Linear(16, 7)
        )
        self.occ = nn.Conv2d(1, 7, 3, padding=1)
        self.planner = nn.Linear(4, 18)  # stage 2 only
        if self.exact:  # float64 (compared to 1e-6); replicas that skip the broadcast differ
            self.double()
            with torch.no_grad():
                for p in self.parameters():
                    p.add_(0.01 * int(os.environ.get("RANK", "0")))

    @property
    def dtype(self) -> torch.dtype:
        return self.planner.weight.dtype

    def perception_modules(self) -> list[nn.Module]:
        return [getattr(self, name) for name in self.PERCEPTION]

    def freeze_perception(self, frozen: bool = True) -> None:
        """As RiskMM's: no gradients into the perception, which stays in eval mode."""
        self._perception_frozen = bool(frozen)
        for m in self.perception_modules():
            for p in m.parameters():
                p.requires_grad_(not frozen)
        self.train(self.training)

    def train(self, mode: bool = True):
        super().train(mode)
        if getattr(self, "_perception_frozen", False):
            for m in self.perception_modules():
                m.eval()
        return self

    def scene_feature(self, batch: dict) -> dict:
        """F_p of the stand-in: the occupancy logits (one fixed shape per sample)."""
        return {"features": self.occ(batch["occupancy"][:, :1].to(self.dtype))}

    def _injected(self, outputs: dict) -> None:
        """``RISKMM_STANDIN_FAIL`` (module docstring)."""
        spec = os.environ.get("RISKMM_STANDIN_FAIL", "").split(":")
        if len(spec) < 2 or int(spec[0]) != int(os.environ.get("RANK", "0")):
            return
        if int(spec[1]) != StandIn.calls:
            return
        msg = f"stand-in: injected failure on rank {spec[0]} at training forward {spec[1]}"
        if spec[2:] == ["backward"]:

            def fail(grad):
                raise RuntimeError(msg + " (backward)")

            outputs["boxes"].register_hook(fail)
            return
        raise RuntimeError(msg)

    def forward(self, batch: dict, stage: int = 2, features=None) -> dict:
        if self.slow:
            time.sleep(self.slow)
        if self.training:
            StandIn.calls += 1
            if self.pause_at and StandIn.calls == self.pause_at:
                with open(self.release + ".waiting", "w") as f:  # tells the test it waits now
                    f.write(str(StandIn.calls))
                deadline = time.time() + 300
                while not os.path.exists(self.release) and time.time() < deadline:
                    time.sleep(0.02)
        boxes = batch["gt_boxes"].to(self.dtype)  # [B, G, 7]
        b, g, _ = boxes.shape
        refined = boxes + 0.1 * self.encoder(boxes / 10.0)  # [B, G, 7]
        occ = features if features is not None else self.scene_feature(batch)["features"]
        out = {"boxes": refined, "occupancy": occ}
        if stage == 2:
            vm = batch["veh_mask"]
            feats = torch.cat(
                [batch["veh_speed"][..., None], batch["veh_size"], torch.ones_like(vm[..., None])],
                -1,
            )[vm].to(self.dtype)  # [ΣV, 4]
            out["plan"] = self.planner(feats).view(-1, 6, 3)
            out["risk_map"] = torch.softmax(
                torch.zeros(len(feats), self.grid.height * self.grid.width), -1
            )
            out["mpc_failures"] = torch.tensor(0.0)
        n_agents = batch["agent_mask"].shape[1] if "agent_mask" in batch else 2
        out["bits"] = torch.full((b, n_agents), 1024.0)
        if self.training:
            self._injected(out)
        return out

    def loss(self, outputs: dict, batch: dict) -> dict:
        m = batch["gt_mask"]
        if self.exact:  # per-sample means, averaged over the samples
            err = ((outputs["boxes"] - batch["gt_boxes"].to(self.dtype)) ** 2).mean(-1) * m
            det = (err.sum(1) / m.sum(1).clamp(min=1)).mean()
        else:
            det = ((outputs["boxes"] - batch["gt_boxes"].to(self.dtype))[m] ** 2).mean()
        occ = nn.functional.binary_cross_entropy_with_logits(
            outputs["occupancy"], batch["occupancy"].to(self.dtype)
        )
        terms = {"det": det, "occ_bce": occ}
        if "plan" in outputs:
            vm = batch["veh_mask"]
            sq = (outputs["plan"] - batch["veh_future"].to(self.dtype)[vm]) ** 2
            if self.exact:
                dense = sq.new_zeros(vm.shape).masked_scatter(vm, sq.mean((1, 2)))
                terms["plan"] = (dense.sum(1) / vm.sum(1).clamp(min=1)).mean()
            else:
                terms["plan"] = sq.mean()
        terms["total"] = sum(terms.values())
        return terms

    def detect(self, outputs: dict) -> list[dict]:
        out = []
        for boxes in outputs["boxes"].detach():
            k = boxes.shape[0]
            out.append(
                {
                    "boxes": boxes,
                    "scores": torch.linspace(0.9, 0.3, k) if k else torch.zeros(0),
                    "labels": torch.zeros(k, dtype=torch.int64),
                    "future": boxes[:, None, :2].repeat(1, 6, 1),
                }
            )
        return out

    @torch.no_grad()
    def interpret(self, batch: dict) -> list[dict]:
        outputs = self(batch, stage=2)
        plan = outputs["plan"].numpy()
        h, w = self.grid.height, self.grid.width
        res, off = [], 0
        for b in range(batch["veh_mask"].shape[0]):
            v = int(batch["veh_mask"][b].sum())
            rng = np.random.default_rng(b)
            t = 7
            res.append(
                {
                    "risk_map": rng.random((v, h, w)).astype(np.float32),
                    "Q": rng.random((v, t, 4)),
                    "R": np.tile(np.eye(2), (v, t, 1, 1)),
                    "g": rng.normal(size=(v, t, 4)),
                    "h": rng.normal(size=(v, t, 2)),
                    "plan": plan[off : off + v],
                    "veh_ids": batch["veh_ids"][b][batch["veh_mask"][b]].numpy(),
                }
            )
            off += v
        return res


def standin_factory(cfg) -> StandIn:
    return StandIn(cfg)
