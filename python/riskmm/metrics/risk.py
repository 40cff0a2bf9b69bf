"""The risk map's focus (DESIGN §4): ``risk_lift`` and ``risk_entropy``, and the conflict cells
they are measured on (also the optional supervision target of the risk map, ``model.
risk_supervision``).

Conflict agents of a vehicle: the GT road users other than the vehicle itself (an agent whose
current centre lies within ``SELF_RADIUS`` = 1 m of the vehicle's is the vehicle) with some
position among their current one and their valid future steps within ``CONFLICT_RANGE`` = 10 m of
some point of the vehicle's path (its current position and its valid GT future steps). Conflict
cells: the BEV cells whose centre lies within ``CELL_RADIUS`` = 2 m of some current or valid
future position of a conflict agent.

For a risk map ``W [H·W]`` (sums to 1) and its conflict cells ``C``:
``lift = (Σ_{c∈C} W[c]) · H·W / |C|`` (a uniform map gives 1; a map that puts all its mass on C
gives ``H·W / |C|``), defined when ``C`` is not empty; ``entropy = −Σ W log W / log(H·W)`` (1 =
uniform, 0 = one cell). The split's ``risk_lift`` is the mean lift over the samples with ``C``
non-empty, ``risk_entropy`` the mean over all samples (the ego's row of each sample).

Everything here is torch (any device), vectorised over the vehicles of a batch.
"""

from __future__ import annotations

import math

import torch

SELF_RADIUS = 1.0  # m: an agent this close to the vehicle now is the vehicle
CONFLICT_RANGE = 10.0  # m: an agent this close to the vehicle's path is in conflict with it
CELL_RADIUS = 2.0  # m: cells this close to a conflict agent's positions are conflict cells


def _near_cells_windowed(agents, av, centres, grid) -> torch.Tensor:
    """``[B, A, H·W]`` bool: the cells whose centre lies within ``CELL_RADIUS`` of some valid
    position of each agent, by looking only at the few cells around each position (the same
    test as the dense one: each candidate's centre distance ``<= CELL_RADIUS``)."""
    b_n, n_a, k = agents.shape[:3]
    h, w = grid.shape
    r = int(math.ceil(CELL_RADIUS / grid.resolution)) + 1
    off = torch.arange(-r, r + 1, device=agents.device)
    dr, dc = torch.meshgrid(off, off, indexing="ij")
    dr, dc = dr.reshape(-1), dc.reshape(-1)  # [O]
    pts = agents.detach()
    col = torch.floor((pts[..., 0] - grid.x_min) / grid.resolution).long()  # [B, A, K]
    row = torch.floor((pts[..., 1] - grid.y_min) / grid.resolution).long()
    rr, cc = row[..., None] + dr, col[..., None] + dc  # [B, A, K, O]
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w) & av[..., None]
    flat = rr.clamp(0, h - 1) * w + cc.clamp(0, w - 1)
    cen = centres.to(pts.dtype)[flat]  # [B, A, K, O, 2]
    close = (cen - pts[..., None, :]).norm(dim=-1) <= CELL_RADIUS
    hit = inside & close
    # a scatter into one spare cell for the misses: no boolean index, so no host sync on a GPU
    out = torch.zeros(b_n, n_a, h * w + 1, dtype=torch.bool, device=agents.device)
    out.scatter_(2, torch.where(hit, flat, h * w).reshape(b_n, n_a, -1), True)
    return out[..., : h * w].contiguous()


def conflict_cells(
    path: torch.Tensor,
    path_valid: torch.Tensor,
    agents: torch.Tensor,
    agents_valid: torch.Tensor,
    centres: torch.Tensor,
    sample: torch.Tensor | None = None,
    grid=None,
) -> torch.Tensor:
    """Conflict cells (module docstring) of N vehicles.

    Args:
        path: ``[N, K, 2]`` the vehicle's positions, step 0 = now (ego frame, m).
        path_valid: ``[N, K]`` bool (step 0 should be valid).
        agents: ``[N, A, K, 2]`` the road users of each vehicle's sample, step 0 = now; or, with
            ``sample``, ``[B, A, K, 2]`` per sample (the cell test then runs once per sample).
        agents_valid: ``[N or B, A, K]`` bool; an agent with step 0 invalid is not an agent.
        centres: ``[H·W, 2]`` cell centres (ego frame).
        sample: ``[N]`` int64, the sample of each vehicle (None: agents are per vehicle).
        grid: the :class:`riskmm.grid.BevGrid` of ``centres`` (row-major cell centres): then only
            the cells around each agent position are tested (the same result, much faster);
            None: every cell against every position.

    Returns:
        ``[N, H·W]`` bool.
    """
    av = agents_valid.bool() & agents_valid[..., :1].bool()
    # cells within CELL_RADIUS of each agent (any valid step): [B or N, A, H·W]
    b_n, n_a, k = agents.shape[:3]
    if n_a == 0:
        return torch.zeros(path.shape[0], centres.shape[0], dtype=torch.bool, device=path.device)
    if grid is None:
        dc = torch.cdist(agents.flatten(1, 2), centres[None].expand(b_n, -1, -1))  # [B, A·K, H·W]
        dc = torch.where(av.flatten(1, 2)[..., None], dc, torch.full_like(dc, math.inf))
        near_cells = dc.unflatten(1, (n_a, k)).amin(2) <= CELL_RADIUS  # [B, A, H·W]
    else:
        near_cells = _near_cells_windowed(agents, av, centres, grid)
    if sample is not None:
        agents, av, near_cells = agents[sample], av[sample], near_cells[sample]
    pv = path_valid.bool()
    is_self = (agents[:, :, 0] - path[:, None, 0]).norm(dim=-1) < SELF_RADIUS  # [N, A]
    d = torch.cdist(agents.flatten(1, 2), path)  # [N, A·K, K]
    ok = av.flatten(1, 2)[..., None] & pv[:, None, :]
    d = torch.where(ok, d, torch.full_like(d, math.inf))
    near_path = d.amin(-1).unflatten(1, (n_a, k)).amin(-1) <= CONFLICT_RANGE  # [N, A]
    conflict = (near_path & ~is_self & av[..., 0]).to(centres.dtype)  # [N, A]
    return (conflict[:, None, :] @ near_cells.to(centres.dtype))[:, 0] > 0


