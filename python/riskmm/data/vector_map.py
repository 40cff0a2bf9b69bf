"""Vector maps of V2XPnP-Seq: the reader's dataclasses, a restricted loader and a writer in the
original format (DESIGN §5).

The original format
-------------------
V2XPnP-Seq ships its vector maps as Python pickles of the dataclasses of V2XPnP's public
``opencood/data_utils/datasets/map/map_types.py`` (``ORIGINAL_MODULE``), whose fields are exactly::

    MapPoint(x: float, y: float, z: float)
    TrafficSignalLaneState(lane: int, state: str)
    DynamicState(timestamp_seconds: float, lane_states: list[TrafficSignalLaneState])
    LaneType(IntEnum): Unknown 0, Driving 1, Sidewalk 2, Shoulder 3, ParkingLane 4
    WalkButton(position: MapPoint, id: int)
    Lane(road_id: int, lane_id: int, type: LaneType, polyline: list[MapPoint],
         entry_lanes: list[str], exit_lanes: list[str], boundary: list[MapPoint])
    Crosswalk(polygon: list[MapPoint], id: int)
    RoadLine(id: int, type: str, polyline: list[MapPoint])
    Map(map_features: list[Lane | Crosswalk | RoadLine | WalkButton],
        dynamic_states: list[DynamicState] | None = None)

World frame, metres. A lane is identified by ``(road_id, lane_id)``; its entry / exit lanes are
strings naming other lanes, which V2XPnP's own map code never parses. The reader keeps them as the
strings they are and resolves one to a lane where it reads ``"<road_id>_<lane_id>"`` and that lane
exists (:meth:`VectorMap.resolve`); any other string stays an opaque key.

Reading (:func:`load_vector_map`)
---------------------------------
The unpickler never imports anything: classes of ``ORIGINAL_MODULE`` resolve to inert stand-ins
that only store their state, numpy's array reconstruction and a handful of builtin containers are
allowed, and every other global (``os.system``, a test's own class, ...) is refused with a
:class:`DataError` naming the file and the class. The original package is not needed. The top
level may be a ``Map``, or a list / tuple / dict of features (walked recursively); a polyline may be
a list of ``MapPoint`` or an ndarray ``[K, 2 or 3]``; ``type`` may be the ``LaneType`` member or a
plain int; other classes of the module (``StopSign``, ...) are counted in ``VectorMap.skipped``.

Writing (:func:`save_vector_map`)
---------------------------------
Writes a ``Map`` of exactly the classes and fields above (module path ``ORIGINAL_MODULE``), state
dicts in field order, one ``LaneType`` member per value, Python floats and ints, so that a plain
``pickle.load`` with the original dataclasses gives the same map. Deterministic (protocol 4).
"""

from __future__ import annotations

import io
import os
import pickle
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ORIGINAL_MODULE = "opencood.data_utils.datasets.map.map_types"

# LaneType of the original module.
LANE_TYPE_UNKNOWN = 0
LANE_TYPE_DRIVING = 1
LANE_TYPE_SIDEWALK = 2
LANE_TYPE_SHOULDER = 3
LANE_TYPE_PARKING = 4
LANE_TYPE_NAMES = {0: "Unknown", 1: "Driving", 2: "Sidewalk", 3: "Shoulder", 4: "ParkingLane"}
# The pseudo type V2XPnP gives to a driving lane's boundary when it cuts the map into polylines.
LANE_TYPE_BOUNDARY = 5
# Road-line types (a free string in the original format; these are what ``riskmm synth`` writes).
ROAD_LINE_UNKNOWN = "Unknown"
ROAD_LINE_BROKEN = "Broken"
ROAD_LINE_SOLID = "Solid"
ROAD_EDGE = "RoadEdge"

_LANE_NAME = re.compile(r"(-?\d+)_(-?\d+)")


from riskmm.errors import DataError  # noqa: E402,F401  (re-exported: riskmm.data.DataError)


@dataclass
class Lane:
    """A lane (the original ``Lane``), identified by ``key = (road_id, lane_id)``.

    Attributes:
        polyline: ``[K, 3]`` float64 centre line (x, y, z) in the world frame, metres, in
            driving direction.
        type: ``LaneType`` value (``LANE_TYPE_DRIVING`` = 1 for a vehicle lane).
        entry_lanes / exit_lanes: the lanes leading into / out of this one, as the strings of the
            file (:meth:`VectorMap.resolve` turns ``"<road_id>_<lane_id>"`` into a lane).
        boundary: ``[B, 3]`` float64 lane boundary (may be empty ``[0, 3]``).
    """

    road_id: int
    lane_id: int
    polyline: np.ndarray
    type: int = LANE_TYPE_DRIVING
    entry_lanes: list[str] = field(default_factory=list)
    exit_lanes: list[str] = field(default_factory=list)
    boundary: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def key(self) -> tuple[int, int]:
        return (self.road_id, self.lane_id)

    @property
    def name(self) -> str:
        """``"<road_id>_<lane_id>"``, how other lanes name this one."""
        return f"{self.road_id}_{self.lane_id}"


