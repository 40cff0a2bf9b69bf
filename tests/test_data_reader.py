"""The V2XPnP-Seq reader (DESIGN §5) on tiny files written here by hand, in the dataset's layout:
YAML frames, ASCII / binary / binary_compressed PCD, .bin clouds and a map pickle made by a stand-in
of the original map package."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import pickle
import pickletools
import struct
import sys
import types
import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from riskmm.data import (
    COMM_RANGE,
    DataError,
    VectorMap,
    agents_in_range,
    class_of,
    discover,
    is_key_frame,
    load_frames,
    load_vector_map,
    read_frame,
    read_points,
    save_vector_map,
    write_frame,
    write_points,
    x_to_world,
)
from riskmm.data import Crosswalk as DCrosswalk
from riskmm.data import Lane as DLane
from riskmm.data import RoadLine as DRoadLine
from riskmm.data.transforms import boxes_to_frame, invert, relative, transform_points, yaw_of
from riskmm.data.vector_map import ORIGINAL_MODULE, iter_polylines
from riskmm.data.vector_map import DynamicState as DDynamicState
from riskmm.data.vector_map import TrafficSignalLaneState as DLaneState
from riskmm.data.vector_map import WalkButton as DWalkButton

FRAME_YAML = """\
ego_speed: 3.2
lidar_pose: [10.5, -4.0, 1.9, 1.5, 30.0, -2.0]
vehicles:
  101:
    angle: [0.0, 90.0, 0.0]
    center: [0.1, -0.2, 0.75]
    extent: [2.25, 0.95, 0.75]
    location: [20.0, 5.0, 0.1]
    obj_type: Car
  -7:
    angle: [1.0, -45.0, 2.0]
    extent: [6.0, 1.5, 1.8]
    location: [-3.0, 2.5, 1e-1]
    obj_type: Bus
  33:
    angle: [0, 180, 0]
    center: [0, 0, 0]
    extent: [0.3, 0.3, 0.9]
    location: [1, 2, 3]
    obj_type: Pedestrian
