"""Type stub of the compiled module ``riskmm._core`` (crates/riskmm_core/src/python/).

Use the ops through ``riskmm.ops``, which validates inputs and wraps them for torch.
"""

import numpy as np
import numpy.typing as npt

__version__: str

def voxelize(
    points: npt.NDArray[np.float32],
    voxel_size: tuple[float, float, float],
    pc_range: tuple[float, float, float, float, float, float],
    max_points: int,
    max_voxels: int,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int32], npt.NDArray[np.int32]]: ...
def voxelize_batch(
    clouds: list[npt.NDArray[np.float32]],
    voxel_size: tuple[float, float, float],
    pc_range: tuple[float, float, float, float, float, float],
    max_points: int,
    max_voxels: int,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int32], npt.NDArray[np.int32]]: ...
def pillar_point_features(
    voxels: npt.NDArray[np.float32],
    num_points: npt.NDArray[np.int32],
    coords: npt.NDArray[np.int32],
    voxel_size: tuple[float, float, float],
    pc_range: tuple[float, float, float, float, float, float],
) -> npt.NDArray[np.float32]: ...
def voxelize_dynamic(
    points: npt.NDArray[np.float32],
    voxel_size: tuple[float, float, float],
    pc_range: tuple[float, float, float, float, float, float],
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int64]]: ...
def voxelize_dynamic_batch(
    clouds: list[npt.NDArray[np.float32]],
    voxel_size: tuple[float, float, float],
    pc_range: tuple[float, float, float, float, float, float],
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int64]]: ...
def pillar_segments(
    point_voxel: npt.NDArray[np.int64], num_voxels: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]: ...
def point_features_dynamic(
    points: npt.NDArray[np.float32],
    point_voxel: npt.NDArray[np.int64],
    coords: npt.NDArray[np.int32],
    voxel_size: tuple[float, float, float],
    pc_range: tuple[float, float, float, float, float, float],
) -> npt.NDArray[np.float32]: ...
def num_threads() -> int: ...

# ---- geometry ----
def box_iou_bev(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], aligned: bool
) -> npt.NDArray[np.float64]: ...
def boxes_overlap(
    a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], aligned: bool
) -> npt.NDArray[np.bool_]: ...
def nms_bev(
    boxes: npt.NDArray[np.float64], scores: npt.NDArray[np.float64], iou_threshold: float
) -> npt.NDArray[np.int64]: ...
def time_to_collision(
    ego: npt.NDArray[np.float64],
    ego_size: npt.NDArray[np.float64],
    agents: npt.NDArray[np.float64],
    agent_size: npt.NDArray[np.float64],
    valid: npt.NDArray[np.bool_],
    dt: float,
    horizon: float,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
def raycast_lidar(
    sensor_to_world: npt.NDArray[np.float64],
    beam_elevations: npt.NDArray[np.float64],
    num_azimuths: int,
    max_range: float,
    boxes: npt.NDArray[np.float32],
    reflectivity: npt.NDArray[np.float32] | None,
    min_range: float,
    ground_z: float | None,
    ground_reflectivity: float,
    range_noise: float,
    seed: int,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int32]]: ...

# ---- the sample builder's LiDAR stage ---- (crates/riskmm_core/src/points.rs; riskmm.data._points)
def move_and_crop(
    clouds: list[npt.NDArray[np.float32]],
    moves: list[npt.NDArray[np.float64] | None],
    cloud_ids: list[int],
    lo: tuple[float, float, float],
    hi: tuple[float, float, float],
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]: ...

# ---- mpc ---- (crates/riskmm_core/src/mpc; validated and wrapped by riskmm.ops.mpc)
# Inputs, X, U and gradients are float32 (mpc_solve_f32) or float64 (mpc_solve_f64); `status` is
# uint8 (STATUS_*). The solver state the backward pass reuses stays in Rust, in the returned
# MpcFactorization.

class MpcFactorization:
    """The state one ``mpc_solve_*`` call leaves for its backward pass (opaque, immutable)."""

    def backward(
        self,
        grad_x: npt.NDArray[np.float32] | npt.NDArray[np.float64] | None,
        grad_u: npt.NDArray[np.float32] | npt.NDArray[np.float64] | None,
    ) -> tuple[npt.NDArray[np.float32] | npt.NDArray[np.float64] | npt.NDArray[np.uint8], ...]:
        """(dx0, dQ, dR, dg, dh, dv_ref, dwheelbase, adjoint_failed [B] uint8) in the forward's
        dtype; None is a zero gradient; problems whose status is not OK (or whose adjoint fails)
        get exactly zero gradients."""

def mpc_solve_f32(
    x0: npt.NDArray[np.float32],
    q: npt.NDArray[np.float32],
    r: npt.NDArray[np.float32],
    g: npt.NDArray[np.float32],
    h: npt.NDArray[np.float32],
    v_ref: npt.NDArray[np.float32],
    wheelbase: npt.NDArray[np.float32],
    dt: float,
    v_max: npt.NDArray[np.float32] | None,
    u_min: npt.NDArray[np.float32] | None,
    u_max: npt.NDArray[np.float32] | None,
    max_iter: int,
) -> tuple[
    npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.uint8], MpcFactorization
]: ...
def mpc_solve_f64(
    x0: npt.NDArray[np.float64],
    q: npt.NDArray[np.float64],
    r: npt.NDArray[np.float64],
    g: npt.NDArray[np.float64],
    h: npt.NDArray[np.float64],
    v_ref: npt.NDArray[np.float64],
    wheelbase: npt.NDArray[np.float64],
    dt: float,
    v_max: npt.NDArray[np.float64] | None,
    u_min: npt.NDArray[np.float64] | None,
    u_max: npt.NDArray[np.float64] | None,
    max_iter: int,
) -> tuple[
    npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.uint8], MpcFactorization
]: ...
