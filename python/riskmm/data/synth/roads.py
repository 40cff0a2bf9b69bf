"""Road networks of the synthetic scenes as lane graphs: crossroad, T-junction, roundabout.

World frame: metres, the junction centre at the origin, z up, ground at z = 0. Traffic drives on
the right. Every arm is a straight two-lane road (one lane per direction, ``LANE_WIDTH`` wide) of
length ``ARM_LENGTH`` from the junction centre; arms of the crossroad and T-junction are jittered a
few degrees off the right angles so that scenes differ.

A :class:`RoadNetwork` holds the lanes (centre lines resampled every ``STEP`` metres, with
successor / predecessor ids), every *route* a vehicle can take (incoming lane → junction lanes →
outgoing lane, as one polyline with arclength), the pairwise *conflicts* of routes inside the
junction (where two routes from different arms come closer than ``CONFLICT_DIST``), crosswalks,
road lines, pedestrian paths, parking spots, building footprints (static occluders) and the two
corner sites of the infrastructure LiDARs. :meth:`RoadNetwork.vector_map` converts it to the
:class:`~riskmm.data.vector_map.VectorMap` the reader loads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from riskmm.data.vector_map import (
    LANE_TYPE_DRIVING,
    ROAD_EDGE,
    ROAD_LINE_SOLID,
    Crosswalk,
    Lane,
    RoadLine,
    VectorMap,
)

LANE_WIDTH = 3.5  # m
ARM_LENGTH = 120.0  # m, junction centre to the end of an arm
STEP = 0.5  # m, resampling step of lane centre lines
CONFLICT_DIST = 2.4  # m, centre lines closer than this make a conflict
SIDEWALK_OFFSET = LANE_WIDTH + 2.8  # m, pedestrian path from the road axis
PARKING_OFFSET = LANE_WIDTH + 1.1  # m, parked-car centre from the road axis
KINDS = ("crossroad", "t_junction", "roundabout")
SYNTH_LANE_ID = -1  # every synthetic lane is lane -1 of its own road (see vector_map)


def resample(points: np.ndarray, step: float = STEP) -> np.ndarray:
    """``[K, 2]`` polyline resampled at (almost) uniform arclength ``step``; keeps both ends."""
    p = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(math.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


def bezier(p0, d0, p3, d3, n: int = 64) -> np.ndarray:
    """Cubic Bézier from ``p0`` leaving along unit ``d0`` to ``p3`` arriving along unit ``d3``."""
    p0, d0, p3, d3 = (np.asarray(v, dtype=np.float64) for v in (p0, d0, p3, d3))
    k = 0.42 * float(np.linalg.norm(p3 - p0))
    p1, p2 = p0 + k * d0, p3 - k * d3
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def arc(radius: float, a0: float, a1: float) -> np.ndarray:
    """Counter-clockwise circular arc about the origin from angle ``a0`` to ``a1`` (radians)."""
    if a1 <= a0:
        a1 += 2 * math.pi
    n = max(int((a1 - a0) * radius / STEP), 2)
    a = np.linspace(a0, a1, n + 1)
    return radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def heading(points: np.ndarray) -> np.ndarray:
    """``[K]`` heading (rad) of a polyline at each vertex (forward differences, last repeated)."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


@dataclass
class LaneSegment:
    """A lane of the graph: centre line ``points [K, 2]`` in driving direction.

    ``kind`` is ``in`` (arm, towards the junction), ``out`` (arm, away), ``junction`` (a
    connector across a crossroad / T-junction) or ``ring`` / ``entry`` / ``exit`` (roundabout).
    """

    id: int
    points: np.ndarray
    kind: str
    arm: int = -1
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)


