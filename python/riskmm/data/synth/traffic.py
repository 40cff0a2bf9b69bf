"""Traffic of the synthetic scenes: vehicles on lane-graph routes with IDM car following and
yielding at conflict points, pedestrians on sidewalks and crosswalks, parked vehicles.

Units: metres, seconds, radians; world frame of the :class:`~.roads.RoadNetwork`.

Vehicles (``Car``, ``Van``, ``Truck``, ``Bus`` — V2XPnP ``obj_type`` names) move along the
arclength ``s`` of their route (``s`` is the box centre). Each step their acceleration is the
Intelligent Driver Model's, ``a = a_max [1 - (v / v_des)^4 - max_k (s*_k / g_k)^2]`` with
``s* = s0 + v T + v Δv / (2 sqrt(a_max b))``, over these obstacles ``k``:

* *leaders*: any vehicle or pedestrian whose centre lies within a corridor along the route
  ahead (so queues, merges and a pedestrian on a crosswalk all brake the vehicle), moving at
  its speed component along the route;
* *yield points*: for each conflict with another vehicle's route (a crossing, or a merge into
  one lane, inside the junction), a virtual stopped obstacle at the stop line (or, already
  inside, just before the conflict) when the other vehicle has right of way and arrives there
  less than ``GAP_S`` seconds after this one would have cleared it (gap acceptance; arrival times
  assume acceleration from the current speed, so a waiting vehicle counts as about to go).
  Right of way is a total order, so waiting never forms a cycle: a vehicle occupying the
  conflict; then vehicles inside the junction, first in first served (so a roundabout's ring has
  priority over entering traffic); then, outside, the T-junction's main road over its stem (only
  for a main-road vehicle that is coming: moving and within ``PRIORITY_GAP_S`` of its stop line;
  a vehicle that has waited at its line over ``MAX_WAIT_S`` counts as main road), the earlier
  arrival at the stop line, the track id. Only the first waiting vehicle of each approach
  holds up the others. A vehicle that could no longer stop comfortably goes (it is committed);
  past a merge point the vehicle ahead is simply a leader.

``v_des`` is the vehicle's desired speed capped by the route's curvature limit, so vehicles slow
down for turns. Pedestrians walk their path (sidewalk, crosswalk, sidewalk) at a constant speed,
wait at the curb while a moving vehicle within 30 m heads their way, and stop rather than walk
into a vehicle; they do not avoid each other (two pedestrians' boxes may overlap).
Everything is a pure function of the ``numpy.random.Generator`` it is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from riskmm.data.synth.roads import RoadNetwork

DT = 0.1  # s, simulation step (the raw 10 Hz of V2XPnP)
GAP_S = 1.0  # s, margin between clearing a conflict and the other vehicle arriving
LOOKAHEAD = 60.0  # m, corridor length searched for leaders
ARRIVED = 4.0  # m, a vehicle this close to its stop line has arrived (queue order)
B_STOP = 5.0  # m/s², a vehicle needing more than this to stop at a yield point goes
PRIORITY_GAP_S = 4.0  # s, a major-road vehicle this close to its stop line has priority
MAX_WAIT_S = 10.0  # s, waiting longer at the stop line gives major-road priority

# obj_type, length, width, height ranges (m), share, desired-speed range (m/s)
VEHICLE_TYPES = (
    ("Car", (4.2, 4.9), (1.8, 2.0), (1.45, 1.7), 0.68, (9.0, 13.0)),
    ("Van", (5.0, 5.6), (1.95, 2.1), (1.9, 2.4), 0.13, (8.0, 12.0)),
    ("Truck", (6.8, 9.0), (2.3, 2.5), (2.9, 3.5), 0.10, (7.0, 10.0)),
    ("Bus", (10.5, 12.5), (2.5, 2.6), (3.0, 3.3), 0.09, (7.0, 10.0)),
)


def _arrival(d: float, v: float, a: float) -> float:
    """Time (s) to cover ``d`` metres from speed ``v`` accelerating at ``a`` (a stopped vehicle
    with right of way is about to go, so it is not treated as never arriving)."""
    d = max(d, 0.0)
    return (-v + math.sqrt(v * v + 2.0 * a * d)) / a


def _idm_term(veh: Vehicle, gap: float, v_lead: float) -> float:
    """IDM interaction term ``(s* / gap)^2`` of ``veh`` behind an obstacle at ``gap`` metres
    moving at ``v_lead`` m/s along its path."""
    v = veh.v
    sqrt_ab = 2.0 * math.sqrt(veh.a_max * veh.b)
    s_star = veh.s0 + max(0.0, v * veh.headway + v * (v - v_lead) / sqrt_ab)
    return (s_star / max(gap, 0.2)) ** 2


@dataclass
class Vehicle:
    track_id: int
    obj_type: str
    length: float
    width: float
    height: float
    route: int
    s: float
    v: float
    v0: float  # desired speed, m/s
    a_max: float  # m/s²
    b: float  # comfortable deceleration, m/s²
    headway: float  # s
    s0: float  # m, standstill gap
    reflectivity: float
    is_cav: bool = False
    entered: float | None = None  # time the front crossed the stop / yield line
    arrived: float | None = None  # time the front came within ARRIVED metres of that line
    # Driven from outside (the closed-loop world's ego, riskmm.drive): its pose (x, y, yaw) is
    # given and the IDM does not move it; ``s`` is then its projection onto its route and ``v``
    # its speed, which the other vehicles' car following and yielding read as for any vehicle.
    pose: tuple[float, float, float] | None = None


@dataclass
class Pedestrian:
    track_id: int
    path: np.ndarray  # [K, 2]
    s_path: np.ndarray  # [K] arclength
    s: float
    speed: float
    size: tuple[float, float, float]  # length, width, height
    reflectivity: float
    s_curb: float = 0.0  # arclength where the path leaves the curb onto the road
    s_other: float = 0.0  # arclength where it reaches the other curb
    v: float = 0.0

    @property
    def on_crosswalk(self) -> bool:
        return self.s_curb - 0.5 <= self.s <= self.s_other + 0.5

    def position(self) -> tuple[float, float, float]:
        """(x, y, heading) on the path."""
        s = min(self.s, float(self.s_path[-1]))
        i = min(int(np.searchsorted(self.s_path, s, side="right")) - 1, len(self.s_path) - 2)
        f = (s - self.s_path[i]) / max(self.s_path[i + 1] - self.s_path[i], 1e-9)
        p = self.path[i] + f * (self.path[i + 1] - self.path[i])
        d = self.path[i + 1] - self.path[i]
        return float(p[0]), float(p[1]), math.atan2(d[1], d[0])


@dataclass
class ParkedVehicle:
    track_id: int
    obj_type: str
    box: np.ndarray  # [7] x, y, z_centre, l, w, h, yaw
    reflectivity: float


@dataclass
class LabelledObject:
    """One annotated object of a frame: world box (z is the box centre), full sizes, yaw."""

    track_id: int
    obj_type: str
    x: float
    y: float
    z: float
    length: float
    width: float
    height: float
    yaw: float
    reflectivity: float
    speed: float = 0.0

    def box(self) -> list[float]:
        return [self.x, self.y, self.z, self.length, self.width, self.height, self.yaw]


@dataclass
class TrafficConfig:
    """Traffic density and composition.

    Attributes:
        spawn_rate: new vehicles per second per arm (Poisson).
        initial_spacing: (min, max) gap in metres between vehicles placed at the start.
        num_pedestrians: (min, max) pedestrians at the start; ``ped_spawn_rate`` per second more.
        parked_fraction: share of the parking spots that hold a parked vehicle.
    """

    spawn_rate: float = 0.09
    initial_spacing: tuple[float, float] = (15.0, 45.0)
    num_pedestrians: tuple[int, int] = (2, 5)
    ped_spawn_rate: float = 0.05
    parked_fraction: float = 0.3


@dataclass
class Traffic:
    """The moving and static objects of one scene; :meth:`step` advances ``DT`` seconds."""

    net: RoadNetwork
    rng: np.random.Generator
    cfg: TrafficConfig = field(default_factory=TrafficConfig)
    vehicles: list[Vehicle] = field(default_factory=list)
    pedestrians: list[Pedestrian] = field(default_factory=list)
    parked: list[ParkedVehicle] = field(default_factory=list)
    next_id: int = 10  # track ids below 10 are kept for the CAVs (track id = agent id)
    time: float = 0.0

    def __post_init__(self) -> None:
        n_arms = len(self.net.arms)
        self._next_spawn = [
            float(self.rng.exponential(1 / self.cfg.spawn_rate)) for _ in range(n_arms)
        ]
        self._next_ped = float(self.rng.exponential(1 / self.cfg.ped_spawn_rate))
        self._populate()

    # ---- creation -------------------------------------------------------------------------

    def _new_id(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def _make_vehicle(self, route: int, s: float, v: float | None = None) -> Vehicle:
        rng = self.rng
        shares = np.array([t[4] for t in VEHICLE_TYPES])
        k = int(rng.choice(len(VEHICLE_TYPES), p=shares / shares.sum()))
        name, lr, wr, hr, _, vr = VEHICLE_TYPES[k]
        heavy = name in ("Truck", "Bus")
        v0 = float(rng.uniform(*vr))
        return Vehicle(
            track_id=self._new_id(),
            obj_type=name,
            length=float(rng.uniform(*lr)),
            width=float(rng.uniform(*wr)),
            height=float(rng.uniform(*hr)),
            route=route,
            s=s,
            v=0.8 * v0 if v is None else v,
            v0=v0,
            a_max=float(rng.uniform(1.0, 1.4) if heavy else rng.uniform(1.5, 2.5)),
            b=float(rng.uniform(1.5, 2.5)),
            headway=float(rng.uniform(1.0, 1.8)),
            s0=float(rng.uniform(1.5, 2.5)),
            reflectivity=float(rng.uniform(0.35, 0.9)),
        )

    def _make_pedestrian(self, s: float | None = None) -> Pedestrian:
        rng = self.rng
        path, s_curb, s_other = self.net.ped_paths[int(rng.integers(0, len(self.net.ped_paths)))]
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        s_path = np.concatenate([[0.0], np.cumsum(seg)])
        start = float(rng.uniform(0.0, 0.9 * s_curb)) if s is None else s
        return Pedestrian(
            track_id=self._new_id(),
            path=path,
            s_path=s_path,
            s=start,
            speed=float(rng.uniform(1.0, 1.6)),
            size=(
                float(rng.uniform(0.45, 0.7)),
                float(rng.uniform(0.45, 0.7)),
                float(rng.uniform(1.55, 1.9)),
            ),
            reflectivity=float(rng.uniform(0.3, 0.6)),
            s_curb=s_curb,
            s_other=s_other,
        )

    def _populate(self) -> None:
        rng, net = self.rng, self.net
        for arm in range(len(net.arms)):
            routes = net.routes_from(arm)
            s = float(rng.uniform(0.0, 10.0))
            s_in = net.routes[routes[0]].s_in
            while s < s_in - 6.0:
                veh = self._make_vehicle(int(rng.choice(routes)), s)
                self.vehicles.append(veh)
                s += veh.length + float(rng.uniform(*self.cfg.initial_spacing))
        for _ in range(
            int(rng.integers(self.cfg.num_pedestrians[0], self.cfg.num_pedestrians[1] + 1))
        ):
            self.pedestrians.append(self._make_pedestrian())
        for x, y, yaw in net.parking:
            if rng.uniform() < self.cfg.parked_fraction:
                van = rng.uniform() < 0.2
                name, lr, wr, hr = (
                    ("Van", (5.0, 5.5), (1.95, 2.05), (1.9, 2.3))
                    if van
                    else ("Car", (4.2, 4.8), (1.8, 1.95), (1.45, 1.65))
                )
                h = float(rng.uniform(*hr))
                box = np.array(
                    [
                        x,
                        y,
                        h / 2,
                        rng.uniform(*lr),
                        rng.uniform(*wr),
                        h,
                        yaw + rng.uniform(-0.04, 0.04),
                    ]
                )
                self.parked.append(
                    ParkedVehicle(self._new_id(), name, box, float(rng.uniform(0.35, 0.9)))
                )

    # ---- stepping -------------------------------------------------------------------------

    def step(self, dt: float = DT) -> None:
        """Advances every object ``dt`` seconds (vehicles, then pedestrians; spawns and exits)."""
        acc = self._accelerations()
        for veh, a in zip(self.vehicles, acc, strict=True):
            if veh.pose is None:  # a driven vehicle moves by its driver (Vehicle.pose)
                v_new = max(veh.v + a * dt, 0.0)
                veh.s += 0.5 * (veh.v + v_new) * dt
                veh.v = v_new
            s_in = self.net.routes[veh.route].s_in
            if veh.arrived is None and veh.s + veh.length / 2 >= s_in - ARRIVED:
                veh.arrived = self.time
            if veh.entered is None and veh.s + veh.length / 2 >= s_in:
                veh.entered = self.time
        # Vehicles past the end of their route leave the scene (a CAV stops at its end instead).
        self.vehicles = [
            v
            for v in self.vehicles
            if v.is_cav or v.s - v.length / 2 <= self.net.routes[v.route].length
        ]
        self._step_pedestrians(dt)
        self.time += dt
        self._spawn()

    def _spawn(self) -> None:
        rng, net = self.rng, self.net
        for arm in range(len(net.arms)):
            if self.time < self._next_spawn[arm]:
                continue
            routes = net.routes_from(arm)
            near = [
                v.s - v.length / 2
                for v in self.vehicles
                if net.routes[v.route].arm_in == arm and v.s < 40.0
            ]
            if near and min(near) < 18.0:
                continue  # entry blocked: try again next step
            veh = self._make_vehicle(int(rng.choice(routes)), 0.0)
            veh.s = veh.length / 2
            if near:
                veh.v = min(veh.v, 6.0)
            self.vehicles.append(veh)
            self._next_spawn[arm] = (
                self.time + 1.5 + float(rng.exponential(1 / self.cfg.spawn_rate))
            )
        if self.time >= self._next_ped:
            self.pedestrians.append(self._make_pedestrian(s=0.0))
            self._next_ped = self.time + float(rng.exponential(1 / self.cfg.ped_spawn_rate))

    def _step_pedestrians(self, dt: float) -> None:
        keep = []
        poses = np.array([self._vehicle_xy(v) for v in self.vehicles]).reshape(-1, 3)
        speeds = np.array([v.v for v in self.vehicles])
        for p in self.pedestrians:
            s_next = p.s + p.speed * dt
            if p.s <= p.s_curb < s_next and len(poses):
                # At the curb: wait while a moving vehicle within 30 m heads towards the crossing.
                x, y, _ = p.position()
                rel = np.array([x, y]) - poses[:, :2]
                dist = np.linalg.norm(rel, axis=1)
                towards = rel[:, 0] * np.cos(poses[:, 2]) + rel[:, 1] * np.sin(poses[:, 2]) > 0
                if np.any((dist < 30.0) & towards & (speeds > 1.0)):
                    s_next = p.s_curb
            if s_next > p.s and len(poses) and self._blocked(p, s_next, poses):
                s_next = p.s  # a vehicle stands in the way (e.g. stopped on the crosswalk)
            p.v = (s_next - p.s) / dt
            p.s = s_next
            if p.s < p.s_path[-1]:
                keep.append(p)
        self.pedestrians = keep

    def _blocked(self, p: Pedestrian, s_next: float, poses: np.ndarray) -> bool:
        """Whether the pedestrian's position at ``s_next`` (plus its size and a margin) would be
        inside a vehicle's footprint."""
        s_old, p.s = p.s, s_next
        x, y, _ = p.position()
        p.s = s_old
        d = np.array([x, y]) - poses[:, :2]
        c, sn = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        lx = np.abs(c * d[:, 0] + sn * d[:, 1])
        ly = np.abs(-sn * d[:, 0] + c * d[:, 1])
        half_l = np.array([v.length / 2 for v in self.vehicles]) + 0.3 + p.size[0] / 2
        half_w = np.array([v.width / 2 for v in self.vehicles]) + 0.3 + p.size[1] / 2
        return bool(np.any((lx < half_l) & (ly < half_w)))

    def _vehicle_xy(self, v: Vehicle) -> tuple[float, float, float]:
        if v.pose is not None:
            return v.pose
        return self.net.routes[v.route].pose_at(v.s)

    def _accelerations(self) -> list[float]:
        net = self.net
        vehs = self.vehicles
        n = len(vehs)
        if n == 0:
            return []
        poses = np.array([self._vehicle_xy(v) for v in vehs]).reshape(-1, 3)
        # Only pedestrians on a crosswalk can be in a vehicle's way (sidewalks are off the road).
        walking = [p for p in self.pedestrians if p.on_crosswalk]
        peds = [p.position() for p in walking]
        ped_xy = np.array([p[:2] for p in peds]).reshape(-1, 2)
        ped_vel = np.array(
            [
                [p.v * math.cos(q[2]), p.v * math.sin(q[2])]
                for p, q in zip(walking, peds, strict=True)
            ]
        ).reshape(-1, 2)
        # Obstacles searched along each corridor: the other vehicles, then the pedestrians.
        obs_xy = np.concatenate([poses[:, :2], ped_xy])
        veh_vel = np.stack(
            [[v.v * math.cos(p[2]), v.v * math.sin(p[2])] for v, p in zip(vehs, poses, strict=True)]
        )
        obs_vel = np.concatenate([veh_vel, ped_vel])
        obs_half_len = np.array([v.length / 2 for v in vehs] + [0.3] * len(peds))
        obs_width = np.array([v.width for v in vehs] + [2.0 * 1.6] * len(peds))
        inside = [v.entered is not None for v in vehs]
        # Outside the junction only the first vehicle of each approach can reach a conflict next;
        # the ones queued behind it must not hold up the other approaches.
        head: dict[int, int] = {}
        for j, v in enumerate(vehs):
            arm = net.routes[v.route].arm_in
            if not inside[j] and (arm not in head or v.s > vehs[head[arm]].s):
                head[arm] = j
        relevant = [inside[j] or head[net.routes[v.route].arm_in] == j for j, v in enumerate(vehs)]
        # Right of way between two vehicles is a total order (so waiting never forms a cycle):
        # inside the junction, first in first served; outside, the major road (T-junction), then
        # the earlier arrival at the stop line (first come first served), then the track id.
        # A major-road vehicle has that priority only while it is coming (moving, and at the stop
        # line within PRIORITY_GAP_S at its speed): one standing at the head of its queue does
        # not hold up a waiting minor-road one; a vehicle waiting at its line longer than
        # MAX_WAIT_S gets major-road priority (no approach starves). Each rank is a property of
        # its vehicle alone, so the order stays total.
        low = min(r.priority for r in net.routes)
        high = max(r.priority for r in net.routes)
        rank = []
        for v in vehs:
            r = net.routes[v.route]
            if v.entered is not None:
                rank.append((0, 0, v.entered, v.track_id))
            else:
                d = r.s_in - v.s - v.length / 2
                arrival = v.arrived
                if arrival is None:
                    arrival = self.time + _arrival(d - ARRIVED, v.v, v.a_max)
                coming = v.v > 1.0 and max(d, 0.0) < PRIORITY_GAP_S * v.v
                starved = v.arrived is not None and self.time - v.arrived > MAX_WAIT_S
                prio = high if starved else (r.priority if coming else low)
                rank.append((1, -prio, round(arrival, 6), v.track_id))
        out = []
        for i, veh in enumerate(vehs):
            route = net.routes[veh.route]
            front = veh.s + veh.length / 2
            v = veh.v
            k = min(int(np.searchsorted(route.s, front)), len(route.s) - 1)
            v_des = min(veh.v0, float(route.v_max[k]))
            if veh.is_cav and route.length - front < 40.0:
                v_des = min(v_des, 2.0 + 0.25 * max(route.length - front - 8.0, 0.0))
            acc_free = veh.a_max * (1.0 - (v / max(v_des, 0.1)) ** 4)
            term = 0.0

            # Leaders in the corridor ahead.
            j0 = int(np.searchsorted(route.s, veh.s))
            j1 = int(np.searchsorted(route.s, front + LOOKAHEAD))
            if j1 > j0:
                pts = route.points[j0:j1]
                d = np.linalg.norm(pts[:, None, :] - obs_xy[None, :, :], axis=2)  # [W, M]
                idx = np.argmin(d, axis=0)
                lat = d[idx, np.arange(len(obs_xy))]
                thr = 0.5 * (veh.width + obs_width) + 0.25
                cand = np.flatnonzero(lat < thr)
                for j in cand:
                    if j == i:
                        continue
                    s_proj = float(route.s[j0 + idx[j]])
                    gap = s_proj - front - obs_half_len[j]
                    if s_proj <= veh.s + 0.5 or s_proj >= route.length:
                        continue
                    yaw = float(route.yaw[j0 + idx[j]])
                    v_lead = max(
                        0.0, float(obs_vel[j, 0] * math.cos(yaw) + obs_vel[j, 1] * math.sin(yaw))
                    )
                    term = max(term, _idm_term(veh, gap, v_lead))
            # Yield points at conflicts with vehicles that have right of way.
            for j, other in enumerate(vehs):
                if j == i or not relevant[j]:
                    continue
                c = net.conflicts.get((veh.route, other.route))
                if c is None:
                    continue
                if front > c.a_enter or veh.s - veh.length / 2 > c.a_exit:
                    continue  # already in (or past) the conflict: committed
                o_front = other.s + other.length / 2
                o_back = other.s - other.length / 2
                if o_back > (c.b_enter if c.merge else c.b_exit) + 0.5:
                    continue  # the other has cleared it (past a merge point it is a leader)
                occupying = o_front >= c.b_enter
                t_other = 0.0 if occupying else _arrival(c.b_enter - o_front, other.v, other.a_max)
                # Time until this vehicle's back has left the conflict (the merge point, or the
                # end of a crossing): it goes only if the other arrives GAP_S after that.
                p_clear = c.a_enter if c.merge else c.a_exit
                t_me = _arrival(p_clear + veh.length - front, v, veh.a_max)
                prio = occupying or rank[j] < rank[i]
                if not prio or t_other > t_me + GAP_S:
                    continue
                stop = c.a_enter - 1.0 if inside[i] else min(route.s_in, c.a_enter - 1.0)
                gap = stop - front
                too_late = gap < -0.5 or (gap <= 0.0 and v > 1.0)
                if too_late or (gap > 0.0 and v * v / (2.0 * gap) > B_STOP):
                    continue  # cannot stop comfortably any more: committed, go
                term = max(term, _idm_term(veh, max(gap, 0.0), 0.0))
            a = acc_free - veh.a_max * term
            out.append(float(np.clip(a, -9.0, veh.a_max)))
        return out

    # ---- output ---------------------------------------------------------------------------

    def objects(self) -> list[LabelledObject]:
        """Every labelled object now (vehicles, pedestrians, parked vehicles), by track id."""
        objs = []
        for v in self.vehicles:
            x, y, yaw = self._vehicle_xy(v)
            objs.append(
                LabelledObject(
                    v.track_id,
                    v.obj_type,
                    x,
                    y,
                    v.height / 2,
                    v.length,
                    v.width,
                    v.height,
                    yaw,
                    v.reflectivity,
                    v.v,
                )
            )
        for p in self.pedestrians:
            x, y, yaw = p.position()
            length, width, height = p.size
            objs.append(
                LabelledObject(
                    p.track_id,
                    "Pedestrian",
                    x,
                    y,
                    height / 2,
                    length,
                    width,
                    height,
                    yaw,
                    p.reflectivity,
                    p.v,
                )
            )
        for pv in self.parked:
            b = pv.box
            objs.append(LabelledObject(pv.track_id, pv.obj_type, *map(float, b), pv.reflectivity))
        objs.sort(key=lambda o: o.track_id)
        return objs