@dataclass
class Crosswalk:
    """A crosswalk: ``polygon [K, 3]`` float64 world-frame outline (not closed: first != last)."""

    id: int
    polygon: np.ndarray


@dataclass
class RoadLine:
    """A painted road line or road edge: ``polyline [K, 3]`` float64 world frame, ``type`` the
    file's string."""

    id: int
    polyline: np.ndarray
    type: str = ROAD_LINE_UNKNOWN


@dataclass
class WalkButton:
    """A pedestrian push button at ``position [3]`` (world frame)."""

    id: int
    position: np.ndarray


@dataclass
class TrafficSignalLaneState:
    lane: int
    state: str


@dataclass
class DynamicState:
    """Traffic-signal states at one time (the original ``DynamicState``)."""

    timestamp_seconds: float
    lane_states: list[TrafficSignalLaneState] = field(default_factory=list)


@dataclass
class VectorMap:
    """A scenario's vector map (world frame), the original ``Map``'s features by kind.

    ``lanes`` keeps every lane in file order (``lanes`` may also be given as a dict); look one up by
    key with :meth:`lane` and resolve entry / exit names with :meth:`resolve`. Should a file repeat
    a ``(road_id, lane_id)``, the first lane holds the key and the others keep their geometry in
    ``lanes`` (counted in ``duplicate_keys``). ``skipped`` counts features of other kinds. After
    changing ``lanes`` call :meth:`reindex`.
    """

    lanes: list[Lane] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    road_lines: list[RoadLine] = field(default_factory=list)
    walk_buttons: list[WalkButton] = field(default_factory=list)
    dynamic_states: list[DynamicState] | None = None
    skipped: int = 0

    def __post_init__(self):
        if isinstance(self.lanes, Mapping):
            self.lanes = list(self.lanes.values())
        self.reindex()

    def reindex(self) -> None:
        self._by_key: dict[tuple[int, int], Lane] = {}
        self.duplicate_keys = 0
        for lane in self.lanes:
            if lane.key in self._by_key:
                self.duplicate_keys += 1
            else:
                self._by_key[lane.key] = lane

    def lane(self, road_id: int, lane_id: int) -> Lane | None:
        return self._by_key.get((int(road_id), int(lane_id)))

    def resolve(self, name: str) -> Lane | None:
        """The lane an entry / exit string names (``"<road_id>_<lane_id>"``), else None (an
        opaque key: another format, or a lane not in this map)."""
        m = _LANE_NAME.fullmatch(str(name).strip())
        return self.lane(int(m.group(1)), int(m.group(2))) if m else None

    def successors(self, lane: Lane) -> list[Lane]:
        """The exit lanes of ``lane`` that resolve to lanes of this map."""
        return [x for x in map(self.resolve, lane.exit_lanes) if x is not None]

    def predecessors(self, lane: Lane) -> list[Lane]:
        """The entry lanes of ``lane`` that resolve to lanes of this map."""
        return [x for x in map(self.resolve, lane.entry_lanes) if x is not None]


# ---------------------------------------------------------------------------------------------
# Loading


class _Inert:
    """Stand-in for a class of the original module: stores whatever state the pickle gives."""

    _name = "?"

    def __init__(self, *args, **kwargs):  # REDUCE / enum-style construction
        self._args = args
        self._kwargs = kwargs

    def __setstate__(self, state):
        slots = None
        if isinstance(state, tuple) and len(state) == 2:
            state, slots = state
        merged = {}
        for part in (state, slots):
            if isinstance(part, Mapping):
                merged.update(part)
        self.__dict__.setdefault("_args", ())
        self.__dict__.setdefault("_kwargs", {})
        self.__dict__["_state"] = merged

    def get(self, *names, default=None):
        state = self.__dict__.get("_state", {})
        kwargs = self.__dict__.get("_kwargs", {})
        for n in names:
            if n in state:
                return state[n]
            if n in kwargs:
                return kwargs[n]
        return default


_STANDINS: dict[str, type] = {}


def _standin(name: str) -> type:
    if name not in _STANDINS:
        _STANDINS[name] = type(name, (_Inert,), {"_name": name})
    return _STANDINS[name]


