"""The LiDAR stage of the sample builder in one Rust call (``riskmm._core.move_and_crop``,
crates/riskmm_core/src/points.rs): a sample's clouds moved, cropped to the voxel grid and
concatenated, bit for bit what the numpy code it replaced computed (``tests/test_points_op.py``
keeps that code as the reference)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from riskmm import _core


def move_and_crop(
    clouds: Sequence[np.ndarray],
    moves: Sequence[np.ndarray | None],
    cloud_ids: Sequence[int],
    lo: Sequence[float],
    hi: Sequence[float],
) -> tuple[np.ndarray, np.ndarray]:
    """The kept points of every cloud, concatenated, and the cloud id of each.

    Args:
        clouds: ``[N_b, 4]`` float32 (x, y, z, intensity) per cloud (not modified).
        moves: per cloud a ``[4, 4]`` float64 rigid transform applied to x, y, z in float32
            (``r = move[:3, :3].astype(float32)``, ``o = move[:3, 3].astype(float32)``,
            ``x' = ((r00·x + r01·y) + r02·z) + o0``, each operation rounded), or None (unmoved).
        cloud_ids: the id of each cloud.
        lo, hi: the crop box (x, y, z), bounds included, compared in float32.

    Returns:
        ``points [K, 4]`` float32, the points with a finite intensity and moved x, y, z inside
        the box (NaN is outside), in input order; ``point_cloud [K]`` int64 their clouds' ids.
        Raises TypeError / ValueError naming the argument for a wrong dtype, shape or length.
    """
    return _core.move_and_crop(
        list(clouds), list(moves), list(cloud_ids), _xyz("lo", lo), _xyz("hi", hi)
    )


def _xyz(name: str, v: Sequence[float]) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)  # float32 values convert exactly
    if a.shape != (3,):
        raise ValueError(f"{name}: expected 3 values (x, y, z), got {a.size}")
    return (float(a[0]), float(a[1]), float(a[2]))
