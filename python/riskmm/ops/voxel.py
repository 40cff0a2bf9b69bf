"""Pillar voxelisation (DESIGN §3 ``voxelize``) and the PointPillars point features.

Semantics are exactly those of spconv 2.x's CPU ``PointToVoxel`` on finite points, in float32:

* grid size per axis ``round((max - min) / size)`` (half away from zero);
* a point's cell ``floor((p - min) / size)``; a point outside ``0 <= cell < grid`` is dropped;
* voxels are numbered in order of first appearance; points of new cells are dropped once
  ``max_voxels`` voxels exist;
* points inside a voxel keep their input order, up to ``max_points``; unused rows are zero;
* coords are ``(z, y, x)`` (``(batch, z, y, x)`` for a batch).

A point with any non-finite feature is dropped (spconv leaves such points undefined). Outputs are
sized for the ``M`` voxels found, never for ``max_voxels``.

The dynamic form (``voxelize_dynamic`` / ``voxelize_dynamic_batch``, the model's input path) has
the same grid, cell and drop rules but no padding and no caps: it returns the voxels' coords and
each point's voxel index; ``pillar_segments`` groups the points by voxel and
``point_features_dynamic`` gives the PointPillars features per point.

CPU tensors run in Rust (``riskmm._core``, GIL released, rayon inside); tensors on other devices
run the pure-torch twins (``voxelize_torch``, ``pillar_point_features_torch``,
``voxelize_dynamic_torch``, ``pillar_segments_torch``, ``point_features_dynamic_torch``), which give
the same result and are the references the tests hold the Rust path to.
"""

from __future__ import annotations

import math
import numbers
import sys
from collections.abc import Sequence

import numpy as np
import torch

from riskmm import _core
from riskmm.ops._checks import as_tensor, check_dtype, check_ndim, float_tuple, positive_int

Voxels = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def _config(voxel_size: object, pc_range: object) -> tuple[tuple[float, ...], tuple[float, ...]]:
    vs = float_tuple(voxel_size, "voxel_size", 3)
    pr = float_tuple(pc_range, "pc_range", 6)
    if any(s <= 0 for s in vs):
        raise ValueError(f"voxel_size: every size must be > 0, got {vs}")
    if any(pr[i + 3] <= pr[i] for i in range(3)):
        raise ValueError(
            f"pc_range: max must exceed min on every axis (x_min, y_min, z_min, x_max, y_max, "
            f"z_max), got {pr}"
        )
    return vs, pr


def grid_size(voxel_size: Sequence[float], pc_range: Sequence[float]) -> tuple[int, int, int]:
    """Grid size (x, y, z) in cells: ``round((max - min) / size)`` in float32, as spconv."""
    vs, pr = _config(voxel_size, pc_range)
    out = []
    for i in range(3):
        extent = np.float32(pr[i + 3]) - np.float32(pr[i])
        cells = float(np.float32(extent / np.float32(vs[i])))
        out.append(int(math.floor(cells + 0.5)))  # round half away from zero (cells > 0)
    return out[0], out[1], out[2]


def _check_points(points: object, name: str = "points") -> torch.Tensor:
    t = as_tensor(points, name)
    check_dtype(t, name, torch.float32)
    check_ndim(t, name, 2, "[N, F] with F >= 3")
    if t.shape[1] < 3:
        raise ValueError(f"{name}: expected shape [N, F] with F >= 3, got {tuple(t.shape)}")
    return t


def voxelize(
    points: torch.Tensor,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 32000,
) -> Voxels:
    """Assigns a point cloud to voxels / pillars.

    Args:
        points: ``[N, F]`` float32, F >= 3 (x, y, z, intensity, ...), metres, sensor frame.
        voxel_size: (x, y, z) voxel size in metres (a pillar has z size = the z range).
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.
        max_points: points kept per voxel (P).
        max_voxels: voxels kept per cloud.

    Returns:
        ``voxels [M, P, F]`` float32, ``coords [M, 3]`` int32 as (z, y, x),
        ``num_points [M]`` int32; on the device of ``points``.
    """
    pts = _check_points(points)
    vs, pr = _config(voxel_size, pc_range)
    mp = positive_int(max_points, "max_points")
    mv = positive_int(max_voxels, "max_voxels")
    if pts.device.type != "cpu":
        return voxelize_torch(pts, voxel_size=vs, pc_range=pr, max_points=mp, max_voxels=mv)
    v, c, n = _core.voxelize(pts.detach().contiguous().numpy(), vs, pr, mp, mv)
    return torch.from_numpy(v), torch.from_numpy(c), torch.from_numpy(n)


