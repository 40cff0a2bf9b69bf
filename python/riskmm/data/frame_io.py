"""One frame's YAML: reading it (``read_frame``; ``frame_table``, arrays) and writing it.

YAML keys used: ``lidar_pose`` [x, y, z, roll, yaw, pitch] (degrees, world) and ``vehicles``:
``{track_id: {location [x, y, z], angle [roll, yaw, pitch] (deg), extent [half l, half w, half h],
center [dx, dy, dz] (optional, world-axis offset added to location, as OpenCOOD does),
obj_type}}``. Everything returned is in metres / radians with full box sizes.

The ``Frame`` and ``Object`` it is read into, and the class groups (``class_of``), are defined here
too (``riskmm.data.v2xpnp`` re-exports them). A missing or malformed file raises
:class:`~riskmm.data.vector_map.DataError` whose message starts with the file's path. The parser is
PyYAML, with a fast path for the plain block YAML frame files are written in (``_fast_yaml``).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from riskmm.data.transforms import x_to_world
from riskmm.data.vector_map import DataError

VEHICLE_TYPES = frozenset({"Car", "PoliceCar", "LongVehicle"})
TRUCK_TYPES = frozenset({"Truck", "Van", "Bus", "ConcreteTruck", "TrashCan"})


def class_of(obj_type: str) -> str:
    """DESIGN §5 grouping: vehicle (Car, PoliceCar, LongVehicle), truck (Truck, Van, Bus,
    ConcreteTruck, TrashCan), pedestrian (every other type)."""
    if obj_type in VEHICLE_TYPES:
        return "vehicle"
    if obj_type in TRUCK_TYPES:
        return "truck"
    return "pedestrian"


@dataclass(frozen=True, slots=True)  # slots: a dataset holds every annotation in memory
class Object:
    """An annotated object in the world frame: box centre (m), full sizes (m), yaw (rad), grouped
    class ``category`` (``CLASS_NAMES``) and the raw ``obj_type``."""

    x: float
    y: float
    z: float
    length: float
    width: float
    height: float
    yaw: float
    category: str
    obj_type: str = "Car"

    def box(self) -> np.ndarray:
        """``[7]`` float64 (x, y, z, length, width, height, yaw)."""
        return np.array(
            [self.x, self.y, self.z, self.length, self.width, self.height, self.yaw], np.float64
        )


@dataclass
class Frame:
    """One agent at one timestamp: ``lidar_to_world [4, 4]`` float64 (= OpenCOOD's
    ``x_to_world(lidar_pose)``), its annotations by track id, and the raw ``lidar_pose`` (deg)."""

    lidar_to_world: np.ndarray
    objects: dict[int, Object]
    lidar_pose: np.ndarray = field(default_factory=lambda: np.zeros(6))


# ---------------------------------------------------------------------------------------------
# YAML


class _YamlLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):  # type: ignore[misc]
    """Safe loader that also reads floats like ``1e-5`` and ``.5`` (as OpenCOOD's ``load_yaml``)."""


_YamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+][0-9]+)?
        |[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+\.[0-9_]*
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


# A fast path for the plain block YAML that frame files are written in (what ``write_frame`` and
# PyYAML's ``dump`` emit): block mappings and sequences (compact ``- - x`` / ``- k: v`` included),
# one-line or wrapped flow sequences, and plain scalars that are decimal ints, decimal floats or
# identifier-like strings. Within that subset the result equals ``yaml.load(text, _YamlLoader)``
# (same types and values: an int stays an int, ``012`` or ``yes`` are not in the subset); any
# other text (quotes, anchors, tags, comments, flow mappings, blank lines, tabs, non-ASCII, ...)
# returns None and is left to PyYAML. It is ~15x faster than the C loader (whose resolver and
# constructor run in Python), which is most of what indexing a data set costs.
# The characters of the subset (printable ASCII and newlines, no quoting, comment, anchor, tag,
# flow-mapping or block-scalar indicators).
_FAST_CHARS = bytes(sorted(set(range(32, 127)) - set(b"\"'#&*!|>%@`{}?\\") | {10}))
_FLOAT = r"[-+]?(?:[0-9]+\.[0-9]*(?:[eE][-+]?[0-9]+)?|[0-9]+[eE][-+]?[0-9]+)"
_FAST_SCALAR = re.compile(
    rf"(?P<int>[-+]?(?:0|[1-9][0-9]*))|(?P<float>{_FLOAT})|(?P<word>[A-Za-z_][A-Za-z0-9_.\-]*)"
).fullmatch
_FAST_FLOATS = re.compile(rf"{_FLOAT}(?: *, *{_FLOAT})*").fullmatch  # "1.5, -2.0, 3e-05"
# YAML 1.1 words PyYAML resolves to booleans or null (never strings).
_YAML_WORDS = frozenset(
    "yes Yes YES no No NO true True TRUE false False FALSE on On ON off Off OFF "
    "null Null NULL".split()
)
_SCALARS: dict[str, object] = {}  # converted scalars (class names, ...): immutable values
_KEYS: dict[str, object] = {}  # converted mapping keys (never floats)


class _NotFast(Exception):
    """The text is outside the fast path's subset."""


def _fast_scalar(t: str):
    v = _SCALARS.get(t)
    if v is not None:
        return v
    m = _FAST_SCALAR(t)
    kind = None if m is None else m.lastgroup
    if kind == "float":
        v = float(t)
    elif kind == "int":
        v = int(t)
    elif kind == "word" and t not in _YAML_WORDS:
        v = t
    else:
        raise _NotFast
    if len(_SCALARS) > 4096:
        _SCALARS.clear()
        _KEYS.clear()
    _SCALARS[t] = v
    return v


def _fast_flow(s: str, i: int) -> tuple[list, int]:
    """The flow sequence opening at ``s[i] == "["``: (items, index after its ``]``)."""
    out: list = []
    i += 1
    n = len(s)
    while True:
        while i < n and s[i] == " ":
            i += 1
        if i >= n:
            raise _NotFast
        if s[i] == "]":
            if out:  # "[1, ]": left to PyYAML
                raise _NotFast
            return out, i + 1
        if s[i] == "[":
            item, i = _fast_flow(s, i)
        else:
            j = i
            while j < n and s[j] not in ",[]":
                j += 1
            item = _fast_scalar(s[i:j].rstrip(" "))
            i = j
        out.append(item)
        while i < n and s[i] == " ":
            i += 1
        if i >= n or s[i] not in ",]":
            raise _NotFast
        if s[i] == "]":
            return out, i + 1
        i += 1


def _fast_value(s: str):
    """A value written on one line: a plain scalar or a flow sequence."""
    if s[0] != "[":
        return _fast_scalar(s)
    if s[-1] == "]" and s.count("[") == 1 and s.count("]") == 1:  # flat
        inner = s[1:-1]
        if _FAST_FLOATS(inner) is not None:
            return list(map(float, inner.split(",")))
        if not inner.strip(" "):
            return []
        return [_fast_scalar(v.strip(" ")) for v in inner.split(",")]
    value, end = _fast_flow(s, 0)
    if end != len(s):
        raise _NotFast
    return value


class _FastYaml:
    def __init__(self, text: str):
        if " \n" in text or "\n\n" in text or text[:1] in ("", "\n") or text[-1] == " ":
            raise _NotFast  # blank lines, trailing spaces
        lines = text.split("\n")
        if lines[-1] == "":
            lines.pop()
        self.con = con = [ln.lstrip(" ") for ln in lines]
        self.ind = ind = [len(a) - len(b) for a, b in zip(lines, con, strict=True)]
        if not con or ind[0] != 0 or con[0].startswith("- ") or con[0] == "-":
            raise _NotFast  # the document must be a block mapping
        value, i = self.node(0, 0)
        if i != len(con):
            raise _NotFast
        self.value = value

    @staticmethod
    def _key_line(c: str) -> bool:
        k, sep, rest = c.partition(":")
        return bool(sep) and (not rest or rest[0] == " ") and "[" not in k

    def node(self, i: int, n: int):
        c = self.con[i]
        if c == "-":
            raise _NotFast
        return self.seq(i, n) if c.startswith("- ") else self.mapping(i, n)

    def inline(self, s: str, i: int, n: int):
        """The value written after ``key: `` / ``- `` on line i (of indentation n), and the next
        line (which must not continue this one)."""
        ind, con = self.ind, self.con
        if s[0] == "[":
            while s.count("[") != s.count("]"):  # a flow sequence wrapped over more lines
                i += 1
                if i >= len(con) or ind[i] <= n:
                    raise _NotFast
                s = s + " " + con[i]
        value = _fast_value(s)
        i += 1
        if i < len(con) and ind[i] > n:
            raise _NotFast
        return value, i

    def mapping(self, i: int, n: int) -> tuple[dict, int]:
        ind, con = self.ind, self.con
        size = len(con)
        out: dict = {}
        while i < size and ind[i] == n:
            c = con[i]
            k, sep, v = c.partition(": ")
            if not sep:  # "key:" and the value on the next lines (or none)
                if c[-1] != ":":
                    raise _NotFast
                k = c[:-1]
            key = _KEYS.get(k)
            if key is None:
                key = _fast_scalar(k)
                if isinstance(key, float):
                    raise _NotFast
                if len(_KEYS) > 4096:
                    _KEYS.clear()
                _KEYS[k] = key
            if not sep:
                i += 1
                if i < size and ind[i] > n:
                    out[key], i = self.node(i, ind[i])
                elif i < size and ind[i] == n and con[i].startswith("- "):
                    out[key], i = self.seq(i, n)  # a sequence may sit at the key's indentation
                else:
                    out[key] = None
                continue
            # The usual lines first: a scalar, or a flow sequence of floats.
            if v[0] != "[":
                value = _SCALARS.get(v)
                if value is None:
                    value = _fast_scalar(v)
            elif v[-1] == "]" and _FAST_FLOATS(v, 1, len(v) - 1) is not None:
                value = list(map(float, v[1:-1].split(",")))
            else:  # other, nested or wrapped flow sequences
                out[key], i = self.inline(v, i, n)
                continue
            out[key] = value
            i += 1
            if i < size and ind[i] > n:
                raise _NotFast
        if i < size and ind[i] > n:
            raise _NotFast
        return out, i

    def seq(self, i: int, n: int) -> tuple[list, int]:
        ind, con = self.ind, self.con
        out: list = []
        while i < len(con) and ind[i] == n and con[i].startswith("- "):
            rest = con[i][2:]
            if rest[0] == " ":
                raise _NotFast
            if rest.startswith("- ") or rest == "-" or self._key_line(rest):
                ind[i], con[i] = n + 2, rest  # a compact nested node: read it in place
                value, i = self.node(i, n + 2)
            else:
                value, i = self.inline(rest, i, n)
            out.append(value)
        if i < len(con) and ind[i] > n:
            raise _NotFast
        return out, i


def _fast_yaml(text: str):
    """``yaml.load(text, _YamlLoader)`` for a text in the fast path's subset, else None."""
    if not text.isascii() or text.encode("ascii").translate(None, _FAST_CHARS):
        return None
    try:
        return _FastYaml(text).value
    except (_NotFast, RecursionError):
        return None


def _floats(value, n: int, path: str, what: str) -> list[float]:
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"{path}: {what}: expected {n} numbers, got {value!r}") from None
    if len(out) != n or not all(map(math.isfinite, out)):
        raise DataError(f"{path}: {what}: expected {n} finite numbers, got {value!r}")
    return out