@dataclass
class Route:
    """A path through the network: consecutive lanes joined into one polyline.

    Attributes:
        lanes: lane ids in order.
        points: ``[K, 2]`` polyline, ``s [K]`` its arclength (m), ``yaw [K]`` heading (rad).
        s_in: arclength of the stop / yield line (end of the incoming lane).
        s_out: arclength where the outgoing lane starts.
        arm_in, arm_out: arm indices; ``turn`` is ``straight``, ``left`` or ``right``.
        priority: 1 on a major road (or any road of a crossroad), 0 on a minor one.
        v_max: ``[K]`` curvature speed limit (m/s) from a lateral-acceleration bound.
    """

    lanes: list[int]
    points: np.ndarray
    s: np.ndarray
    yaw: np.ndarray
    s_in: float
    s_out: float
    arm_in: int
    arm_out: int
    turn: str
    priority: int
    v_max: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, yaw) at arclength ``s`` (clamped to the route)."""
        s = min(max(s, 0.0), self.length)
        i = min(int(np.searchsorted(self.s, s, side="right")) - 1, len(self.s) - 2)
        f = (s - self.s[i]) / max(self.s[i + 1] - self.s[i], 1e-9)
        x, y = self.points[i] + f * (self.points[i + 1] - self.points[i])
        return float(x), float(y), float(self.yaw[i])


@dataclass
class Conflict:
    """Routes ``a`` and ``b`` come close between arclengths ``[a_enter, a_exit]`` of a and
    ``[b_enter, b_exit]`` of b. ``merge``: they meet at a shallow angle and go on in one lane
    (after the merge point the one ahead is simply a leader), otherwise they cross."""

    a_enter: float
    a_exit: float
    b_enter: float
    b_exit: float
    merge: bool = False


@dataclass
class RoadNetwork:
    """A junction scene's static layout (world frame, metres). See the module docstring."""

    kind: str
    arms: list[float]  # arm directions (rad), centre → outwards
    lanes: dict[int, LaneSegment]
    routes: list[Route]
    conflicts: dict[tuple[int, int], Conflict]  # (route a, route b) → conflict, both orders
    crosswalks: list[np.ndarray]  # [4, 2] polygons
    road_lines: list[tuple[np.ndarray, str]]  # ([K, 2], type)
    # ([K, 2] polyline pedestrians walk, arclength where it leaves the curb, where it reaches
    # the other curb)
    ped_paths: list[tuple[np.ndarray, float, float]]
    parking: list[tuple[float, float, float]]  # (x, y, yaw) candidate parked-car spots
    buildings: list[np.ndarray]  # [7] boxes (x, y, z, l, w, h, yaw)
    infra_sites: list[tuple[float, float, float]]  # (x, y, yaw) of the infrastructure LiDARs
    stop_distance: float  # distance of the stop / yield lines from the centre

    def routes_from(self, arm: int) -> list[int]:
        return [i for i, r in enumerate(self.routes) if r.arm_in == arm]

    def vector_map(self) -> VectorMap:
        """The lane graph as the reader's :class:`VectorMap` (z = 0, boundaries ± half a lane).

        Each lane segment is a road of one lane: ``road_id`` = the segment id, ``lane_id`` = -1
        (OpenDRIVE's first lane right of the reference line, in driving direction); entry / exit
        lanes are named ``"<road_id>_<lane_id>"`` as in V2XPnP's maps."""
        lanes = []
        for lid in sorted(self.lanes):
            seg = self.lanes[lid]
            p = seg.points
            yaw = heading(p)
            nrm = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1) * (LANE_WIDTH / 2)
            boundary = np.concatenate([p + nrm, (p - nrm)[::-1]])  # left side, then right back
            lanes.append(
                Lane(
                    road_id=lid,
                    lane_id=SYNTH_LANE_ID,
                    polyline=_z0(p),
                    type=LANE_TYPE_DRIVING,
                    entry_lanes=[f"{i}_{SYNTH_LANE_ID}" for i in sorted(seg.predecessors)],
                    exit_lanes=[f"{i}_{SYNTH_LANE_ID}" for i in sorted(seg.successors)],
                    boundary=_z0(boundary),
                )
            )
        base = 10_000
        crosswalks = [Crosswalk(base + i, _z0(c)) for i, c in enumerate(self.crosswalks)]
        lines = [RoadLine(2 * base + i, _z0(p), t) for i, (p, t) in enumerate(self.road_lines)]
        return VectorMap(lanes=lanes, crosswalks=crosswalks, road_lines=lines)


