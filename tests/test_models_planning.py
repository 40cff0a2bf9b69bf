"""Risk map, cost map, MPC planner, planning losses, baselines and interpret (issue 10; paper
Sec. III-B/C). Small grids and hand-built scenes; every test asserts numbers."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from torch import nn

from riskmm.config import ModelConfig, load_config
from riskmm.data import BevGrid, toy_batch
from riskmm.metrics.planning import ade
from riskmm.models.baselines import CNNPlanner, ModularPlanner, detections_from_gt
from riskmm.models.cost_map import CostMap, r_from_params
from riskmm.models.interpret import interpret
from riskmm.models.planner import (
    MPCPlanner,
    collision_penalty,
    constant_velocity_plan,
    plan_to_ego,
    planning_loss,
)
from riskmm.models.risk_map import RiskMap, cell_centres

SMALL = BevGrid(-16.0, -8.0, 16.0, 8.0, 1.0)  # 16 x 32 cells


def _paint(grid: BevGrid, b: int, c: int, centres: list[list[tuple]], radius: float = 2.0):
    """A feature map [b, c, H, W]: channel k of a disc of ``radius`` around centre (x, y) gets
    value vals[k] for every (x, y, *vals) in centres[sample]."""
    cen = cell_centres(grid)
    f = torch.zeros(b, c, cen.shape[0])
    for i, items in enumerate(centres):
        for x, y, *vals in items:
            near = (cen - torch.tensor([x, y])).norm(dim=-1) < radius
            for k, v in enumerate(vals):
                f[i, k, near] = v
    return f.reshape(b, c, *grid.shape)


# ---------------------------------------------------------------------------------------------
# risk map
# ---------------------------------------------------------------------------------------------


def test_risk_map_rows_are_distributions_in_mask_order():
    torch.manual_seed(0)
    rm = RiskMap(8, 2, SMALL)
    feat = torch.randn(2, 8, *SMALL.shape)
    xy = torch.tensor([[[0.0, 0.0], [5.0, 2.0], [-3.0, 1.0]], [[1.0, -1.0], [9.0, 9.0], [2, 3]]])
    mask = torch.tensor([[True, True, False], [True, False, True]])
    f_r, w_r, _ = rm(feat, xy, mask)
    assert f_r.shape == (4, 8) and w_r.shape == (4, SMALL.height * SMALL.width)
    assert float(w_r.detach().min()) >= 0
    torch.testing.assert_close(w_r.sum(1), torch.ones(4), atol=1e-5, rtol=0)
    # Order: batch-major, then vehicle index; a masked vehicle's position changes nothing.
    xy2 = xy.clone()
    xy2[0, 2] = torch.tensor([7.0, -7.0])
    xy2[1, 1] = torch.tensor([-9.0, 0.0])
    f2, w2, _ = rm(feat, xy2, mask)
    torch.testing.assert_close(f2, f_r)
    one_f, one_w, _ = rm(feat[1:], xy[1:, 2:], torch.tensor([[True]]))
    torch.testing.assert_close(one_f[0], f_r[3], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(one_w[0], w_r[3], atol=1e-6, rtol=1e-5)


def test_risk_map_shifts_toward_a_vehicle_in_the_ego_path():
    """Constructed weights: keys read channel 0 (occupancy), every head's query is a constant,
    position embeddings off. Placing a vehicle 10 m ahead of the ego moves the ego's attention
    mass onto it."""
    c, heads = 8, 2
    rm = RiskMap(c, heads, SMALL)
    with torch.no_grad():
        for p in rm.parameters():
            p.zero_()
        rm.norm.weight.fill_(1.0)
        w = rm.attn.in_proj_weight  # [3C, C]: q, k, v
        b = rm.attn.in_proj_bias
        d = c // heads
        for hd in range(heads):
            b[hd * d] = 4.0  # query
            w[c + hd * d, 0] = 4.0  # key <- occupancy
            w[2 * c + hd * d, 0] = 1.0  # value <- occupancy
        rm.attn.out_proj.weight.copy_(torch.eye(c))
    ego = (0.0, 0.0, 1.0)
    empty = _paint(SMALL, 1, c, [[ego]])
    placed = _paint(SMALL, 1, c, [[ego, (10.0, 0.0, 1.0)]])
    mask = torch.tensor([[True]])
    xy = torch.zeros(1, 1, 2)
    _, w0, _ = rm(empty, xy, mask)
    _, w1, _ = rm(placed, xy, mask)
    near = (cell_centres(SMALL) - torch.tensor([10.0, 0.0])).norm(dim=-1) < 3.0
    m0, m1 = float(w0[0, near].sum().detach()), float(w1[0, near].sum().detach())
    torch.testing.assert_close(w1.sum(1), torch.ones(1), atol=1e-5, rtol=0)
    assert m0 < 0.05 and m1 > 0.3, (m0, m1)
    # The risk feature carries it too: the attended occupancy (channel 0) went up.
    f0, _, _ = rm(empty, xy, mask)
    f1, _, _ = rm(placed, xy, mask)
    assert not torch.allclose(f0, f1)


# ---------------------------------------------------------------------------------------------
# cost map
# ---------------------------------------------------------------------------------------------

_any_float = st.floats(allow_nan=False, allow_infinity=True, width=32)


@given(st.lists(_any_float, min_size=4, max_size=4), st.sampled_from([1e-3, 1e-2, 0.5]))
def test_r_is_symmetric_positive_definite_for_any_input(z, r_floor):
    for dtype in (torch.float32, torch.float64):
        r = r_from_params(torch.tensor(z, dtype=dtype), r_floor)
        assert torch.equal(r, r.transpose(-1, -2))
        eig = torch.linalg.eigvalsh(r.double())
        tol = 1e-9 if dtype == torch.float64 else 1e-4
        assert float(eig.min()) >= r_floor - tol, (z, eig)
        torch.linalg.cholesky(r)  # numerically PD in its own dtype


def test_cost_map_shapes_floors_and_nearly_free_init():
    torch.manual_seed(0)
    cm = CostMap(8, steps=7, hidden=16, r_floor=0.01, q_floor=0.05)
    out = cm(1e4 * torch.randn(5, 8))
    assert out["Q"].shape == (5, 7, 4, 4) and out["R"].shape == (5, 7, 2, 2)
    assert out["g"].shape == (5, 7, 4) and out["h"].shape == (5, 7, 2)
    assert out["Z"].shape == (5, 7, 14)
    q = torch.diagonal(out["Q"], dim1=-2, dim2=-1).detach()
    assert float(q.min()) >= 0.05
    assert torch.count_nonzero(out["Q"] - torch.diag_embed(q)) == 0
    assert float(torch.linalg.eigvalsh(out["R"].detach()).min()) >= 0.01 - 1e-6


def test_untrained_planner_is_close_to_constant_velocity():
    cfg = load_config("demo")
    grid = cfg.data.bev_grid()
    batch = toy_batch(cfg.data, batch_size=2, boxes=8)
    m = batch["veh_mask"]
    torch.manual_seed(0)
    rm, cm, pl = RiskMap(32, 4, grid), CostMap(32), MPCPlanner(cfg.model)
    f_r, _, _ = rm(torch.randn(2, 32, *grid.shape), batch["veh_pose"][..., :2], m)
    # (the demo plans along each vehicle's route: the toy routes are the line ahead)
    out = pl(cm(f_r), batch["veh_speed"][m], batch["veh_size"][m], batch["veh_route"][m])
    assert out["plan"].shape == (int(m.sum()), 6, 3)
    assert out["X"].shape == (int(m.sum()), 7, 4) and out["U"].shape == (int(m.sum()), 7, 2)
    assert bool((out["status"] == 0).all())
    cv = constant_velocity_plan(batch["veh_speed"][m])
    # toy speeds are <= 8 m/s: the nearly free cost moves the 3 s plan by centimetres.
    assert float((out["plan"] - cv).abs().max().detach()) < 0.2
    torch.testing.assert_close(out["X"][:, 0, 1], batch["veh_speed"][m])


def test_relinearized_planner_matches_on_straight_driving():
    cfg = ModelConfig(relinearize=True)
    pl = MPCPlanner(cfg)
    n = 3
    cost = {
        "Q": torch.diag_embed(torch.tensor([0.0, 1.0, 0.1, 0.1]).expand(n, 7, 4)),
        "R": torch.eye(2).expand(n, 7, 2, 2),
        "g": torch.zeros(n, 7, 4),
        "h": torch.zeros(n, 7, 2),
    }
    cost["g"][:, :, 1] = -torch.tensor([4.0, 6.0, 8.0])[:, None]  # target speeds = v0 + {-1,0,1}
    speed = torch.tensor([5.0, 6.0, 7.0])
    out = pl(cost, speed, torch.tensor([[4.5, 1.8]] * n))
    v_end = out["X"][:, -1, 1]
    assert float(v_end[0]) < 5 and abs(float(v_end[1]) - 6) < 1e-5 and float(v_end[2]) > 7
    assert float(out["plan"][..., 1:].abs().max()) < 1e-5  # no lateral motion


# ---------------------------------------------------------------------------------------------
# gradients through the MPC
# ---------------------------------------------------------------------------------------------


def _tiny_pipeline(dtype):
    torch.manual_seed(0)
    enc = nn.Conv2d(3, 8, 3, padding=1).to(dtype)
    rm = RiskMap(8, 2, SMALL).to(dtype)
    cm = CostMap(8, hidden=16).to(dtype)
    with torch.no_grad():  # a less trivial cost than the nearly free initial one
        cm.mlp[-1].weight.mul_(30.0)
    pl = MPCPlanner(ModelConfig())
    x = torch.randn(1, 3, *SMALL.shape, dtype=dtype)
    batch = {
        "veh_mask": torch.tensor([[True, True]]),
        "veh_pose": torch.tensor([[[0.0, 0.0, 0.0], [6.0, 3.0, 0.5]]], dtype=dtype),
        "veh_speed": torch.tensor([[5.0, 3.0]], dtype=dtype),
        "veh_size": torch.tensor([[[4.5, 1.8], [4.0, 1.7]]], dtype=dtype),
        "veh_future_valid": torch.ones(1, 2, 6, dtype=torch.bool),
    }
    t = 0.5 * torch.arange(1, 7, dtype=dtype)
    fut = torch.zeros(1, 2, 6, 3, dtype=dtype)
    fut[0, 0, :, 0] = 5 * t - 0.3 * t**2
    fut[0, 0, :, 1] = 0.1 * t**2
    fut[0, 1, :, 0] = 3 * t + 0.2 * t**2
    batch["veh_future"] = fut

    def loss():
        f = enc(x)
        f_r, _, _ = rm(f, batch["veh_pose"][..., :2], batch["veh_mask"])
        out = pl(cm(f_r), batch["veh_speed"][0], batch["veh_size"][0])
        return planning_loss(out["plan"], batch)["plan"]

    return enc, loss


def test_planning_loss_reaches_an_encoder_weight_through_the_mpc():
    """Finite difference (f64, central) of one weight of the conv encoder vs autograd: the only
    path from that weight to the loss is risk map -> cost map -> mpc_solve -> plan."""
    enc, loss = _tiny_pipeline(torch.float64)
    loss().backward()
    auto = float(enc.weight.grad[2, 1, 1, 1])
    eps = 1e-6
    with torch.no_grad():
        w = enc.weight
        w[2, 1, 1, 1] += eps
        up = float(loss())
        w[2, 1, 1, 1] -= 2 * eps
        down = float(loss())
        w[2, 1, 1, 1] += eps
    fd = (up - down) / (2 * eps)
    assert abs(auto) > 1e-6
    assert abs(auto - fd) <= 1e-6 * max(1.0, abs(fd)), (auto, fd)


@pytest.mark.filterwarnings("ignore:mpc_solve backward")
def test_an_infeasible_vehicle_gives_finite_gradients():
    cfg = ModelConfig(u_min=(-0.5, -0.1), u_max=(0.5, 0.1))
    torch.manual_seed(0)
    cm = CostMap(8, hidden=16)
    pl = MPCPlanner(cfg)
    f_r = torch.randn(3, 8)
    # Vehicle 1 starts 5 m/s above v_max and may brake at 0.5 m/s² only: infeasible.
    speed = torch.tensor([5.0, cfg.v_max + 5.0, 8.0])
    from riskmm.engine.runlog import mpc_failure_count
    from riskmm.ops import mpc_failures

    mpc_failures(reset=True)
    out = pl(cm(f_r), speed, torch.tensor([[4.5, 1.8]] * 3))
    assert out["status"].tolist()[1] != 0 and out["status"][[0, 2]].tolist() == [0, 0]
    # The failure counters: the op's process-wide ones (3 problems, 1 unsolved, counted once)
    # and the one the run log reads from the planner's outputs.
    counts = mpc_failures(reset=True)
    assert counts["problems"] == 3
    assert counts["infeasible"] + counts["max_iter"] + counts["not_pd"] == 1
    assert mpc_failure_count({"plan_status": out["status"]}) == 1.0
    assert bool(torch.isfinite(out["plan"]).all())
    torch.testing.assert_close(out["plan"][1], constant_velocity_plan(speed[1:2])[0])
    target = constant_velocity_plan(speed) + 0.3
    ((out["plan"] - target) ** 2).mean().backward()
    grads = [p.grad for p in cm.parameters()]
    assert all(bool(torch.isfinite(g).all()) for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


# ---------------------------------------------------------------------------------------------
# a short stage-2 run
# ---------------------------------------------------------------------------------------------


def _scene(grid: BevGrid, c: int, seed: int = 1):
    """toy_batch with per-vehicle accelerations and lateral drifts (not constant velocity), and a
    fixed feature map with them painted at each vehicle (what a trained encoder would provide)."""
    cfg = load_config("demo")
    batch = toy_batch(cfg.data, batch_size=2, boxes=12, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    v0 = batch["veh_speed"]
    acc = torch.maximum(torch.rand(v0.shape, generator=gen) * 3 - 1.5, -v0 / 3)
    lat = torch.rand(v0.shape, generator=gen) * 0.4 - 0.2
    t = 0.5 * torch.arange(1, 7)
    s = v0[..., None] * t + 0.5 * acc[..., None] * t**2
    lane = lat[..., None] * t**2
    yaw = torch.atan2(2 * lat[..., None] * t, v0[..., None] + acc[..., None] * t)
    batch["veh_future"] = torch.stack([s, lane, yaw], -1)
    items = [
        [
            (
                *batch["veh_pose"][b, v, :2].tolist(),
                1.0,
                acc[b, v] / 1.5,
                lat[b, v] / 0.2,
                v0[b, v] / 8,
            )
            for v in range(v0.shape[1])
        ]
        for b in range(2)
    ]
    feat = _paint(grid, 2, c, items, radius=2.5)
    feat[:, 4:] = 0.1 * torch.randn(2, c - 4, *grid.shape, generator=gen)
    return cfg, batch, feat


def test_short_stage2_run_beats_constant_velocity():
    cfg = load_config("demo")
    grid = BevGrid(*cfg.data.eval_range[:2], *cfg.data.eval_range[2:], 3.2)  # 25 x 44
    c = 16
    cfg, batch, feat = _scene(grid, c)
    m = batch["veh_mask"]
    torch.manual_seed(0)
    rm, cm, pl = RiskMap(c, 4, grid), CostMap(c), MPCPlanner(cfg.model)
    opt = torch.optim.Adam([*rm.parameters(), *cm.parameters()], lr=3e-3)
    gt = batch["veh_future"][m][..., :2]
    speed, size = batch["veh_speed"][m], batch["veh_size"][m]
    ade_cv = ade(constant_velocity_plan(speed)[..., :2], gt)
    for _ in range(80):
        f_r, _, _ = rm(feat, batch["veh_pose"][..., :2], m)
        out = pl(cm(f_r), speed, size, batch["veh_route"][m])
        loss = planning_loss(out["plan"], batch, cfg.model)["plan"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        f_r, _, _ = rm(feat, batch["veh_pose"][..., :2], m)
        plan = pl(cm(f_r), speed, size, batch["veh_route"][m])["plan"]
    ade_plan = ade(plan[..., :2], gt)
    print(f"stage-2 run: ADE {ade_plan:.3f} m vs constant velocity {ade_cv:.3f} m")
    assert ade_cv > 0.8  # the scene is far from constant velocity
    assert ade_plan < 0.3 * ade_cv, (ade_plan, ade_cv)


# ---------------------------------------------------------------------------------------------
# baselines
# ---------------------------------------------------------------------------------------------


def test_cnn_planner_shape_and_it_trains_through_the_planning_loss():
    grid = BevGrid(-70.4, -40.0, 70.4, 40.0, 3.2)
    c = 16
    cfg, batch, feat = _scene(grid, c)
    model_cfg = ModelConfig(channels=c, cost_hidden=32)
    torch.manual_seed(0)
    cnn = CNNPlanner(model_cfg, grid)
    m = batch["veh_mask"]
    plan = cnn(feat, batch["veh_pose"], m, speed=batch["veh_speed"])
    assert plan.shape == (int(m.sum()), 6, 3)
    no_speed = cnn(feat, batch["veh_pose"], m)
    assert no_speed.shape == plan.shape
    opt = torch.optim.Adam(cnn.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        loss = planning_loss(cnn(feat, batch["veh_pose"], m, speed=batch["veh_speed"]), batch)
        opt.zero_grad()
        loss["plan"].backward()
        opt.step()
        first = float(loss["plan"].detach()) if first is None else first
    print(f"CNN planner: planning loss {first:.3f} -> {float(loss['plan'].detach()):.3f}")
    assert float(loss["plan"].detach()) < 0.5 * first, first


def test_modular_planner_slows_for_a_predicted_agent_ahead():
    cfg = ModelConfig()
    mod = ModularPlanner(cfg)
    t = 0.5 * torch.arange(1, 7)
    pose = torch.tensor([[[0.0, 0.0, 0.0]]])
    size = torch.tensor([[[4.5, 1.8]]])
    speed = torch.tensor([[8.0]])
    mask = torch.tensor([[True]])

    def dets(ahead: float):
        fut = torch.stack([ahead + 2.0 * t, torch.zeros(6)], -1)  # slower car ahead
        return [{"boxes": torch.tensor([[ahead, 0, -1, 4.2, 1.8, 1.6, 0]]), "future": fut[None]}]

    free = mod(
        [{"boxes": torch.zeros(0, 7), "future": torch.zeros(0, 6, 2)}], pose, size, speed, mask
    )
    near = mod(dets(12.0), pose, size, speed, mask)
    assert free.shape == near.shape == (1, 6, 3)
    torch.testing.assert_close(free, constant_velocity_plan(speed[0]), atol=1e-4, rtol=0)
    assert float(near[0, -1, 0]) < float(free[0, -1, 0]) - 1.0
    # GT as detections, on a toy batch: right shape, finite, vehicles skip themselves.
    batch = toy_batch(load_config("demo").data, batch_size=2, boxes=8)
    m = batch["veh_mask"]
    plan = mod(
        detections_from_gt(batch), batch["veh_pose"], batch["veh_size"], batch["veh_speed"], m
    )
    assert plan.shape == (int(m.sum()), 6, 3) and bool(torch.isfinite(plan).all())
    field = mod.risk_field(detections_from_gt(batch), BevGrid(-70.4, -40, 70.4, 40, 3.2))
    assert field.shape == (2, 6, 25, 44) and float(field.max()) > 0.5


# ---------------------------------------------------------------------------------------------
# RiskMM* collision penalty
# ---------------------------------------------------------------------------------------------


def _pair_batch(offset: float):
    """The ego driving at 5 m/s along x and one GT agent driving beside it at lateral offset
    ``offset`` (m), plus a GT box at the ego's own place (itself; must be skipped)."""
    t = 0.5 * torch.arange(1, 7)
    ego_fut = torch.stack([5 * t, torch.zeros(6), torch.zeros(6)], -1)
    agent = torch.stack([5 * t, torch.full((6,), offset)], -1)
    itself = torch.stack([5 * t, torch.zeros(6)], -1)
    return {
        "veh_mask": torch.tensor([[True]]),
        "veh_is_ego": torch.tensor([[True]]),
        "veh_pose": torch.zeros(1, 1, 3),
        "veh_size": torch.tensor([[[4.5, 1.8]]]),
        "veh_future": ego_fut[None, None],
        "veh_future_valid": torch.ones(1, 1, 6, dtype=torch.bool),
        "gt_boxes": torch.tensor(
            [[[0, offset, -1, 4.2, 1.8, 1.6, 0], [0, 0, -1, 4.5, 1.8, 1.6, 0]]]
        ),
        "gt_future": torch.stack([agent, itself])[None],
        "gt_future_yaw": torch.zeros(1, 2, 6),
        "gt_future_valid": torch.ones(1, 2, 6, dtype=torch.bool),
        "gt_mask": torch.tensor([[True, True]]),
    }


