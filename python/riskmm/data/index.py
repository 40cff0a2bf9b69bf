"""The frame index of a data set: every frame YAML parsed once and cached beside the data, so that
building a :class:`~riskmm.data.V2XSampleDataset` (each torchrun rank, each setting of an
evaluation sweep) costs a directory scan and a few file reads instead of parsing the whole split.

What is cached, per scenario: for every frame YAML of every agent that discovery finds (key frames
and raw 10 Hz frames alike) what :func:`~riskmm.data.frame_io.read_frame` returns, as arrays: the
raw ``lidar_pose`` [6] and ``lidar_to_world`` [4, 4], and the object table (track id, box x y z
l w h yaw, ``obj_type``); for a file that does not parse, its error message (without the file's
path, which is put back at use, so a moved data set keeps its cache). Frames are rebuilt from the
arrays bit for bit (float64 throughout), so samples are identical with and without the index.
Nothing in the index depends on the :class:`~riskmm.config.SampleConfig` (``skip_bad``, delay,
history, ego choice only decide later which entries are used and how a bad one is reported), so
one index serves every setting.

Where: ``<scenario>/.riskmm_index-v<INDEX_VERSION>.bin`` (inside the scenario folder: it moves,
copies and is removed with the scenario; ``riskmm synth --overwrite`` removes it with the scene).
If that cannot be written (a read-only data set), in ``$XDG_CACHE_HOME/riskmm/index`` (default
``~/.cache/riskmm/index``) under a name derived from the scenario folder's real path; if that
fails too, the index is only kept in memory.

Key: :data:`INDEX_VERSION` and a SHA-256 over the sorted list of the scenario's frame YAMLs (path
relative to the scenario folder, size, ``mtime_ns``). Any touched, changed, added or removed YAML
changes it, and that scenario alone is parsed again. Timestamps are coarse (a file rewritten within
the same clock tick keeps its mtime), so a scenario with a YAML modified less than
:data:`RACY_NS` before the scan is used but not written (it is parsed again next time, as git does
with "racily clean" entries). LiDAR files are not indexed (they are read per sample).

File format (no pickle: a cache file is data, never code): ``b"RISKMMIX"``, a little-endian u64
header length, a JSON header (version, key, per agent its counts, ``obj_type`` names and errors,
the payload's size and CRC-32), then the payload of little-endian 8-byte arrays. A file that is
truncated, corrupt or of another version is ignored and rewritten.

Disabling: ``V2XSampleDataset(..., index_cache=False)`` or ``RISKMM_INDEX_CACHE=0`` (also
``false`` / ``off`` / ``no``): frames are then parsed from the YAMLs as needed, without an index.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import time
import weakref
import zlib
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from riskmm.data.frame_io import Frame, Object, class_of, frame_table, read_frame
from riskmm.data.transforms import x_to_world
from riskmm.data.v2xpnp import Scenario
from riskmm.data.vector_map import DataError

INDEX_VERSION = 1
CACHE_NAME = f".riskmm_index-v{INDEX_VERSION}.bin"
ENV_VAR = "RISKMM_INDEX_CACHE"
RACY_NS = 2_000_000_000  # files modified this recently are not trusted to a cache file
_MAGIC = b"RISKMMIX"
_OFF = ("0", "false", "off", "no")
# Parsing in processes pays off from this many files on (~0.7 ms each; below it, starting the
# processes and sending the results back cost more than they save).
_PARALLEL_MIN_FILES = 1000


def cache_enabled(index_cache: bool | None = None) -> bool:
    """``index_cache`` if given, else whether ``$RISKMM_INDEX_CACHE`` allows it (default on)."""
    if index_cache is not None:
        return bool(index_cache)
    return os.environ.get(ENV_VAR, "1").strip().lower() not in _OFF


class AgentIndex:
    """One agent's parsed frame YAMLs (``n`` timestamps, ``m`` objects in all).

    ``timestamps [n]`` int64 (ascending), ``lidar_pose [n, 6]``, ``lidar_to_world [n, 4, 4]``
    float64; frame r's objects are rows ``offsets[r] : offsets[r + 1]`` of ``track_ids [m]``,
    ``boxes [m, 7]`` float64 (x, y, z, length, width, height, yaw) and ``types [m]`` (index into
    ``type_names``); ``errors``: timestamp -> (message starts with the file's path, the message
    without it)."""

    __slots__ = (
        "timestamps",
        "lidar_pose",
        "lidar_to_world",
        "offsets",
        "track_ids",
        "boxes",
        "types",
        "type_names",
        "errors",
        "_rows",
        "_categories",
        "__weakref__",
    )

    def __init__(
        self,
        timestamps: np.ndarray,
        lidar_pose: np.ndarray,
        lidar_to_world: np.ndarray,
        offsets: np.ndarray,
        track_ids: np.ndarray,
        boxes: np.ndarray,
        types: np.ndarray,
        type_names: Sequence[str],
        errors: dict[int, tuple[bool, str]],
    ):
        self.timestamps = timestamps
        self.lidar_pose = lidar_pose
        self.lidar_to_world = lidar_to_world
        self.offsets = offsets
        self.track_ids = track_ids
        self.boxes = boxes
        self.types = types
        self.type_names = tuple(type_names)
        self.errors = errors
        self._rows = {t: r for r, t in enumerate(timestamps.tolist())}
        self._categories = tuple(class_of(t) for t in self.type_names)

    def __getstate__(self):
        return {k: getattr(self, k) for k in self.__slots__ if not k.startswith("_")}

    def __setstate__(self, state):
        self.__init__(**state)

    def __contains__(self, ts: object) -> bool:
        return ts in self._rows

    def error(self, ts: int, path: str | os.PathLike) -> str | None:
        """The :class:`DataError` message reading ``path`` (the YAML at ``ts``) gave, or None."""
        e = self.errors.get(ts)
        if e is None:
            return None
        prefixed, text = e
        return os.fspath(path) + text if prefixed else text

    def frame(self, ts: int) -> Frame:
        """The frame at ``ts``, equal to what ``read_frame`` returns (fresh arrays)."""
        r = self._rows[ts]
        a, b = int(self.offsets[r]), int(self.offsets[r + 1])
        names, cats = self.type_names, self._categories
        objects = {
            tid: Object(x, y, z, le, w, h, yaw, cats[k], names[k])
            for tid, (x, y, z, le, w, h, yaw), k in zip(
                self.track_ids[a:b].tolist(),
                self.boxes[a:b].tolist(),
                self.types[a:b].tolist(),
                strict=True,
            )
        }
        return Frame(
            lidar_to_world=self.lidar_to_world[r].copy(),
            objects=objects,
            lidar_pose=self.lidar_pose[r].copy(),
        )


# ---------------------------------------------------------------------------------------------
# Building


def parse_agent(items: Sequence[tuple[int, str]]) -> AgentIndex:
    """Parses the YAMLs ``[(timestamp, path)]`` of one agent (sorted here) into an index."""
    items = sorted(items)
    n = len(items)
    pose = np.zeros((n, 6))
    l2w = np.zeros((n, 4, 4))
    counts = np.zeros(n, np.int64)
    tids: list[int] = []
    kinds: list[int] = []
    names: dict[str, int] = {}
    errors: dict[int, tuple[bool, str]] = {}
    boxes: list[np.ndarray] = []
    for r, (ts, path) in enumerate(items):
        try:
            text = Path(path).read_text()  # as read_frame reads it
        except (OSError, UnicodeDecodeError):
            text = None
        table = None if text is None else frame_table(text)
        if table is None:  # outside the fast subset, or bad: read_frame's frame or error
            try:
                f = read_frame(path)
            except DataError as e:
                msg = str(e)
                p = os.fspath(path)
                errors[ts] = (True, msg[len(p) :]) if msg.startswith(p) else (False, msg)
                continue
            table = (
                f.lidar_pose,
                list(f.objects),
                np.array(
                    [
                        (o.x, o.y, o.z, o.length, o.width, o.height, o.yaw)
                        for o in f.objects.values()
                    ],
                    np.float64,
                ).reshape(-1, 7),
                [o.obj_type for o in f.objects.values()],
            )
        lidar_pose, track_ids, frame_boxes, obj_types = table
        pose[r] = lidar_pose
        l2w[r] = x_to_world(lidar_pose)
        counts[r] = len(track_ids)
        tids.extend(track_ids)
        boxes.append(frame_boxes)
        kinds.extend(names.setdefault(t, len(names)) for t in obj_types)
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    try:
        track_ids = np.array(tids, np.int64)
    except OverflowError:  # a track id beyond int64: kept as Python ints
        track_ids = np.array(tids, object)
    return AgentIndex(
        np.array([t for t, _ in items], np.int64),
        pose,
        l2w,
        offsets,
        track_ids,
        np.concatenate(boxes) if boxes else np.zeros((0, 7)),
        np.array(kinds, np.int64),
        list(names),
        errors,
    )


def _can_fork() -> bool:
    return (
        "fork" in multiprocessing.get_all_start_methods()
        and not multiprocessing.current_process().daemon  # e.g. inside a DataLoader worker
    )


def _workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def parse_agents(
    tasks: Sequence[Sequence[tuple[int, str]]],
    workers: int | None = None,
    progress: bool = False,
) -> list[AgentIndex]:
    """:func:`parse_agent` over ``tasks``, in forked processes where that pays off (``workers``:
    default the usable cores, at most 8; 1 = in this process)."""
    n_files = sum(len(t) for t in tasks)
    workers = min(workers or _workers(), 8, len(tasks))
    from tqdm import tqdm

    bar = tqdm(total=n_files, desc="indexing frames", unit="file", disable=not progress)
    out: list[AgentIndex] = []
    try:
        if workers > 1 and n_files >= _PARALLEL_MIN_FILES and _can_fork():
            try:
                ctx = multiprocessing.get_context("fork")
                with ProcessPoolExecutor(workers, mp_context=ctx) as ex:
                    for task, res in zip(tasks, ex.map(parse_agent, tasks), strict=True):
                        out.append(res)
                        bar.update(len(task))
                return out
            except (OSError, RuntimeError, AssertionError):  # no processes here: parse below
                out.clear()
        for task in tasks:
            out.append(parse_agent(task))
            bar.update(len(task))
        return out
    finally:
        bar.close()


# ---------------------------------------------------------------------------------------------
# The cache files

_ARRAYS = (  # (attribute, dtype, shape after the leading count; "n" or "m" rows)
    ("timestamps", "<i8", "n", ()),
    ("lidar_pose", "<f8", "n", (6,)),
    ("lidar_to_world", "<f8", "n", (4, 4)),
    ("offsets", "<i8", "n+1", ()),
    ("track_ids", "<i8", "m", ()),
    ("boxes", "<f8", "m", (7,)),
    ("types", "<i8", "m", ()),
)


def scenario_key(sc: Scenario) -> tuple[str, int]:
    """The SHA-256 key of a scenario's frame YAMLs (relative path, size, mtime_ns; sorted) and
    their newest mtime_ns. Raises OSError if one cannot be stat'ed."""
    entries = []
    newest = 0
    for agent in sc.agents.values():
        a = agent.path.name
        for y in agent.yaml_paths.values():
            st = os.stat(y)
            entries.append(f"{a}/{y.name}\0{st.st_size}\0{st.st_mtime_ns}")
            newest = max(newest, st.st_mtime_ns)
    entries.sort()
    h = hashlib.sha256(f"riskmm index v{INDEX_VERSION}\n".encode())
    h.update("\n".join(entries).encode("utf-8", "surrogateescape"))
    return h.hexdigest(), newest


