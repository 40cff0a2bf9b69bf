"""The risk-aware planner (paper Sec. III-C, Eq. 4-10): one learned MPC per vehicle, its losses,
and the RiskMM* collision penalty.

Frames and units. Every vehicle plans in its own frame at t (x forward along its heading, y left;
the frame of ``batch["veh_future"]``): state ``X = [s, v, l, φ]`` (m, m/s, m, rad) with
``X_0 = [0, v0, 0, 0]``, controls ``U = [a, δ]`` (m/s², rad), ``T = 7`` steps of 0.5 s. The plan
is ``(s, l, φ)`` of ``X_1 … X_6`` read as ``(x, y, yaw)``: ``plan [ΣV, 6, 3]``, the poses at
t + 0.5k, k = 1 … 6, as ``veh_future``. The linearised dynamics use ``v_ref = v0`` at every step
(or, with ``relinearize``, the speeds of a first solve, detached: a fixed-point refinement, not a
path to differentiate), and the wheelbase ``l_fr = WHEELBASE_RATIO × box length`` (a passenger car
of 4.5 m has about 2.7 m), at least ``MIN_WHEELBASE``.

Unsolved problems (one failure path). ``mpc_solve(..., return_status=True)`` flags problems that
ended infeasible, at the active-set iteration cap or with a non-positive-definite Hessian, and
sends exactly zero gradient into every input of such a problem. The planner is the one place that
decides what such a row plans: its constant-velocity rollout (detached). ``status`` leaves the
planner as ``plan_status``; the run log counts ``plan_status != 0`` (``mpc_failures``), so one bad
problem never puts NaN into the model and is always counted once.

Losses (:func:`planning_loss`): the planning MSE over the valid future steps of all vehicles,
``mean_valid (Δx² + Δy² + yaw_weight·wrap(Δyaw)²)``, and for RiskMM* (``collision_penalty > 0``)
:func:`collision_penalty` against the other agents' GT futures.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from riskmm.batch import packed, vehicle_sample
from riskmm.frames import KEY_DT as DT  # s per control step
from riskmm.frames import ROUTE_SPACING, wrap_angle
from riskmm.frenet import cartesian_to_frenet, frenet_to_cartesian
from riskmm.models.islands import float32_island
from riskmm.ops.mpc import STATUS_OK, mpc_solve

WHEELBASE_RATIO = 0.6  # wheelbase / box length
MIN_WHEELBASE = 0.5  # m (guards zero-size boxes)
YAW_WEIGHT = 1.0  # rad² against m² in the planning MSE
# Collision penalty (RiskMM*, on the pairs CR flags): each box is covered by CIRCLES discs along
# its length; a flagged pair of discs costs relu(r_i + r_j + SAFETY_MARGIN - closest gap)². Agents
# whose current centre lies within SELF_RADIUS of a vehicle's are that vehicle itself (distinct
# boxes cannot be that close without overlapping).
CIRCLES = 3
SAFETY_MARGIN = 0.5  # m
SELF_RADIUS = 1.0  # m


def wheelbase_from_length(length: torch.Tensor) -> torch.Tensor:
    """``[N]`` box length (m) -> wheelbase (m) = ``WHEELBASE_RATIO·length``, ≥ MIN_WHEELBASE."""
    return (WHEELBASE_RATIO * length).clamp(min=MIN_WHEELBASE)


def constant_velocity_plan(speed: torch.Tensor, steps: int = 6, dt: float = DT) -> torch.Tensor:
    """``speed [N]`` (m/s) -> ``[N, steps, 3]`` own-frame poses of driving straight at that
    speed (the constant-velocity baseline of DESIGN §7, in each vehicle's frame)."""
    t = dt * torch.arange(1, steps + 1, dtype=speed.dtype, device=speed.device)
    plan = speed.new_zeros(speed.shape[0], steps, 3)
    plan[..., 0] = speed[:, None] * t
    return plan


def plan_to_ego(plan: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Own-frame poses ``plan [N, K, 3]`` of vehicles at ``pose [N, 3]`` (x, y, yaw in the ego
    frame) -> ego-frame poses ``[N, K, 3]``."""
    c, s = pose[:, None, 2].cos(), pose[:, None, 2].sin()
    x = pose[:, None, 0] + c * plan[..., 0] - s * plan[..., 1]
    y = pose[:, None, 1] + s * plan[..., 0] + c * plan[..., 1]
    return torch.stack([x, y, plan[..., 2] + pose[:, None, 2]], -1)


class MPCPlanner(nn.Module):
    """``ops.mpc_solve`` per vehicle (module docstring). Has no parameters: what it learns comes
    from the cost map.

    Args:
        cfg: a ``ModelConfig`` (``v_max``, ``u_min`` / ``u_max``, ``relinearize``).

    ``forward(cost: dict(Q [N, T, 4, 4], R [N, T, 2, 2], g [N, T, 4], h [N, T, 2]), speed [N]
    (m/s), size [N, 2] (length, width, m), route [N, P, 3] | None) -> dict(plan [N, T-1, 3],
    X [N, T, 4], U [N, T, 2], status [N] uint8)``. With ``plan_frame = "route"`` the state's
    (s, l, φ) are along ``route`` (each vehicle's ``veh_route``, own frame): X_0 = [s0, v0, l0, φ0]
    is the vehicle's own pose in the route's coordinates, and the plan is X mapped back to the
    own frame (``riskmm.frenet.frenet_to_cartesian``).
    """

    def __init__(self, cfg):
        super().__init__()
        # "ego" (the paper) or "route": the frame the MPC's (s, l, φ) live in (config plan_frame;
        # older configs without it: "ego")
        self.frame = str(getattr(cfg, "plan_frame", "ego"))
        self.v_max = float(cfg.v_max)
        self.u_min = None if cfg.u_min is None else tuple(float(u) for u in cfg.u_min)
        self.u_max = None if cfg.u_max is None else tuple(float(u) for u in cfg.u_max)
        self.relinearize = bool(cfg.relinearize)
        # ops.mpc_solve's backend (config ``mpc_backend``; older configs without it: "auto").
        self.backend = str(getattr(cfg, "mpc_backend", "auto"))

    def _solve(self, x0, q, r, g, h, v_ref, wb):
        with warnings.catch_warnings():
            # The caller (forward) handles the status: no second report of the same failure.
            warnings.filterwarnings("ignore", message="mpc_solve", category=RuntimeWarning)
            return mpc_solve(
                x0,
                q,
                r,
                g,
                h,
                v_ref,
                wb,
                dt=DT,
                v_max=self.v_max,
                u_min=self.u_min,
                u_max=self.u_max,
                backend=self.backend,
                return_status=True,
            )

    @float32_island  # ops.mpc_solve takes float32 / float64 (riskmm.models.islands)
    def forward(
        self,
        cost: dict[str, torch.Tensor],
        speed: torch.Tensor,
        size: torch.Tensor,
        route: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        q = cost["Q"]
        n, t = q.shape[:2]
        dtype = q.dtype
        speed = speed.to(dtype)
        zero = torch.zeros_like(speed)
        x0 = torch.stack([zero, speed, zero, zero], -1)  # [N, 4]
        if self.frame == "route":
            if route is None:
                raise ValueError("route: plan_frame 'route' needs each vehicle's veh_route")
            route = route.to(dtype)
            # the vehicle (its own frame's origin) in the route's coordinates: s0 ≈ 0 (the route
            # starts at its projection), l0 its offset from the centre line, φ0 its heading error
            s0, l0, phi0 = cartesian_to_frenet(route, torch.zeros_like(route[:, :1]), ROUTE_SPACING)
            x0 = torch.stack([s0[:, 0], speed, l0[:, 0], phi0[:, 0]], -1)
        v_ref = speed[:, None].expand(n, t)
        wb = wheelbase_from_length(size[:, 0].to(dtype))
        if n == 0:
            x = x0[:, None].expand(0, t, 4)
            return {
                "plan": x0.new_zeros(0, t - 1, 3),
                "X": x,
                "U": x0.new_zeros(0, t, 2),
                "status": torch.zeros(0, dtype=torch.uint8),
            }
        ins = [x0, q, cost["R"], cost["g"], cost["h"]]
        x, u, status = self._solve(*ins, v_ref, wb)
        if self.relinearize:
            solved = (status == STATUS_OK).to(x.device)[:, None]
            v_ref = torch.where(solved, x[..., 1].detach().nan_to_num(), v_ref)
            x, u, status2 = self._solve(*ins, v_ref, wb)
            status = torch.maximum(status, status2)
        # The one place that decides what an unsolved problem plans: its constant-velocity rollout
        # (detached). Its gradient is zero twice over: the op already sends exactly zero into
        # every input of an unsolved problem, and torch.where picks the detached rollout. The
        # count reaches the run log through ``status`` (``plan_status``); the op's own warning is
        # silenced above because the caller handles the status.
        # (No host read of whether any problem failed: the rollout is cheap and torch.where
        # picks it only where one did.)
        bad = (status != STATUS_OK).to(x.device)
        s_cv = torch.cat([zero[:, None], constant_velocity_plan(speed, t - 1)[..., 0]], 1)
        s_cv = s_cv + x0[:, :1]
        z_t = torch.zeros_like(s_cv)
        cv_x = torch.stack([s_cv, speed[:, None].expand(n, t), z_t, z_t], -1).detach()
        m = bad[:, None, None]
        x = torch.where(m, cv_x, x)
        u = torch.where(m, torch.zeros_like(u), u)
        if self.frame == "route":  # (s, l, φ) along the route -> (x, y, yaw) in the own frame
            plan = frenet_to_cartesian(route, x[:, 1:, 0], x[:, 1:, 2], x[:, 1:, 3], ROUTE_SPACING)
        else:
            plan = x[:, 1:, [0, 2, 3]]
        return {"plan": plan, "X": x, "U": u, "status": status}


@float32_island
def collision_penalty(plan: torch.Tensor, batch: dict) -> torch.Tensor:
    """RiskMM*'s collision penalty of ``plan [ΣV, 6, 3]`` (own frames), acting on what CR counts
    (DESIGN §4): a scalar, the mean over the planned vehicles.

    Each planned vehicle is checked as CR checks the ego: its plan (current pose first, ego frame)
    against every other road user of its sample, the GT boxes with their GT futures and, for the
    other vehicles, the ego with its GT future (the ego's own box is not among the GT boxes); an
    agent whose current centre lies within ``SELF_RADIUS`` of the vehicle's is the vehicle itself.
    A (step k ≥ 1, agent j) pair counts where CR's rule flags it on the plan as it is:
    ``TTC_jk < 0.9 s`` and ``lateral_jk < 3.5 m`` (``ops.time_to_collision``, the metric's own op,
    on the detached poses). A counted pair costs, smoothly, how deep the two boxes come into each
    other within the TTC horizon: each box is covered by ``CIRCLES`` discs along its length (radius
    ``hypot(width/2, length/(2·CIRCLES))``, so boxes that touch have overlapping discs), each
    pair of discs moves linearly at the finite-difference velocities of the op (relative velocity
    w, offset d) and costs ``relu(r_i + r_j + SAFETY_MARGIN − min_{τ∈[0, 0.9]} |d + w τ|)²``
    (m²). So the penalty, and its gradient, is exactly zero for a plan CR does not flag, and
    positive for one it flags; the gradient pushes the closest approach apart. Sums over agents,
    steps and disc pairs."""
    from riskmm.metrics.planning import LATERAL_THRESHOLD, TTC_THRESHOLD
    from riskmm.ops import time_to_collision

    mask = batch["veh_mask"].bool()
    n = plan.shape[0]
    if n == 0:
        return plan.sum() * 0
    b_n = mask.shape[0]
    dtype = plan.dtype
    pose = packed(batch, "veh_pose").to(dtype)
    size = packed(batch, "veh_size").to(dtype)
    sample = vehicle_sample(batch)  # [N]
    path = torch.cat([pose[:, None], plan_to_ego(plan, pose)], 1)  # [N, T, 3], now first
    t = path.shape[1]

    # Road users per sample (now + future, ego frame): the GT boxes, then the ego's GT future.
    gt_mask = batch["gt_mask"].bool()
    g_pose = torch.cat(
        [
            batch["gt_boxes"][..., None, [0, 1, 6]].to(dtype),
            torch.cat([batch["gt_future"], batch["gt_future_yaw"][..., None]], -1).to(dtype),
        ],
        2,
    )  # [B, G, T, 3]
    g_valid = torch.cat([gt_mask[..., None], batch["gt_future_valid"].bool()], 2)
    g_valid = g_valid & gt_mask[..., None]
    is_ego = batch["veh_is_ego"].bool() & mask
    has_ego = is_ego.any(1)
    e_idx = is_ego.float().argmax(1)
    rows = torch.arange(b_n, device=mask.device)
    e_pose = batch["veh_pose"][rows, e_idx].to(dtype)  # [B, 3]
    e_fut = plan_to_ego(batch["veh_future"][rows, e_idx].to(dtype), e_pose)
    e_path = torch.cat([e_pose[:, None], e_fut], 1)  # [B, T, 3]
    e_valid = torch.cat([has_ego[:, None], batch["veh_future_valid"][rows, e_idx].bool()], 1)
    e_valid = e_valid & has_ego[:, None]
    a_pose = torch.cat([g_pose, e_path[:, None]], 1)[sample]  # [N, A, T, 3]
    a_valid = torch.cat([g_valid, e_valid[:, None]], 1)[sample]  # [N, A, T]
    gt_size = batch["gt_boxes"][..., 3:5].to(dtype)
    e_size = batch["veh_size"][rows, e_idx].to(dtype)[:, None]
    a_size = torch.cat([gt_size, e_size], 1)[sample]  # [N, A, 2]
    not_self = (a_pose[:, :, 0, :2] - pose[:, None, :2]).norm(dim=-1) >= SELF_RADIUS
    a_valid = a_valid & not_self[..., None] & a_valid[..., :1]
    a_pose = torch.where(a_valid[..., None], a_pose, torch.zeros_like(a_pose))

    # Which (agent, step) pairs CR flags on this plan (no gradient: a mask).
    with torch.no_grad():
        ttc, lateral = time_to_collision(
            path.detach().double().cpu(),
            size.detach().double().cpu(),
            a_pose.detach().double().cpu(),
            a_size.detach().double().cpu(),
            a_valid.cpu(),
            dt=DT,
            horizon=TTC_THRESHOLD,
        )
        flag = (ttc < TTC_THRESHOLD) & (lateral < LATERAL_THRESHOLD)
        flag[..., 0] = False
        flag = flag.to(plan.device)

    def velocity(p, valid):  # [..., T, 2] -> the op's finite differences
        v = (p[..., 1:, :] - p[..., :-1, :]) / DT
        if valid is not None:
            v = v * (valid[..., 1:] & valid[..., :-1])[..., None].to(dtype)
        return torch.cat([v, v[..., -1:, :]], -2)

    def discs(xy, yaw, length, width):
        # xy [..., 2], yaw [...], length / width broadcast to yaw -> centres [..., C, 2], r [...]
        off = (torch.arange(CIRCLES, dtype=dtype, device=xy.device) + 0.5) / CIRCLES - 0.5
        along = length[..., None] * off  # [..., C]
        cen = (
            xy[..., None, :]
            + along[..., None] * torch.stack([yaw.cos(), yaw.sin()], -1)[..., None, :]
        )
        r = torch.hypot(0.5 * width, 0.5 * length / CIRCLES)
        return cen, r

    v_e = velocity(path[..., :2], None)  # [N, T, 2]
    v_a = velocity(a_pose[..., :2], a_valid)  # [N, A, T, 2]
    c_e, r_e = discs(path[..., :2], path[..., 2], size[:, None, 0].expand(n, t), size[:, None, 1])
    c_a, r_a = discs(
        a_pose[..., :2],
        a_pose[..., 2],
        a_size[..., None, 0].expand_as(a_pose[..., 2]),
        a_size[..., None, 1],
    )  # [N, A, T, C, 2], [N, A, 1]
    d = c_a[:, :, :, None, :, :] - c_e[:, None, :, :, None, :]  # [N, A, T, C, C, 2]
    w = (v_a - v_e[:, None])[:, :, :, None, None, :]  # [N, A, T, 1, 1, 2]
    ww = w.square().sum(-1)
    tau = (-(d * w).sum(-1) / ww.clamp(min=1e-12)).clamp(0.0, TTC_THRESHOLD)
    gap = ((d + w * tau[..., None]).square().sum(-1) + 1e-12).sqrt()
    reach = r_e[:, None, :, None, None] + r_a[..., None, None] + SAFETY_MARGIN
    pen = torch.relu(reach - gap).square()
    pen = torch.where(flag[..., None, None], pen, torch.zeros_like(pen))
    return pen.sum() / n


@float32_island
def planning_loss(
    plan: torch.Tensor,
    batch: dict,
    config=None,
    *,
    yaw_weight: float = YAW_WEIGHT,
) -> dict[str, torch.Tensor]:
    """Planning terms of ``plan [ΣV, 6, 3]`` (own frames, vehicles in ``veh_mask`` order).

    Args:
        plan: the planner's output.
        batch: needs ``veh_future``, ``veh_future_valid``, ``veh_mask`` (and for the collision
            term ``veh_pose``, ``veh_size``, ``veh_is_ego``, ``gt_*``).
        config: a ``ModelConfig`` for ``plan_weight`` and ``collision_penalty`` (None: 1 and 0).
        yaw_weight: weight of the squared heading error (rad²) against the position error (m²).

    Returns:
        ``{"plan": plan_weight · MSE}`` and, when ``collision_penalty > 0`` (RiskMM*),
        ``"collision": collision_penalty · collision_penalty(plan, batch)``: every term is already
        weighted, so the planning part of the total is the sum of the values. MSE = mean over the
        valid future steps of all vehicles of ``Δx² + Δy² + yaw_weight·wrap(Δyaw)²``; 0 when no
        step is valid.
    """
    plan_weight = 1.0 if config is None else float(config.plan_weight)
    coll = 0.0 if config is None else float(config.collision_penalty)
    gt = packed(batch, "veh_future").to(plan.dtype)
    valid = packed(batch, "veh_future_valid").to(plan.dtype)
    err = (plan[..., :2] - gt[..., :2]).square().sum(-1)
    err = err + yaw_weight * wrap_angle(plan[..., 2] - gt[..., 2]).square()
    mse = (err * valid).sum() / valid.sum().clamp(min=1)
    out = {"plan": plan_weight * mse}
    if coll > 0:
        out["collision"] = coll * collision_penalty(plan, batch)
    return out


__all__ = [
    "MPCPlanner",
    "collision_penalty",
    "constant_velocity_plan",
    "plan_to_ego",
    "planning_loss",
    "wheelbase_from_length",
    "wrap_angle",
]