def test_collision_penalty_zero_unless_cr_flags_and_growing_as_an_agent_approaches():
    plan = constant_velocity_plan(torch.tensor([5.0]))
    # Side by side at the same speed: CR flags only boxes that already overlap (1.8 m wide
    # each: offsets below 1.8 m). (Below SELF_RADIUS = 1 m the agent would be the vehicle.)
    offsets = [20.0, 6.0, 3.0, 2.0, 1.85, 1.75, 1.5, 1.25, 1.05]
    pens = [float(collision_penalty(plan, _pair_batch(o))) for o in offsets]
    assert pens[:5] == [0.0] * 5, pens
    assert all(b > a for a, b in zip(pens[5:], pens[6:], strict=False)), pens
    assert pens[5] > 0
    # The loss term: weighted by collision_penalty, absent when it is 0; it pushes the plan away.
    batch = _pair_batch(1.5)
    p = plan.clone().requires_grad_()
    terms = planning_loss(p, batch, ModelConfig(collision_penalty=2.0))
    assert set(terms) == {"plan", "collision"}
    torch.testing.assert_close(terms["collision"], 2.0 * collision_penalty(plan, batch))
    terms["collision"].backward()
    assert float(p.grad[:, :, 1].sum()) > 0  # gradient descent moves y down, away from y = 1.5
    assert set(planning_loss(plan, batch, ModelConfig())) == {"plan"}