def _z0(p: np.ndarray) -> np.ndarray:
    return np.concatenate([p, np.zeros((len(p), 1))], axis=1)


# ---------------------------------------------------------------------------------------------
# Builders


def build_network(kind: str, rng: np.random.Generator) -> RoadNetwork:
    """A random network of ``kind`` (one of ``KINDS``)."""
    if kind == "crossroad":
        arms = [a + rng.uniform(-0.1, 0.1) for a in (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)]
        return _junction(kind, arms, major=None, rng=rng)
    if kind == "t_junction":
        stem = int(rng.integers(0, 4))
        base = [0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi]
        main = [(stem + 1) % 4, (stem + 3) % 4]
        keep = sorted([stem, *main])
        arms = [base[i] + (rng.uniform(-0.1, 0.1) if i == stem else 0.0) for i in keep]
        return _junction(kind, arms, major={keep.index(m) for m in main}, rng=rng)
    if kind == "roundabout":
        n_arms = int(rng.choice([3, 4]))
        if n_arms == 4:
            arms = [a * math.pi + rng.uniform(-0.08, 0.08) for a in (0.0, 0.5, 1.0, 1.5)]
        else:
            arms = [a + rng.uniform(-0.1, 0.1) for a in (0.0, 2 * math.pi / 3, 4 * math.pi / 3)]
        return _roundabout(arms, rng)
    raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")


def _arm_lanes(arms, stop: float, lanes: dict[int, LaneSegment]):
    """Incoming / outgoing lane of each arm; returns their ids per arm."""
    inc, out = {}, {}
    for a, th in enumerate(arms):
        u, n = unit(th), unit(th + math.pi / 2)
        off = n * (LANE_WIDTH / 2)
        far, near = u * ARM_LENGTH, u * stop
        lid = len(lanes)
        lanes[lid] = LaneSegment(lid, resample(np.stack([far + off, near + off])), "in", a)
        inc[a] = lid
        lid = len(lanes)
        lanes[lid] = LaneSegment(lid, resample(np.stack([near - off, far - off])), "out", a)
        out[a] = lid
    return inc, out


def _turn(th_in: float, th_out: float) -> str:
    """Turn of a movement from arm ``th_in`` (driving towards the centre) out along ``th_out``."""
    d_in, d_out = -unit(th_in), unit(th_out)
    cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    ang = math.degrees(math.atan2(cross, float(d_in @ d_out)))
    if abs(ang) < 30:
        return "straight"
    return "left" if ang > 0 else "right"


def _link(lanes, a: int, b: int) -> None:
    lanes[a].successors.append(b)
    lanes[b].predecessors.append(a)


def _junction(kind, arms, major, rng) -> RoadNetwork:
    stop = 10.0
    lanes: dict[int, LaneSegment] = {}
    inc, out = _arm_lanes(arms, stop, lanes)
    paths = []  # (lane ids, arm_in, arm_out, turn)
    for a, th_a in enumerate(arms):
        for b, th_b in enumerate(arms):
            if a == b:
                continue
            p0 = lanes[inc[a]].points[-1]
            p3 = lanes[out[b]].points[0]
            pts = resample(bezier(p0, -unit(th_a), p3, unit(th_b)))
            lid = len(lanes)
            lanes[lid] = LaneSegment(lid, pts, "junction")
            _link(lanes, inc[a], lid)
            _link(lanes, lid, out[b])
            turn = _turn(th_a, th_b)
            # Crossroad: uncontrolled, first come first served; T-junction: the main road has
            # right of way over the stem.
            prio = 1 if major is None or a in major else 0
            paths.append(([inc[a], lid, out[b]], a, b, turn, prio))
    net = _finish(kind, arms, lanes, paths, stop, rng)
    return net