def voxelize_batch(
    clouds: Sequence[torch.Tensor],
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 32000,
) -> Voxels:
    """Voxelises several clouds at once (in parallel on the CPU); ``max_voxels`` is per cloud.

    Args:
        clouds: a sequence of ``[N_b, F]`` float32 tensors, all with the same F.

    Returns:
        ``voxels [M, P, F]``, ``coords [M, 4]`` int32 as (batch, z, y, x) with the voxels of cloud
        b after those of cloud b - 1, ``num_points [M]``.
    """
    pts = _check_clouds(clouds)
    vs, pr = _config(voxel_size, pc_range)
    mp = positive_int(max_points, "max_points")
    mv = positive_int(max_voxels, "max_voxels")
    if pts and pts[0].device.type != "cpu":
        return _batch_torch(pts, vs, pr, mp, mv)
    if not pts:
        return (
            torch.zeros((0, mp, 4), dtype=torch.float32),
            torch.zeros((0, 4), dtype=torch.int32),
            torch.zeros((0,), dtype=torch.int32),
        )
    arrays = [p.detach().contiguous().numpy() for p in pts]
    v, c, n = _core.voxelize_batch(arrays, vs, pr, mp, mv)
    return torch.from_numpy(v), torch.from_numpy(c), torch.from_numpy(n)


def _batch_torch(pts, vs, pr, mp, mv) -> Voxels:
    """The batch twin: one vectorised pass over all clouds (no per-cloud loop; a constant number
    of syncs), or cloud by cloud where (cloud, cell) does not fit one int64 key."""
    if not _one_key(len(pts), vs, pr):
        parts = [
            voxelize_torch(p, voxel_size=vs, pc_range=pr, max_points=mp, max_voxels=mv) for p in pts
        ]
        coords = [
            torch.cat([torch.full_like(c[:, :1], b), c], 1) for b, (_, c, _) in enumerate(parts)
        ]
        return (
            torch.cat([v for v, _, _ in parts]),
            torch.cat(coords),
            torch.cat([n for _, _, n in parts]),
        )
    cat, cloud = _packed(pts)
    return _voxelize_packed(cat, cloud, len(pts), vs, pr, mp, mv, batch=True)


def _one_key(n_clouds: int, vs, pr) -> bool:
    """Whether every (cloud, cell) pair of ``n_clouds`` clouds fits one int64 key."""
    gx, gy, gz = grid_size(vs, pr)
    return n_clouds * gx * gy * gz < 2**63  # Python ints: exact