def _one_agent_batch(agent_xy, agent_yaw, agent_v, agent_len):
    """The ego (4.5 × 1.8 m) at the origin and one GT agent moving straight at ``agent_v`` m/s."""
    t = 0.5 * torch.arange(0, 7, dtype=torch.float64)
    c, s = math.cos(agent_yaw), math.sin(agent_yaw)
    xy = torch.tensor(agent_xy, dtype=torch.float64) + agent_v * t[:, None] * torch.tensor([c, s])
    return {
        "veh_mask": torch.tensor([[True]]),
        "veh_is_ego": torch.tensor([[True]]),
        "veh_pose": torch.zeros(1, 1, 3),
        "veh_size": torch.tensor([[[4.5, 1.8]]]),
        "veh_future": torch.zeros(1, 1, 6, 3),
        "veh_future_valid": torch.ones(1, 1, 6, dtype=torch.bool),
        "gt_boxes": torch.tensor([[[*agent_xy, -1.0, agent_len, 1.8, 1.6, agent_yaw]]]).float(),
        "gt_future": xy[1:].float()[None, None],
        "gt_future_yaw": torch.full((1, 1, 6), agent_yaw),
        "gt_future_valid": torch.ones(1, 1, 6, dtype=torch.bool),
        "gt_mask": torch.tensor([[True]]),
    }


