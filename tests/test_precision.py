"""Mixed precision (issue 16 item 3): ``train.precision`` (riskmm.engine.precision) and the float32
islands of the model (riskmm.models.islands).

The training test runs the demo model at 8 channels on a toy batch, stage 1 then stage 2 (a fresh
AdamW at the paper's lr 2e-4 per stage, as the loop does), STEPS steps each, from one seed and
initialisation, in fp32 and under CPU bf16 autocast. Measured (this machine, STEPS = 3): the total
loss of every step within 0.12 % of fp32, every term within 2.1 % (``det_dir``, a cross-entropy
over the few positive anchors, is the most sensitive; occupancy BCE 0.6 %, ``det_cls`` 0.33 %,
the others below 0.2 %; ``plan`` is ~5e-5 m² on the toy batch's constant-velocity vehicles).
Asserted with margin: every term finite and within ``REL_TERM`` = 10 % (plus ``ABS_TERM`` = 1e-3)
of fp32, the total within ``REL_TOTAL`` = 1 %. (At the demo's lr 2e-3 the first steps of a fresh
Adam turn bf16's gradient noise, sign flips on ~8 % of the backbone's entries, into full lr-sized
steps, and single terms drift apart by tens of per cent within a few steps: a property of Adam's
early steps, not of the islands.)
"""

from __future__ import annotations

import contextlib
import math

import pytest
import torch

from riskmm.config import load_config
from riskmm.data import toy_batch
from riskmm.engine.precision import (
    GradScalerLike,
    autocast_context,
    check_precision,
    enable_tf32,
    restore_tf32,
    tf32_state,
)
from riskmm.models.detection_head import DetectionHead
from riskmm.models.islands import autocast_off, float32_island, to_float32
from riskmm.models.riskmm import RiskMM

SMALL = ["model.channels=8", "model.pfn_channels=8", "model.map_channels=8"]
STEPS = 3  # optimiser steps per stage
LR = 2e-4
REL_TERM, ABS_TERM, REL_TOTAL = 0.10, 1e-3, 0.01


def _train(precision: str | None, cfg, batch):
    """Per step ``{term: float}`` of STEPS steps of stage 1 then of stage 2, and the final
    parameters; ``precision`` None: no context at all. The first stage-2 step's outputs are
    returned too (dtype checks)."""
    torch.manual_seed(0)
    model = RiskMM(cfg)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    scaler = GradScalerLike(precision or "fp32", "cpu")
    history, first_stage2 = [], None
    for stage in (1, 2):
        opt = torch.optim.AdamW(params, lr=LR, weight_decay=0.01)
        for _ in range(STEPS):
            if precision is None:
                outputs = model(batch, stage=stage)
                losses = model.loss(outputs, batch)
            else:
                with autocast_context(precision, "cpu"):
                    outputs = model(batch, stage=stage)
                    losses = model.loss(outputs, batch)
            if stage == 2 and first_stage2 is None:
                first_stage2 = outputs
            opt.zero_grad(set_to_none=True)
            scaler.scale(losses["total"]).backward()
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            scaler.step(opt)
            scaler.update()
            history.append((stage, {k: float(v.detach()) for k, v in losses.items()}))
    return history, [p.detach().clone() for p in model.parameters()], first_stage2


@pytest.fixture(scope="module")
def setup():
    cfg = load_config("demo", SMALL)
    return cfg, toy_batch(cfg.data, batch_size=2, agents=2, boxes=4, seed=3)


@pytest.fixture(scope="module")
def fp32_run(setup):
    return _train("fp32", *setup)


def test_fp32_context_is_bit_identical_to_no_context(setup, fp32_run):
    plain, plain_params, _ = _train(None, *setup)
    run, params, _ = fp32_run
    assert run == plain  # every loss of every step, exactly
    assert all(torch.equal(a, b) for a, b in zip(params, plain_params, strict=True))


def test_bf16_both_stages_finite_and_close_to_fp32(setup, fp32_run):
    ref, _, _ = fp32_run
    run, params, out = _train("bf16", *setup)
    assert [s for s, _ in run] == [1] * STEPS + [2] * STEPS
    for (stage, got), (_, want) in zip(run, ref, strict=True):
        assert got.keys() == want.keys()
        assert all(math.isfinite(v) for v in got.values()), (stage, got)
        for k, v in want.items():
            tol = REL_TOTAL * abs(v) if k == "total" else REL_TERM * abs(v) + ABS_TERM
            assert abs(got[k] - v) <= tol, (stage, k, got[k], v)
    assert all(bool(torch.isfinite(p).all()) for p in params)
    # Under autocast the heavy layers ran in bf16, the islands in float32.
    assert out["features"].dtype == torch.bfloat16
    for k in ("Q", "R", "g", "h"):
        assert out["cost"][k].dtype == torch.float32, k
    assert out["plan"].dtype == out["risk_map"].dtype == torch.float32


def test_decode_under_bf16_gives_float32_boxes_through_nms():
    cfg = load_config("demo", [*SMALL, "model.score_threshold=0.0", "model.pre_nms_top_k=50"])
    torch.manual_seed(0)
    head = DetectionHead(cfg.model, cfg.data.bev_grid()).eval()
    feature = torch.randn(1, 8, *cfg.data.bev_grid().shape)
    with torch.no_grad():
        ref = head.decode(head(feature))[0]
        with autocast_context("bf16", "cpu"):
            out = head(feature)
            assert out["box"].dtype == torch.bfloat16
            det = head.decode(out)[0]
    assert det["boxes"].dtype == det["scores"].dtype == torch.float32
    assert det["boxes"].shape[0] > 0 and ref["boxes"].shape[0] > 0


