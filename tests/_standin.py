"""A small stand-in for ``riskmm.models.RiskMM`` with the same interface (tests only).

It lets the training / evaluation plumbing be tested fast and independently of the networks:
``forward(batch, stage)``, ``loss(outputs, batch)`` (named terms + "total"; stage-2 terms only in
stage 2, whose parameters get no gradient in stage 1), ``detect(outputs)`` and
``interpret(batch)``. It reads only keys that every batch layout has (GT boxes, planner vehicles,
occupancy), uses dropout (so resuming must restore the RNG) and reports ``bits`` and
``mpc_failures``. ``slow`` sleeps per forward so a test can signal a run mid-way.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torch import nn


class StandIn(nn.Module):
    slow: float = 0.0

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.data.bev_grid()
        self.encoder = nn.Sequential(nn.Linear(7, 16), nn.ReLU(), nn.Dropout(0.1), nn.Linear(16, 7))
        self.occ = nn.Conv2d(1, 7, 3, padding=1)
        self.planner = nn.Linear(4, 18)  # stage 2 only

    def forward(self, batch: dict, stage: int = 2) -> dict:
        if self.slow:
            time.sleep(self.slow)
        boxes = batch["gt_boxes"].float()  # [B, G, 7]
        b, g, _ = boxes.shape
        refined = boxes + 0.1 * self.encoder(boxes / 10.0)  # [B, G, 7]
        occ_in = batch["occupancy"][:, :1].float()  # [B, 1, H, W]
        out = {"boxes": refined, "occupancy": self.occ(occ_in)}
        if stage == 2:
            vm = batch["veh_mask"]
            feats = torch.cat(
                [batch["veh_speed"][..., None], batch["veh_size"], torch.ones_like(vm[..., None])],
                -1,
            )[vm].float()  # [ΣV, 4]
            out["plan"] = self.planner(feats).view(-1, 6, 3)
            out["risk_map"] = torch.softmax(
                torch.zeros(len(feats), self.grid.height * self.grid.width), -1
            )
            out["mpc_failures"] = torch.tensor(0.0)
        n_agents = batch["agent_mask"].shape[1] if "agent_mask" in batch else 2
        out["bits"] = torch.full((b, n_agents), 1024.0)
        return out

    def loss(self, outputs: dict, batch: dict) -> dict:
        m = batch["gt_mask"]
        det = ((outputs["boxes"] - batch["gt_boxes"].float())[m] ** 2).mean()
        occ = nn.functional.binary_cross_entropy_with_logits(
            outputs["occupancy"], batch["occupancy"].float()
        )
        terms = {"det": det, "occ_bce": occ}
        if "plan" in outputs:
            vm = batch["veh_mask"]
            terms["plan"] = ((outputs["plan"] - batch["veh_future"].float()[vm]) ** 2).mean()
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
