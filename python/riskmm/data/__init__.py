"""Data: the V2XPnP-Seq reader (DESIGN §5), vector maps, transforms, rasterisation and the
training-sample builder. This file is a plain list of re-exports (one block per module)."""
# ruff: noqa: F401

from riskmm.data.batching import collate, make_loader
from riskmm.data.frame_io import Frame, Object, class_of, read_frame, write_frame
from riskmm.data.points_io import read_points, write_points
from riskmm.data.raster import BevGrid, gather_cell_map, occupancy_flow, rasterize_boxes
from riskmm.data.sample import SampleConfig, V2XSampleDataset
from riskmm.data.scene_cache import load_scene_map
from riskmm.data.synth import SynthConfig, generate_dataset
from riskmm.data.toy import toy_batch
from riskmm.data.transforms import invert, relative, transform_points, x_to_world, yaw_of
from riskmm.data.v2xpnp import (
    CLASS_NAMES,
    COMM_RANGE,
    KEY_FRAME_STEP,
    Agent,
    Scenario,
    agents_in_range,
    discover,
    is_key_frame,
    load_frames,
)
from riskmm.data.vector_map import (
    Crosswalk,
    DataError,
    DynamicState,
    Lane,
    RoadLine,
    TrafficSignalLaneState,
    VectorMap,
    WalkButton,
    iter_polylines,
    load_vector_map,
    save_vector_map,
)
