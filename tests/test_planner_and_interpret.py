"""Issue 15's tests with teeth around the planners, interpret, the warm start and eval's numbers:
each against an independent computation (a hand computation, a rotation, the plain planner)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from riskmm.batch import ego_rows
from riskmm.config import ModelConfig, load_config
from riskmm.data import toy_batch
from riskmm.engine.evaluation import evaluate
from riskmm.engine.loop import load_init_state
from riskmm.grid import BevGrid
from riskmm.models import RiskMM
from riskmm.models.baselines import CNNPlanner
from riskmm.models.cost_map import CostMap
from riskmm.models.planner import MPCPlanner, constant_velocity_plan

SMALL = ["model.channels=8", "model.pfn_channels=8", "model.map_channels=8"]


def _model(extra=()):
    cfg = load_config("demo", [*SMALL, *extra])
    torch.manual_seed(0)
    return RiskMM(cfg.model, cfg.data), cfg


# ---------------------------------------------------------------------------------------------
# planners


@pytest.mark.parametrize("extra", [0, 3])
def test_an_untrained_residual_cnn_plans_constant_velocity(extra):
    grid = BevGrid(-20, -20, 20, 20, 1.6)
    torch.manual_seed(0)
    p = CNNPlanner(ModelConfig(channels=8, cost_hidden=16), grid, steps=5, extra=extra)
    feat = torch.randn(2, 8, *grid.shape)
    pose = torch.tensor([[[0.0, 0.0, 0.0], [5.0, 3.0, 1.0]], [[-4.0, 2.0, -2.0], [0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True], [True, False]])
    speed = torch.tensor([[5.0, 2.0], [7.0, 0.0]])
    cmd = torch.eye(3)[:extra] if extra else None
    plan = p(feat, pose, mask, speed, cmd)
    torch.testing.assert_close(plan, constant_velocity_plan(speed[mask], 5), rtol=0, atol=0)


@pytest.mark.parametrize("residual", [True, False])
def test_rotating_the_scene_with_the_vehicle_leaves_its_own_frame_plan_unchanged(residual):
    # A square grid centred at the origin: rot90 of the map maps cell centres onto cell centres,
    # so a vehicle rotated with the scene crops exactly the same features.
    grid = BevGrid(-16, -16, 16, 16, 1.6)
    torch.manual_seed(1)
    p = CNNPlanner(ModelConfig(channels=8, cost_hidden=16), grid, residual=residual)
    with torch.no_grad():
        p.head[-1].weight.normal_(0, 0.1)  # a planner that reads the crop
    feat = torch.randn(1, 8, *grid.shape)
    pose = torch.tensor([[[3.2, -1.6, 0.3]]])
    mask = torch.tensor([[True]])
    speed = torch.tensor([[4.0]])
    # rotate the scene by +90°: (x, y) -> (-y, x); rows follow y, columns x
    # F'(x, y) = F(y, -x): F'[i, j] = F[N - 1 - j, i] (row i <-> y, column j <-> x)
    feat_r = feat.flip(2).transpose(2, 3)
    x, y, yaw = pose[0, 0]
    pose_r = torch.tensor([[[-y, x, yaw + math.pi / 2]]])
    a = p(feat, pose, mask, speed)
    b = p(feat_r, pose_r, mask, speed)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(a, constant_velocity_plan(speed[mask]), atol=1e-3)


def test_the_relinearised_planner_equals_the_plain_one_on_straight_driving():
    torch.manual_seed(0)
    cm = CostMap(8, hidden=16, param="residual", extra=0)
    f_r = torch.randn(4, 8)
    speed = torch.tensor([0.0, 3.0, 8.0, 12.0])
    size = torch.tensor([[4.5, 1.8]] * 4)
    cost = cm(f_r, None, speed)  # untrained residual cost: its optimum is constant velocity
    plain = MPCPlanner(ModelConfig())(cost, speed, size)["plan"]
    relin = MPCPlanner(ModelConfig(relinearize=True))(cost, speed, size)["plan"]
    torch.testing.assert_close(plain, constant_velocity_plan(speed), rtol=0, atol=1e-5)
    torch.testing.assert_close(relin, plain, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# interpret


@pytest.mark.parametrize(
    "extra",
    [
        (),
        (
            "model.route_command=true",
            "model.cost_param=residual",
            "model.risk_feature=attention",
            "model.risk_geometry=true",
        ),
    ],
)
def test_interpret_rows_are_the_forward_pass_rows(extra):
    model, cfg = _model(extra)
    batch = toy_batch(cfg.data, batch_size=2, agents=2, boxes=6, seed=4)
    batch["veh_mask"][1, -1] = False  # the samples now have different vehicle counts
    counts = batch["veh_mask"].sum(1).tolist()
    assert counts[0] != counts[1]
    model.eval()
    with torch.no_grad():
        out = model(batch, stage=2)
    per = model.interpret(batch)
    h, w = cfg.data.bev_grid().shape
    off = 0
    for b, n in enumerate(counts):
        it = per[b]
        assert it["risk_map"].shape == (n, h, w)
        np.testing.assert_array_equal(
            it["risk_map"].reshape(n, -1), out["risk_map"][off : off + n].numpy()
        )
        q = torch.diagonal(out["cost"]["Q"][off : off + n], dim1=-2, dim2=-1).numpy()
        np.testing.assert_array_equal(it["Q"], q)
        np.testing.assert_array_equal(it["plan"], out["plan"][off : off + n].numpy())
        np.testing.assert_array_equal(it["veh_ids"], batch["veh_ids"][b][batch["veh_mask"][b]])
        off += n


# ---------------------------------------------------------------------------------------------
# the warm start


def test_the_warm_start_loads_every_perception_tensor_and_refuses_a_partial_one():
    src, _ = _model()
    dst, _ = _model(["model.planner=cnn"])
    torch.manual_seed(5)
    for p in src.parameters():  # make the two differ everywhere
        p.data.normal_()
    fresh = {k: v.clone() for k, v in dst.state_dict().items()}
    loaded = load_init_state(dst, src.state_dict())
    own = dst.state_dict()
    prefixes = tuple(f"{m}." for m in dst.PERCEPTION)
    for name, t in src.state_dict().items():
        if name.startswith(prefixes):
            assert name in loaded
            torch.testing.assert_close(own[name], t, rtol=0, atol=0)
    # every other tensor keeps the run's own fresh initialisation, bit for bit
    rest = [k for k in own if not k.startswith(prefixes)]
    assert rest and not set(rest) & set(loaded)
    for name in rest:
        assert torch.equal(own[name], fresh[name]), name
    # with the occupancy heads in the perception (model.occupancy_stage=1) they are loaded too
    dst1, _ = _model(["model.occupancy_stage=1"])
    src1, _ = _model(["model.occupancy_stage=1"])
    for p in src1.parameters():
        p.data.normal_()
    loaded1 = load_init_state(dst1, src1.state_dict())
    assert any(k.startswith("occupancy_head.") for k in loaded1)
    assert not any(k.startswith(("risk_map.", "cost_map.")) for k in loaded1)
    partial = {k: v for k, v in src.state_dict().items() if not k.startswith("backbone.")}
    with pytest.raises(ValueError, match="lacks the perception tensor backbone"):
        load_init_state(dst, partial)
    other, _ = _model(["model.channels=16", "model.pfn_channels=16"])
    with pytest.raises(ValueError, match="has shape"):
        load_init_state(dst, other.state_dict())


# ---------------------------------------------------------------------------------------------
# eval's planning numbers by hand


class _KnownPlanner(torch.nn.Module):
    """A stand-in whose ego plan is its GT future shifted by (dx, dy): ADE = hypot(dx, dy)."""

    def __init__(self, shift):
        super().__init__()
        self.shift = torch.tensor(shift)
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def forward(self, batch, stage=2):
        plan = batch["veh_future"][batch["veh_mask"]].clone()
        rows = ego_rows(batch)
        plan[rows, :, :2] += self.shift
        b, t = batch["occupancy"].shape[:2]
        return {"plan": plan, "occupancy": torch.zeros_like(batch["occupancy"]), "boxes": None}

    def detect(self, outputs):
        n = outputs["occupancy"].shape[0]
        return [
            {"boxes": torch.zeros(0, 7), "scores": torch.zeros(0), "future": torch.zeros(0, 6, 2)}
        ] * n


class _FixedSource:
    def __init__(self, batch):
        self.b = batch

    def __len__(self):
        return self.b["veh_mask"].shape[0]

    def batch(self, indices):
        assert list(indices) == list(range(len(self)))
        return self.b


def _ego_second(batch, b):
    """Moves sample b's ego from vehicle 0 to vehicle 1 (every veh_* key)."""
    for k in [k for k in batch if k.startswith("veh_")]:
        v = batch[k][b].clone()
        v[[0, 1]] = v[[1, 0]]
        batch[k][b] = v


