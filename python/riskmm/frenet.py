"""Curvilinear (Frenet) coordinates along a sampled path, in torch: ``(s, l, φ)`` (arc length
along the path, signed lateral offset to its left, heading relative to its tangent) to and from
``(x, y, yaw)`` in the path's frame.

A path is ``[N, P, 3]`` (x, y, tangent yaw) sampled every ``spacing`` m from s = 0, as a sample's
``veh_route`` (``riskmm.data.route``). Between samples the position and the tangent are
interpolated linearly (the heading the short way round); before s = 0 and past the last sample the
path continues straight along its first / last segment with its first / last tangent. Everything
is differentiable in ``s``, ``l`` and ``φ`` (piecewise linear in s), batched over N paths and any
number K of points per path, on any device.
"""

from __future__ import annotations

import math

import torch


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(a.sin(), a.cos())


def path_pose(path: torch.Tensor, s: torch.Tensor, spacing: float) -> torch.Tensor:
    """``path [N, P, 3]``, arc lengths ``s [N, K]`` -> ``[N, K, 3]`` (x, y, yaw) on the path (module
    docstring; P ≥ 2)."""
    n, p = path.shape[:2]
    if p < 2:
        raise ValueError(f"path: needs at least 2 points, got {p}")
    u = s / spacing
    i = u.detach().floor().clamp(0, p - 2).long()  # [N, K]
    f = u - i.to(u.dtype)  # < 0 before the start, > 1 past the end: straight extrapolation
    idx = i[..., None].expand(-1, -1, 3)
    a = torch.gather(path, 1, idx)
    b = torch.gather(path, 1, idx + 1)
    xy = a[..., :2] + f[..., None] * (b[..., :2] - a[..., :2])
    dyaw = _wrap(b[..., 2] - a[..., 2])
    yaw = a[..., 2] + f.clamp(0.0, 1.0) * dyaw
    return torch.cat([xy, yaw[..., None]], -1)


def frenet_to_cartesian(
    path: torch.Tensor, s: torch.Tensor, lat: torch.Tensor, phi: torch.Tensor, spacing: float
) -> torch.Tensor:
    """``(s, l, φ) [N, K]`` along ``path [N, P, 3]`` -> ``[N, K, 3]`` (x, y, yaw): the path's
    point at ``s`` moved ``lat`` along its left normal, heading = tangent + ``φ``."""
    base = path_pose(path, s, spacing)
    yaw = base[..., 2]
    x = base[..., 0] - lat * yaw.sin()
    y = base[..., 1] + lat * yaw.cos()
    return torch.stack([x, y, yaw + phi], -1)


def cartesian_to_frenet(
    path: torch.Tensor, pose: torch.Tensor, spacing: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Poses ``[N, K, 3]`` (x, y, yaw) -> ``(s, l, φ)`` each ``[N, K]``: the projection onto the
    nearest segment of ``path [N, P, 3]`` (its first / last segment extended, so a point before
    the start or past the end gets s < 0 or s > the path's length), φ wrapped to (−π, π]."""
    a = path[:, None, :-1, :2]  # [N, 1, P-1, 2]
    d = path[:, None, 1:, :2] - a
    q = pose[:, :, None, :2]  # [N, K, 1, 2]
    dd = d.square().sum(-1).clamp(min=1e-12)
    t = ((q - a) * d).sum(-1) / dd  # [N, K, P-1]
    p = path.shape[1]
    lo = torch.zeros_like(t)
    hi = torch.ones_like(t)
    lo[..., 0] = -math.inf  # the first segment extends backwards, the last forwards
    hi[..., p - 2] = math.inf
    t = torch.maximum(torch.minimum(t, hi), lo)
    foot = a + t[..., None] * d
    dist = (q - foot).square().sum(-1)
    j = dist.argmin(-1)  # [N, K]
    tj = torch.gather(t, 2, j[..., None])[..., 0]
    s = (j.to(t.dtype) + tj) * spacing
    base = path_pose(path, s, spacing)
    rel = pose[..., :2] - base[..., :2]
    yaw = base[..., 2]
    lat = -rel[..., 0] * yaw.sin() + rel[..., 1] * yaw.cos()
    return s, lat, _wrap(pose[..., 2] - yaw)


__all__ = ["cartesian_to_frenet", "frenet_to_cartesian", "path_pose"]
