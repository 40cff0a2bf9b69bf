"""Planner baselines of the paper, on the same inputs, data and loss as RiskMM's planner.

* :class:`CNNPlanner` (Table II, "without the risk map"): a small conv head on the feature map
  ``F_p`` cropped around each vehicle (rotated to its heading, more of the road ahead than behind)
  regresses the future poses; no risk map, no MPC. ``residual=False`` (``model.planner = cnn``,
  the paper's row): direct regression of the poses from the crop and the speed.
  ``residual=True`` (``model.planner = cnn_residual``, a stronger extra baseline): a correction
  to the constant-velocity rollout (the prior of the untrained MPC planner, so the comparison is
  about the risk map + MPC, not the starting point). With ``model.route_command`` both also read
  the route command, as the MPC's cost map does.
* :class:`ModularPlanner` (Table I row 0, CooperRisk-style): detections -> predicted futures ->
  a hand-crafted risk field (an isotropic Gaussian of width ``FIELD_SIGMA`` around every other
  agent's predicted position at each step) -> the cost of the same MPC: fixed speed tracking
  (Q_v, g_v = −Q_v·v0), lane keeping (Q_l, Q_φ), fixed control weights, and the field read on
  the constant-velocity nominal path as linear state terms: ``g_s = FIELD_WEIGHT·field`` (a price
  on progress where the nominal path is risky: the vehicle slows for what lies on its way) and
  ``g_l = FIELD_WEIGHT·∂field/∂l`` (the linearised lateral repulsion: it moves down the field's
  gradient, away from the agents). The longitudinal term is the field's value, not its gradient:
  a nominal path that runs through an agent has a gradient pointing *through* it past the
  agent's centre, which would speed the vehicle up. Nothing is learned.

Pure end-to-end training without the modular stage 1 (Table III) is ``TrainConfig.end_to_end``.
Frames as :mod:`riskmm.models.planner`: plans are ``[ΣV, 6, 3]`` in each vehicle's own frame.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from riskmm.grid import BevGrid
from riskmm.models.islands import float32_island
from riskmm.models.planner import SELF_RADIUS, MPCPlanner, constant_velocity_plan
from riskmm.models.risk_map import cell_centres

# CNN crop: CROP_LATERAL cells across, CROP_BEHIND + CROP_AHEAD + 1 cells along the heading.
CROP_LATERAL = 9
CROP_BEHIND, CROP_AHEAD = 2, 10
# Modular planner's hand-crafted cost.
FIELD_SIGMA = 2.0  # m
FIELD_WEIGHT = 2.0
Q_SPEED, Q_LANE, Q_HEADING = 0.5, 0.1, 0.1
R_ACC, R_STEER = 1.0, 4.0


def _rot(xy: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotates ``xy [..., 2]`` by ``yaw`` (broadcast against ``xy[..., 0]``)."""
    c, s = yaw.cos(), yaw.sin()
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