def test_eval_ade_and_cr_equal_a_hand_computation_with_the_ego_not_first():
    cfg = load_config("demo")
    batch = toy_batch(cfg.data, batch_size=2, agents=2, boxes=4, seed=2)
    batch["scenario"] = ["s0", "s1"]
    _ego_second(batch, 1)
    assert ego_rows(batch)[1] == int(batch["veh_mask"][0].sum()) + 1
    # GT road users far away: no TTC conflict for any plan, so CR = 0 by hand ...
    batch["gt_boxes"][..., :2] += 500.0
    batch["gt_future"] += 500.0
    r = evaluate(_KnownPlanner((0.3, 0.4)), _FixedSource(batch), cfg, batch_size=2, n_boot=20)
    assert r["metrics"]["ade"] == pytest.approx(0.5, abs=1e-6)  # hypot(0.3, 0.4)
    assert r["metrics"]["cr"] == 0.0 and r["metrics"]["box_collision_rate"] == 0.0
    # constant velocity by hand: each ego's |v0·t − GT| over its 6 steps
    want = []
    for b in range(2):
        e = int(torch.nonzero(batch["veh_is_ego"][b])[0])
        gt = batch["veh_future"][b, e, :, :2].double()
        t = 0.5 * torch.arange(1, 7, dtype=torch.float64)
        cv = torch.stack([batch["veh_speed"][b, e].double() * t, torch.zeros(6).double()], -1)
        want.append(float((cv - gt).norm(dim=-1).mean()))
    assert r["references"]["constant_velocity"]["ade"] == pytest.approx(np.mean(want), abs=1e-5)
    assert r["meta"]["scenes"] == 2 and r["ci95"]["ade"] == pytest.approx([0.5, 0.5], abs=1e-6)
    # ... and a road user parked on the ego's planned path of sample 0: that scenario collides
    e = int(torch.nonzero(batch["veh_is_ego"][0])[0])
    on_path = batch["veh_future"][0, e, 2, :2] + torch.tensor([0.3, 0.4])
    batch["gt_boxes"][0, 0, :2] = on_path
    batch["gt_boxes"][0, 0, 6] = 0.0
    batch["gt_future"][0, 0] = on_path
    batch["gt_future_valid"][0, 0] = True
    r = evaluate(_KnownPlanner((0.3, 0.4)), _FixedSource(batch), cfg, batch_size=2, n_boot=0)
    assert r["metrics"]["box_collision_rate"] == pytest.approx(0.5)
    assert r["metrics"]["cr"] == pytest.approx(0.5)