def user_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "riskmm" / "index"


def cache_paths(sc: Scenario, real: str | None = None) -> list[Path]:
    """Where a scenario's index is looked for, in order: beside the data, in the user cache
    (named after ``real``, the scenario folder's real path)."""
    real = os.path.realpath(sc.path) if real is None else real
    name = hashlib.sha256(real.encode("utf-8", "surrogateescape")).hexdigest()[:32]
    return [Path(sc.path) / CACHE_NAME, user_cache_dir() / f"{name}-v{INDEX_VERSION}.bin"]


def encode(key: str, agents: dict[int, AgentIndex]) -> bytes:
    parts: list[bytes] = []
    meta = []
    for aid, ai in agents.items():
        big = ai.track_ids.dtype == object
        entry = {
            "id": aid,
            "n": len(ai.timestamps),
            "m": len(ai.boxes),
            "type_names": list(ai.type_names),
            "errors": [[ts, p, t] for ts, (p, t) in sorted(ai.errors.items())],
            "big_track_ids": [int(t) for t in ai.track_ids] if big else None,
        }
        meta.append(entry)
        for attr, dt, _, _ in _ARRAYS:
            arr = np.zeros(len(ai.track_ids), np.int64) if big and attr == "track_ids" else None
            arr = getattr(ai, attr) if arr is None else arr
            parts.append(np.ascontiguousarray(arr, dtype=dt).tobytes())
    payload = b"".join(parts)
    header = {
        "version": INDEX_VERSION,
        "key": key,
        "agents": meta,
        "payload_bytes": len(payload),
        "payload_crc32": zlib.crc32(payload),
    }
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-(len(_MAGIC) + 8 + len(head)) % 8)  # the payload 8-byte aligned
    return _MAGIC + len(head).to_bytes(8, "little") + head + payload