@given(
    st.floats(2.0, 30.0),  # agent x (m)
    st.floats(-6.0, 6.0),  # agent y (m)
    st.floats(-math.pi, math.pi),  # agent heading
    st.floats(0.0, 10.0),  # agent speed
    st.floats(0.0, 12.0),  # ego speed
    st.floats(-0.15, 0.15),  # ego lateral drift per step (m)
    st.floats(3.5, 9.0),  # agent length
)
@settings(max_examples=120, deadline=None)
@example(12.0, 0.0, 0.0, 0.0, 10.0, 0.0, 4.5)  # a stopped car ahead: flagged
@example(12.0, 4.0, 0.0, 0.0, 10.0, 0.0, 4.5)  # the same one lane over (4 m): not flagged
@example(25.0, 0.0, math.pi, 8.0, 8.0, 0.0, 4.5)  # head-on: flagged
def test_collision_penalty_changes_the_gradient_exactly_of_plans_cr_flags(
    ax, ay, ayaw, av, ev, drift, alen
):
    from riskmm.metrics.planning import collision_flags

    batch = _one_agent_batch((ax, ay), ayaw, av, alen)
    plan = constant_velocity_plan(torch.tensor([ev]))
    plan[0, :, 1] = drift * torch.arange(1, 7)
    plan = plan.requires_grad_()
    pen = collision_penalty(plan, batch)
    pen.backward()
    ego = torch.cat([torch.zeros(1, 1, 3), plan.detach()], 1).double()
    agents = torch.cat(
        [
            batch["gt_boxes"][:, :, None, [0, 1, 6]],
            torch.cat([batch["gt_future"], batch["gt_future_yaw"][..., None]], -1),
        ],
        2,
    ).double()
    flagged = bool(
        collision_flags(
            ego,
            torch.tensor([[4.5, 1.8]]).double(),
            agents,
            torch.tensor([[[alen, 1.8]]]).double(),
            torch.ones(1, 1, 7, dtype=torch.bool),
        )[0]
    )
    if flagged:
        assert float(pen.detach()) > 0 and float(plan.grad.abs().sum()) > 0
    else:
        assert float(pen.detach()) == 0.0 and float(plan.grad.abs().sum()) == 0.0


