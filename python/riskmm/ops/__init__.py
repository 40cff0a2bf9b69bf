"""Fast ops as torch functions. CPU tensors run in Rust (``riskmm._core``); tensors on other
devices run the pure-torch twins (same results). Contracts: DESIGN §3."""

from riskmm.ops.geometry import (
    box_iou_bev,
    box_iou_bev_torch,
    boxes_overlap,
    boxes_overlap_torch,
    nms_bev,
    time_to_collision,
)
from riskmm.ops.lidar import raycast_lidar, uniform_beams
from riskmm.ops.mpc import mpc_failures, mpc_solve, mpc_solve_torch
from riskmm.ops.voxel import (
    grid_size,
    pillar_point_features,
    pillar_point_features_torch,
    pillar_segments,
    pillar_segments_torch,
    point_features_dynamic,
    point_features_dynamic_torch,
    voxelize,
    voxelize_batch,
    voxelize_dynamic,
    voxelize_dynamic_batch,
    voxelize_dynamic_packed,
    voxelize_dynamic_torch,
    voxelize_torch,
)

__all__ = [
    "box_iou_bev",
    "box_iou_bev_torch",
    "boxes_overlap",
    "boxes_overlap_torch",
    "nms_bev",
    "time_to_collision",
    "grid_size",
    "mpc_failures",
    "mpc_solve",
    "mpc_solve_torch",
    "pillar_point_features",
    "pillar_point_features_torch",
    "pillar_segments",
    "pillar_segments_torch",
    "point_features_dynamic",
    "point_features_dynamic_torch",
    "raycast_lidar",
    "uniform_beams",
    "voxelize",
    "voxelize_batch",
    "voxelize_dynamic",
    "voxelize_dynamic_batch",
    "voxelize_dynamic_packed",
    "voxelize_dynamic_torch",
    "voxelize_torch",
]