"""


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def hand_x_to_world(x, y, z, roll, yaw, pitch):
    """OpenCOOD's x_to_world written from elementary rotations: T · Rz(yaw) · Ry(−pitch) · Rx(−roll)
    (CARLA's left-handed pitch / roll signs), angles in degrees."""
    r = _rz(math.radians(yaw)) @ _ry(-math.radians(pitch)) @ _rx(-math.radians(roll))
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = (x, y, z)
    return m


# ---------------------------------------------------------------------------------------------
# Frames


def test_read_frame_exact_boxes_and_pose(tmp_path):
    p = tmp_path / "000005.yaml"
    p.write_text(FRAME_YAML)
    f = read_frame(p)
    np.testing.assert_allclose(
        f.lidar_to_world, hand_x_to_world(10.5, -4.0, 1.9, 1.5, 30.0, -2.0), atol=1e-12
    )
    assert sorted(f.objects) == [-7, 33, 101]
    car = f.objects[101]
    assert (car.x, car.y, car.z) == pytest.approx((20.1, 4.8, 0.85))
    assert (car.length, car.width, car.height) == pytest.approx((4.5, 1.9, 1.5))
    assert car.yaw == pytest.approx(math.pi / 2)
    assert (car.category, car.obj_type) == ("vehicle", "Car")
    bus = f.objects[-7]
    assert (bus.x, bus.y, bus.z) == pytest.approx((-3.0, 2.5, 0.1))  # no center: zero offset
    assert (bus.length, bus.width, bus.height) == pytest.approx((12.0, 3.0, 3.6))
    assert bus.yaw == pytest.approx(-math.pi / 4)
    assert bus.category == "truck"
    assert f.objects[33].category == "pedestrian"
    assert f.objects[33].yaw == pytest.approx(math.pi)
    np.testing.assert_allclose(f.objects[101].box(), [20.1, 4.8, 0.85, 4.5, 1.9, 1.5, math.pi / 2])


def test_x_to_world_hand_cases():
    # yaw 90°: x axis -> world y, y axis -> world -x.
    np.testing.assert_allclose(
        x_to_world([1, 2, 3, 0, 90, 0]),
        [[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]],
        atol=1e-15,
    )
    # pitch 90° alone (OpenCOOD / CARLA sign): the x axis points up.
    m = x_to_world([0, 0, 0, 0, 0, 90])
    np.testing.assert_allclose(m[:3, 0], [0, 0, 1], atol=1e-15)
    # roll 90° alone: the y axis points down (CARLA's left-handed roll).
    m = x_to_world([0, 0, 0, 90, 0, 0])
    np.testing.assert_allclose(m[:3, 1], [0, 0, -1], atol=1e-15)
    with pytest.raises(ValueError, match="pose"):
        x_to_world([1, 2, 3])


@given(
    st.lists(st.floats(-200, 200), min_size=3, max_size=3),
    st.lists(st.floats(-180, 180), min_size=3, max_size=3),
)
def test_x_to_world_matches_elementary_rotations(xyz, angles):
    roll, yaw, pitch = angles
    np.testing.assert_allclose(
        x_to_world([*xyz, roll, yaw, pitch]), hand_x_to_world(*xyz, roll, yaw, pitch), atol=1e-12
    )


def test_class_grouping():
    for t in ("Car", "PoliceCar", "LongVehicle"):
        assert class_of(t) == "vehicle"
    for t in ("Truck", "Van", "Bus", "ConcreteTruck", "TrashCan"):
        assert class_of(t) == "truck"
    for t in ("Pedestrian", "Cyclist", "Scooter", "Motorcycle", ""):
        assert class_of(t) == "pedestrian"


# ---------------------------------------------------------------------------------------------
# Point clouds

PTS = np.array(
    [[1.5, -2.25, 0.125, 0.5], [-30.0, 12.0, -1.75, 0.0], [0.0, 0.0, 0.0, 1.0]], dtype=np.float32
)


def _pcd_header(n: int, data: str) -> str:
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
        "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )


def test_read_points_all_formats(tmp_path):
    ascii_p = tmp_path / "a.pcd"
    ascii_p.write_text(
        _pcd_header(len(PTS), "ascii")
        + "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in PTS)
    )
    bin_pcd = tmp_path / "b.pcd"
    bin_pcd.write_bytes(
        _pcd_header(len(PTS), "binary").encode() + b"".join(struct.pack("<4f", *r) for r in PTS)
    )
    raw = tmp_path / "c.bin"
    raw.write_bytes(b"".join(struct.pack("<4f", *r) for r in PTS))
    from pypcd4 import Encoding, PointCloud

    comp = tmp_path / "d.pcd"
    PointCloud.from_xyzi_points(PTS).save(comp, encoding=Encoding.BINARY_COMPRESSED)
    for p in (ascii_p, bin_pcd, raw, comp):
        got = read_points(p)
        assert got.dtype == np.float32 and got.shape == (3, 4), p
        np.testing.assert_array_equal(got, PTS)


@pytest.mark.parametrize(
    "name, encoding",
    [("a.pcd", "ascii"), ("b.pcd", "binary"), ("c.pcd", "binary_compressed"), ("d.bin", "")],
)
def test_write_points_round_trip(tmp_path, name, encoding):
    write_points(tmp_path / name, PTS, encoding or "binary")
    np.testing.assert_array_equal(read_points(tmp_path / name), PTS)


def test_write_frame_round_trip(tmp_path):
    obj = {"location": [1.0, 2.0, 0.5], "angle": [0.0, 30.0, 0.0], "extent": [2.0, 1.0, 0.7]}
    write_frame(tmp_path / "f.yaml", [1, 2, 3, 0, 45, 0], {5: {**obj, "obj_type": "Van"}})
    f = read_frame(tmp_path / "f.yaml")
    np.testing.assert_allclose(f.lidar_to_world, hand_x_to_world(1, 2, 3, 0, 45, 0), atol=1e-12)
    o = f.objects[5]
    assert (o.x, o.length, o.yaw, o.category) == (1.0, 4.0, pytest.approx(math.pi / 6), "truck")


def test_read_points_without_intensity_reads_zero(tmp_path):
    p = tmp_path / "xyz.pcd"
    p.write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2 3\n"
    )
    np.testing.assert_array_equal(read_points(p), [[1, 2, 3, 0]])


