"""Oriented boxes in bird's-eye view (DESIGN §3): rotated IoU, overlap, rotated NMS and the
time to collision of a planned ego trajectory against agent boxes.

A box is a row ``(x, y, length, width, yaw)``: centre in metres, full extents along the box's
own heading (x) and lateral (y) axes, yaw in radians counter-clockwise from the frame's x axis
(the ego LiDAR frame in this package). Boxes are closed sets: boxes that only touch *overlap*
(:func:`boxes_overlap` is True) but have IoU 0; a zero length or width is a segment / point with
area 0 (IoU 0 against anything). float32 and float64 inputs are accepted (numpy arrays or torch
tensors); everything is computed in float64 and returned as a torch tensor of the promoted input
dtype, on the input device.

CPU tensors run in Rust (``riskmm._core``: exact convex clipping for the IoU, the separating-axis
test for overlap, parry2d's shape cast for time to collision; GIL released, rayon inside, cheap
bounding-circle culling before any exact test). Tensors on other devices run the pure-torch twins
:func:`box_iou_bev_torch` / :func:`boxes_overlap_torch` (same results up to float rounding);
:func:`nms_bev` and :func:`time_to_collision` are post-processing / evaluation ops without a GPU
twin: they copy to the CPU and return on the input device.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import torch

from riskmm import _core
from riskmm.errors import NonFiniteError
from riskmm.ops._checks import as_tensor, check_dtype, check_finite, check_ndim

_FLOATS = (torch.float32, torch.float64)


def _check_boxes(x: object, name: str) -> torch.Tensor:
    t = as_tensor(x, name)
    check_dtype(t, name, *_FLOATS)
    check_ndim(t, name, 2, "[K, 5] (x, y, length, width, yaw)")
    if t.shape[1] != 5:
        raise ValueError(
            f"{name}: expected shape [K, 5] (x, y, length, width, yaw), got {tuple(t.shape)}"
        )
    check_finite(t, name)
    if bool((t[:, 2:4] < 0).any()):
        raise ValueError(f"{name}: length and width must be >= 0")
    return t


def _np64(t: torch.Tensor) -> np.ndarray:
    return t.detach().to("cpu", torch.float64).contiguous().numpy()


def _pair(a: object, b: object, aligned: bool) -> tuple[torch.Tensor, torch.Tensor, torch.dtype]:
    ta, tb = _check_boxes(a, "a"), _check_boxes(b, "b")
    if ta.device != tb.device:
        raise ValueError(f"b: is on {tb.device}, a on {ta.device}")
    if aligned and ta.shape[0] != tb.shape[0]:
        raise ValueError(
            f"b: aligned=True needs as many boxes as a ({ta.shape[0]}), got {tb.shape[0]}"
        )
    return ta, tb, torch.promote_types(ta.dtype, tb.dtype)


def box_iou_bev(a: torch.Tensor, b: torch.Tensor, *, aligned: bool = False) -> torch.Tensor:
    """Rotated-rectangle IoU in bird's-eye view.

    Args:
        a: ``[N, 5]`` boxes (x, y, length, width, yaw), metres / radians, float32 or float64.
        b: ``[M, 5]`` boxes in the same frame.
        aligned: if True, ``N == M`` and the result is the ``[N]`` IoU of ``a[i]`` with ``b[i]``.

    Returns:
        ``[N, M]`` (or ``[N]``) IoU = area(a ∩ b) / area(a ∪ b) in [0, 1], exact up to float64
        rounding; 0 where the union has zero area. Dtype: the promoted input dtype.
    """
    ta, tb, dtype = _pair(a, b, aligned)
    if ta.device.type != "cpu":
        return box_iou_bev_torch(ta, tb, aligned=aligned)
    out = _core.box_iou_bev(_np64(ta), _np64(tb), bool(aligned))
    return torch.from_numpy(out).to(dtype)


def boxes_overlap(a: torch.Tensor, b: torch.Tensor, *, aligned: bool = False) -> torch.Tensor:
    """Whether the (closed) boxes share at least one point; touching edges or corners count.

    Args / shapes as :func:`box_iou_bev`. Returns ``[N, M]`` (or ``[N]``) bool.
    """
    ta, tb, _ = _pair(a, b, aligned)
    if ta.device.type != "cpu":
        return boxes_overlap_torch(ta, tb, aligned=aligned)
    return torch.from_numpy(_core.boxes_overlap(_np64(ta), _np64(tb), bool(aligned)))


def nms_bev(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Rotated non-maximum suppression on :func:`box_iou_bev`.

    Visits the boxes by decreasing score (equal scores: lower index first) and keeps a box unless
    its IoU with an already kept box is ``> iou_threshold`` (as ``torchvision.ops.nms``).

    Args:
        boxes: ``[N, 5]`` (x, y, length, width, yaw).
        scores: ``[N]`` float, no NaN.
        iou_threshold: suppression threshold.

    Returns:
        ``[K]`` int64 indices of the kept boxes, by decreasing score, on the device of ``boxes``.
    """
    tb = _check_boxes(boxes, "boxes")
    ts = as_tensor(scores, "scores")
    check_dtype(ts, "scores", torch.float16, torch.bfloat16, *_FLOATS)
    check_ndim(ts, "scores", 1, "[N]")
    if ts.shape[0] != tb.shape[0]:
        raise ValueError(f"scores: expected {tb.shape[0]} scores (one per box), got {ts.shape[0]}")
    if bool(torch.isnan(ts).any()):
        raise ValueError("scores: contains NaN")
    if isinstance(iou_threshold, bool) or not isinstance(iou_threshold, numbers.Real):
        raise TypeError(f"iou_threshold: expected a float, got {type(iou_threshold).__name__}")
    if not math.isfinite(float(iou_threshold)):
        raise ValueError(f"iou_threshold: must be finite, got {iou_threshold}")
    kept = _core.nms_bev(_np64(tb), _np64(ts), float(iou_threshold))
    return torch.from_numpy(kept).to(tb.device)