def _packed(pts: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """The concatenated clouds and each point's cloud index (built on the host from the shapes,
    then copied: no sync)."""
    ids = np.repeat(np.arange(len(pts), dtype=np.int64), [p.shape[0] for p in pts])
    cloud = torch.from_numpy(ids).to(pts[0].device, non_blocking=True)
    return torch.cat([p.detach() for p in pts]), cloud


def _first_appearance(pts: torch.Tensor, vs, pr, cloud: torch.Tensor | None = None):
    """The torch twins' grid rule (spconv's): cell = floor((p − min) / size), points outside the
    grid or non-finite dropped, voxels numbered by first appearance. Returns ``idx [K]`` (kept
    points, input order), ``vid [K]`` (their voxel numbers) and ``coords [U, 3]`` int64 (z, y, x)
    of the voxels in number order.

    With ``cloud [N]`` (each point's cloud index, non-decreasing: concatenated clouds) a voxel is
    a (cloud, cell) pair, so the voxels of cloud b come after those of cloud b − 1 and each cloud's
    are numbered by first appearance in it; ``coords`` is then ``[U, 4]`` (cloud, z, y, x)."""
    gx, gy, gz = grid_size(vs, pr)
    dev = pts.device
    lo = torch.tensor(pr[:3], dtype=torch.float32, device=dev)
    size = torch.tensor(vs, dtype=torch.float32, device=dev)
    grid = torch.tensor([gx, gy, gz], dtype=torch.float32, device=dev)
    cell = torch.floor((pts[:, :3] - lo) / size)  # [N, 3] (x, y, z)
    inside = torch.isfinite(pts).all(1) & (cell >= 0).all(1) & (cell < grid).all(1)
    idx = inside.nonzero().squeeze(1)
    ci = cell[idx].long()
    lin = (ci[:, 2] * gy + ci[:, 1]) * gx + ci[:, 0]
    cells_per_cloud = gx * gy * gz
    if cloud is not None:
        lin = lin + cloud[idx] * cells_per_cloud
    uniq, inv = torch.unique(lin, return_inverse=True)
    u = uniq.numel()
    first = torch.full((u,), idx.numel(), dtype=torch.long, device=dev)
    first.scatter_reduce_(0, inv, torch.arange(idx.numel(), device=dev), reduce="amin")
    order = torch.argsort(first)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(u, device=dev)
    cells = uniq[order]
    zyx = [(cells // (gx * gy)) % gz, (cells // gx) % gy, cells % gx]
    if cloud is not None:
        zyx.insert(0, cells // cells_per_cloud)
    return idx, rank[inv], torch.stack(zyx, dim=1)


def _voxelize_packed(pts, cloud, n_clouds, vs, pr, mp, mv, *, batch: bool) -> Voxels:
    """:func:`voxelize_torch` of the concatenated clouds ``pts`` with point cloud indices
    ``cloud`` (``None``: one cloud), ``max_voxels`` per cloud; coords ``[M, 4]`` if ``batch``."""
    dev, n_feat = pts.device, pts.shape[1]
    idx, vid, coords = _first_appearance(pts, vs, pr, cloud if batch else None)
    u = coords.shape[0]
    # Slot = position among the voxel's points in input order (stable sort keeps that order).
    sorted_vid, perm = torch.sort(vid, stable=True)
    counts = torch.bincount(vid, minlength=u)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.empty_like(vid)
    slot[perm] = torch.arange(vid.numel(), device=dev) - starts[sorted_vid]
    # The voxel's number within its cloud decides the max_voxels cap.
    if batch:
        per_cloud = torch.bincount(coords[:, 0], minlength=n_clouds)
        first_of = torch.cumsum(per_cloud, 0) - per_cloud
        kept_voxel = torch.arange(u, device=dev) - first_of[coords[:, 0]] < mv
    else:
        kept_voxel = torch.arange(u, device=dev) < mv
    new_number = torch.cumsum(kept_voxel, 0) - 1  # the voxels' rows after the cap
    m = int(kept_voxel.sum()) if batch else min(u, mv)
    keep = kept_voxel[vid] & (slot < mp)
    # The Rust path's rule: an output that cannot exist is a MemoryError.
    if m * mp * n_feat * 4 > sys.maxsize:
        raise MemoryError(f"voxels: [{m}, {mp}, {n_feat}] float32 does not fit in memory")
    try:
        voxels = torch.zeros((m, mp, n_feat), dtype=torch.float32, device=dev)
    except RuntimeError as e:  # torch's allocation failure (torch.OutOfMemoryError on GPUs)
        raise MemoryError(f"voxels: cannot allocate [{m}, {mp}, {n_feat}] float32: {e}") from e
    voxels[new_number[vid[keep]], slot[keep]] = pts[idx[keep]]
    num_points = counts[kept_voxel].clamp(max=mp)  # counts is indexed by voxel number
    return voxels, coords[kept_voxel].to(torch.int32), num_points.to(torch.int32)


def voxelize_torch(
    points: torch.Tensor,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
    max_points: int = 32,
    max_voxels: int = 32000,
) -> Voxels:
    """Pure-torch twin of :func:`voxelize` (any device, vectorised, same result)."""
    pts = _check_points(points).detach()
    vs, pr = _config(voxel_size, pc_range)
    mp = positive_int(max_points, "max_points")
    mv = positive_int(max_voxels, "max_voxels")
    return _voxelize_packed(pts, None, 1, vs, pr, mp, mv, batch=False)


def _check_pillars(voxels, num_points, coords):
    v = as_tensor(voxels, "voxels")
    n = as_tensor(num_points, "num_points")
    c = as_tensor(coords, "coords")
    check_dtype(v, "voxels", torch.float32)
    check_dtype(n, "num_points", torch.int32)
    check_dtype(c, "coords", torch.int32)
    check_ndim(v, "voxels", 3, "[M, P, F] with F >= 3")
    if v.shape[2] < 3:
        raise ValueError(f"voxels: expected shape [M, P, F] with F >= 3, got {tuple(v.shape)}")
    check_ndim(n, "num_points", 1, "[M]")
    check_ndim(c, "coords", 2, "[M, 3] or [M, 4]")
    if n.shape[0] != v.shape[0]:
        raise ValueError(f"num_points: has {n.shape[0]} rows, voxels has {v.shape[0]}")
    if c.shape[0] != v.shape[0] or c.shape[1] not in (3, 4):
        raise ValueError(f"coords: expected shape [{v.shape[0]}, 3 or 4], got {tuple(c.shape)}")
    return v, n, c


def pillar_point_features(
    voxels: torch.Tensor,
    num_points: torch.Tensor,
    coords: torch.Tensor,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
) -> torch.Tensor:
    """PointPillars point features, as OpenPCDet's ``PillarVFE`` (absolute xyz, no distance).

    Args:
        voxels: ``[M, P, F]`` float32 from :func:`voxelize`.
        num_points: ``[M]`` int32.
        coords: ``[M, 3]`` (z, y, x) or ``[M, 4]`` (batch, z, y, x) int32.

    Returns:
        ``[M, P, F + 6]`` float32: the F point features, ``xyz - mean(xyz of the voxel)``,
        ``xyz - centre of the voxel's cell``; rows past ``num_points`` are zero. With F = 4 these
        are the 10 channels ``[x, y, z, r, x-x̄, y-ȳ, z-z̄, x-x_c, y-y_c, z-z_c]``.
    """
    v, n, c = _check_pillars(voxels, num_points, coords)
    vs, pr = _config(voxel_size, pc_range)
    if v.device.type != "cpu":
        return pillar_point_features_torch(v, n, c, voxel_size=vs, pc_range=pr)
    # num_points outside 0 ..= P is refused by the Rust op (ValueError naming num_points) in the
    # same pass that copies the inputs, so no separate full scan here.
    out = _core.pillar_point_features(
        v.detach().contiguous().numpy(),
        n.contiguous().numpy(),
        c.contiguous().numpy(),
        vs,
        pr,
    )
    return torch.from_numpy(out)


def pillar_point_features_torch(
    voxels: torch.Tensor,
    num_points: torch.Tensor,
    coords: torch.Tensor,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
) -> torch.Tensor:
    """Pure-torch twin of :func:`pillar_point_features` (any device; differentiable in voxels)."""
    v, n, c = _check_pillars(voxels, num_points, coords)
    vs, pr = _config(voxel_size, pc_range)
    p = v.shape[1]
    mask = (torch.arange(p, device=v.device)[None, :] < n[:, None]).unsqueeze(-1)  # [M, P, 1]
    xyz = v[..., :3]
    mean = (xyz * mask).sum(1, keepdim=True) / n.clamp(min=1).to(v.dtype)[:, None, None]
    zyx = c[:, -3:].to(v.dtype)
    size = torch.tensor(vs, dtype=v.dtype, device=v.device)
    offset = size / 2 + torch.tensor(pr[:3], dtype=v.dtype, device=v.device)
    centre = zyx.flip(1) * size + offset  # (x, y, z)
    feats = torch.cat([v, xyz - mean, xyz - centre[:, None, :]], dim=-1)
    return feats * mask


# ------------------------------------------------------------------------------------------------
# dynamic voxels (DESIGN §3 voxelize_dynamic): every point keeps its voxel index, no padding
# ------------------------------------------------------------------------------------------------

DynamicVoxels = tuple[torch.Tensor, torch.Tensor]


def voxelize_dynamic(
    points: torch.Tensor, *, voxel_size: Sequence[float], pc_range: Sequence[float]
) -> DynamicVoxels:
    """Assigns every point of a cloud to its voxel / pillar, without padding or caps.

    The grid and cell rule are those of :func:`voxelize` (so the same points are dropped: outside
    the grid, or any non-finite feature), and voxels are numbered in order of first appearance, so
    ``coords`` equals spconv's ``PointToVoxel`` coords for the same cloud when its ``max_voxels``
    is not reached.

    Args:
        points: ``[N, F]`` float32, F >= 3 (x, y, z, intensity, ...), metres, sensor frame.
        voxel_size: (x, y, z) voxel size in metres.
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) in metres.

    Returns:
        ``coords [M, 3]`` int32 as (z, y, x) and ``point_voxel [N]`` int64, the voxel (row of
        ``coords``) of each point or -1 for a dropped point; on the device of ``points``.
    """
    pts = _check_points(points)
    vs, pr = _config(voxel_size, pc_range)
    if pts.device.type != "cpu":
        return voxelize_dynamic_torch(pts, voxel_size=vs, pc_range=pr)
    c, pv = _core.voxelize_dynamic(pts.detach().contiguous().numpy(), vs, pr)
    return torch.from_numpy(c), torch.from_numpy(pv)


def voxelize_dynamic_batch(
    clouds: Sequence[torch.Tensor], *, voxel_size: Sequence[float], pc_range: Sequence[float]
) -> DynamicVoxels:
    """:func:`voxelize_dynamic` of several clouds at once (in parallel on the CPU).

    Args:
        clouds: a sequence of ``[N_b, F]`` float32 tensors, all with the same F and device.

    Returns:
        ``coords [M, 4]`` int32 as (cloud, z, y, x), the voxels of cloud b after those of cloud
        b - 1, and ``point_voxel [ΣN_b]`` int64 for the concatenation of the clouds (in order),
        indexing into those coords (-1 for a dropped point).
    """
    pts = _check_clouds(clouds)
    vs, pr = _config(voxel_size, pc_range)
    if not pts:
        return torch.zeros((0, 4), dtype=torch.int32), torch.zeros((0,), dtype=torch.int64)
    if pts[0].device.type != "cpu":
        return _dynamic_batch_torch(pts, vs, pr)
    arrays = [p.detach().contiguous().numpy() for p in pts]
    c, pv = _core.voxelize_dynamic_batch(arrays, vs, pr)
    return torch.from_numpy(c), torch.from_numpy(pv)


def voxelize_dynamic_packed(
    points: torch.Tensor,
    cloud: torch.Tensor,
    n_clouds: int,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
) -> DynamicVoxels:
    """:func:`voxelize_dynamic_batch` of ``n_clouds`` clouds given packed: ``points [N, F]`` the
    clouds concatenated, ``cloud [N]`` int64 each point's cloud (non-decreasing, in ``[0,
    n_clouds)``). The same result as the batch form of the split clouds; on a GPU it needs no
    host round trip (the twin reads ``cloud`` where it lives; the batch form would rebuild it on
    the host from the clouds' sizes), on the CPU the clouds go to Rust as the batch form's."""
    pts = _check_points(points)
    vs, pr = _config(voxel_size, pc_range)
    cl = as_tensor(cloud, "cloud")
    if cl.dtype != torch.int64 or cl.shape != (pts.shape[0],):
        raise ValueError(
            f"cloud: expected [{pts.shape[0]}] int64, got {cl.dtype} {tuple(cl.shape)}"
        )
    if cl.device != pts.device:
        raise ValueError(f"cloud: is on {cl.device}, points on {pts.device}")
    if isinstance(n_clouds, bool) or not isinstance(n_clouds, int) or n_clouds < 0:
        raise ValueError(f"n_clouds: expected an int >= 0, got {n_clouds!r}")
    if pts.device.type == "cpu" or not _one_key(n_clouds, vs, pr):
        # the host path reads ``cloud`` anyway: its values are checked there (on a GPU the
        # packed twin does not read them back, so they are the caller's promise)
        if len(cl) and (int(cl[0]) < 0 or int(cl[-1]) >= n_clouds or bool((cl.diff() < 0).any())):
            raise ValueError(f"cloud: expected non-decreasing values in [0, {n_clouds})")
        sizes = torch.bincount(cl, minlength=n_clouds)[:n_clouds].tolist()
        return voxelize_dynamic_batch(list(torch.split(pts, sizes)), voxel_size=vs, pc_range=pr)
    return _dynamic_packed_torch(pts, cl, vs, pr)


def _dynamic_packed_torch(pts, cloud, vs, pr) -> DynamicVoxels:
    """The packed twin (any device): the grid rule once over all points, voxels keyed by
    (cloud, cell) (by cell alone for ``cloud=None``: one cloud); no host round trip beyond the
    grid rule's own sizes."""
    idx, vid, coords = _first_appearance(pts.detach(), vs, pr, cloud)
    point_voxel = torch.full((pts.shape[0],), -1, dtype=torch.int64, device=pts.device)
    point_voxel[idx] = vid
    return coords.to(torch.int32), point_voxel


def _check_clouds(clouds: object) -> list[torch.Tensor]:
    if isinstance(clouds, torch.Tensor | np.ndarray) or not isinstance(clouds, Sequence):
        raise TypeError("clouds: expected a list of [N, F] float32 tensors")
    pts = [_check_points(c, f"clouds[{i}]") for i, c in enumerate(clouds)]
    for i, p in enumerate(pts):
        if p.shape[1] != pts[0].shape[1]:
            raise ValueError(
                f"clouds[{i}]: has {p.shape[1]} features, clouds[0] has {pts[0].shape[1]}"
            )
        if p.device != pts[0].device:
            raise ValueError(f"clouds[{i}]: is on {p.device}, clouds[0] on {pts[0].device}")
    return pts


def _dynamic_batch_torch(pts, vs, pr) -> DynamicVoxels:
    """The batch twin: one vectorised pass over all clouds (no per-cloud loop; a constant number
    of syncs), or cloud by cloud where (cloud, cell) does not fit one int64 key."""
    if not _one_key(len(pts), vs, pr):
        coords, pvs, m = [], [], 0
        for b, p in enumerate(pts):
            c, pv = voxelize_dynamic_torch(p, voxel_size=vs, pc_range=pr)
            coords.append(torch.cat([torch.full_like(c[:, :1], b), c], dim=1))
            pvs.append(torch.where(pv >= 0, pv + m, pv))
            m += c.shape[0]
        return torch.cat(coords), torch.cat(pvs)
    return _dynamic_packed_torch(*_packed(pts), vs, pr)


def voxelize_dynamic_torch(
    points: torch.Tensor, *, voxel_size: Sequence[float], pc_range: Sequence[float]
) -> DynamicVoxels:
    """Pure-torch twin of :func:`voxelize_dynamic` (any device, vectorised, same result)."""
    pts = _check_points(points)
    vs, pr = _config(voxel_size, pc_range)
    return _dynamic_packed_torch(pts, None, vs, pr)  # one cloud: keyed by cell alone


def _check_point_voxel(point_voxel: object, name: str = "point_voxel") -> torch.Tensor:
    pv = as_tensor(point_voxel, name)
    check_dtype(pv, name, torch.int64)
    check_ndim(pv, name, 1, "[N]")
    return pv


def _num_voxels(num_voxels: object) -> int:
    if isinstance(num_voxels, bool) or not isinstance(num_voxels, numbers.Integral):
        raise TypeError(f"num_voxels: expected an int, got {type(num_voxels).__name__}")
    if int(num_voxels) < 0:
        raise ValueError(f"num_voxels: must be >= 0, got {int(num_voxels)}")
    return int(num_voxels)


def _check_voxel_range(pv: torch.Tensor, m: int) -> None:
    if pv.numel() and bool(((pv < -1) | (pv >= m)).any()):
        bad = pv[(pv < -1) | (pv >= m)][0].item()
        raise ValueError(f"point_voxel: {bad} is outside -1 ..= num_voxels - 1 = {m - 1}")


def pillar_segments(point_voxel: torch.Tensor, num_voxels: int) -> DynamicVoxels:
    """The points grouped by voxel: a stable counting sort, O(N + M).

    Args:
        point_voxel: ``[N]`` int64 from :func:`voxelize_dynamic` (-1 = no voxel).
        num_voxels: M (the rows of ``coords``).

    Returns:
        ``order [N']`` int64, the indices of the N' points with a voxel, sorted by voxel and in
        input order within a voxel, and ``counts [M]`` int64, the points per voxel: voxel v's
        points are ``order[s_v : s_v + counts[v]]`` with ``s_v = counts[:v].sum()``.
    """
    pv = _check_point_voxel(point_voxel)
    m = _num_voxels(num_voxels)
    if pv.device.type != "cpu":
        return pillar_segments_torch(pv, m)
    order, counts = _core.pillar_segments(pv.contiguous().numpy(), m)
    return torch.from_numpy(order), torch.from_numpy(counts)


def pillar_segments_torch(point_voxel: torch.Tensor, num_voxels: int) -> DynamicVoxels:
    """Pure-torch twin of :func:`pillar_segments` (any device, same result)."""
    pv = _check_point_voxel(point_voxel)
    m = _num_voxels(num_voxels)
    _check_voxel_range(pv, m)
    idx = (pv >= 0).nonzero().squeeze(1)
    vid = pv[idx]
    _, perm = torch.sort(vid, stable=True)
    return idx[perm], torch.bincount(vid, minlength=m)


def _check_point_features_args(points, point_voxel, coords):
    pts = _check_points(points)
    pv = _check_point_voxel(point_voxel)
    c = as_tensor(coords, "coords")
    check_dtype(c, "coords", torch.int32)
    check_ndim(c, "coords", 2, "[M, 3] or [M, 4]")
    if c.shape[1] not in (3, 4):
        raise ValueError(f"coords: expected shape [M, 3] or [M, 4], got {tuple(c.shape)}")
    if pv.shape[0] != pts.shape[0]:
        raise ValueError(f"point_voxel: has {pv.shape[0]} entries, points has {pts.shape[0]} rows")
    for name, t in (("point_voxel", pv), ("coords", c)):
        if t.device != pts.device:
            raise ValueError(f"{name}: is on {t.device}, points on {pts.device}")
    return pts, pv, c


def point_features_dynamic(
    points: torch.Tensor,
    point_voxel: torch.Tensor,
    coords: torch.Tensor,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
) -> torch.Tensor:
    """PointPillars point features per point (the dynamic form of :func:`pillar_point_features`).

    Args:
        points: ``[N, F]`` float32 (for a batch: the concatenated clouds).
        point_voxel: ``[N]`` int64 from :func:`voxelize_dynamic` / ``voxelize_dynamic_batch``.
        coords: ``[M, 3]`` (z, y, x) or ``[M, 4]`` (cloud, z, y, x) int32, from the same call.

    Returns:
        ``[N, F + 6]`` float32: the F point features, ``xyz - mean(xyz of the voxel's points)``,
        ``xyz - centre of the voxel's cell``; rows of points without a voxel are zero. With F = 4
        the 10 channels ``[x, y, z, r, x-x̄, y-ȳ, z-z̄, x-x_c, y-y_c, z-z_c]``, equal (bit for bit
        on the CPU) to :func:`pillar_point_features` of the same points when no voxel lost points
        to ``max_points``. Not differentiable on the CPU path (the inputs are data); the torch twin
        is.
    """
    pts, pv, c = _check_point_features_args(points, point_voxel, coords)
    vs, pr = _config(voxel_size, pc_range)
    if pts.device.type != "cpu":
        return point_features_dynamic_torch(pts, pv, c, voxel_size=vs, pc_range=pr)
    out = _core.point_features_dynamic(
        pts.detach().contiguous().numpy(),
        pv.contiguous().numpy(),
        c.contiguous().numpy(),
        vs,
        pr,
    )
    return torch.from_numpy(out)


def point_features_dynamic_torch(
    points: torch.Tensor,
    point_voxel: torch.Tensor,
    coords: torch.Tensor,
    *,
    voxel_size: Sequence[float],
    pc_range: Sequence[float],
) -> torch.Tensor:
    """Pure-torch twin of :func:`point_features_dynamic` (any device; differentiable in points;
    the voxel means are summed in another order, so equal to rounding, not bit for bit)."""
    pts, pv, c = _check_point_features_args(points, point_voxel, coords)
    vs, pr = _config(voxel_size, pc_range)
    m = c.shape[0]
    _check_voxel_range(pv, m)
    valid = pv >= 0
    vid = pv.clamp(min=0)
    xyz = pts[:, :3]
    # where, not a 0/1 weight: a dropped point may be NaN, and NaN · 0 is NaN.
    keep = valid[:, None]
    xyz_kept = torch.where(keep, xyz, torch.zeros_like(xyz))
    sums = torch.zeros((m, 3), dtype=pts.dtype, device=pts.device).index_add(0, vid, xyz_kept)
    counts = torch.bincount(pv[valid], minlength=m).clamp(min=1).to(pts.dtype)
    mean = sums / counts[:, None]
    size = torch.tensor(vs, dtype=pts.dtype, device=pts.device)
    offset = size / 2 + torch.tensor(pr[:3], dtype=pts.dtype, device=pts.device)
    centre = c[:, -3:].flip(1).to(pts.dtype) * size + offset  # (x, y, z)
    if m == 0:
        mean, centre = xyz.new_zeros((1, 3)), xyz.new_zeros((1, 3))
    feats = torch.cat([pts, xyz - mean[vid], xyz - centre[vid]], dim=1)
    return torch.where(keep, feats, torch.zeros_like(feats))