def read_frame(yaml_path: str | os.PathLike) -> Frame:
    """Reads one V2XPnP-Seq frame YAML (world frame, metres, radians, full sizes).

    Box centre = ``location + center``; yaw = ``radians(angle[1])``; sizes = ``2 * extent``;
    ``lidar_to_world = x_to_world(lidar_pose)`` exactly as OpenCOOD.
    """
    p = os.fspath(yaml_path)
    try:
        text = Path(p).read_text()
    except OSError as e:
        raise DataError(f"{p}: cannot read frame yaml ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{p}: frame yaml is not text ({e})") from None
    data = _fast_yaml(text)
    try:
        if data is None:
            data = yaml.load(text, Loader=_YamlLoader)
    except yaml.YAMLError as e:
        raise DataError(f"{p}: corrupt frame yaml ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise DataError(f"{p}: frame yaml must be a mapping, got {type(data).__name__}")
    if "lidar_pose" not in data:
        raise DataError(f"{p}: frame yaml has no 'lidar_pose'")
    pose = np.array(_floats(data["lidar_pose"], 6, p, "lidar_pose"))
    vehicles = data.get("vehicles") or {}
    if not isinstance(vehicles, dict):
        raise DataError(f"{p}: 'vehicles' must be a mapping of track id -> object")
    objects: dict[int, Object] = {}
    for tid, v in vehicles.items():
        what = f"vehicles[{tid}]"
        if not isinstance(v, dict):
            raise DataError(f"{p}: {what} must be a mapping")
        # Only integer keys (YAML ``12:``); ``1.7`` or a quoted ``'1'`` is not a track id.
        if isinstance(tid, bool) or not isinstance(tid, int):
            raise DataError(f"{p}: {what}: track id is not an integer ({tid!r})")
        track = tid
        for key in ("location", "angle", "extent"):
            if key not in v:
                raise DataError(f"{p}: {what} has no '{key}'")
        loc = _floats(v["location"], 3, p, f"{what}.location")
        ang = _floats(v["angle"], 3, p, f"{what}.angle")
        ext = _floats(v["extent"], 3, p, f"{what}.extent")
        if any(e <= 0 for e in ext):
            raise DataError(f"{p}: {what}.extent: half sizes must be > 0, got {v['extent']!r}")
        ctr = _floats(v.get("center", [0.0, 0.0, 0.0]), 3, p, f"{what}.center")
        obj_type = str(v.get("obj_type", "Car"))
        objects[track] = Object(
            x=loc[0] + ctr[0],
            y=loc[1] + ctr[1],
            z=loc[2] + ctr[2],
            length=2.0 * ext[0],
            width=2.0 * ext[1],
            height=2.0 * ext[2],
            yaw=math.radians(ang[1]),
            category=class_of(obj_type),
            obj_type=obj_type,
        )
    return Frame(lidar_to_world=x_to_world(pose), objects=objects, lidar_pose=pose)


def frame_table(text: str) -> tuple[np.ndarray, list[int], np.ndarray, list[str]] | None:
    """What :func:`read_frame` makes of a frame YAML's text, as arrays, for a text in the fast
    YAML subset whose content is valid: ``(lidar_pose [6], track ids [k], boxes [k, 7] (x, y, z,
    length, width, height, yaw; bit for bit read_frame's), obj_types [k])``. None for anything
    else (read_frame then gives the frame or the error). For indexing many files: no ``Object``
    is made and the checks run on arrays."""
    data = _fast_yaml(text)
    if not isinstance(data, dict) or "lidar_pose" not in data:
        return None
    try:
        pose = np.array(data["lidar_pose"], np.float64)
        vehicles = data.get("vehicles") or {}
        if pose.shape != (6,) or not np.isfinite(pose).all() or not isinstance(vehicles, dict):
            return None
        tids = list(vehicles)
        objs = list(vehicles.values())
        if not all(type(t) is int for t in tids) or not all(type(v) is dict for v in objs):
            return None
        k = len(objs)
        if k == 0:
            return pose, [], np.zeros((0, 7)), []
        zero = (0.0, 0.0, 0.0)
        loc = np.array([v["location"] for v in objs], np.float64)
        ang = np.array([v["angle"] for v in objs], np.float64)
        ext = np.array([v["extent"] for v in objs], np.float64)
        ctr = np.array([v.get("center", zero) for v in objs], np.float64)
        if any(a.shape != (k, 3) or not np.isfinite(a).all() for a in (loc, ang, ext, ctr)):
            return None
        if not (ext > 0).all():
            return None
        boxes = np.empty((k, 7))
        boxes[:, :3] = loc + ctr
        boxes[:, 3:6] = 2.0 * ext
        boxes[:, 6] = [math.radians(a) for a in ang[:, 1].tolist()]
        types = [str(v.get("obj_type", "Car")) for v in objs]
    except (KeyError, TypeError, ValueError, OverflowError):
        return None
    return pose, tids, boxes, types


# ---------------------------------------------------------------------------------------------
# Writing (the same format; used by the synthetic generator, the tests' scenes and the benches)


def write_frame(
    yaml_path: str | os.PathLike,
    lidar_pose: Sequence[float],
    objects: dict[int, dict],
    extra: dict | None = None,
) -> None:
    """Writes a frame YAML that :func:`read_frame` reads.

    Args:
        lidar_pose: ``[x, y, z, roll, yaw, pitch]`` (m, degrees, world).
        objects: ``{track_id: {"location": [x, y, z], "angle": [roll, yaw, pitch] (deg),
            "extent": [half l, half w, half h], "center": [dx, dy, dz] (optional),
            "obj_type": str}}`` — the dataset's own keys, written as given.
        extra: more top-level keys to write (e.g. ``ego_speed``).
    """
    data: dict = {"lidar_pose": [float(v) for v in lidar_pose]}
    if extra:
        data.update(extra)
    data["vehicles"] = {
        int(tid): {
            k: ([float(x) for x in v] if isinstance(v, list | tuple | np.ndarray) else v)
            for k, v in obj.items()
        }
        for tid, obj in sorted(objects.items())
    }
    p = Path(os.fspath(yaml_path))
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