def decode(data: bytes, key: str) -> dict[int, AgentIndex] | None:
    """The agents of a cache file's bytes if it is well formed and has ``key``, else None."""
    try:
        if data[: len(_MAGIC)] != _MAGIC:
            return None
        start = len(_MAGIC) + 8
        n_head = int.from_bytes(data[len(_MAGIC) : start], "little")
        header = json.loads(data[start : start + n_head])
        if header.get("version") != INDEX_VERSION or header.get("key") != key:
            return None
        buf = memoryview(data)[start + n_head :]
        if len(buf) != header["payload_bytes"] or zlib.crc32(buf) != header["payload_crc32"]:
            return None
        out: dict[int, AgentIndex] = {}
        pos = 0
        for entry in header["agents"]:
            n, m = int(entry["n"]), int(entry["m"])
            arrays = {}
            for attr, dt, rows, shape in _ARRAYS:
                count = {"n": n, "n+1": n + 1, "m": m}[rows]
                size = count * int(np.prod(shape, dtype=np.int64))
                if pos + 8 * size > len(buf):
                    return None
                arr = np.frombuffer(buf, dt, size, pos) if size else np.zeros(0, dt)
                arrays[attr] = arr.reshape(count, *shape)
                pos += 8 * size
            if entry["big_track_ids"] is not None:
                arrays["track_ids"] = np.array(entry["big_track_ids"], object)
            off = arrays["offsets"]
            names = [str(t) for t in entry["type_names"]]
            types = arrays["types"]
            if (
                off[0] != 0
                or off[-1] != m
                or np.any(np.diff(off) < 0)
                or (m and (types.min() < 0 or types.max() >= len(names)))
            ):
                return None
            errors = {int(ts): (bool(p), str(t)) for ts, p, t in entry["errors"]}
            out[int(entry["id"])] = AgentIndex(type_names=names, errors=errors, **arrays)
        return out if pos == len(buf) else None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError):
        return None