def test_collision_penalty_uses_ego_frame_poses_and_the_ego_future():
    """A non-ego vehicle (yawed) whose plan runs into the ego's GT future is penalised; its own GT
    box is skipped."""
    batch = _pair_batch(30.0)  # the GT agent far away
    batch["veh_mask"] = torch.tensor([[True, True]])
    batch["veh_is_ego"] = torch.tensor([[True, False]])
    # Vehicle 1 20 m ahead of the ego, facing it (yaw π).
    batch["veh_pose"] = torch.tensor([[[0.0, 0.0, 0.0], [20.0, 0.0, math.pi]]])
    batch["veh_size"] = torch.tensor([[[4.5, 1.8], [4.5, 1.8]]])
    batch["veh_future"] = torch.cat([batch["veh_future"], torch.zeros(1, 1, 6, 3)], 1)
    batch["veh_future_valid"] = torch.ones(1, 2, 6, dtype=torch.bool)
    batch["gt_boxes"][0, 1, :2] = torch.tensor([20.0, 0.0])  # vehicle 1's own box
    batch["gt_future"][0, 1] = torch.tensor([20.0, 0.0])
    stay = torch.zeros(2, 6, 3)
    stay[0] = constant_velocity_plan(torch.tensor([5.0]))[0]
    pen_stay = float(collision_penalty(stay, batch))
    # Vehicle 1 driving "forward" in its own frame = towards the ego (-x in the ego frame).
    drive = stay.clone()
    drive[1] = constant_velocity_plan(torch.tensor([4.0]))[0]
    ego_pts = plan_to_ego(drive[1:], batch["veh_pose"][0, 1:])
    assert float(ego_pts[0, -1, 0]) == pytest.approx(20.0 - 12.0, abs=1e-5)
    pen_drive = float(collision_penalty(drive, batch))
    # Staying: the ego's plan reaches x = 15 at t = 3 s, 5 m short of vehicle 1: a little overlap
    # of the safety discs only at the end; driving towards each other: much more.
    assert pen_drive > pen_stay + 1.0