def _roundabout(arms, rng) -> RoadNetwork:
    ring_r = 16.0
    stop = ring_r + 11.0
    delta = math.radians(24.0)
    lanes: dict[int, LaneSegment] = {}
    inc, out = _arm_lanes(arms, stop, lanes)
    # Ring nodes: each arm's merge (after its axis, counter-clockwise) and diverge (before it).
    nodes = []
    for a, th in enumerate(arms):
        nodes.append(((th + delta) % (2 * math.pi), "merge", a))
        nodes.append(((th - delta) % (2 * math.pi), "diverge", a))
    nodes.sort()
    ring = []  # ring lane ids, ring[i] goes from nodes[i] to nodes[i + 1]
    for i, (ang, _, _) in enumerate(nodes):
        nxt = nodes[(i + 1) % len(nodes)][0]
        lid = len(lanes)
        lanes[lid] = LaneSegment(lid, resample(arc(ring_r, ang, nxt)), "ring")
        ring.append(lid)
    for i in range(len(ring)):
        _link(lanes, ring[i], ring[(i + 1) % len(ring)])
    entry, exit_ = {}, {}
    for i, (ang, what, a) in enumerate(nodes):
        tangent = unit(ang + math.pi / 2)
        on_ring = ring_r * unit(ang)
        lid = len(lanes)
        if what == "merge":
            p0 = lanes[inc[a]].points[-1]
            lanes[lid] = LaneSegment(
                lid, resample(bezier(p0, -unit(arms[a]), on_ring, tangent)), "entry", a
            )
            _link(lanes, inc[a], lid)
            _link(lanes, lid, ring[i])
            entry[a] = (lid, i)
        else:
            p3 = lanes[out[a]].points[0]
            lanes[lid] = LaneSegment(
                lid, resample(bezier(on_ring, tangent, p3, unit(arms[a]))), "exit", a
            )
            _link(lanes, ring[(i - 1) % len(ring)], lid)
            _link(lanes, lid, out[a])
            exit_[a] = (lid, i)
    paths = []
    for a in range(len(arms)):
        for b in range(len(arms)):
            if a == b:
                continue
            e_lid, i = entry[a]
            seq = [inc[a], e_lid]
            j = i
            while True:  # ring lanes from the merge node until the diverge node of arm b
                if nodes[j][1] == "diverge" and nodes[j][2] == b:
                    break
                seq.append(ring[j])
                j = (j + 1) % len(nodes)
            seq += [exit_[b][0], out[b]]
            paths.append((seq, a, b, _turn(arms[a], arms[b]), 0))
    net = _finish("roundabout", arms, lanes, paths, stop, rng, ring_r=ring_r)
    return net


def _join(lanes, ids) -> np.ndarray:
    parts = [lanes[ids[0]].points]
    for lid in ids[1:]:
        p = lanes[lid].points
        parts.append(p[1:] if np.linalg.norm(p[0] - parts[-1][-1]) < 1e-6 else p)
    return np.concatenate(parts)


def _speed_limit(points: np.ndarray, s: np.ndarray, a_lat: float = 2.0) -> np.ndarray:
    """Curvature speed limit sqrt(a_lat / κ), smoothed so braking into a curve is gentle."""
    yaw = np.unwrap(heading(points))
    ds = np.maximum(np.gradient(s), 1e-6)
    kappa = np.abs(np.gradient(yaw) / ds)
    kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
    v = np.minimum(np.sqrt(a_lat / np.maximum(kappa, 1e-6)), 30.0)
    b = 1.5  # m/s², comfortable deceleration towards the curve
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * b * (s[i + 1] - s[i])))
    return v


def _route(lanes, ids, a, b, turn, prio) -> Route:
    pts = _join(lanes, ids)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    first_len = float(np.sum(np.linalg.norm(np.diff(lanes[ids[0]].points, axis=0), axis=1)))
    last_len = float(np.sum(np.linalg.norm(np.diff(lanes[ids[-1]].points, axis=0), axis=1)))
    return Route(
        lanes=list(ids),
        points=pts,
        s=s,
        yaw=heading(pts),
        s_in=first_len,
        s_out=float(s[-1]) - last_len,
        arm_in=a,
        arm_out=b,
        turn=turn,
        priority=prio,
        v_max=_speed_limit(pts, s),
    )