def test_bad_points_name_the_file(tmp_path):
    with pytest.raises(DataError, match="missing.pcd"):
        read_points(tmp_path / "missing.pcd")
    junk = tmp_path / "junk.pcd"
    junk.write_bytes(b"\x00\xffnot a pcd at all\n")
    with pytest.raises(DataError, match="junk.pcd"):
        read_points(junk)
    trunc = tmp_path / "trunc.pcd"
    trunc.write_bytes(_pcd_header(3, "binary").encode() + b"\x00" * 10)
    with pytest.raises(DataError, match="trunc.pcd"):
        read_points(trunc)
    odd = tmp_path / "odd.bin"
    odd.write_bytes(b"\x00" * 20)  # 5 float32, not a multiple of 4
    with pytest.raises(DataError, match="odd.bin"):
        read_points(odd)
    other = tmp_path / "x.ply"
    other.write_bytes(b"ply")
    with pytest.raises(DataError, match="x.ply"):
        read_points(other)


def test_truncated_pcd_raises_naming_the_file(tmp_path):
    """Fewer points than the header's POINTS (= WIDTH x HEIGHT) is an error, in every encoding."""
    body = b"".join(struct.pack("<4f", *r) for r in PTS)
    cut = tmp_path / "cut.pcd"  # binary, the last point cut short by 4 bytes
    cut.write_bytes(_pcd_header(3, "binary").encode() + body[:-4])
    whole = tmp_path / "whole.pcd"  # ... one point short but whole rows
    whole.write_bytes(_pcd_header(3, "binary").encode() + body[:32])
    lines = tmp_path / "lines.pcd"  # ascii, a line missing
    lines.write_text(
        _pcd_header(3, "ascii")
        + "".join(" ".join(repr(float(v)) for v in r) + "\n" for r in PTS[:2])
    )
    mismatch = tmp_path / "mismatch.pcd"  # POINTS disagrees with WIDTH x HEIGHT
    mismatch.write_bytes(_pcd_header(3, "binary").replace("POINTS 3", "POINTS 2").encode() + body)
    for p in (cut, whole, lines, mismatch):
        with pytest.raises(DataError, match=p.name):
            read_points(p)
    # Extra bytes after the promised points are ignored; the promised ones are read exactly.
    extra = tmp_path / "extra.pcd"
    extra.write_bytes(_pcd_header(3, "binary").encode() + body + b"\x00" * 7)
    np.testing.assert_array_equal(read_points(extra), PTS)


def test_binary_pcd_with_other_field_layouts(tmp_path):
    """The direct binary reader: any field order, other types and extra fields (the x y z and
    intensity columns are picked by name and cast to float32), as pypcd4 reads them."""
    p = tmp_path / "mixed.pcd"
    head = (
        "VERSION 0.7\nFIELDS intensity ring x y z t\nSIZE 1 2 8 8 8 4\nTYPE U U F F F F\n"
        "COUNT 1 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA binary\n"
    )
    rows = [(7, 3, 1.5, -2.25, 0.125, 0.5), (0, 1, -30.0, 12.0, -1.75, 0.0), (255, 0, 0, 0, 0, 1)]
    p.write_bytes(head.encode() + b"".join(struct.pack("<BHdddf", *r) for r in rows))
    want = np.array([[r[2], r[3], r[4], r[0]] for r in rows], np.float32)
    np.testing.assert_array_equal(read_points(p), want)
    from pypcd4 import PointCloud

    pc = PointCloud.from_path(p)
    np.testing.assert_array_equal(pc.numpy(("x", "y", "z", "intensity")).astype(np.float32), want)


_ONE = (
    "lidar_pose: [0,0,0,0,0,0]\nvehicles:\n  %s: {location: [0,0,0], angle: [0,0,0], extent: %s}\n"
)