def vehicle_paths_and_agents(batch: dict) -> tuple[torch.Tensor, ...]:
    """For every packed vehicle of a batch (``veh_mask`` order): its path ``[ΣV, F+1, 2]`` and
    validity; every sample's road users ``[B, G+1, F+1, 2]`` and validity: the GT boxes (now and
    ``gt_future``) and the ego (its GT future; the ego's own box is not among the GT boxes), all
    in the ego frame; and the sample of each vehicle ``[ΣV]``."""
    from riskmm.batch import packed, vehicle_sample
    from riskmm.models.planner import plan_to_ego

    dtype = batch["veh_future"].dtype
    pose = packed(batch, "veh_pose").to(dtype)  # [N, 3]
    fut = plan_to_ego(packed(batch, "veh_future").to(dtype), pose)[..., :2]  # [N, F, 2]
    path = torch.cat([pose[:, None, :2], fut], 1)
    fv = packed(batch, "veh_future_valid").bool()
    path_valid = torch.cat([torch.ones_like(fv[:, :1]), fv], 1)

    b = batch["veh_mask"].shape[0]
    rows = torch.arange(b, device=pose.device)
    e_idx = batch["veh_is_ego"].float().argmax(1)
    e_pose = batch["veh_pose"][rows, e_idx].to(dtype)  # [B, 3]
    e_fut = plan_to_ego(batch["veh_future"][rows, e_idx].to(dtype), e_pose)[..., :2]
    e_path = torch.cat([e_pose[:, None, :2], e_fut], 1)  # [B, F+1, 2]
    has_ego = batch["veh_is_ego"].bool().any(1)
    e_valid = torch.cat([has_ego[:, None], batch["veh_future_valid"][rows, e_idx].bool()], 1)
    e_valid = e_valid & has_ego[:, None]
    gt_mask = batch["gt_mask"].bool()
    g_path = torch.cat(
        [batch["gt_boxes"][..., None, :2].to(dtype), batch["gt_future"].to(dtype)], 2
    )
    g_valid = (
        torch.cat([gt_mask[..., None], batch["gt_future_valid"].bool()], 2) & gt_mask[..., None]
    )
    agents = torch.cat([g_path, e_path[:, None]], 1)  # [B, G+1, F+1, 2]
    valid = torch.cat([g_valid, e_valid[:, None]], 1)
    return path, path_valid, agents, valid, vehicle_sample(batch)


def batch_conflict_cells(batch: dict, centres: torch.Tensor, grid=None) -> torch.Tensor:
    """``[ΣV, H·W]`` bool: the conflict cells of every packed vehicle of ``batch`` (``grid``: as
    :func:`conflict_cells`)."""
    path, pv, agents, av, sample = vehicle_paths_and_agents(batch)
    return conflict_cells(path, pv, agents, av, centres.to(path.dtype), sample, grid)


def lift(risk_map: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """``[N]`` lift of risk maps ``[N, H·W]`` on conflict cells ``[N, H·W]`` (NaN where a vehicle
    has none)."""
    w = risk_map.to(torch.float64)
    c = cells.to(torch.float64)
    n = c.sum(-1)
    mass = (w * c).sum(-1)
    return torch.where(n > 0, mass * w.shape[-1] / n.clamp(min=1), torch.full_like(n, math.nan))


def entropy(risk_map: torch.Tensor) -> torch.Tensor:
    """``[N]`` normalised entropy of risk maps ``[N, H·W]`` (1 = uniform)."""
    w = risk_map.to(torch.float64)
    h = -(w * torch.log(w.clamp(min=1e-300))).sum(-1)
    return h / math.log(w.shape[-1])


def supervision_loss(risk_map: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of risk maps ``[N, H·W]`` against the uniform distribution over each
    vehicle's conflict cells, mean over the vehicles that have some (0 when none has)."""
    c = cells.to(risk_map.dtype)
    n = c.sum(-1)
    has = n > 0
    if not bool(has.any()):
        return risk_map.sum() * 0
    target = c[has] / n[has, None]
    logw = torch.log(risk_map[has].clamp(min=1e-12))
    return -(target * logw).sum(-1).mean()


__all__ = [
    "CELL_RADIUS",
    "CONFLICT_RANGE",
    "SELF_RADIUS",
    "batch_conflict_cells",
    "conflict_cells",
    "entropy",
    "lift",
    "supervision_loss",
    "vehicle_paths_and_agents",
]
