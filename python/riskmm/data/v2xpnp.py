"""The V2XPnP-Seq reader (DESIGN §5): frames, point clouds, discovery of splits, scenarios, agents.

On-disk layout (the real dataset, and what ``riskmm synth`` writes)::

    <root>/<split>/<scenario>/<agent_id>/<ts:06d>.yaml     split in {train, validate, test}
    <root>/<split>/<scenario>/<agent_id>/<ts:06d>.pcd      (or .bin: float32 x, y, z, intensity)
    <root>/<split>/<scenario>/map.pkl                      the scenario's vector map (see below)

Agent ids > 0 are CAVs, < 0 infrastructure units; other entries of a scenario folder are ignored.
Raw data is 10 Hz; key frames are the timestamps with ``ts % 5 == 0`` (2 Hz). The vector map of a
scenario is looked up, in order, as ``<scenario>/map.pkl``, the only ``*.pkl`` file in
``<scenario>/``, ``<root>/maps/<scenario>.pkl``, ``<root>/map/<scenario>.pkl``; a scenario without
one gets an empty map, with one warning per dataset (the real dataset ships its maps separately:
put them in one of these places).

YAML keys used: ``lidar_pose`` [x, y, z, roll, yaw, pitch] (degrees, world) and ``vehicles``:
``{track_id: {location [x, y, z], angle [roll, yaw, pitch] (deg), extent [half l, half w, half h],
center [dx, dy, dz] (optional, world-axis offset added to location, as OpenCOOD does),
obj_type}}``. Everything returned is in metres / radians with full box sizes.

Errors: a missing or malformed file raises :class:`~riskmm.data.vector_map.DataError` whose message
starts with the file's path. Discovery with ``skip_bad=True`` skips bad frames instead and reports
how many in one ``UserWarning``.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from riskmm.config import CLASS_NAMES, COMM_RANGE  # noqa: F401  (re-exported)
from riskmm.data.transforms import x_to_world
from riskmm.data.vector_map import DataError
from riskmm.frames import KEY_FRAME_STEP, RAW_DT  # noqa: F401  (re-exported)

SPLITS = ("train", "validate", "test")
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
# Point clouds


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4"}
_PCD_TYPES.update({("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"})
_INTENSITY = ("intensity", "i", "reflectance")


def _pcd_header(p: str, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """The PCD header's fields (``{KEY: values}``) and the offset where the data starts."""
    header: dict[str, list[str]] = {}
    pos = 0
    while "DATA" not in header:
        nl = raw.find(b"\n", pos)
        if nl < 0 or pos > 4096:
            raise DataError(f"{p}: corrupt PCD (no complete header)")
        line = raw[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
    return header, pos


def _pcd_count(p: str, header: dict[str, list[str]]) -> int:
    """Number of points the header promises (POINTS, which must equal WIDTH × HEIGHT)."""
    try:
        n = int(header["POINTS"][0]) if "POINTS" in header else None
        wh = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (KeyError, IndexError, ValueError):
        raise DataError(f"{p}: corrupt PCD header (WIDTH / HEIGHT / POINTS)") from None
    if n is not None and n != wh:
        raise DataError(f"{p}: corrupt PCD header: POINTS {n} != WIDTH x HEIGHT {wh}")
    return wh


def _pcd_binary(p: str, header: dict[str, list[str]], body: bytes, n: int) -> np.ndarray | None:
    """Uncompressed binary PCD in one ``np.frombuffer``; None for layouts left to pypcd4."""
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
    except (KeyError, ValueError):
        raise DataError(f"{p}: corrupt PCD header (FIELDS / SIZE / TYPE / COUNT)") from None
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise DataError(f"{p}: corrupt PCD header (FIELDS / SIZE / TYPE / COUNT lengths differ)")
    if len(set(fields)) != len(fields) or any(
        (t, z) not in _PCD_TYPES for t, z in zip(types, sizes, strict=True)
    ):
        return None
    dt = np.dtype(
        [
            (f, "<" + _PCD_TYPES[(t, z)], (c,)) if c > 1 else (f, "<" + _PCD_TYPES[(t, z)])
            for f, z, t, c in zip(fields, sizes, types, counts, strict=True)
        ]
    )
    if len(body) < n * dt.itemsize:
        raise DataError(
            f"{p}: truncated PCD: header promises {n} points ({n * dt.itemsize} bytes), "
            f"the data holds {len(body)} bytes"
        )
    if not {"x", "y", "z"} <= set(fields) or any(dt[f].shape for f in ("x", "y", "z")):
        raise DataError(f"{p}: PCD has fields {tuple(fields)}, needs x y z")
    rec = np.frombuffer(body, dtype=dt, count=n)
    out = np.zeros((n, 4), np.float32)
    for k, f in enumerate(("x", "y", "z")):
        out[:, k] = rec[f]
    inten = next((f for f in _INTENSITY if f in fields and not dt[f].shape), None)
    if inten is not None:
        out[:, 3] = rec[inten]
    return out


_PCD_HEAD = 8192


def _plain_xyzi(header: dict[str, list[str]]) -> bool:
    """Fields exactly x y z intensity, float32, one each."""
    return (
        header.get("FIELDS", [])[:3] == ["x", "y", "z"]
        and header.get("FIELDS", [])[3:] in (["intensity"], ["i"], ["reflectance"])
        and header.get("SIZE") == ["4"] * 4
        and header.get("TYPE") == ["F"] * 4
        and header.get("COUNT", ["1"] * 4) == ["1"] * 4
    )


def read_points(path: str | os.PathLike) -> np.ndarray:
    """Reads a LiDAR file into ``[N, 4]`` float32 (x, y, z, intensity) in the sensor frame.

    ``.pcd`` (binary: read directly after the header; ASCII and binary_compressed via pypcd4; a
    missing intensity field reads as 0) or ``.bin`` (raw float32 × 4). Non-finite points are kept
    (the voxeliser drops them). A PCD holding fewer points than its header's ``POINTS`` (=
    ``WIDTH × HEIGHT``) raises :class:`DataError` naming the file (a truncated file).
    """
    p = os.fspath(path)
    suffix = Path(p).suffix.lower()
    if not Path(p).is_file():
        raise DataError(f"{p}: LiDAR file not found")
    if suffix == ".bin":
        try:
            raw = np.fromfile(p, dtype=np.float32)
        except (OSError, ValueError) as e:
            raise DataError(f"{p}: cannot read LiDAR .bin ({e})") from None
        if raw.size % 4:
            raise DataError(f"{p}: LiDAR .bin holds {raw.size} float32, not a multiple of 4")
        return raw.reshape(-1, 4)
    if suffix != ".pcd":
        raise DataError(f"{p}: unknown LiDAR file type {suffix!r} (expected .pcd or .bin)")
    try:
        with open(p, "rb") as fh:
            raw = fh.read(_PCD_HEAD)  # the header (at most 4 KiB) and the start of the data
            header, start = _pcd_header(p, raw)
            n = _pcd_count(p, header)
            data = (header["DATA"] or [""])[0].lower()
            if data == "binary" and _plain_xyzi(header):
                # The usual layout (what riskmm synth writes): the data is the [N, 4] array,
                # read straight into it.
                fh.seek(start)
                out = np.fromfile(fh, dtype="<f4", count=4 * n)
                if out.size < 4 * n:
                    raise DataError(
                        f"{p}: truncated PCD: header promises {n} points ({16 * n} bytes), "
                        f"the data holds {4 * out.size} bytes"
                    )
                return out.reshape(n, 4).astype(np.float32, copy=False)
            if len(raw) == _PCD_HEAD:
                raw += fh.read()
    except OSError as e:
        raise DataError(f"{p}: cannot read PCD ({e.strerror or e})") from None
    if data == "binary":
        out = _pcd_binary(p, header, raw[start:], n)
        if out is not None:
            return out
    from pypcd4 import PointCloud  # only needed for ascii / binary_compressed PCDs

    try:
        pc = PointCloud.from_path(p)
        fields = tuple(pc.fields)
        if not {"x", "y", "z"} <= set(fields):
            raise DataError(f"{p}: PCD has fields {fields}, needs x y z")
        xyz = pc.numpy(("x", "y", "z")).astype(np.float32)
        inten = next((f for f in _INTENSITY if f in fields), None)
        if inten is None:
            i = np.zeros((len(xyz), 1), np.float32)
        else:
            i = pc.numpy((inten,)).astype(np.float32).reshape(-1, 1)
    except DataError:
        raise
    except Exception as e:  # pypcd4 raises assorted errors on corrupt files
        raise DataError(f"{p}: corrupt PCD ({type(e).__name__}: {e})") from None
    out = np.ascontiguousarray(np.concatenate([xyz.reshape(-1, 3), i], axis=1))
    if len(out) != n:
        raise DataError(
            f"{p}: truncated PCD: header promises {n} points, the data holds {len(out)}"
        )
    return out


# ---------------------------------------------------------------------------------------------
# Discovery


@dataclass
class Agent:
    """One agent's files in a scenario: per timestamp its YAML and LiDAR paths."""

    id: int
    path: Path
    yaml_paths: dict[int, Path] = field(default_factory=dict)
    lidar_paths: dict[int, Path] = field(default_factory=dict)

    @property
    def is_cav(self) -> bool:
        return self.id > 0

    @property
    def timestamps(self) -> list[int]:
        return sorted(self.yaml_paths)


@dataclass
class Scenario:
    """A scenario folder: its split, agents (by id) and vector-map path (None: no map)."""

    split: str
    name: str
    path: Path
    agents: dict[int, Agent]
    map_path: Path | None = None

    @property
    def cav_ids(self) -> list[int]:
        return sorted(a for a in self.agents if a > 0)

    def key_frames(self, agent_id: int) -> list[int]:
        """The agent's key-frame timestamps (``ts % 5 == 0``), ascending."""
        return [t for t in self.agents[agent_id].timestamps if is_key_frame(t)]


def is_key_frame(ts: int) -> bool:
    return ts % KEY_FRAME_STEP == 0


def _int_name(name: str) -> int | None:
    try:
        return int(name)
    except ValueError:
        return None


def find_map(root: Path, scenario_dir: Path) -> Path | None:
    """The scenario's vector-map pickle, by the lookup order in the module docstring."""
    own = scenario_dir / "map.pkl"
    if own.is_file():
        return own
    pkls = sorted(scenario_dir.glob("*.pkl"))
    if len(pkls) == 1:
        return pkls[0]
    for sub in ("maps", "map"):
        cand = root / sub / f"{scenario_dir.name}.pkl"
        if cand.is_file():
            return cand
    return None


def _subdirs(path: Path) -> list[str]:
    """The names of the folders in ``path`` (links to folders included), sorted."""
    with os.scandir(path) as it:
        return sorted(e.name for e in it if e.is_dir())


def discover(
    root: str | os.PathLike,
    splits: Sequence[str] | str | None = None,
    *,
    skip_bad: bool = False,
) -> list[Scenario]:
    """Finds the scenarios of ``splits`` (default: those of train / validate / test present).

    Frames whose LiDAR file is missing raise :class:`DataError` naming the YAML (with
    ``skip_bad=True`` they are dropped and counted in a warning). Scenarios are sorted by split
    (in the order given) then name; agents by id.
    """
    r = Path(os.fspath(root))
    if not r.is_dir():
        raise DataError(f"{r}: dataset root not found")
    explicit = splits is not None
    split_list = [splits] if isinstance(splits, str) else list(splits or SPLITS)
    out: list[Scenario] = []
    bad: list[str] = []
    for split in split_list:
        sdir = r / split
        if not sdir.is_dir():
            if explicit:
                raise DataError(f"{sdir}: split folder not found")
            continue
        # One os.scandir per folder (what Path.iterdir / glob / is_file did with a stat per file).
        for scen_name in _subdirs(sdir):
            scen_dir = sdir / scen_name
            agents: dict[int, Agent] = {}
            for agent_name in _subdirs(scen_dir):
                aid = _int_name(agent_name)
                if aid is None or aid == 0:
                    continue
                adir = scen_dir / agent_name
                agent = Agent(id=aid, path=adir)
                with os.scandir(adir) as it:
                    entries = {e.name: e for e in it}
                for name in sorted(n for n in entries if n.endswith(".yaml")):
                    stem = name[: -len(".yaml")]
                    ts = _int_name(stem)
                    if ts is None:
                        continue
                    y = adir / name
                    lidar = next(
                        (
                            stem + s
                            for s in (".pcd", ".bin")
                            if stem + s in entries and entries[stem + s].is_file()
                        ),
                        None,
                    )
                    if lidar is None:
                        msg = f"{y}: no LiDAR file {stem}.pcd or .bin beside it"
                        if not skip_bad:
                            raise DataError(msg)
                        bad.append(msg)
                        continue
                    agent.yaml_paths[ts] = y
                    agent.lidar_paths[ts] = adir / lidar
                if agent.yaml_paths:
                    agents[aid] = agent
            if agents:
                out.append(Scenario(split, scen_dir.name, scen_dir, agents, find_map(r, scen_dir)))
    warn_skipped(bad, "frames without a LiDAR file")
    return out


def warn_skipped(bad: list[str], what: str) -> None:
    """One warning counting skipped bad inputs (``skip_bad=True``), naming the first few."""
    if bad:
        shown = "; ".join(bad[:3]) + (" ..." if len(bad) > 3 else "")
        warnings.warn(f"skipped {len(bad)} {what}: {shown}", UserWarning, stacklevel=3)


def load_frames(
    scenario: Scenario, *, skip_bad: bool = False, bad: list[str] | None = None
) -> dict[int, dict[int, Frame]]:
    """Reads every frame YAML of a scenario: ``{agent_id: {ts: Frame}}``.

    A bad YAML raises :class:`DataError` (``skip_bad=False``) or is left out and its message
    appended to ``bad`` (the caller warns once for the whole dataset).
    """
    out: dict[int, dict[int, Frame]] = {}
    for aid, agent in scenario.agents.items():
        frames: dict[int, Frame] = {}
        for ts, y in sorted(agent.yaml_paths.items()):
            try:
                frames[ts] = read_frame(y)
            except DataError as e:
                if not skip_bad:
                    raise
                if bad is not None:
                    bad.append(str(e))
        if frames:
            out[aid] = frames
    return out


def agents_in_range(
    positions: dict[int, np.ndarray], ego_id: int, radius: float = COMM_RANGE
) -> list[int]:
    """Agents whose position (xy of ``[>=2]`` arrays, world frame) lies within ``radius`` metres of
    the ego's: the ego first, then the others by ascending id."""
    if ego_id not in positions:
        raise ValueError(f"ego_id: {ego_id} has no position")
    e = np.asarray(positions[ego_id])[:2]
    others = [
        a
        for a in sorted(positions)
        if a != ego_id and float(np.hypot(*(np.asarray(positions[a])[:2] - e))) <= radius
    ]
    return [ego_id, *others]


def iter_key_frames(
    scenario: Scenario, frames: dict[int, dict[int, Frame]], ego_ids: Iterable[int]
) -> Iterable[tuple[int, int]]:
    """(ego_id, ts) for each requested CAV and each of its key frames that was read."""
    for ego in ego_ids:
        for ts in sorted(frames.get(ego, {})):
            if is_key_frame(ts):
                yield ego, ts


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


def write_points(path: str | os.PathLike, points: np.ndarray, encoding: str = "binary") -> None:
    """Writes ``[N, 4]`` float32 (x, y, z, intensity) as ``.bin`` (raw) or ``.pcd`` with
    ``encoding`` in {"ascii", "binary", "binary_compressed"} (fields x y z intensity)."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 4))
    p = Path(os.fspath(path))
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix.lower() == ".bin":
        pts.tofile(p)
        return
    from pypcd4 import Encoding, PointCloud

    PointCloud.from_xyzi_points(pts).save(p, encoding=Encoding(encoding))