def test_bad_yaml_names_the_file(tmp_path):
    with pytest.raises(DataError, match="000000.yaml"):
        read_frame(tmp_path / "000000.yaml")
    cases = {
        "broken.yaml": "lidar_pose: [1, 2\nvehicles: {",
        "nopose.yaml": "vehicles: {}\n",
        "shortpose.yaml": "lidar_pose: [1, 2, 3]\n",
        "list.yaml": "- 1\n- 2\n",
        "noextent.yaml": "lidar_pose: [0,0,0,0,0,0]\nvehicles:\n  1: {location: [0,0,0]}\n",
        "nan.yaml": "lidar_pose: [0,0,0,0,.nan,0]\n",
        "floatid.yaml": _ONE % ("1.7", "[1,1,1]"),
        "strid.yaml": _ONE % ("'1'", "[1,1,1]"),
        "zeroext.yaml": _ONE % ("1", "[1,0,1]"),
        "negext.yaml": _ONE % ("1", "[-1,1,1]"),
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(DataError, match=name):
            read_frame(tmp_path / name)


# ---------------------------------------------------------------------------------------------
# Vector maps

# A hand-written copy of V2XPnP's public opencood/data_utils/datasets/map/map_types.py (the
# classes and fields exactly), compiled into a stand-in module registered under its real name.
MAP_TYPES_SOURCE = """
import dataclasses
from enum import IntEnum
from typing import List, Union

@dataclasses.dataclass
class MapPoint:
    x: float
    y: float
    z: float

@dataclasses.dataclass
class TrafficSignalLaneState:
    lane: int
    state: str

@dataclasses.dataclass
class DynamicState:
    timestamp_seconds: float
    lane_states: List[TrafficSignalLaneState]

class LaneType(IntEnum):
    Unknown = 0
    Driving = 1
    Sidewalk = 2
    Shoulder = 3
    ParkingLane = 4

@dataclasses.dataclass
class WalkButton:
    position: MapPoint
    id: int

@dataclasses.dataclass
class Lane:
    road_id: int
    lane_id: int
    type: LaneType
    polyline: List[MapPoint]
    entry_lanes: List[str]
    exit_lanes: List[str]
    boundary: List[MapPoint]

@dataclasses.dataclass
class Crosswalk:
    polygon: List[MapPoint]
    id: int

@dataclasses.dataclass
class RoadLine:
    id: int
    type: str
    polyline: List[MapPoint]

@dataclasses.dataclass
class Map:
    map_features: List[Union[Lane, Crosswalk, RoadLine, WalkButton]]
    dynamic_states: List[DynamicState] = None

# not in the original module: a kind the reader does not know, to test that it is skipped
@dataclasses.dataclass
class StopSign:
    id: int
    position: MapPoint
"""


@contextlib.contextmanager
def original_package():
    """Registers the copy of the original map module (and its parent packages) in sys.modules."""
    names = ["opencood", "opencood.data_utils", "opencood.data_utils.datasets"]
    names += ["opencood.data_utils.datasets.map", ORIGINAL_MODULE]
    saved = {n: sys.modules.get(n) for n in names}
    mods = {n: types.ModuleType(n) for n in names}
    sys.modules.update(mods)
    try:
        exec(compile(MAP_TYPES_SOURCE, "map_types.py", "exec"), mods[ORIGINAL_MODULE].__dict__)
        yield mods[ORIGINAL_MODULE]
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


def _original_map(mt):
    """A map as V2XPnP's data would hold it: two lanes naming each other and a lane outside the
    map, a sidewalk lane, a crosswalk, a road line, a walk button, a traffic-light state."""
    pts = lambda *xyz: [mt.MapPoint(float(x), float(y), float(z)) for x, y, z in xyz]  # noqa: E731
    lane = mt.Lane(
        road_id=12,
        lane_id=-1,
        type=mt.LaneType.Driving,
        polyline=pts((0, 0, 0.5), (10, 0, 0.5), (20, 1, 0.5)),
        entry_lanes=["7_-1", "junction 3"],  # not in this map / not a road_lane name
        exit_lanes=["13_1"],
        boundary=pts((0, 1.75, 0), (20, 2.75, 0)),
    )
    lane2 = mt.Lane(13, 1, mt.LaneType.Driving, pts((20, 1, 0), (30, 1, 0)), ["12_-1"], [], [])
    walk = mt.Lane(13, 3, mt.LaneType.Sidewalk, pts((20, 5, 0), (30, 5, 0)), [], [], pts(
        (20, 6, 0), (30, 6, 0)))  # fmt: skip
    cw = mt.Crosswalk(pts((1, 1, 0), (2, 1, 0), (2, 3, 0), (1, 3, 0)), 9)
    rl = mt.RoadLine(11, "SolidSolid", pts((0, -2, 0), (9, -2, 0)))
    button = mt.WalkButton(mt.MapPoint(3.0, 3.0, 1.0), 14)
    states = [mt.DynamicState(0.5, [mt.TrafficSignalLaneState(12, "LANE_STATE_GO")])]
    return mt.Map([lane, lane2, walk, cw, rl, button], states)


def _expected_vector_map():
    return VectorMap(
        lanes=[
            DLane(12, -1, np.array([[0, 0, 0.5], [10, 0, 0.5], [20, 1, 0.5]]), 1,
                  ["7_-1", "junction 3"], ["13_1"], np.array([[0, 1.75, 0], [20, 2.75, 0]])),
            DLane(13, 1, np.array([[20.0, 1, 0], [30, 1, 0]]), 1, ["12_-1"], []),
            DLane(13, 3, np.array([[20.0, 5, 0], [30, 5, 0]]), 2, [], [],
                  np.array([[20.0, 6, 0], [30, 6, 0]])),
        ],
        crosswalks=[DCrosswalk(9, np.array([[1.0, 1, 0], [2, 1, 0], [2, 3, 0], [1, 3, 0]]))],
        road_lines=[DRoadLine(11, np.array([[0.0, -2, 0], [9, -2, 0]]), "SolidSolid")],
        walk_buttons=[DWalkButton(14, np.array([3.0, 3.0, 1.0]))],
        dynamic_states=[DDynamicState(0.5, [DLaneState(12, "LANE_STATE_GO")])],
    )  # fmt: skip


def assert_same_vector_map(a: VectorMap, b: VectorMap):
    def same(x, y):
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.shape == y.shape and x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
        elif isinstance(x, list):
            assert isinstance(y, list) and len(x) == len(y)
            for u, v in zip(x, y, strict=True):
                same(u, v)
        elif dataclasses.is_dataclass(x):
            assert type(x) is type(y)
            for f in dataclasses.fields(x):
                same(getattr(x, f.name), getattr(y, f.name))
        else:
            assert type(x) is type(y) and x == y, (x, y)

    same(a, b)


def assert_same_original(x, y):
    """Equal and of the same types all the way down (dataclass == alone would let 1 == 1.0)."""
    assert type(x) is type(y), (type(x), type(y))
    if dataclasses.is_dataclass(x):
        for f in dataclasses.fields(x):
            assert_same_original(getattr(x, f.name), getattr(y, f.name))
    elif isinstance(x, list):
        assert len(x) == len(y)
        for u, v in zip(x, y, strict=True):
            assert_same_original(u, v)
    else:
        assert x == y, (x, y)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_load_map_pickled_by_the_original_dataclasses(tmp_path, protocol):
    with original_package() as mt:
        data = pickle.dumps(_original_map(mt), protocol=protocol)
    assert ORIGINAL_MODULE not in sys.modules  # the loader must not need it
    p = tmp_path / "map.pkl"
    p.write_bytes(data)
    vm = load_vector_map(p)
    assert_same_vector_map(vm, _expected_vector_map())
    assert vm.skipped == 0 and vm.duplicate_keys == 0
    # Lanes by (road_id, lane_id); entry / exit names resolved where they name a lane of the map.
    assert vm.lane(13, 1) is vm.lanes[1] and vm.lane(13, 2) is None
    assert vm.resolve("13_1") is vm.lanes[1] and vm.resolve("12_-1") is vm.lanes[0]
    assert vm.resolve("7_-1") is None and vm.resolve("junction 3") is None  # kept opaque
    assert vm.successors(vm.lanes[0]) == [vm.lanes[1]]
    assert vm.predecessors(vm.lanes[0]) == [] and vm.predecessors(vm.lanes[1]) == [vm.lanes[0]]
    # The map's polylines as V2XPnP uses them: centre lines, boundaries of driving lanes only.
    kinds = [cls for _, cls in iter_polylines(vm)]
    assert kinds == [0, 1, 0, 0, 2, 3]


def test_original_map_top_level_variants(tmp_path):
    """A bare feature list or a dict of lists (no Map) reads the same; unknown kinds are
    skipped and counted."""
    with original_package() as mt:
        m = _original_map(mt)
        stop = mt.StopSign(3, mt.MapPoint(0.0, 0.0, 0.0))
        cases = {
            "list.pkl": pickle.dumps([*m.map_features, stop]),
            "dict.pkl": pickle.dumps({"lanes": m.map_features[:3], "other": m.map_features[3:]}),
        }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        vm = load_vector_map(tmp_path / name)
        want = _expected_vector_map()
        want.dynamic_states, want.skipped = None, int(name == "list.pkl")  # the stop sign
        assert_same_vector_map(vm, want)


def test_save_map_is_the_original_format_both_ways(tmp_path):
    """save_vector_map writes what the original dataclasses pickle: a plain pickle.load with them
    gives the same Map (types included), the bytes equal pickle.dumps of that Map, and the reader
    gives back the VectorMap it was written from."""
    vm = _expected_vector_map()
    p = tmp_path / "map.pkl"
    save_vector_map(vm, p)
    data = p.read_bytes()
    strings = {arg for op, arg, _ in pickletools.genops(data) if isinstance(arg, str)}
    assert ORIGINAL_MODULE in strings and not any("riskmm" in s for s in strings)
    with original_package() as mt:
        loaded = pickle.loads(data)
        want = _original_map(mt)
        assert type(loaded) is mt.Map and loaded == want
        assert_same_original(loaded, want)
        assert loaded.map_features[0].type is mt.LaneType.Driving
        assert data == pickle.dumps(want, protocol=4)  # byte for byte
    assert_same_vector_map(load_vector_map(p), vm)
    save_vector_map(vm, tmp_path / "again.pkl")
    assert (tmp_path / "again.pkl").read_bytes() == data  # deterministic
    # A map without traffic lights writes Map(..., dynamic_states=None), the dataclass default.
    bare = VectorMap(lanes=vm.lanes[:1])
    save_vector_map(bare, tmp_path / "bare.pkl")
    with original_package() as mt:
        m = pickle.loads((tmp_path / "bare.pkl").read_bytes())
        assert m.dynamic_states is None and len(m.map_features) == 1
    assert load_vector_map(tmp_path / "bare.pkl").dynamic_states is None


def test_save_map_checks_its_input(tmp_path):
    with pytest.raises(TypeError, match="vmap"):
        save_vector_map([], tmp_path / "x.pkl")
    bad = VectorMap(lanes=[DLane(1, -1, np.zeros((2, 2)))])
    with pytest.raises(ValueError, match="lane 1_-1 polyline"):
        save_vector_map(bad, tmp_path / "x.pkl")
    with pytest.raises(ValueError, match="type"):
        save_vector_map(VectorMap(lanes=[DLane(1, -1, np.zeros((2, 3)), 7)]), tmp_path / "x.pkl")
    assert not (tmp_path / "x.pkl").exists()


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_foreign_pickle_class_refused(tmp_path):
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps([_Evil()]))
    with pytest.raises(DataError, match=r"evil\.pkl.*(posix|nt|os)\.system"):
        load_vector_map(p)
    import collections

    q = tmp_path / "counter.pkl"
    q.write_bytes(pickle.dumps(collections.Counter("ab")))
    with pytest.raises(DataError, match="counter.pkl.*Counter"):
        load_vector_map(q)


