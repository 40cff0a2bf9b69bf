"""Per-process caches shared by a scene's samples: its map's segments and its lane graph.

Both come from one load of the map file (:func:`_vector_map`), keyed by the file's identity (real
path, size, mtime), so scenarios sharing a map file, datasets of several splits and every sample
of a scene load it once per process (forked workers inherit what the parent loaded). A bad file
raises :class:`DataError` and is not cached."""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

from riskmm.data.raster import MapSegments, map_segments
from riskmm.data.route import LaneGraph
from riskmm.data.vector_map import VectorMap, iter_polylines, load_vector_map

_CACHE_SIZE = 64
_FILE_CACHE: OrderedDict[tuple, VectorMap] = OrderedDict()  # file identity -> the map
_MAP_CACHE: OrderedDict[tuple, MapSegments] = OrderedDict()  # + segment settings -> segments
_LANE_CACHE: OrderedDict[tuple, LaneGraph] = OrderedDict()  # file identity -> lane graph


def _identity(path: str | os.PathLike) -> tuple:
    p = Path(os.fspath(path)).resolve()
    try:
        st = p.stat()
        return (os.fspath(p), st.st_size, st.st_mtime_ns)
    except OSError:
        return (os.fspath(p), None, None)


def _remember(cache: OrderedDict, key: tuple, value):
    cache[key] = value
    if len(cache) > _CACHE_SIZE:
        cache.popitem(last=False)
    return value


def _vector_map(path: str | os.PathLike) -> VectorMap:
    key = _identity(path)
    if key in _FILE_CACHE:
        _FILE_CACHE.move_to_end(key)
        return _FILE_CACHE[key]
    return _remember(_FILE_CACHE, key, load_vector_map(path))


def load_scene_map(path: str | os.PathLike, n_waypoints: int, spacing: float) -> MapSegments:
    """A scenario's vector map as world-frame segments (``raster.map_segments``), cached per
    process by the file's identity and the settings (module docstring)."""
    key = (*_identity(path), n_waypoints, float(spacing))
    if key in _MAP_CACHE:
        _MAP_CACHE.move_to_end(key)
        return _MAP_CACHE[key]
    segs = map_segments(iter_polylines(_vector_map(path)), n_waypoints, spacing)
    return _remember(_MAP_CACHE, key, segs)


def load_lane_graph(path: str | os.PathLike | None) -> LaneGraph:
    """A scenario's vector map as a :class:`riskmm.data.route.LaneGraph` (the routes of the
    planner's vehicles), cached per process like :func:`load_scene_map`; None: an empty graph."""
    if path is None:
        return LaneGraph(None)
    key = _identity(path)
    if key in _LANE_CACHE:
        _LANE_CACHE.move_to_end(key)
        return _LANE_CACHE[key]
    return _remember(_LANE_CACHE, key, LaneGraph(_vector_map(path)))


def clear() -> None:
    """Empties every cache of this module (tests)."""
    for c in (_FILE_CACHE, _MAP_CACHE, _LANE_CACHE):
        c.clear()


__all__ = ["clear", "load_lane_graph", "load_scene_map"]
