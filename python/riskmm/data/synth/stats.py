"""How much cooperation can see that the ego cannot: the occlusion statistic of issue 5.

Read back with the dataset reader (so it checks the written files, not the generator's memory).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from riskmm.data.frame_io import read_frame
from riskmm.data.points_io import read_points
from riskmm.data.v2xpnp import COMM_RANGE


def _points_in_boxes(points_world: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """``[K]`` number of points inside each upright box (x, y, z, l, w, h, yaw), inflated.

    Vectorised: a coarse 1 m grid labels the cells under each box's axis-aligned hull with that
    box (or "several"); a point is tested only against the box of its cell, or against every box
    where hulls overlap, so the work is linear in the points. The test is the exact one
    (|local x| <= l/2 + margin, |local y| <= w/2 + margin, |dz| <= h/2 + margin, float64)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    k = len(b)
    counts = np.zeros(k, dtype=np.int64)
    p = np.asarray(points_world, dtype=np.float64)[:, :3]
    if k == 0 or len(p) == 0:
        return counts
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    hl, hw, hh = b[:, 3] / 2 + margin, b[:, 4] / 2 + margin, b[:, 5] / 2 + margin
    ex = np.abs(c) * hl + np.abs(s) * hw  # half extents of each box's axis-aligned hull
    ey = np.abs(s) * hl + np.abs(c) * hw
    x0, y0 = (b[:, 0] - ex).min() - 1.0, (b[:, 1] - ey).min() - 1.0
    cols = int(np.ceil((b[:, 0] + ex).max() + 1.0 - x0)) + 1
    rows = int(np.ceil((b[:, 1] + ey).max() + 1.0 - y0)) + 1
    label = np.full((rows, cols), -1, np.int64)  # -1 no box, -2 several, else the box
    for n, (j0, j1, i0, i1) in enumerate(
        zip(
            np.floor(b[:, 0] - ex - x0).astype(int),
            np.floor(b[:, 0] + ex - x0).astype(int) + 1,
            np.floor(b[:, 1] - ey - y0).astype(int),
            np.floor(b[:, 1] + ey - y0).astype(int) + 1,
            strict=True,
        )
    ):
        cell = label[i0:i1, j0:j1]
        before = cell.copy()
        cell[before == -1] = n
        cell[before >= 0] = -2
    ci, cj = np.floor(p[:, 1] - y0), np.floor(p[:, 0] - x0)
    idx = np.flatnonzero((ci >= 0) & (ci < rows) & (cj >= 0) & (cj < cols))
    lab = label[ci[idx].astype(np.int64), cj[idx].astype(np.int64)]

    def inside(q: np.ndarray, n) -> np.ndarray:  # q [m, 3] against boxes n ([m] or [1, K])
        d = q - b[n, :3] if np.ndim(n) == 1 else q[:, None, :] - b[None, :, :3]
        lx = c[n] * d[..., 0] + s[n] * d[..., 1]
        ly = -s[n] * d[..., 0] + c[n] * d[..., 1]
        return (np.abs(lx) <= hl[n]) & (np.abs(ly) <= hw[n]) & (np.abs(d[..., 2]) <= hh[n])

    one = lab >= 0
    n_one = lab[one]
    counts += np.bincount(n_one[inside(p[idx[one]], n_one)], minlength=k)
    several = p[idx[lab == -2]]
    every = np.arange(k)[None, :]
    for start in range(0, len(several), 8192):  # [m, K] blocks of bounded size
        counts += inside(several[start : start + 8192], every).sum(0)
    return counts


def _world_cloud(path: Path, frame) -> np.ndarray:
    """The LiDAR file's points in the world frame."""
    p = read_points(path).astype(np.float64)
    t = frame.lidar_to_world
    return p[:, :3] @ t[:3, :3].T + t[:3, 3]