def test_bad_map_names_the_file(tmp_path):
    with pytest.raises(DataError, match="nomap.pkl"):
        load_vector_map(tmp_path / "nomap.pkl")
    bad = tmp_path / "trunc.pkl"
    bad.write_bytes(pickle.dumps([1, 2, 3])[:-3])
    with pytest.raises(DataError, match="trunc.pkl"):
        load_vector_map(bad)
    with original_package() as mt:
        text = pickle.dumps([mt.Lane(1, 1, 1, [["a", "b"]], [], [], [])])
        float_id = pickle.dumps([mt.Lane(1.5, 1, 1, [], [], [], [])])
    for name, data, msg in [
        ("text.pkl", text, "not numeric"),
        ("float_id.pkl", float_id, "road_id"),
    ]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(DataError, match=f"{name}.*{msg}"):
            load_vector_map(tmp_path / name)


def test_lane_without_keys_is_refused(tmp_path):
    """The format before issue 8 (``Lane(id, ...)``, int links) is not V2XPnP's: a clear error."""

    class Lane:  # pickled under the original module's name, without road_id / lane_id
        pass

    Lane.__module__, Lane.__qualname__ = ORIGINAL_MODULE, "Lane"
    with original_package() as mt:
        mt.Lane = Lane
        old = Lane()
        old.__dict__.update(id=3, type=1, polyline=[], entry_lanes=[1], exit_lanes=[2])
        data = pickle.dumps([old])
    (tmp_path / "old.pkl").write_bytes(data)
    with pytest.raises(DataError, match="old.pkl.*road_id"):
        load_vector_map(tmp_path / "old.pkl")