def time_to_collision(
    ego: torch.Tensor,
    ego_size: torch.Tensor,
    agents: torch.Tensor,
    agent_size: torch.Tensor,
    valid: torch.Tensor,
    *,
    dt: float = 0.5,
    horizon: float = 0.9,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Time to collision of the planned ego boxes against agent boxes (DESIGN §3).

    Velocities are finite differences ``vel_k = (p_{k+1} - p_k) / dt``, the last step repeating
    the previous one, for the ego and the agents alike; an agent needs steps k and k+1 valid, else
    its velocity at k is 0. For each step ``k >= 1`` and valid agent j, ``ttc[b, j, k]`` is the
    earliest ``tau in [0, horizon]`` (seconds) at which the ego box at ``(p_k + vel_k tau,
    yaw_k)`` touches agent j's box at ``(q_jk + vel_jk tau, yaw_jk)`` (linear motion, no rotation;
    0 if they already overlap, touching included; ``+inf`` if they never touch), from parry2d's
    shape cast. ``ttc`` is ``+inf`` at k = 0 and wherever the agent is invalid. The overlap test
    behind ``ttc = 0`` is exact; the shape cast has parry's contact tolerance, so boxes whose gap
    stays below about 1e-8 m may be reported as touching (a finite ``ttc``): the times are exact
    up to that tolerance (and GJK's rounding, ~1e-9 s here).
    ``lateral[b, j, k] = |(q_jk - p_k) . (-sin yaw_k, cos yaw_k)|`` (metres, the offset across the
    ego heading) is the formula on the given poses at every entry, also where ``valid`` is False
    (NaN there if the padding is NaN).

    Args:
        ego: ``[B, T, 3]`` planned ego poses (x, y, yaw), step 0 = now, finite.
        ego_size: ``[B, 2]`` (length, width) of the ego, >= 0.
        agents: ``[B, N, T, 3]`` agent poses (x, y, yaw); may be non-finite where not valid.
        agent_size: ``[B, N, 2]`` (length, width), >= 0.
        valid: ``[B, N, T]`` bool.
        dt: step length in seconds, a finite real > 0 (else ``TypeError`` / ``ValueError``).
        horizon: longest time to collision looked for, seconds, a finite real >= 0.

    Returns:
        ``(ttc [B, N, T], lateral [B, N, T])`` in the promoted float dtype of the pose/size inputs,
        on the device of ``ego``.
    """
    # Values (NaN, negative sizes) are checked by the Rust core, with the same messages.
    te, tes, ta, tas, tv = check_ttc_inputs(ego, ego_size, agents, agent_size, valid, values=False)
    dt_f, hz_f = _real(dt, "dt"), _real(horizon, "horizon")
    if dt_f <= 0:
        raise ValueError(f"dt: must be > 0, got {dt}")
    if hz_f < 0:
        raise ValueError(f"horizon: must be >= 0, got {horizon}")
    dtype = torch.promote_types(
        torch.promote_types(te.dtype, tes.dtype), torch.promote_types(ta.dtype, tas.dtype)
    )
    ttc, lateral = _core.time_to_collision(
        _np64(te),
        _np64(tes),
        _np64(ta),
        _np64(tas),
        tv.detach().to("cpu").contiguous().numpy(),
        dt_f,
        hz_f,
    )
    dev = te.device
    return torch.from_numpy(ttc).to(dev, dtype), torch.from_numpy(lateral).to(dev, dtype)


def check_ttc_inputs(
    ego: object,
    ego_size: object,
    agents: object,
    agent_size: object,
    valid: object,
    *,
    values: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validates the inputs of :func:`time_to_collision` (shapes and dtypes; with ``values`` also
    finite poses where they matter and sizes >= 0) and returns them as tensors."""
    te = as_tensor(ego, "ego")
    tes = as_tensor(ego_size, "ego_size")
    ta = as_tensor(agents, "agents")
    tas = as_tensor(agent_size, "agent_size")
    tv = as_tensor(valid, "valid")
    for t, name in ((te, "ego"), (tes, "ego_size"), (ta, "agents"), (tas, "agent_size")):
        check_dtype(t, name, *_FLOATS)
    check_dtype(tv, "valid", torch.bool)
    check_ndim(te, "ego", 3, "[B, T, 3]")
    if te.shape[2] != 3:
        raise ValueError(f"ego: expected shape [B, T, 3] (x, y, yaw), got {tuple(te.shape)}")
    b, t = te.shape[0], te.shape[1]
    check_ndim(ta, "agents", 4, f"[{b}, N, {t}, 3]")
    n = ta.shape[1]
    want = {
        "ego_size": (tes, (b, 2), "[B, 2]"),
        "agents": (ta, (b, n, t, 3), "[B, N, T, 3]"),
        "agent_size": (tas, (b, n, 2), "[B, N, 2]"),
        "valid": (tv, (b, n, t), "[B, N, T]"),
    }
    for name, (x, shape, doc) in want.items():
        if tuple(x.shape) != shape:
            raise ValueError(f"{name}: expected shape {doc} = {list(shape)}, got {tuple(x.shape)}")
    if not values:
        return te, tes, ta, tas, tv
    check_finite(te, "ego")
    for x, name in ((tes, "ego_size"), (tas, "agent_size")):
        check_finite(x, name)
        if bool((x < 0).any()):
            raise ValueError(f"{name}: sizes must be >= 0")
    if bool((~torch.isfinite(ta) & tv[..., None]).any()):
        raise NonFiniteError("agents: contains NaN or inf at a step marked valid")
    return te, tes, ta, tas, tv


def _real(x: object, name: str) -> float:
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise TypeError(f"{name}: expected a float, got {type(x).__name__}")
    if not math.isfinite(float(x)):
        raise ValueError(f"{name}: must be finite, got {x}")
    return float(x)


# ---------------------------------------------------------------------------------------------
# pure-torch twins (any device)
# ---------------------------------------------------------------------------------------------

# Pairs per chunk in the twins: bounds the [chunk, 24, 2] candidate-vertex buffers.
_TWIN_CHUNK = 1 << 18
# Tolerances of the twin, all relative so that results do not depend on the unit of length (a
# pair of 1e-6 m boxes must give the IoU a pair of 1 m boxes gives):
# - point-in-box slack: _REL_SLACK times the pair's size scale (largest extent), plus
#   _ROUND_SLACK times the coordinates' magnitude for the rounding of the world-frame corners,
#   so that corners lying on the other box's boundary are kept despite the rounding of sin / cos;
# - edge-edge crossings: edges count as parallel when |sin(angle)| <= _PARALLEL, and the crossing
#   parameters (dimensionless) get a slack of _PARAM_SLACK.
_REL_SLACK = 1e-9
_ROUND_SLACK = 8 * float(np.finfo(np.float64).eps)
_PARALLEL = 1e-12
_PARAM_SLACK = 1e-12


def _corners(t: torch.Tensor) -> torch.Tensor:
    """``[K, 5]`` boxes → ``[K, 4, 2]`` corners, counter-clockwise."""
    c, s = torch.cos(t[:, 4]), torch.sin(t[:, 4])
    hl, hw = t[:, 2] / 2, t[:, 3] / 2
    sx = t.new_tensor([1.0, -1.0, -1.0, 1.0])
    sy = t.new_tensor([1.0, 1.0, -1.0, -1.0])
    lx, ly = sx[None] * hl[:, None], sy[None] * hw[:, None]  # [K, 4] in the box frame
    x = t[:, 0:1] + lx * c[:, None] - ly * s[:, None]
    y = t[:, 1:2] + lx * s[:, None] + ly * c[:, None]
    return torch.stack([x, y], -1)


def _inside(p: torch.Tensor, box: torch.Tensor, slack: torch.Tensor) -> torch.Tensor:
    """Points ``p [K, P, 2]`` inside (or within ``slack [K]`` metres of) boxes ``box [K, 5]`` →
    ``[K, P]`` bool."""
    d = p - box[:, None, :2]
    c, s = torch.cos(box[:, 4:5]), torch.sin(box[:, 4:5])
    u = d[..., 0] * c + d[..., 1] * s
    v = -d[..., 0] * s + d[..., 1] * c
    tol = slack[:, None]
    return (u.abs() <= box[:, 2:3] / 2 + tol) & (v.abs() <= box[:, 3:4] / 2 + tol)


def _iou_aligned_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of aligned pairs ``[K, 5]``: the intersection polygon's vertices are the corners of
    each box inside the other plus the edge-edge crossings; sorted by angle about their mean
    they form the convex intersection, whose shoelace area gives the IoU."""
    ca, cb = _corners(a), _corners(b)  # [K, 4, 2]
    scale = torch.maximum(a[:, 2:4].amax(1), b[:, 2:4].amax(1))  # [K] metres
    coords = torch.maximum(a[:, :2].abs().amax(1), b[:, :2].abs().amax(1))
    slack = _REL_SLACK * scale + _ROUND_SLACK * coords
    in_a = _inside(ca, b, slack)
    in_b = _inside(cb, a, slack)
    # Edge crossings: edges P_i -> P_{i+1} of a against Q_j -> Q_{j+1} of b.
    p, r = ca[:, :, None, :], (ca.roll(-1, 1) - ca)[:, :, None, :]  # [K, 4, 1, 2]
    q, sv = cb[:, None, :, :], (cb.roll(-1, 1) - cb)[:, None, :, :]  # [K, 1, 4, 2]

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    den = cross(r, sv)  # [K, 4, 4] = |r| |s| sin(angle)
    qp = q - p
    ok = den.abs() > _PARALLEL * r.norm(dim=-1) * sv.norm(dim=-1)
    safe = torch.where(ok, den, torch.ones_like(den))
    tt, uu = cross(qp, sv) / safe, cross(qp, r) / safe
    lo, hi = -_PARAM_SLACK, 1 + _PARAM_SLACK
    ok = ok & (tt >= lo) & (tt <= hi) & (uu >= lo) & (uu <= hi)
    cross_pts = (p + tt[..., None] * r).reshape(-1, 16, 2)
    pts = torch.cat([ca, cb, cross_pts], 1)  # [K, 24, 2]
    mask = torch.cat([in_a, in_b, ok.reshape(-1, 16)], 1)  # [K, 24]
    cnt = mask.sum(1)
    w = mask.to(pts.dtype)[..., None]
    centre = (pts * w).sum(1) / cnt.clamp(min=1)[:, None].to(pts.dtype)
    rel = pts - centre[:, None]
    ang = torch.atan2(rel[..., 1], rel[..., 0])
    ang = torch.where(mask, ang, torch.full_like(ang, 10.0))  # invalid vertices sort last
    order = ang.argsort(1)
    rel = rel.gather(1, order[..., None].expand(-1, -1, 2))
    smask = mask.gather(1, order)
    # Invalid vertices repeat the first vertex, so they add zero-length edges to the shoelace.
    rel = torch.where(smask[..., None], rel, rel[:, :1])
    inter = 0.5 * cross(rel, rel.roll(-1, 1)).sum(1).abs()
    inter = torch.where(cnt >= 3, inter, torch.zeros_like(inter))
    area_a, area_b = a[:, 2] * a[:, 3], b[:, 2] * b[:, 3]
    inter = torch.minimum(inter, torch.minimum(area_a, area_b))
    union = area_a + area_b - inter
    iou = torch.where(union > 0, inter / union.clamp(min=1e-300), torch.zeros_like(inter))
    return iou.clamp(0, 1)


def _overlap_aligned_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Separating-axis test of aligned pairs ``[K, 5]`` (strict separation, closed boxes)."""
    d = b[:, :2] - a[:, :2]
    ua = torch.stack([torch.cos(a[:, 4]), torch.sin(a[:, 4])], -1)
    ub = torch.stack([torch.cos(b[:, 4]), torch.sin(b[:, 4])], -1)
    va, vb = torch.stack([-ua[:, 1], ua[:, 0]], -1), torch.stack([-ub[:, 1], ub[:, 0]], -1)
    ha, wa, hb, wb = a[:, 2] / 2, a[:, 3] / 2, b[:, 2] / 2, b[:, 3] / 2
    sep = torch.zeros(a.shape[0], dtype=torch.bool, device=a.device)
    for axis in (ua, va, ub, vb):
        reach_a = ha * (ua * axis).sum(-1).abs() + wa * (va * axis).sum(-1).abs()
        reach_b = hb * (ub * axis).sum(-1).abs() + wb * (vb * axis).sum(-1).abs()
        sep |= (d * axis).sum(-1).abs() > reach_a + reach_b
    return ~sep


def _pairwise_torch(a, b, aligned, fn, out_dtype):
    if aligned:
        return fn(a, b).to(out_dtype)
    n, m = a.shape[0], b.shape[0]
    out = torch.empty((n, m), dtype=out_dtype, device=a.device)
    if n * m == 0:
        return out
    rows = max(1, _TWIN_CHUNK // m)
    for i in range(0, n, rows):
        ai = a[i : i + rows]
        k = ai.shape[0]
        flat = fn(
            ai[:, None].expand(k, m, 5).reshape(-1, 5), b[None].expand(k, m, 5).reshape(-1, 5)
        )
        out[i : i + k] = flat.reshape(k, m).to(out_dtype)
    return out


def box_iou_bev_torch(a: torch.Tensor, b: torch.Tensor, *, aligned: bool = False) -> torch.Tensor:
    """Pure-torch twin of :func:`box_iou_bev` (any device, float64 inside, not differentiated).

    Its tolerances are relative to the boxes' size (and, for rounding, to their coordinates), so
    tiny and huge boxes get the same relative accuracy as metre-sized ones."""
    ta, tb, dtype = _pair(a, b, aligned)
    a64, b64 = ta.detach().to(torch.float64), tb.detach().to(torch.float64)
    return _pairwise_torch(a64, b64, aligned, _iou_aligned_torch, dtype)


def boxes_overlap_torch(a: torch.Tensor, b: torch.Tensor, *, aligned: bool = False) -> torch.Tensor:
    """Pure-torch twin of :func:`boxes_overlap` (any device)."""
    ta, tb, _ = _pair(a, b, aligned)
    a64, b64 = ta.detach().to(torch.float64), tb.detach().to(torch.float64)
    return _pairwise_torch(a64, b64, aligned, _overlap_aligned_torch, torch.bool)
