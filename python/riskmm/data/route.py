"""Where a vehicle is going: its route command from its recorded path, and the lane-graph route
that command selects from the vector map (DESIGN §5 "Route command", §8 ``route_cv``).

**Command** (:func:`command_from_path`): left / straight / right from the signed heading change
over the next ``COMMAND_DISTANCE`` = 40 m of the vehicle's recorded *path* (arc length along its
whole remaining track, not a time window): ``|Δψ| < COMMAND_ANGLE`` (30°) is straight, ``Δψ > 0``
left. A track shorter than 40 m uses what it has (its last pose); a vehicle that never moves is
"straight". Because only the path counts, *when* the car moves never changes its command: a car
waiting at a stop line before a left turn is "left" at every waiting frame.

**Route** (:class:`LaneGraph`): the centre line of the lane the vehicle is on, continued through
the lane graph's exits along the branch whose own heading change over 40 m gives the vehicle's
command (the navigation's choice at each junction), as a polyline resampled every
``ROUTE_SPACING`` m from the vehicle's projection onto its lane, ``ROUTE_POINTS`` points (80 m).
A vehicle on no lane (parked, off the map, or no map) gets the straight line along its heading,
``on_lane`` False. A route shorter than 80 m (the map ends) continues straight along its last
tangent.

Everything here is numpy, world frame (metres, radians); :func:`route_in_frame` expresses a route
in a vehicle's own frame (x forward, y left), as the samples carry it (``veh_route``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from riskmm.data.vector_map import LANE_TYPE_DRIVING, VectorMap
from riskmm.frames import ROUTE_POINTS, ROUTE_SPACING

COMMANDS = ("left", "straight", "right")
COMMAND_DISTANCE = 40.0  # m of path over which the heading change decides the command
COMMAND_ANGLE = math.radians(30.0)  # |Δψ| below this is straight
MATCH_DISTANCE = 2.5  # m: a vehicle this close to a lane's centre line can be on it
MATCH_HEADING = math.radians(60.0)  # and heading within this of the lane's direction
MAX_BRANCHES = 64  # candidate paths explored per vehicle (bounds dense real maps)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _arclength(xy: np.ndarray) -> np.ndarray:
    if len(xy) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])


def heading_change(xy: np.ndarray, yaw: np.ndarray, distance: float = COMMAND_DISTANCE) -> float:
    """Signed heading change (rad, wrapped) between the first pose of a path and its pose at arc
    length ``distance`` (linear interpolation of the wrapped heading between the two poses that
    bracket it; the last pose when the path is shorter). ``xy [K, 2]``, ``yaw [K]``."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    if len(xy) != len(yaw):
        raise ValueError(f"yaw: expected {len(xy)} headings, one per point, got {len(yaw)}")
    if len(xy) == 0:
        return 0.0
    s = _arclength(xy)
    rel = _wrap(yaw - yaw[0])
    # unwrap along the path so a heading that passes ±π between two poses interpolates the short
    # way round
    rel = np.concatenate([[0.0], np.cumsum(_wrap(np.diff(rel)))]) if len(rel) > 1 else rel
    if s[-1] <= distance:
        return float(_wrap(rel[-1]))
    i = int(np.searchsorted(s, distance, side="left"))
    f = (distance - s[i - 1]) / max(s[i] - s[i - 1], 1e-12)
    return float(_wrap(rel[i - 1] + f * (rel[i] - rel[i - 1])))


def command_index(delta_yaw: float) -> int:
    """0 left, 1 straight, 2 right, from a heading change (rad)."""
    if abs(delta_yaw) < COMMAND_ANGLE:
        return 1
    return 0 if delta_yaw > 0 else 2


def command_from_path(xy: np.ndarray, yaw: np.ndarray) -> int:
    """The route command (module docstring) of a vehicle whose recorded path from now on is
    ``xy [K, 2]`` with headings ``yaw [K]`` (K ≥ 1, now first): 0 left, 1 straight, 2 right."""
    return command_index(heading_change(xy, yaw))


def one_hot(index: Sequence[int]) -> np.ndarray:
    """``[V]`` command indices -> ``[V, 3]`` float32 one-hot (left, straight, right)."""
    idx = np.asarray(index, np.int64).reshape(-1)
    out = np.zeros((len(idx), 3), np.float32)
    out[np.arange(len(idx)), idx] = 1.0
    return out