def test_vector_map_keys_and_duplicates():
    a = DLane(1, -1, np.zeros((2, 3)), exit_lanes=["2_-1", "1_-1"])
    b = DLane(2, -1, np.ones((2, 3)), entry_lanes=["1_-1"])
    dup = DLane(1, -1, np.full((2, 3), 5.0))
    vm = VectorMap(lanes=[a, b, dup])
    assert vm.duplicate_keys == 1 and len(vm.lanes) == 3  # geometry kept, first holds the key
    assert vm.lane(1, -1) is a and vm.successors(a) == [b, a] and a.name == "1_-1"
    assert VectorMap(lanes={(1, -1): a}).lanes == [a]
    vm.lanes.remove(a)
    vm.reindex()
    assert vm.lane(1, -1) is dup and vm.duplicate_keys == 0


# ---------------------------------------------------------------------------------------------
# Discovery


def _frame_text(pose):
    return f"lidar_pose: {list(pose)}\nvehicles: {{}}\n"


def _write_agent(d, timestamps, pose=(0, 0, 0, 0, 0, 0), lidar=".pcd"):
    d.mkdir(parents=True, exist_ok=True)
    for ts in timestamps:
        (d / f"{ts:06d}.yaml").write_text(_frame_text(pose))
        if lidar:
            (d / f"{ts:06d}{lidar}").write_bytes(PTS.tobytes() if lidar == ".bin" else b"")