def test_islands_change_nothing_outside_autocast():
    x = {"a": torch.ones(2), "b": [torch.zeros(1, dtype=torch.float64), "s"], "c": 3}
    assert to_float32(x) is x  # the same objects: fp32 code sees exactly its inputs
    assert isinstance(autocast_off(), contextlib.nullcontext)
    y = to_float32({"a": torch.ones(2, dtype=torch.bfloat16), "b": (torch.ones(1).half(),)})
    assert y["a"].dtype == y["b"][0].dtype == torch.float32

    @float32_island
    def matmul(a, b):
        return a @ b

    a = torch.randn(4, 4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert (a @ a).dtype == torch.bfloat16
        assert matmul(a, a.bfloat16()).dtype == torch.float32
        assert torch.is_autocast_enabled("cpu")  # restored after the island
    assert torch.equal(matmul(a, a), a @ a)


def test_precision_settings():
    with pytest.raises(ValueError, match=r"train\.precision=fp16 needs a CUDA"):
        autocast_context("fp16", "cpu")
    with pytest.raises(ValueError, match=r"train\.precision"):
        check_precision("fp8", "cpu")
    with pytest.raises(ValueError, match=r"train\.precision"):
        load_config("demo", ["train.precision=fp8"])
    assert load_config("demo", ["train.precision=bf16"]).train.precision == "bf16"
    assert load_config("demo").train.precision == "fp32"
    # The scaler is a no-op without fp16: the loss itself, optimizer.step() itself.
    p = torch.nn.Parameter(torch.ones(2))
    opt = torch.optim.SGD([p], lr=1.0)
    scaler = GradScalerLike("bf16", "cpu")
    loss = (p * 2).sum()
    assert scaler.scale(loss) is loss and not scaler.enabled and scaler.get_scale() == 1.0
    loss.backward()
    scaler.unscale_(opt)
    scaler.step(opt)
    scaler.update()
    assert torch.equal(p.detach(), torch.full((2,), -1.0))
    assert scaler.state_dict() == {}
    # TF32 (train.tf32): never off CUDA nor when disabled; on CUDA whatever the precision (an
    # fp32 run too), and restore_tf32 puts the settings back.
    before = tf32_state()
    assert enable_tf32(True, "cpu") == before and tf32_state() == before
    assert enable_tf32(False, "cuda") == before and tf32_state() == before
    try:
        enable_tf32(True, "cuda")
        assert tf32_state() == {"matmul": True, "cudnn": True, "precision": "high"}
    finally:
        restore_tf32(before)
    assert tf32_state() == before
    with pytest.raises(TypeError, match="train.tf32"):
        enable_tf32("bf16", "cuda")
    # the default is on, and a run records it in its config
    assert load_config("demo").train.tf32 is True
    assert load_config("demo").to_dict()["train"]["tf32"] is True


def test_the_training_loop_runs_both_stages_in_bf16(tmp_path):
    """train.precision=bf16 through riskmm.engine.train (autocast on the CPU) on the real model:
    bf16 was used (the backbone's output dtype inside the loop's forward), every logged loss
    finite, and within 10 % of the fp32 run's after the same steps."""
    import json

    from riskmm.engine import train

    class Toy:
        def __init__(self, cfg):
            self.cfg = cfg

        def __len__(self):
            return 4

        def batch(self, indices):
            b = toy_batch(self.cfg.data, batch_size=len(indices), agents=2, boxes=4, seed=1)
            b["index"] = list(indices)
            return b

        def batches(self, lists):
            for b in lists:
                yield self.batch(b)

    logs, seen = {}, {}

    def factory_for(precision):
        def factory(cfg):
            from riskmm.models import build_model

            model = build_model(cfg)
            dtypes = seen.setdefault(precision, set())
            model.backbone.register_forward_hook(lambda m, a, out: dtypes.add(out.dtype))
            return model

        return factory

    for precision in ("fp32", "bf16"):
        cfg = load_config(
            "demo",
            [
                "model.channels=8",
                "model.pfn_channels=8",
                "model.map_channels=8",
                "train.steps_stage1=2",
                "train.steps_stage2=2",
                "train.lr=2e-4",
                f"train.precision={precision}",
            ],
        )
        run = tmp_path / precision
        train(
            cfg,
            run,
            data=Toy(cfg),
            progress=False,
            handle_signals=False,
            model_factory=factory_for(precision),
        )
        logs[precision] = [json.loads(ln) for ln in (run / "log.jsonl").read_text().splitlines()]
    # bf16 really ran: the backbone's convolutions computed in bf16 inside the loop's forward
    # (the frozen perception's F_p cache is filled outside autocast, in float32)
    assert torch.bfloat16 in seen["bf16"] and seen["fp32"] == {torch.float32}
    assert [r["stage"] for r in logs["bf16"]] == [1, 1, 2, 2]
    for a, b in zip(logs["fp32"], logs["bf16"], strict=True):
        assert math.isfinite(b["loss"]) and b["grad_norm"] is not None
        assert b["loss"] == pytest.approx(a["loss"], rel=0.1)