def _resample(xy: np.ndarray, spacing: float, n: int) -> np.ndarray:
    """``n`` points every ``spacing`` m along the polyline ``xy [K, 2]`` (K ≥ 2) from its first
    point, continued straight along its last segment past its end; returns ``[n, 3]`` (x, y,
    tangent yaw)."""
    s = _arclength(xy)
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    xy, s = xy[keep], s[keep]
    q = spacing * np.arange(n)
    if len(xy) < 2:
        raise ValueError("a route needs two distinct points")
    seg_yaw = np.arctan2(*(np.diff(xy, axis=0)[:, ::-1].T))  # [K-1]
    i = np.clip(np.searchsorted(s, q, side="right") - 1, 0, len(s) - 2)
    f = (q - s[i]) / (s[i + 1] - s[i])  # > 1 past the end: straight extrapolation
    pts = xy[i] + f[:, None] * (xy[i + 1] - xy[i])
    # tangent: the vertex headings (mean of the adjacent segments), interpolated along each
    # segment, so the heading is continuous in s
    vy = np.concatenate([seg_yaw[:1], seg_yaw[:-1] + 0.5 * _wrap(seg_yaw[1:] - seg_yaw[:-1])])
    vy = np.concatenate([vy, seg_yaw[-1:]])  # [K]
    fc = np.clip(f, 0.0, 1.0)
    yaw = vy[i] + fc * _wrap(vy[i + 1] - vy[i])
    return np.concatenate([pts, _wrap(yaw)[:, None]], 1)


def straight_route(pose: Sequence[float], spacing: float = ROUTE_SPACING, n: int = ROUTE_POINTS):
    """The straight line ahead of ``pose`` (x, y, yaw): ``[n, 3]`` world frame."""
    x, y, yaw = (float(v) for v in pose)
    q = spacing * np.arange(n)
    return np.stack([x + q * math.cos(yaw), y + q * math.sin(yaw), np.full(n, _wrap(yaw))], 1)