# Globals other than the original module's that a map pickle may legitimately contain.
_SAFE_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),  # protocol 5
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "object"),
    ("collections", "OrderedDict"),
    ("copyreg", "_reconstructor"),
    # protocols 0-2 write bytes (e.g. numpy buffers) as _codecs.encode(str, "latin1"), and
    # name builtins as Python 2 did
    ("_codecs", "encode"),
    ("copy_reg", "_reconstructor"),
    ("__builtin__", "object"),
    ("__builtin__", "set"),
    ("__builtin__", "frozenset"),
}


class _MapUnpickler(pickle.Unpickler):
    def __init__(self, file, path: str):
        super().__init__(file)
        self._path = path

    def find_class(self, module, name):
        if module == ORIGINAL_MODULE or module.startswith(ORIGINAL_MODULE + "."):
            return _standin(name.rpartition(".")[2])
        if (module, name) in _SAFE_GLOBALS:
            return super().find_class(module, name)
        raise DataError(
            f"{self._path}: refusing to unpickle class {module}.{name}: a vector map may only "
            f"contain classes of {ORIGINAL_MODULE} (and numpy arrays)"
        )


def _point(p, path: str, what: str) -> tuple:
    """A ``MapPoint`` (or an (x, y[, z]) sequence) -> (x, y, z)."""
    if isinstance(p, _Inert):
        x, y, z = p.get("x"), p.get("y"), p.get("z", default=0.0)
        if x is None or y is None:
            args = p.__dict__.get("_args", ())
            if len(args) < 2:
                raise DataError(f"{path}: {what}: a {p._name} point has no x / y")
            x, y, z = args[0], args[1], (args[2] if len(args) > 2 else 0.0)
        return (x, y, z)
    return p


def _points(value, path: str, what: str) -> np.ndarray:
    """Any polyline representation -> ``[K, 3]`` float64."""
    if value is None:
        return np.zeros((0, 3))
    if isinstance(value, _Inert):  # a lone point
        value = [value]
    if isinstance(value, np.ndarray):
        arr = value
    else:
        rows = [_point(p, path, what) for p in value]
        arr = rows if rows else np.zeros((0, 3))
    try:
        arr = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DataError(f"{path}: {what}: points are not numeric ({e})") from None
    if arr.size == 0:
        return np.zeros((0, 3))
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise DataError(f"{path}: {what}: expected points [K, 2 or 3], got shape {arr.shape}")
    if arr.shape[1] == 2:
        arr = np.concatenate([arr, np.zeros((arr.shape[0], 1))], axis=1)
    if not np.isfinite(arr).all():
        raise DataError(f"{path}: {what}: non-finite coordinates")
    return np.ascontiguousarray(arr)


def _int(value, path: str, what: str, default: int | None = None) -> int:
    if isinstance(value, _Inert):  # an enum member of the original module (LaneType(1))
        args = value.__dict__.get("_args", ())
        value = args[0] if args else value.get("value", "_value_")
    if value is None and default is not None:
        return default
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise DataError(f"{path}: {what}: expected an int, got {value!r}")
    return int(value)


def _str(value) -> str:
    if isinstance(value, _Inert):  # an enum-like member: its value or name
        args = value.__dict__.get("_args", ())
        value = args[0] if args else value.get("name", "value", default=value._name)
    return value if isinstance(value, str) else str(value)


def _names(value) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str | int | np.integer):
        return [str(value)]
    return [_str(v) for v in value]


