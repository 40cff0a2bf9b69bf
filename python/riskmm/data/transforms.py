"""Poses and frame changes (DESIGN §2): world ↔ agent ↔ ego.

A *pose* is V2XPnP's / OpenCOOD's ``[x, y, z, roll, yaw, pitch]`` with the angles in **degrees**
(as stored in the YAML files). A *transform* ``T_a_to_b`` is a ``[4, 4]`` float64 homogeneous
matrix mapping points of frame a into frame b: ``p_b = T_a_to_b @ [p_a, 1]``. ``x_to_world(pose)``
is the agent's ``lidar_to_world``. All numpy, float64 (world coordinates can be large).
"""

from __future__ import annotations

import numpy as np

from riskmm.frames import wrap_angle  # noqa: F401  (re-exported)


def x_to_world(pose) -> np.ndarray:
    """``[4, 4]`` float64 transform of the frame at ``pose`` into the world frame.

    Exactly OpenCOOD's ``transformation_utils.x_to_world(pose, degree_flag=True)``: pose is
    ``[x, y, z, roll, yaw, pitch]`` in metres and degrees, and the rotation is (as written there)

        [[c_p c_y, c_y s_p s_r - s_y c_r, -c_y s_p c_r - s_y s_r],
         [s_y c_p, s_y s_p s_r + c_y c_r, -s_y s_p c_r + c_y s_r],
         [s_p,     -c_p s_r,              c_p c_r]].
    """
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (6,):
        raise ValueError(f"pose: expected [x, y, z, roll, yaw, pitch], got {p.shape[0]} values")
    x, y, z = p[:3]
    roll, yaw, pitch = np.radians(p[3:])
    c_y, s_y = np.cos(yaw), np.sin(yaw)
    c_r, s_r = np.cos(roll), np.sin(roll)
    c_p, s_p = np.cos(pitch), np.sin(pitch)
    m = np.identity(4)
    m[0, 3], m[1, 3], m[2, 3] = x, y, z
    m[0, 0] = c_p * c_y
    m[0, 1] = c_y * s_p * s_r - s_y * c_r
    m[0, 2] = -c_y * s_p * c_r - s_y * s_r
    m[1, 0] = s_y * c_p
    m[1, 1] = s_y * s_p * s_r + c_y * c_r
    m[1, 2] = -s_y * s_p * c_r + c_y * s_r
    m[2, 0] = s_p
    m[2, 1] = -c_p * s_r
    m[2, 2] = c_p * c_r
    return m


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) ``[..., 4, 4]`` (rotation transposed, exact for rigid T)."""
    t = np.asarray(t, dtype=np.float64)
    r = np.swapaxes(t[..., :3, :3], -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = r
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", r, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative(a_to_world: np.ndarray, b_to_world: np.ndarray) -> np.ndarray:
    """``T_a_to_b = inv(T_b_to_world) @ T_a_to_world`` (OpenCOOD's ``x1_to_x2``)."""
    return invert(b_to_world) @ np.asarray(a_to_world, dtype=np.float64)


def transform_points(
    t: np.ndarray, points: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """Applies ``t [4, 4]`` to ``points [..., >=3]`` (extra columns, e.g. intensity, kept).

    ``out``: where to write (may be ``points`` itself: in place); a new array by default.
    """
    t = np.asarray(t)
    pts = np.asarray(points)
    # Column by column in the points' dtype: for float32 clouds this is several times faster
    # than a matmul on the strided [..., :3] view (and uses no BLAS threads in a worker).
    r, o = t[:3, :3].astype(pts.dtype), t[:3, 3].astype(pts.dtype)
    x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
    if out is None:
        out = np.empty_like(pts)
        out[..., 3:] = pts[..., 3:]
    elif np.shares_memory(out, pts):
        x, y, z = x.copy(), y.copy(), z.copy()
    for i in range(3):
        out[..., i] = r[i, 0] * x + r[i, 1] * y + r[i, 2] * z + o[i]
    return out


def yaw_of(t: np.ndarray) -> np.ndarray:
    """Heading of the frame's x axis projected on the ground plane: ``atan2(R[1,0], R[0,0])``."""
    t = np.asarray(t)
    return np.arctan2(t[..., 1, 0], t[..., 0, 0])


def boxes_to_frame(boxes: np.ndarray, frame_to_world: np.ndarray) -> np.ndarray:
    """World boxes ``[N, 7]`` (x, y, z, l, w, h, yaw) → the same boxes in a frame.

    The centre is transformed as a point; the yaw is that of the box's heading vector
    ``(cos yaw, sin yaw, 0)`` rotated into the frame and projected on its ground plane, so roll and
    pitch of the frame are handled without assuming they are zero.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    w2f = invert(frame_to_world)
    out = b.copy()
    out[:, :3] = b[:, :3] @ w2f[:3, :3].T + w2f[:3, 3]
    heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(len(b))], axis=1)
    hf = heading @ w2f[:3, :3].T
    out[:, 6] = np.arctan2(hf[:, 1], hf[:, 0])
    return out


def se2(x, y, yaw) -> np.ndarray:
    """Planar transform(s) ``[..., 4, 4]`` from (x, y, yaw) (z = 0, no roll / pitch)."""
    x, y, yaw = np.broadcast_arrays(
        np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(yaw, np.float64)
    )
    m = np.zeros(x.shape + (4, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1] = c, -s, s, c
    m[..., 2, 2] = m[..., 3, 3] = 1.0
    m[..., 0, 3], m[..., 1, 3] = x, y
    return m


def to_local_xy_yaw(xy_yaw: np.ndarray, origin_xy_yaw: np.ndarray) -> np.ndarray:
    """Planar poses ``[..., 3]`` (x, y, yaw) expressed in the planar frame ``origin [..., 3]``
    (x forward along the origin's yaw, y left). Broadcasts over leading axes."""
    p = np.asarray(xy_yaw, dtype=np.float64)
    o = np.asarray(origin_xy_yaw, dtype=np.float64)
    dx, dy = p[..., 0] - o[..., 0], p[..., 1] - o[..., 1]
    c, s = np.cos(o[..., 2]), np.sin(o[..., 2])
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(p[..., 2] - o[..., 2])], -1)
