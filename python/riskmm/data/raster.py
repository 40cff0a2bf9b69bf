"""BEV rasterisation: occupancy and flow from boxes, and the map features per BEV cell.

Grid convention (DESIGN §2): ego frame, x forward, y left; cell (row i, column j) covers
``x ∈ [x_min + j·res, x_min + (j+1)·res)``, ``y ∈ [y_min + i·res, y_min + (i+1)·res)``; its
centre is ``(x_min + (j+½)·res, y_min + (i+½)·res)``. Row index follows y, column index follows x.

Occupancy: a cell is occupied by a box if the cell's centre lies inside the box (boundary included),
and the cell holding a box's centre is always occupied (so a pedestrian smaller than a cell still
shows). Where boxes overlap, the box listed last owns the cell (deterministic).

Flow (the paper: "the number of grids moved in H and W direction"): ``flow[k, i, j] = (Δrow, Δcol)``
in cells, the displacement from step k to k+1 of the point at cell (i, j)'s centre when it moves
rigidly with the object that owns the cell at step k:
``p' = c_{k+1} + R(ψ_{k+1} − ψ_k)(p − c_k)``, ``(Δrow, Δcol) = ((p'−p)_y, (p'−p)_x) / res``.
Cells not owned at step k, or owned by an object not present at step k+1, have flow 0.

Map features: every polyline (lane centre, lane boundary, crosswalk outline, road line) is resampled
at ``spacing`` metres along its length and cut into segments of ``n_waypoints`` points (consecutive
segments share their end point; a short last segment is zero-padded and masked). Each waypoint has
``N_A = 8`` attributes in the ego frame: ``[x, y, dir_x, dir_y, is_lane, is_boundary,
is_crosswalk, is_road_line]`` (dir = unit tangent in driving / drawing direction). For each cell of
the *map grid* (same extent, its own resolution) the ``n_polylines`` segments whose centres (mean
of the valid waypoints; as V2XPnP selects map polylines) are nearest to the cell's centre, within
``max_distance``, are listed by index, nearest first (ties: lower index), ``-1`` where fewer
exist. ``gather_cell_map`` expands that to the paper's ``[H, W, N_m, N_w, N_a]`` tensor.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from riskmm.grid import BevGrid  # noqa: F401  (re-exported: riskmm.data.raster.BevGrid)

N_A = 8  # map attributes per waypoint
POLYLINE_CLASSES = ("lane", "boundary", "crosswalk", "road_line")


def _owners(boxes: np.ndarray, layer: np.ndarray, n_layers: int, grid: BevGrid) -> np.ndarray:
    """Owner maps ``[n_layers, H, W]`` int64 for ``boxes [M, 5]`` drawn into ``layer [M]``: the
    index (into ``boxes``) of the box owning each cell, ``-1`` where none; within a layer the box
    listed last wins. All boxes at once: each box's candidate cells are the cells of its
    axis-aligned hull, tested for "centre inside" (plus the cell holding its centre)."""
    h, w = grid.shape
    r = grid.resolution
    owner = np.full(n_layers * h * w, -1, dtype=np.int64)
    m = len(boxes)
    if m == 0:
        return owner.reshape(n_layers, h, w)
    cx, cy, length, width, yaw = (boxes[:, i] for i in range(5))
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    ex = np.abs(c) * hl + np.abs(s) * hw  # half extents of the box's axis-aligned hull
    ey = np.abs(s) * hl + np.abs(c) * hw
    with np.errstate(invalid="ignore"):
        j0 = np.clip(np.floor((cx - ex - grid.x_min) / r), 0, w).astype(np.int64)
        j1 = np.clip(np.floor((cx + ex - grid.x_min) / r) + 1, 0, w).astype(np.int64)
        i0 = np.clip(np.floor((cy - ey - grid.y_min) / r), 0, h).astype(np.int64)
        i1 = np.clip(np.floor((cy + ey - grid.y_min) / r) + 1, 0, h).astype(np.int64)
    nj, ni = np.maximum(j1 - j0, 0), np.maximum(i1 - i0, 0)
    # One flat list of (box, candidate cell) pairs; a box's window is nj x ni cells.
    counts = nj * ni
    box = np.repeat(np.arange(m), counts)
    local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    col = j0[box] + local % np.maximum(nj[box], 1)
    row = i0[box] + local // np.maximum(nj[box], 1)
    xs, ys = grid.centres()
    dx, dy = xs[col] - cx[box], ys[row] - cy[box]
    lx = c[box] * dx + s[box] * dy
    ly = -s[box] * dx + c[box] * dy
    tol = 1e-9
    inside = (np.abs(lx) <= hl[box] + tol) & (np.abs(ly) <= hw[box] + tol)
    box, row, col = box[inside], row[inside], col[inside]
    # The cell holding the centre is always the box's (a pedestrian smaller than a cell shows).
    with np.errstate(invalid="ignore"):
        jc = np.floor((cx - grid.x_min) / r)
        ic = np.floor((cy - grid.y_min) / r)
    on = (jc >= 0) & (jc < w) & (ic >= 0) & (ic < h)
    box = np.concatenate([box, np.nonzero(on)[0]])
    row = np.concatenate([row, ic[on].astype(np.int64)])
    col = np.concatenate([col, jc[on].astype(np.int64)])
    # The last-listed box wins: the largest index per cell.
    np.maximum.at(owner, (layer[box] * h + row) * w + col, box)
    return owner.reshape(n_layers, h, w)


def rasterize_boxes(boxes: np.ndarray, grid: BevGrid) -> np.ndarray:
    """Owner map ``[H, W]`` int64: index of the box owning each cell, ``-1`` where none.

    Args:
        boxes: ``[N, 5]`` (x, y, length, width, yaw) in the grid's frame (m, rad).
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    return _owners(b, np.zeros(len(b), np.int64), 1, grid)[0]