def read_cache(sc: Scenario, key: str, real: str | None = None) -> dict[int, AgentIndex] | None:
    for path in cache_paths(sc, real):
        try:
            data = path.read_bytes()
        except OSError:
            continue
        agents = decode(data, key)
        if agents is not None:
            return agents
    return None


def write_cache(
    sc: Scenario, key: str, agents: dict[int, AgentIndex], real: str | None = None
) -> Path | None:
    """Writes the scenario's index atomically (a temporary file, then ``os.replace``) to the
    first place that takes it (:func:`cache_paths`); None if none does."""
    data = encode(key, agents)
    for path in cache_paths(sc, real):
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{time.monotonic_ns()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as fh:
                fh.write(data)
            os.replace(tmp, path)
            return path
        except OSError:
            try:
                tmp.unlink()
            except OSError:
                pass
    return None


# ---------------------------------------------------------------------------------------------

# The indexes alive in this process, by (scenario real path, key, agent id): datasets over the same
# files (other settings, splits built twice) share them instead of reading them again.
_ALIVE: weakref.WeakValueDictionary[tuple[str, str, int], AgentIndex] = (
    weakref.WeakValueDictionary()
)


def _alive(real: str, key: str, agent_ids) -> dict[int, AgentIndex] | None:
    agents = {aid: _ALIVE.get((real, key, aid)) for aid in agent_ids}
    return None if any(a is None for a in agents.values()) else agents  # type: ignore[return-value]


def index_scenarios(
    scenarios: Sequence[Scenario],
    *,
    cache: bool = True,
    workers: int | None = None,
    progress: bool | None = None,
) -> list[dict[int, AgentIndex]]:
    """The index of each scenario (agent id -> :class:`AgentIndex`, for the agents and YAMLs
    discovery found): read from its cache file where the key matches, else parsed (in parallel
    over agents) and, with ``cache``, written for next time (not if its files changed less than
    :data:`RACY_NS` ago). ``progress``: a progress bar while parsing (None: when 20 or more
    scenarios need it; False: never)."""
    scan_ns = time.time_ns()
    out: list[dict[int, AgentIndex] | None] = []
    keys: list[tuple[str, int] | None] = []
    reals = [os.path.realpath(sc.path) for sc in scenarios]
    for sc, real in zip(scenarios, reals, strict=True):
        try:
            key = scenario_key(sc)
        except OSError:  # a file vanished: parsed below, where its error is reported
            key = None
        keys.append(key)
        agents = None
        if cache and key is not None:
            agents = _alive(real, key[0], sc.agents) or read_cache(sc, key[0], real)
            for aid, ai in (agents or {}).items():
                _ALIVE[(real, key[0], aid)] = ai
        out.append(agents)
    todo = [i for i, agents in enumerate(out) if agents is None]
    tasks = [
        [(ts, os.fspath(p)) for ts, p in agent.yaml_paths.items()]
        for i in todo
        for agent in scenarios[i].agents.values()
    ]
    show = len(todo) >= 20 if progress is None else bool(progress) and len(todo) > 0
    parsed = iter(parse_agents(tasks, workers, progress=show))
    for i in todo:
        sc = scenarios[i]
        agents = {aid: next(parsed) for aid in sc.agents}
        out[i] = agents
        key = keys[i]
        if cache and key is not None and key[1] < scan_ns - RACY_NS:
            write_cache(sc, key[0], agents, reals[i])
            for aid, ai in agents.items():
                _ALIVE[(reals[i], key[0], aid)] = ai
    return out  # type: ignore[return-value]


__all__ = [
    "CACHE_NAME",
    "ENV_VAR",
    "INDEX_VERSION",
    "AgentIndex",
    "cache_enabled",
    "index_scenarios",
    "parse_agent",
]