def _conflict(ra: Route, rb: Route) -> Conflict | None:
    """First stretch where the junction parts of two routes come within ``CONFLICT_DIST``."""
    ma = (ra.s >= ra.s_in - 1.0) & (ra.s <= ra.s_out + 4.0)
    mb = (rb.s >= rb.s_in - 1.0) & (rb.s <= rb.s_out + 4.0)
    pa, pb = ra.points[ma], rb.points[mb]
    sa, sb = ra.s[ma], rb.s[mb]
    d = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
    close = d < CONFLICT_DIST
    rows = np.flatnonzero(close.any(1))
    if rows.size == 0:
        return None
    # The first contiguous run of close samples along a, capped so a merge ends soon after.
    run = rows[: int(np.argmax(np.diff(np.append(rows, rows[-1] + 2)) > 1)) + 1]
    a_enter = float(sa[run[0]])
    a_exit = min(float(sa[run[-1]]), a_enter + 8.0)
    cols = np.flatnonzero(close[run].any(0))
    b_enter = float(sb[cols[0]])
    b_exit = min(float(sb[cols[-1]]), b_enter + 8.0)
    ya = float(ra.yaw[np.searchsorted(ra.s, a_exit)])
    yb = float(rb.yaw[np.searchsorted(rb.s, b_exit)])
    merge = abs(math.remainder(ya - yb, 2 * math.pi)) < math.radians(30.0)
    return Conflict(a_enter, a_exit, b_enter, b_exit, merge)


def _point_in_box(p: np.ndarray, box: np.ndarray, margin: float) -> np.ndarray:
    """Which of ``p [K, 2]`` lie in the footprint of ``box`` inflated by ``margin``."""
    c, s = math.cos(box[6]), math.sin(box[6])
    d = p - box[:2]
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    return (np.abs(lx) <= box[3] / 2 + margin) & (np.abs(ly) <= box[4] / 2 + margin)