class LaneGraph:
    """The driving lanes of a :class:`VectorMap` as a graph of centre lines (module docstring).

    ``route(pose, command) -> (route [ROUTE_POINTS, 3] world (x, y, yaw), on_lane bool)``.
    """

    def __init__(self, vmap: VectorMap | None):
        self.lines: list[np.ndarray] = []
        self.s: list[np.ndarray] = []
        self.succ: list[list[int]] = []
        self._cache: dict[tuple, tuple[np.ndarray, bool]] = {}
        if vmap is None:
            return
        index: dict[tuple[int, int], int] = {}
        lanes = []
        for lane in vmap.lanes:
            if lane.type != LANE_TYPE_DRIVING or len(lane.polyline) < 2 or lane.key in index:
                continue
            xy = np.asarray(lane.polyline, np.float64)[:, :2]
            s = _arclength(xy)
            keep = np.concatenate([[True], np.diff(s) > 1e-9])
            if keep.sum() < 2:
                continue
            index[lane.key] = len(lanes)
            lanes.append(lane)
            self.lines.append(xy[keep])
            self.s.append(s[keep])
        for lane in lanes:
            self.succ.append([index[x.key] for x in vmap.successors(lane) if x.key in index])
        if self.lines:
            # every segment of every centre line, for one vectorised projection per vehicle
            self._a = np.concatenate([p[:-1] for p in self.lines])
            d = np.concatenate([np.diff(p, axis=0) for p in self.lines])
            self._d, self._dd = d, (d * d).sum(1)
            self._s0 = np.concatenate([s[:-1] for s in self.s])
            self._yaw = np.arctan2(d[:, 1], d[:, 0])
            self._owner = np.concatenate([np.full(len(p) - 1, i) for i, p in enumerate(self.lines)])

    def _matches(self, xy: np.ndarray, yaw: float) -> list[tuple[float, float, int, float]]:
        """The lanes a vehicle at ``xy`` heading ``yaw`` can be on, nearest first: ``(distance,
        heading mismatch, lane, arc length of the projection)`` per lane (its nearest segment
        within ``MATCH_DISTANCE`` whose direction is within ``MATCH_HEADING``)."""
        t = np.clip(((xy - self._a) * self._d).sum(1) / self._dd, 0.0, 1.0)
        q = self._a + t[:, None] * self._d
        dist = np.hypot(*(xy - q).T)
        mis = np.abs(_wrap(yaw - self._yaw))
        ok = np.flatnonzero((dist <= MATCH_DISTANCE) & (mis <= MATCH_HEADING))
        best: dict[int, tuple[float, float, int, float]] = {}
        for i in ok[np.argsort(dist[ok], kind="stable")]:
            lane = int(self._owner[i])
            if lane not in best:
                s = float(self._s0[i] + t[i] * np.sqrt(self._dd[i]))
                best[lane] = (float(dist[i]), float(mis[i]), lane, s)
        return sorted(best.values())

    def _paths(self, lane: int, s0: float, length: float) -> list[np.ndarray]:
        """Every polyline from arc length ``s0`` of ``lane`` on through its successors, each cut
        once it is ``length`` m long (or where the graph ends); at most MAX_BRANCHES."""
        out: list[np.ndarray] = []

        def tail(i: int, start: float) -> np.ndarray:
            p, s = self.lines[i], self.s[i]
            j = int(np.searchsorted(s, start, side="right"))
            j = min(max(j, 1), len(s) - 1)
            f = (start - s[j - 1]) / (s[j] - s[j - 1])
            first = p[j - 1] + f * (p[j] - p[j - 1])
            return np.concatenate([first[None], p[j:]])

        stack = [(tail(lane, s0), lane, 0)]
        while stack and len(out) < MAX_BRANCHES:
            pts, last, depth = stack.pop()
            if _arclength(pts)[-1] >= length or not self.succ[last] or depth >= 16:
                out.append(pts)
                continue
            for nxt in reversed(self.succ[last]):
                nxt_pts = self.lines[nxt]
                skip = 1 if np.hypot(*(nxt_pts[0] - pts[-1])) < 1e-6 else 0
                stack.append((np.concatenate([pts, nxt_pts[skip:]]), nxt, depth + 1))
        return out

    def route(
        self,
        pose: Sequence[float],
        command: int,
        spacing: float = ROUTE_SPACING,
        n: int = ROUTE_POINTS,
    ) -> tuple[np.ndarray, bool]:
        """The route of a vehicle at ``pose`` (x, y, yaw, world) with ``command`` (0 left, 1
        straight, 2 right): ``([n, 3] world (x, y, yaw), on_lane)`` (module docstring). Among the
        lanes the vehicle can be on (within ``MATCH_DISTANCE``, heading within
        ``MATCH_HEADING``) and the paths through the graph from each, the chosen path is one whose
        heading change over 40 m gives ``command``, on the nearest such lane (then the smallest
        heading mismatch); with no such path, the path whose heading change is nearest to the
        command's range."""
        key = (*(float(v) for v in pose[:3]), int(command), float(spacing), int(n))
        hit = self._cache.get(key)
        if hit is None:
            hit = self._route(pose, int(command), float(spacing), int(n))
            if len(self._cache) >= 4096:  # the same parked / queued vehicle recurs: a cache
                self._cache.clear()
            self._cache[key] = hit
        return hit[0].copy(), hit[1]

    def _route(self, pose, command: int, spacing: float, n: int) -> tuple[np.ndarray, bool]:
        xy = np.asarray(pose[:2], np.float64)
        yaw = float(pose[2])
        if not self.lines:
            return straight_route(pose, spacing, n), False
        best, best_key = None, None
        length = spacing * (n - 1)
        for dist, mis, lane, s0 in self._matches(xy, yaw):
            for path in self._paths(lane, s0, length):
                if len(path) < 2 or _arclength(path)[-1] < 1e-6:
                    continue
                r = _resample(path, spacing, n)
                dpsi = heading_change(r[:, :2], r[:, 2])
                miss = _command_miss(dpsi, command)
                key = (miss, round(dist, 3), round(mis, 3))
                if best_key is None or key < best_key:
                    best, best_key = r, key
        if best is None:
            return straight_route(pose, spacing, n), False
        return best, True


def _command_miss(delta_yaw: float, command: int) -> float:
    """How far (rad) a heading change lies outside the range of ``command`` (0 inside)."""
    if command == 1:
        return max(0.0, abs(delta_yaw) - COMMAND_ANGLE)
    if command == 0:
        return max(0.0, COMMAND_ANGLE - delta_yaw)
    return max(0.0, delta_yaw + COMMAND_ANGLE)


def route_in_frame(route: np.ndarray, pose: Sequence[float]) -> np.ndarray:
    """A world route ``[n, 3]`` in the own frame of a vehicle at ``pose`` (x, y, yaw): ``[n, 3]``
    (x forward, y left, yaw relative)."""
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = route[:, 0] - x, route[:, 1] - y
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(route[:, 2] - yaw)], 1)


__all__ = [
    "COMMANDS",
    "COMMAND_ANGLE",
    "COMMAND_DISTANCE",
    "ROUTE_POINTS",
    "ROUTE_SPACING",
    "LaneGraph",
    "command_from_path",
    "command_index",
    "heading_change",
    "one_hot",
    "route_in_frame",
    "straight_route",
]