def _convert(obj, path: str) -> VectorMap:
    lanes: list[Lane] = []
    crosswalks: list[Crosswalk] = []
    road_lines: list[RoadLine] = []
    buttons: list[WalkButton] = []
    states: list[DynamicState] | None = None
    skipped = 0
    seen: dict[int, object] = {}  # id -> object (kept alive so ids are not reused)

    def walk(x) -> None:
        nonlocal states, skipped
        if id(x) in seen:
            return
        seen[id(x)] = x
        if isinstance(x, Mapping):
            for v in x.values():
                walk(v)
        elif isinstance(x, list | tuple | set | frozenset):
            for v in x:
                walk(v)
        elif isinstance(x, _Inert):
            name = x._name
            if name == "Map":
                walk(x.get("map_features", default=[]))
                ds = x.get("dynamic_states")
                if ds is not None:
                    states = [_dynamic_state(d, path) for d in ds]
            elif name == "Lane":
                if x.get("road_id") is None or x.get("lane_id") is None:
                    raise DataError(
                        f"{path}: a Lane without road_id / lane_id (not the V2XPnP format; a map "
                        "written by riskmm before issue 8? write it again with riskmm synth)"
                    )
                rid = _int(x.get("road_id"), path, "lane road_id")
                lid = _int(x.get("lane_id"), path, "lane lane_id")
                what = f"lane {rid}_{lid}"
                lanes.append(
                    Lane(
                        road_id=rid,
                        lane_id=lid,
                        polyline=_points(x.get("polyline"), path, f"{what} polyline"),
                        type=_int(x.get("type"), path, f"{what} type", LANE_TYPE_UNKNOWN),
                        entry_lanes=_names(x.get("entry_lanes")),
                        exit_lanes=_names(x.get("exit_lanes")),
                        boundary=_points(x.get("boundary"), path, f"{what} boundary"),
                    )
                )
            elif name == "Crosswalk":
                cid = _int(x.get("id"), path, "crosswalk id", -1)
                polygon = _points(x.get("polygon"), path, f"crosswalk {cid}")
                crosswalks.append(Crosswalk(cid, polygon))
            elif name == "RoadLine":
                rid = _int(x.get("id"), path, "road line id", -1)
                polyline = _points(x.get("polyline"), path, f"road line {rid}")
                road_lines.append(RoadLine(rid, polyline, _str(x.get("type", default="Unknown"))))
            elif name == "WalkButton":
                bid = _int(x.get("id"), path, "walk button id", -1)
                pos = _points(x.get("position"), path, f"walk button {bid}")
                buttons.append(WalkButton(bid, pos[0] if len(pos) else np.zeros(3)))
            else:  # a kind this reader does not use (StopSign, ...)
                skipped += 1
        elif isinstance(x, np.ndarray | str | bytes | int | float | bool) or x is None:
            return
        else:
            skipped += 1

    walk(obj)
    return VectorMap(lanes, crosswalks, road_lines, buttons, states, skipped)


def _dynamic_state(d, path: str) -> DynamicState:
    if not isinstance(d, _Inert):
        raise DataError(f"{path}: dynamic_states: expected DynamicState objects, got {d!r}")
    lane_states = [
        TrafficSignalLaneState(_int(s.get("lane"), path, "lane state lane"), _str(s.get("state")))
        for s in d.get("lane_states", default=[]) or []
        if isinstance(s, _Inert)
    ]
    t = d.get("timestamp_seconds", default=0.0)
    return DynamicState(float(t), lane_states)


def load_vector_map(path: str | os.PathLike) -> VectorMap:
    """Loads a V2XPnP-Seq vector-map pickle into a :class:`VectorMap` (no original package needed).

    Coordinates stay in the world frame (metres). Raises :class:`DataError` naming the file if it is
    missing, not a pickle, contains a class outside the original map module, or has malformed
    geometry.
    """
    p = os.fspath(path)
    try:
        data = Path(p).read_bytes()
    except OSError as e:
        raise DataError(f"{p}: cannot read vector map ({e.strerror or e})") from None
    try:
        obj = _MapUnpickler(io.BytesIO(data), p).load()
    except DataError:
        raise
    except Exception as e:  # any unpickling failure of a corrupt file
        raise DataError(
            f"{p}: not a readable vector-map pickle ({type(e).__name__}: {e})"
        ) from None
    try:
        return _convert(obj, p)
    except DataError:
        raise
    except Exception as e:  # malformed content of an allowed shape
        raise DataError(f"{p}: malformed vector map ({type(e).__name__}: {e})") from None


# ---------------------------------------------------------------------------------------------
# Writing (in the original package's class paths)


class _OriginalBase:
    """Instances pickle as ``ORIGINAL_MODULE.<class name>`` with their plain ``__dict__`` as state
    (object's default reduce: NEWOBJ, then BUILD), exactly as a dataclass of the original module."""

    def __init__(self, **state):
        self.__dict__.update(state)


def _marker(name: str) -> type:
    return type(name, (_OriginalBase,), {"_original_path": (ORIGINAL_MODULE, name)})


_M = {
    n: _marker(n)
    for n in (
        "MapPoint",
        "TrafficSignalLaneState",
        "DynamicState",
        "WalkButton",
        "Lane",
        "Crosswalk",
        "RoadLine",
        "Map",
    )
}


class _LaneTypeMember:
    """Pickles as the original ``LaneType(value)`` (how an IntEnum member reduces)."""

    _original_path = (ORIGINAL_MODULE, "LaneType")

    def __init__(self, value: int):
        self.value = value

    def __reduce__(self):
        return (_LaneTypeMember, (self.value,))