def _frame_counts(job) -> tuple[int, int, int]:
    """(vehicles, without ego points, of those seen by another agent) at one key frame, summed
    over its CAV egos (see :func:`occlusion_stats`)."""
    scen, agents, ts, radius, comm_range, margin = job
    cavs = [a for a in agents if a > 0]
    total = hidden = rescued = 0
    frames = {a: read_frame(scen / str(a) / f"{ts:06d}.yaml") for a in agents}
    pos = {a: f.lidar_to_world[:2, 3] for a, f in frames.items()}
    objs = {}
    for f in frames.values():
        objs.update(f.objects)
    # The vehicles near any ego, counted once per cloud for all egos.
    tids = [
        tid
        for tid, o in sorted(objs.items())
        if o.category in ("vehicle", "truck")
        and min(np.hypot(o.x - pos[e][0], o.y - pos[e][1]) for e in cavs) <= radius
    ]
    boxes = np.array([objs[t].box() for t in tids]).reshape(-1, 7)
    per_ego = []  # (ego, its vehicles among ``tids``, the agents in range)
    for ego in cavs:
        mine = np.array(
            [
                tid != ego
                and np.hypot(objs[tid].x - pos[ego][0], objs[tid].y - pos[ego][1]) <= radius
                for tid in tids
            ],
            bool,
        ).reshape(-1)
        near = [a for a in agents if a != ego and np.hypot(*(pos[a] - pos[ego])) <= comm_range]
        if mine.any():
            per_ego.append((ego, mine, near))
    needed = sorted({a for ego, _, near in per_ego for a in (ego, *near)})
    counts = {
        a: _points_in_boxes(_world_cloud(scen / str(a) / f"{ts:06d}.pcd", frames[a]), boxes, margin)
        for a in needed
    }
    for ego, mine, near in per_ego:
        own = counts[ego][mine]
        other = sum((counts[a][mine] for a in near), np.zeros(int(mine.sum()), np.int64))
        total += int(mine.sum())
        hidden += int((own == 0).sum())
        rescued += int(((own == 0) & (other > 0)).sum())
    return total, hidden, rescued


def occlusion_stats(
    root: str | os.PathLike,
    *,
    radius: float = 50.0,
    comm_range: float = COMM_RANGE,
    margin: float = 0.15,
    max_frames: int | None = None,
    progress: bool = False,
    workers: int = 1,
) -> dict[str, float]:
    """Counts, over every CAV ego and key frame under ``root``, the GT vehicles (classes vehicle
    and truck; every agent's labels merged, the ego itself excluded) within ``radius`` m of the
    ego LiDAR: how many have no ego-LiDAR point inside their box (inflated by ``margin`` m) but
    at least one from another agent within ``comm_range`` m.

    ``max_frames`` limits the number of key frames counted in total (over all scenarios, in
    order); raw (non-key) frames are not counted. ``progress``: a tqdm bar over the key frames.
    ``workers``: processes counting frames in parallel (the result does not depend on it; most
    of the time goes to parsing the frame YAMLs).

    Returns ``{"vehicles", "no_ego_points", "seen_by_others_only", "fraction"}`` where
    ``fraction = seen_by_others_only / vehicles``.
    """
    from tqdm import tqdm

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be a positive int, got {workers!r}")
    root = Path(os.fspath(root))
    jobs = []  # one per key frame, in order
    for scen in sorted(p for p in root.glob("*/*") if p.is_dir()):
        agents = sorted(int(a.name) for a in scen.iterdir() if a.is_dir())
        stamps = sorted(
            ts for p in (scen / str(agents[0])).glob("*.yaml") if (ts := int(p.stem)) % 5 == 0
        )
        jobs += [(scen, agents, ts, radius, comm_range, margin) for ts in stamps]
    if max_frames is not None:
        jobs = jobs[:max_frames]
    total = hidden = rescued = 0
    bar = tqdm(total=len(jobs), desc="occlusion statistic", unit="frame", disable=not progress)
    with bar:
        if workers == 1:
            results = map(_frame_counts, jobs)
            pool = None
        else:
            import multiprocessing as mp

            pool = mp.get_context("spawn").Pool(workers)
            results = pool.imap(_frame_counts, jobs, chunksize=4)
        try:
            for t, h, r in results:
                total, hidden, rescued = total + t, hidden + h, rescued + r
                bar.update(1)
        finally:
            if pool is not None:
                pool.close()
                pool.join()
    return {
        "vehicles": float(total),
        "no_ego_points": float(hidden),
        "seen_by_others_only": float(rescued),
        "fraction": rescued / total if total else 0.0,
    }