# ---------------------------------------------------------------------------------------------
# interpret
# ---------------------------------------------------------------------------------------------


class _TinyModel(nn.Module):
    def __init__(self, grid, cfg):
        super().__init__()
        self.risk_map = RiskMap(8, 2, grid)
        self.cost_map = CostMap(8, hidden=16)
        self.planner = MPCPlanner(cfg)

    def forward(self, batch):
        m = batch["veh_mask"]
        feat = torch.ones(m.shape[0], 8, *self.risk_map.grid.shape)
        f_r, w_r, _ = self.risk_map(feat, batch["veh_pose"][..., :2], m)
        cost = self.cost_map(f_r)
        route = batch["veh_route"][m] if "veh_route" in batch else None
        out = self.planner(cost, batch["veh_speed"][m], batch["veh_size"][m], route)
        return {"plan": out["plan"], "risk_map": w_r, "cost": cost}


def test_interpret_gives_per_sample_numpy_arrays():
    cfg = load_config("demo")
    batch = toy_batch(cfg.data, batch_size=2, boxes=6)
    batch["veh_mask"][1, -1] = False
    model = _TinyModel(BevGrid(-70.4, -40.0, 70.4, 40.0, 3.2), cfg.model)
    model.train()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = interpret(model, batch)
    assert model.training
    assert len(res) == 2
    for b, d in enumerate(res):
        v = int(batch["veh_mask"][b].sum())
        assert d["risk_map"].shape == (v, 25, 44) and isinstance(d["risk_map"], np.ndarray)
        np.testing.assert_allclose(d["risk_map"].sum((1, 2)), 1.0, atol=1e-5)
        assert d["Q"].shape == (v, 7, 4) and d["R"].shape == (v, 7, 2, 2)
        assert d["g"].shape == (v, 7, 4) and d["h"].shape == (v, 7, 2)
        assert d["plan"].shape == (v, 6, 3)
        np.testing.assert_array_equal(d["veh_ids"], batch["veh_ids"][b][:v].numpy())
    assert float(res[0]["Q"].min()) >= 0


@pytest.mark.parametrize("backend", ["torch", "rust"])
def test_the_configured_mpc_backend_is_the_one_called(backend, monkeypatch):
    """model.mpc_backend=torch / rust: the planner's solves go to that backend (calls counted),
    never to the other."""
    import riskmm.ops.mpc.solve as solve_mod

    calls = {"torch": 0, "rust": 0}
    real = {"torch": solve_mod.solve_torch, "rust": solve_mod.solve_rust}

    def counting(name):
        def f(*a, **k):
            calls[name] += 1
            return real[name](*a, **k)

        return f

    monkeypatch.setattr(solve_mod, "solve_torch", counting("torch"))
    monkeypatch.setattr(solve_mod, "solve_rust", counting("rust"))
    cfg = ModelConfig(mpc_backend=backend, relinearize=True)
    torch.manual_seed(0)
    cm = CostMap(8, hidden=16)
    speed = torch.tensor([5.0, 3.0])
    MPCPlanner(cfg)(cm(torch.randn(2, 8)), speed, torch.tensor([[4.5, 1.8]] * 2))
    other = "rust" if backend == "torch" else "torch"
    assert calls[backend] == 2 and calls[other] == 0  # two solves: relinearized