class _OriginalPickler(pickle._Pickler):  # the pure-Python pickler lets us name foreign globals
    def save_global(self, obj, name=None):
        path = getattr(obj, "_original_path", None) if isinstance(obj, type) else None
        if path is None:
            return super().save_global(obj, name)
        self.save(path[0])
        self.save(path[1])
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)


def _map_points(arr: np.ndarray, what: str) -> list[_OriginalBase]:
    a = np.asarray(arr, dtype=np.float64)
    if a.size == 0:
        return []
    if a.ndim != 2 or a.shape[1] != 3 or not np.isfinite(a).all():
        raise ValueError(f"vmap: {what} must be a finite [K, 3] array, got shape {a.shape}")
    return [_M["MapPoint"](x=x, y=y, z=z) for x, y, z in a.tolist()]


def _check_int(v, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer):
        raise ValueError(f"vmap: {what} must be an int, got {v!r}")
    return int(v)


def save_vector_map(vmap: VectorMap, path: str | os.PathLike) -> None:
    """Writes ``vmap`` as the original format's ``Map`` (module docstring): ``map_features`` =
    the lanes, crosswalks, road lines and walk buttons in that order, ``dynamic_states`` as given
    (None by default). Deterministic: the same map gives byte-identical files. Protocol 4."""
    if not isinstance(vmap, VectorMap):
        raise TypeError(f"vmap: expected a VectorMap, got {type(vmap).__name__}")
    lane_types: dict[int, _LaneTypeMember] = {}  # one member object per value, as an enum
    features: list[_OriginalBase] = []
    for lane in vmap.lanes:
        what = f"lane {lane.road_id}_{lane.lane_id}"
        t = _check_int(lane.type, f"{what} type")
        if t not in LANE_TYPE_NAMES:
            raise ValueError(f"vmap: {what} type must be a LaneType value 0..4, got {t}")
        features.append(
            _M["Lane"](
                road_id=_check_int(lane.road_id, f"{what} road_id"),
                lane_id=_check_int(lane.lane_id, f"{what} lane_id"),
                type=lane_types.setdefault(t, _LaneTypeMember(t)),
                polyline=_map_points(lane.polyline, f"{what} polyline"),
                entry_lanes=[str(s) for s in lane.entry_lanes],
                exit_lanes=[str(s) for s in lane.exit_lanes],
                boundary=_map_points(lane.boundary, f"{what} boundary"),
            )
        )
    for cw in vmap.crosswalks:
        poly = _map_points(cw.polygon, f"crosswalk {cw.id} polygon")
        features.append(_M["Crosswalk"](polygon=poly, id=_check_int(cw.id, "crosswalk id")))
    for rl in vmap.road_lines:
        features.append(
            _M["RoadLine"](
                id=_check_int(rl.id, "road line id"),
                type=str(rl.type),
                polyline=_map_points(rl.polyline, f"road line {rl.id} polyline"),
            )
        )
    for wb in vmap.walk_buttons:
        pos = _map_points(np.asarray(wb.position).reshape(1, 3), f"walk button {wb.id}")[0]
        features.append(_M["WalkButton"](position=pos, id=_check_int(wb.id, "walk button id")))
    states = None
    if vmap.dynamic_states is not None:
        states = [
            _M["DynamicState"](
                timestamp_seconds=float(d.timestamp_seconds),
                lane_states=[
                    _M["TrafficSignalLaneState"](lane=int(s.lane), state=str(s.state))
                    for s in d.lane_states
                ],
            )
            for d in vmap.dynamic_states
        ]
    buf = io.BytesIO()
    _OriginalPickler(buf, protocol=4).dump(_M["Map"](map_features=features, dynamic_states=states))
    p = Path(os.fspath(path))
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(buf.getvalue())


def iter_polylines(vmap: VectorMap) -> Iterable[tuple[np.ndarray, int]]:
    """Every polyline of the map with its class: lane centres (0), boundaries of driving lanes (1;
    as V2XPnP uses a boundary only for type 1), crosswalk outlines closed (2), road lines (3).
    World frame ``[K, 3]``."""
    for lane in vmap.lanes:
        if len(lane.polyline) >= 2:
            yield lane.polyline, 0
        if lane.type == LANE_TYPE_DRIVING and len(lane.boundary) >= 2:
            yield lane.boundary, 1
    for cw in vmap.crosswalks:
        if len(cw.polygon) >= 2:
            yield np.concatenate([cw.polygon, cw.polygon[:1]]), 2
    for rl in vmap.road_lines:
        if len(rl.polyline) >= 2:
            yield rl.polyline, 3