def occupancy_flow(
    boxes: np.ndarray, valid: np.ndarray, grid: BevGrid
) -> tuple[np.ndarray, np.ndarray]:
    """Occupancy ``[T, H, W]`` and flow ``[T-1, H, W, 2]`` (float32) from tracked boxes.

    Args:
        boxes: ``[N, T, 5]`` (x, y, length, width, yaw) per object and step, grid frame.
        valid: ``[N, T]`` bool, whether object n exists at step k.

    Returns:
        ``occupancy`` in {0, 1}; ``flow[k]`` = (Δrow, Δcol) in cells from step k to k+1 (module
        docstring). Where boxes overlap at a step, the object listed last owns the cell.
    """
    b = np.asarray(boxes, dtype=np.float64)
    v = np.asarray(valid, dtype=bool)
    if b.ndim != 3 or b.shape[2] != 5:
        raise ValueError(f"boxes: expected [N, T, 5], got {b.shape}")
    if v.shape != b.shape[:2]:
        raise ValueError(f"valid: expected {b.shape[:2]}, got {v.shape}")
    n, t = v.shape
    h, w = grid.shape
    # Present (object, step) pairs in step-major order, objects ascending within a step, so the
    # owner's index order within a step is the objects' order.
    step, obj = np.nonzero(v.T)
    owner = _owners(b[obj, step], step, t, grid)  # [T, H, W] into the (step, obj) pairs
    occ = (owner >= 0).astype(np.float32)
    flow = np.zeros((max(t - 1, 0), h, w, 2), dtype=np.float32)
    if t < 2:
        return occ, flow
    k, rows, cols = np.nonzero(owner[:-1] >= 0)
    o = obj[owner[k, rows, cols]]
    moving = v[o, k + 1]
    k, rows, cols, o = k[moving], rows[moving], cols[moving], o[moving]
    xs, ys = grid.centres()
    c0, c1 = b[o, k, :2], b[o, k + 1, :2]
    dpsi = b[o, k + 1, 4] - b[o, k, 4]
    px, py = xs[cols] - c0[:, 0], ys[rows] - c0[:, 1]
    cd, sd = np.cos(dpsi), np.sin(dpsi)
    nx = c1[:, 0] + cd * px - sd * py
    ny = c1[:, 1] + sd * px + cd * py
    flow[k, rows, cols, 0] = (ny - ys[rows]) / grid.resolution
    flow[k, rows, cols, 1] = (nx - xs[cols]) / grid.resolution
    return occ, flow


# ---------------------------------------------------------------------------------------------
# Map


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """``[K, >=2]`` polyline → ``[M, 2]`` points every ``spacing`` m along it, both ends included
    (the last step may be shorter). Repeated points are ignored."""
    p = np.asarray(points, dtype=np.float64)[:, :2]
    if len(p) == 0:
        return np.zeros((0, 2))
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    if len(p) == 1:
        return p
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    n = max(int(math.ceil(s[-1] / spacing - 1e-9)), 1)
    t = np.minimum(np.arange(n + 1) * spacing, s[-1])
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


@dataclass
class MapSegments:
    """Map segments in the world frame: ``points [S, N_w, 2]``, ``dirs [S, N_w, 2]`` (unit),
    ``mask [S, N_w]`` bool, ``cls [S]`` int (index into ``POLYLINE_CLASSES``)."""

    points: np.ndarray
    dirs: np.ndarray
    mask: np.ndarray
    cls: np.ndarray