class CNNPlanner(nn.Module):
    """Direct trajectory regression from ``F_p`` (module docstring).

    Args:
        cfg: a ``ModelConfig`` (``channels``, ``cost_hidden`` as the MLP width).
        grid: the feature's BEV grid.
        steps: planned poses per vehicle (``data.future``).
        residual: regress a correction to the constant-velocity rollout instead of the poses.
        extra: width of an optional per-vehicle input (the route command).

    ``forward(F_p [B, C, H, W], veh_pose [B, V, 3], veh_mask [B, V], speed [B, V] | None,
    extra [ΣV, k] | None) -> plan [ΣV, F, 3]``.
    """

    def __init__(
        self, cfg, grid: BevGrid, steps: int = 6, *, residual: bool = True, extra: int = 0
    ):
        super().__init__()
        c, hidden = cfg.channels, cfg.cost_hidden
        self.grid, self.future = grid, int(steps)
        self.residual, self.extra = bool(residual), int(extra)
        along = torch.arange(-CROP_BEHIND, CROP_AHEAD + 1, dtype=torch.float32)
        across = torch.arange(CROP_LATERAL, dtype=torch.float32) - (CROP_LATERAL - 1) / 2
        la, al = torch.meshgrid(across, along, indexing="ij")  # rows lateral, columns along
        offsets = torch.stack([al, la], -1) * grid.resolution  # [Hc, Wc, 2] (forward, left)
        self.register_buffer("offsets", offsets, persistent=False)
        self.conv = nn.Sequential(
            nn.Conv2d(c, c, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(c, c, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d((2, 2)),
        )
        self.head = nn.Sequential(
            nn.Linear(4 * c + 1 + self.extra, hidden),
            nn.ReLU(),
            nn.Linear(hidden, self.future * 3),
        )
        with torch.no_grad():
            # residual: starts exactly at constant velocity; direct: small random poses
            self.head[-1].weight.mul_(0.0 if self.residual else 0.01)
            self.head[-1].bias.zero_()

    def crops(self, feature: torch.Tensor, veh_pose: torch.Tensor, veh_mask: torch.Tensor):
        """``[ΣV, C, CROP_LATERAL, CROP_BEHIND + CROP_AHEAD + 1]`` heading-aligned crops."""
        b, c = feature.shape[:2]
        v = veh_pose.shape[1]
        pose = veh_pose.to(feature.dtype)
        pts = pose[:, :, None, None, :2] + _rot(
            self.offsets.to(feature.dtype), pose[:, :, None, None, 2]
        )  # [B, V, Hc, Wc, 2] ego frame
        g = self.grid
        u = (pts[..., 0] - g.x_min) / (g.x_max - g.x_min) * 2 - 1
        w = (pts[..., 1] - g.y_min) / (g.y_max - g.y_min) * 2 - 1
        hc, wc = self.offsets.shape[:2]
        loc = torch.stack([u, w], -1).reshape(b, v * hc, wc, 2)
        out = nn.functional.grid_sample(feature, loc, align_corners=False)  # [B, C, V·Hc, Wc]
        out = out.reshape(b, c, v, hc, wc).transpose(1, 2)
        return out[veh_mask.bool()]

    @float32_island  # crop positions and poses in metres (riskmm.models.islands)
    def forward(
        self,
        feature: torch.Tensor,
        veh_pose: torch.Tensor,
        veh_mask: torch.Tensor,
        speed: torch.Tensor | None = None,
        extra: torch.Tensor | None = None,
    ) -> torch.Tensor:
        x = self.conv(self.crops(feature, veh_pose, veh_mask)).flatten(1)  # [ΣV, 4C]
        mask = veh_mask.bool()
        v0 = None if speed is None else speed[mask].to(x.dtype)
        inputs = [x, x.new_zeros(x.shape[0], 1) if v0 is None else 0.1 * v0[:, None]]
        if self.extra:
            if extra is None or extra.shape[-1] != self.extra:
                raise ValueError(f"extra: expected [ΣV, {self.extra}] per-vehicle inputs")
            inputs.append(extra.to(x.dtype))
        plan = self.head(torch.cat(inputs, 1)).reshape(-1, self.future, 3)
        if self.residual and v0 is not None:
            plan = plan + constant_velocity_plan(v0, self.future)
        return plan


def detections_from_gt(batch: dict) -> list[dict]:
    """The GT boxes and futures in the detection format (per sample ``boxes [K, 7]``, ``future
    [K, 6, 2]``, ``future_valid [K, 6]``, ego frame): the modular planner with oracle inputs."""
    out = []
    for b in range(batch["gt_boxes"].shape[0]):
        m = batch["gt_mask"][b].bool()
        out.append(
            {
                "boxes": batch["gt_boxes"][b][m],
                "future": batch["gt_future"][b][m],
                "future_valid": batch["gt_future_valid"][b][m].bool(),
            }
        )
    return out


def _pad_detections(detections: list[dict], dtype, device, future: int):
    """Per-sample lists -> now [B, K, 2], future [B, K, F, 2], valid [B, K, F] (K padded)."""
    b_n = len(detections)
    k = max([int(d["boxes"].shape[0]) for d in detections] + [1])
    now = torch.zeros(b_n, k, 2, dtype=dtype, device=device)
    fut = torch.zeros(b_n, k, future, 2, dtype=dtype, device=device)
    valid = torch.zeros(b_n, k, future, dtype=torch.bool, device=device)
    for b, d in enumerate(detections):
        n = int(d["boxes"].shape[0])
        if not n:
            continue
        now[b, :n] = d["boxes"][:, :2].to(dtype)
        fut[b, :n] = d["future"].to(dtype)
        fv = d.get("future_valid")
        valid[b, :n] = True if fv is None else fv.bool()
    return now, fut, valid


class ModularPlanner(nn.Module):
    """CooperRisk-style modular pipeline (module docstring), on the same MPC.

    Args:
        cfg: a ``ModelConfig`` (the MPC's bounds, as :class:`MPCPlanner`).

    ``forward(detections: list per sample of dict(boxes [K, 7], future [K, 6, 2] ego frame,
    optional future_valid [K, 6]), veh_pose [B, V, 3], veh_size [B, V, 2], veh_speed [B, V],
    veh_mask [B, V]) -> plan [ΣV, 6, 3]``. :meth:`cost` gives the MPC weights it uses and
    :meth:`risk_field` the field itself on a grid (for figures).
    """

    def __init__(self, cfg, steps: int = 7):
        super().__init__()
        self.steps = steps  # MPC steps T = data.future + 1
        # its hand-crafted cost lives in each vehicle's own frame (model.plan_frame is the
        # learned planner's)
        self.planner = MPCPlanner(dataclasses.replace(cfg, plan_frame="ego"))

    def _agents(self, detections, veh_pose, veh_mask):
        """Other agents' predicted positions in each vehicle's own frame: [N, K, 6, 2], valid."""
        mask = veh_mask.bool()
        dtype = veh_pose.dtype
        now, fut, valid = _pad_detections(detections, dtype, veh_pose.device, self.steps - 1)
        sample = torch.arange(mask.shape[0], device=mask.device)[:, None].expand_as(mask)[mask]
        pose = veh_pose[mask]  # [N, 3]
        now, fut, valid = now[sample], fut[sample], valid[sample]
        not_self = (now - pose[:, None, :2]).norm(dim=-1) >= SELF_RADIUS  # [N, K]
        local = _rot(fut - pose[:, None, None, :2], -pose[:, None, None, 2])
        return local, valid & not_self[..., None]

    def cost(self, detections, veh_pose, veh_speed, veh_mask) -> dict[str, torch.Tensor]:
        """The hand-crafted MPC weights ``Q, R, g, h`` ([ΣV, T, …], as the cost map's)."""
        mask = veh_mask.bool()
        v0 = veh_speed[mask].to(veh_pose.dtype)
        n, t = v0.shape[0], self.steps
        agents, valid = self._agents(detections, veh_pose.to(v0.dtype), veh_mask)
        nominal = constant_velocity_plan(v0, t - 1)[..., :2]  # [N, 6, 2]
        d = nominal[:, None] - agents  # [N, K, 6, 2]
        bump = torch.exp(-0.5 * d.square().sum(-1) / FIELD_SIGMA**2) * valid.to(d.dtype)
        field = bump.sum(1)  # [N, 6] at the nominal poses
        grad_l = (-d[..., 1] / FIELD_SIGMA**2 * bump).sum(1)  # [N, 6] ∂field/∂l there
        g = v0.new_zeros(n, t, 4)
        g[:, 1:, 0] = FIELD_WEIGHT * field
        g[:, 1:, 2] = FIELD_WEIGHT * grad_l
        g[:, :, 1] = -Q_SPEED * v0[:, None]
        q_diag = torch.tensor([0.0, Q_SPEED, Q_LANE, Q_HEADING], dtype=v0.dtype, device=v0.device)
        r_diag = torch.tensor([R_ACC, R_STEER], dtype=v0.dtype, device=v0.device)
        q = torch.diag_embed(q_diag.expand(n, t, 4))
        r = torch.diag_embed(r_diag.expand(n, t, 2))
        return {"Q": q, "R": r, "g": g, "h": v0.new_zeros(n, t, 2)}

    def risk_field(self, detections: list[dict], grid: BevGrid) -> torch.Tensor:
        """``[B, 6, H, W]`` the field (sum of the agents' Gaussians, peak 1 each) per future step on
        ``grid`` in the ego frame (every agent, no vehicle excluded)."""
        dtype = torch.float32
        now, fut, valid = _pad_detections(detections, dtype, torch.device("cpu"), self.steps - 1)
        cen = cell_centres(grid, dtype)  # [H·W, 2]
        d2 = (cen[None, None, None] - fut[..., None, :]).square().sum(-1)  # [B, K, 6, H·W]
        f = (torch.exp(-0.5 * d2 / FIELD_SIGMA**2) * valid[..., None]).sum(1)
        return f.reshape(len(detections), fut.shape[2], *grid.shape)

    def forward(self, detections, veh_pose, veh_size, veh_speed, veh_mask) -> torch.Tensor:
        cost = self.cost(detections, veh_pose, veh_speed, veh_mask)
        out = self.planner(cost, veh_speed[veh_mask.bool()], veh_size[veh_mask.bool()])
        return out["plan"]


__all__ = ["CNNPlanner", "ModularPlanner", "detections_from_gt"]