def test_discovery_layout(tmp_path):
    root = tmp_path
    _write_agent(root / "train" / "s1" / "1", range(0, 12))
    _write_agent(root / "train" / "s1" / "2", [0, 5, 10], lidar=".bin")
    _write_agent(root / "train" / "s1" / "-1", [0, 5])
    (root / "train" / "s1" / "notes").mkdir()  # not an agent
    (root / "train" / "s1" / "map.pkl").write_bytes(b"")
    _write_agent(root / "test" / "s9" / "1", [5])
    (root / "maps").mkdir()
    (root / "maps" / "s9.pkl").write_bytes(b"")
    scen = discover(root)
    assert [(s.split, s.name) for s in scen] == [("train", "s1"), ("test", "s9")]
    s1 = scen[0]
    assert sorted(s1.agents) == [-1, 1, 2]
    assert s1.cav_ids == [1, 2]
    assert s1.agents[-1].is_cav is False
    assert s1.key_frames(1) == [0, 5, 10]
    assert s1.agents[2].lidar_paths[5].suffix == ".bin"
    assert s1.map_path == root / "train" / "s1" / "map.pkl"
    assert scen[1].map_path == root / "maps" / "s9.pkl"
    assert [s.name for s in discover(root, "test")] == ["s9"]
    with pytest.raises(DataError, match="validate"):
        discover(root, ["validate"])
    with pytest.raises(DataError, match="nowhere"):
        discover(root / "nowhere")
    assert [is_key_frame(t) for t in (0, 3, 5, 10, 11)] == [True, False, True, True, False]