def _finish(kind, arms, lanes, paths, stop, rng, ring_r: float | None = None) -> RoadNetwork:
    routes = [_route(lanes, *p) for p in paths]
    conflicts: dict[tuple[int, int], Conflict] = {}
    for i, ra in enumerate(routes):
        for j in range(i + 1, len(routes)):
            rb = routes[j]
            if ra.arm_in == rb.arm_in:
                continue  # same approach: car following, not a conflict
            c = _conflict(ra, rb)
            if c is not None:
                conflicts[(i, j)] = c
                conflicts[(j, i)] = Conflict(c.b_enter, c.b_exit, c.a_enter, c.a_exit, c.merge)

    road_lines: list[tuple[np.ndarray, str]] = []
    crosswalks, ped_paths, parking = [], [], []
    cw_dist = stop - 2.0
    for th in arms:
        u, n = unit(th), unit(th + math.pi / 2)
        road_lines.append((resample(np.stack([u * stop, u * ARM_LENGTH]), 2.0), ROAD_LINE_SOLID))
        for side in (1, -1):
            edge = np.stack(
                [u * stop + side * n * LANE_WIDTH, u * ARM_LENGTH + side * n * LANE_WIDTH]
            )
            road_lines.append((resample(edge, 2.0), ROAD_EDGE))
        c0 = u * cw_dist
        half = LANE_WIDTH + 0.5
        crosswalks.append(
            np.stack(
                [
                    c0 - 1.5 * u + half * n,
                    c0 + 1.5 * u + half * n,
                    c0 + 1.5 * u - half * n,
                    c0 - 1.5 * u - half * n,
                ]
            )
        )
        # Pedestrian paths: along a sidewalk towards the junction, across this arm's crosswalk,
        # and out along the other sidewalk (both directions).
        side_far = rng.uniform(25.0, 45.0)
        for side in (1, -1):
            start = u * side_far + side * n * SIDEWALK_OFFSET
            curb = u * cw_dist + side * n * SIDEWALK_OFFSET
            other = u * cw_dist - side * n * SIDEWALK_OFFSET
            end = u * side_far - side * n * SIDEWALK_OFFSET
            s_curb = float(np.linalg.norm(curb - start))
            ped_paths.append(
                (
                    resample(np.stack([start, curb, other, end]), 0.5),
                    s_curb,
                    s_curb + 2.0 * SIDEWALK_OFFSET,
                )
            )
        for side in (1, -1):
            yaw = th + math.pi if side > 0 else th  # parked in the direction of its lane
            for d in np.arange(stop + 14.0, 75.0, 6.5):
                parking.append((*(u * d + side * n * PARKING_OFFSET), yaw))

    # Buildings in the corners between consecutive arms (counter-clockwise): block-like, aligned
    # with an arm, set back a few metres behind the sidewalk, so they hide cross traffic from a
    # vehicle approaching the junction.
    order = sorted(range(len(arms)), key=lambda i: arms[i] % (2 * math.pi))
    buildings = []
    corner_sites = []
    clear = (ring_r + LANE_WIDTH / 2 + 4.0) if ring_r is not None else 0.0
    lane_pts = np.concatenate([seg.points for seg in lanes.values()])
    walk_pts = np.concatenate([p for p, _, _ in ped_paths])
    for k, ia in enumerate(order):
        ib = order[(k + 1) % len(order)]
        ta, tb = arms[ia], arms[ib]
        span = (tb - ta) % (2 * math.pi)
        mid = ta + span / 2
        # Infrastructure site: on the corner, a little outside both sidewalks.
        if ring_r is None:
            dist = (SIDEWALK_OFFSET + 1.5) / max(math.sin(min(span, math.pi) / 2), 0.3)
        else:
            dist = ring_r + LANE_WIDTH / 2 + 3.5
        corner_sites.append((*(unit(mid) * dist), (mid + math.pi) % (2 * math.pi)))
        sides = [(ta, 1.0)] + ([(tb, -1.0)] if span > 0.75 * math.pi else [])
        for th, side in sides:
            length, width = rng.uniform(14.0, 32.0), rng.uniform(12.0, 26.0)
            height = rng.uniform(5.0, 22.0)
            off = max(SIDEWALK_OFFSET, clear / math.sqrt(2.0)) + rng.uniform(2.5, 7.0)
            centre = unit(th) * (off + length / 2) + side * unit(th + math.pi / 2) * (
                off + width / 2
            )
            box = np.array([*centre, height / 2, length, width, height, th])
            # Shrink until it keeps clear of lanes and sidewalks (a building is never on a road).
            for _ in range(8):
                if not (
                    _point_in_box(lane_pts, box, LANE_WIDTH).any()
                    or _point_in_box(walk_pts, box, 1.0).any()
                ):
                    buildings.append(box)
                    break
                box = box.copy()
                box[3] *= 0.8
                box[4] *= 0.8
    if ring_r is not None:  # the central island: a low planted mound, an occluder too
        side = rng.uniform(0.9, 1.2) * ring_r - 2.0 * LANE_WIDTH
        buildings.append(np.array([0.0, 0.0, 0.8, side, side, 1.6, rng.uniform(0, math.pi)]))
    # Two infrastructure units on opposite corners.
    i0 = int(rng.integers(0, len(corner_sites)))
    i1 = (i0 + len(corner_sites) // 2) % len(corner_sites)
    infra = [corner_sites[i0], corner_sites[i1]]
    return RoadNetwork(
        kind=kind,
        arms=list(arms),
        lanes=lanes,
        routes=routes,
        conflicts=conflicts,
        crosswalks=crosswalks,
        road_lines=road_lines,
        ped_paths=ped_paths,
        parking=parking,
        buildings=buildings,
        infra_sites=infra,
        stop_distance=stop,
    )