def map_segments(polylines, n_waypoints: int, spacing: float) -> MapSegments:
    """Cuts ``(points [K, 3], class)`` polylines (e.g. ``vector_map.iter_polylines``) into
    segments of ``n_waypoints`` resampled waypoints (module docstring)."""
    if n_waypoints < 2:
        raise ValueError(f"n_waypoints: must be >= 2, got {n_waypoints}")
    pts, dirs, masks, classes = [], [], [], []
    step = n_waypoints - 1
    for poly, cls in polylines:
        q = resample_polyline(poly, spacing)
        if len(q) < 2:
            continue
        d = np.diff(q, axis=0)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        d = np.concatenate([d, d[-1:]], axis=0)  # last waypoint keeps the last tangent
        for start in range(0, len(q) - 1, step):
            chunk = slice(start, min(start + n_waypoints, len(q)))
            m = chunk.stop - chunk.start
            cp, cd = np.zeros((n_waypoints, 2)), np.zeros((n_waypoints, 2))
            cp[:m], cd[:m] = q[chunk], d[chunk]
            mk = np.zeros(n_waypoints, dtype=bool)
            mk[:m] = True
            pts.append(cp)
            dirs.append(cd)
            masks.append(mk)
            classes.append(int(cls))
    if not pts:
        return MapSegments(
            np.zeros((0, n_waypoints, 2)),
            np.zeros((0, n_waypoints, 2)),
            np.zeros((0, n_waypoints), bool),
            np.zeros(0, np.int64),
        )
    return MapSegments(np.stack(pts), np.stack(dirs), np.stack(masks), np.asarray(classes))


@functools.lru_cache(maxsize=16)
def _cell_centres(grid: BevGrid) -> np.ndarray:
    """The centres of ``grid``'s cells, ``[H*W, 2]`` (x, y), row-major; cached per grid (and
    read-only)."""
    xs, ys = grid.centres()
    centres = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    centres.setflags(write=False)
    return centres


def map_cell_features(
    segments: MapSegments,
    world_to_ego: np.ndarray,
    grid: BevGrid,
    n_polylines: int,
    max_distance: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The map per cell of ``grid`` (ego frame).

    Args:
        segments: world-frame segments (:func:`map_segments`).
        world_to_ego: ``[4, 4]`` world → ego transform (only its planar part is used).

    Returns:
        ``polylines [S', N_w, N_A]`` float32 (ego frame, the segments near the grid only),
        ``mask [S', N_w]`` bool, ``cell_index [H, W, n_polylines]`` int64 into ``polylines``
        (nearest first, ``-1`` = none within ``max_distance``).
    """
    t = np.asarray(world_to_ego, dtype=np.float64)
    r2 = t[:2, :2]
    nw = segments.points.shape[1] if segments.points.ndim == 3 else 0
    h, w = grid.shape
    pts = segments.points @ r2.T + t[:2, 3]  # [S, N_w, 2]
    dirs = segments.dirs @ r2.T
    # Segment centre = mean of its valid waypoints (as V2XPnP's generate_center_map selects map
    # polylines by their centres, with a KD-tree); keep those that can be near a cell.
    count = np.maximum(segments.mask.sum(1, keepdims=True), 1)
    centre = (pts * segments.mask[..., None]).sum(1) / count  # [S, 2]
    lo = np.array([grid.x_min - max_distance, grid.y_min - max_distance])
    hi = np.array([grid.x_max + max_distance, grid.y_max + max_distance])
    near = ((centre >= lo) & (centre <= hi)).all(-1) & segments.mask.any(1)
    idx = np.nonzero(near)[0]
    seg_centre = centre[idx]
    pts, dirs, mask, cls = pts[idx], dirs[idx], segments.mask[idx], segments.cls[idx]
    s = len(idx)
    feats = np.zeros((s, nw, N_A), dtype=np.float32)
    feats[..., 0:2] = pts
    feats[..., 2:4] = dirs
    feats[np.arange(s), :, 4 + cls] = 1.0
    feats[~mask] = 0.0
    cell_index = np.full((h, w, n_polylines), -1, dtype=np.int64)
    if s == 0:
        return feats, mask, cell_index
    centres = _cell_centres(grid)
    k = min(n_polylines, s)
    dist, nn = cKDTree(seg_centre).query(
        centres, k=k, distance_upper_bound=float(np.nextafter(max_distance, math.inf))
    )
    dist, nn = dist.reshape(len(centres), k), nn.reshape(len(centres), k)
    # The tree lists each cell's segments by distance; ties (e.g. symmetric layouts) go to the
    # lower segment index, independently of the tree: only the rows with a tie are re-sorted.
    tied = np.nonzero(((dist[:, 1:] == dist[:, :-1]) & np.isfinite(dist[:, 1:])).any(1))[0]
    if len(tied):
        d, n = dist[tied], nn[tied]
        order = np.lexsort((n, d), axis=-1)
        dist[tied], nn[tied] = np.take_along_axis(d, order, -1), np.take_along_axis(n, order, -1)
    cell_index.reshape(-1, n_polylines)[:, :k] = np.where(np.isfinite(dist), nn, -1)
    return feats, mask, cell_index


def gather_cell_map(polylines: torch.Tensor, cell_index: torch.Tensor) -> torch.Tensor:
    """Dense per-cell map ``[..., H, W, N_m, N_w, N_A]`` from ``polylines [S, N_w, N_A]`` and
    ``cell_index [..., H, W, N_m]`` (``-1`` → zeros). Works on any device."""
    s, nw, na = polylines.shape
    padded = torch.cat([polylines, polylines.new_zeros(1, nw, na)], 0)
    idx = torch.where(cell_index < 0, torch.full_like(cell_index, s), cell_index)
    return padded[idx]