def test_discovery_missing_lidar_and_skip_bad(tmp_path):
    _write_agent(tmp_path / "train" / "s" / "1", [0, 5, 10])
    (tmp_path / "train" / "s" / "1" / "000005.pcd").unlink()
    with pytest.raises(DataError, match="000005.yaml"):
        discover(tmp_path)
    with pytest.warns(UserWarning, match=r"skipped 1 .*000005"):
        scen = discover(tmp_path, skip_bad=True)
    assert scen[0].agents[1].timestamps == [0, 10]


def test_load_frames_skip_bad_counts(tmp_path):
    _write_agent(tmp_path / "train" / "s" / "1", [0, 5, 10])
    _write_agent(tmp_path / "train" / "s" / "2", [0, 5])
    (tmp_path / "train" / "s" / "1" / "000005.yaml").write_text("lidar_pose: [1, 2")
    (tmp_path / "train" / "s" / "2" / "000000.yaml").write_text("vehicles: {}")
    (scen,) = discover(tmp_path)
    with pytest.raises(DataError, match="1/000005.yaml"):
        load_frames(scen)
    bad: list[str] = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        frames = load_frames(scen, skip_bad=True, bad=bad)
    assert len(bad) == 2
    assert sorted(frames[1]) == [0, 10] and sorted(frames[2]) == [5]


def test_agents_in_range():
    pos = {1: np.array([0.0, 0.0, 2.0]), 2: np.array([30.0, 40.0, 0.0]), -1: np.array([30.0, 40.1])}
    pos[3] = np.array([-10.0, 5.0])
    assert agents_in_range(pos, 1) == [1, 2, 3]  # exactly 50 m is in range
    assert agents_in_range(pos, 1, radius=20.0) == [1, 3]
    assert agents_in_range(pos, 2) == [2, -1, 1]
    assert COMM_RANGE == 50.0
    with pytest.raises(ValueError, match="ego_id"):
        agents_in_range(pos, 7)


# ---------------------------------------------------------------------------------------------
# Transforms

POSE = st.tuples(
    st.floats(-500, 500), st.floats(-500, 500), st.floats(-5, 5),
    st.floats(-10, 10), st.floats(-180, 180), st.floats(-10, 10),
)  # fmt: skip


@given(POSE, POSE, st.lists(st.floats(-100, 100), min_size=3, max_size=3))
def test_world_agent_ego_round_trip(agent_pose, ego_pose, point):
    a2w, e2w = x_to_world(agent_pose), x_to_world(ego_pose)
    p_world = np.array([[*point, 0.7]])
    p_agent = transform_points(invert(a2w), p_world)
    p_ego_via_agent = transform_points(relative(a2w, e2w), p_agent)
    p_ego = transform_points(np.linalg.inv(e2w), p_world)
    np.testing.assert_allclose(p_ego_via_agent, p_ego, atol=1e-8)
    np.testing.assert_allclose(transform_points(e2w, p_ego), p_world, atol=1e-8)
    np.testing.assert_allclose(invert(a2w) @ a2w, np.eye(4), atol=1e-12)
    assert p_ego[0, 3] == 0.7  # extra columns untouched


@given(POSE, st.floats(-math.pi, math.pi))
def test_boxes_to_frame_round_trip(pose, yaw):
    flat = list(pose)
    flat[3] = flat[5] = 0.0  # planar frames: yaw of a box is exactly relative
    f2w = x_to_world(flat)
    box = np.array([[12.0, -3.0, 0.5, 4.0, 2.0, 1.5, yaw]])
    local = boxes_to_frame(box, f2w)
    d = (local[0, 6] - (yaw - yaw_of(f2w)) + math.pi) % (2 * math.pi) - math.pi
    assert abs(d) < 1e-9
    back = boxes_to_frame(local, invert(f2w))
    np.testing.assert_allclose(back[0, :6], box[0, :6], atol=1e-8)
    assert abs((back[0, 6] - yaw + math.pi) % (2 * math.pi) - math.pi) < 1e-9


def test_refused_pickle_runs_nothing(tmp_path, capfd):
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(DataError):
        load_vector_map(p)
    assert "pwned" not in capfd.readouterr().out
