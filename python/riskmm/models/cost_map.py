"""The planner's cost map (paper Sec. III-C): an MLP decodes each vehicle's risk feature F_r into
Z [N, T, 14], the weights of its MPC at every control step (Eq. 9; ``riskmm.ops.mpc_solve``).

Per step k the 14 numbers are, in order:

* ``Z[..., 0:4]`` -> ``Q_k = diag(softplus(z) + q_floor)`` over the state ``[s, v, l, φ]``
  (m, m/s, m, rad): Q ⪰ 0 for any input.
* ``Z[..., 4:8]`` -> ``R_k = M Mᵀ + r_floor·I`` over the control ``[a, δ]`` (m/s², rad), with
  ``M = [[z4, z5], [z6, z7]]`` squashed elementwise by ``m·tanh(z / m)`` (``m = M_MAX``). Every
  symmetric R with ``r_floor·I ⪯ R`` and bounded entries is reached (M Mᵀ covers the PSD
  matrices), and ``λ_min(R) ≥ r_floor`` for ANY input, ±inf included; the squash bounds
  ``λ_max(R) ≤ 2·M_MAX² + r_floor``, so the float32 rounding of the entries (≈ 1e-5) stays far
  below the smallest allowed eigenvalue (r_floor ≥ 1e-3 in the shipped configs): R stays
  numerically positive definite too, not only in exact arithmetic.
* ``Z[..., 8:12]`` -> ``g_k`` (state, linear), ``Z[..., 12:14]`` -> ``h_k`` (control, linear),
  unsquashed.

Initialisation: the last layer starts small (weights × INIT_GAIN) around a bias that gives a
nearly free problem (Q ≈ diag(1e-4, 1e-3, 0.1, 0.1), R ≈ diag(1, 4), g = h = 0). Its optimum
keeps the controls near 0, i.e. the untrained planner extrapolates each vehicle's current speed and
heading (constant velocity) with a weak pull to its lane (l, φ → 0).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from riskmm.models.islands import float32_island

M_MAX = 10.0  # bound on |M_ij| of R = M Mᵀ + r_floor·I (so λ_max(R) ≤ 200 + r_floor)
INIT_GAIN = 0.01
N_PARAMS = 14  # 4 Q diagonal, 4 R, 4 g, 2 h (paper: M = 14)


def _softplus_inv(y: float) -> float:
    return y + math.log(-math.expm1(-y))


# Initial bias of one step's 14 parameters (module docstring).
_INIT_Q = (1e-4, 1e-3, 0.1, 0.1)  # s, v, l, φ
_INIT_M = (1.0, 0.0, 0.0, 2.0)  # R = M Mᵀ ≈ diag(1, 4)
# Residual parametrisation: the targets start at constant velocity, so the tracking weights can
# start large enough that a learned offset moves the plan (with 1e-4 on s it would not).
_INIT_Q_RESIDUAL = (0.1, 0.1, 0.1, 0.1)


def q_from_params(z: torch.Tensor, q_floor: float = 0.0) -> torch.Tensor:
    """``z [..., 4] -> Q [..., 4, 4]`` diagonal, ``softplus(z) + q_floor``."""
    return torch.diag_embed(nn.functional.softplus(z) + q_floor)


def r_from_params(z: torch.Tensor, r_floor: float) -> torch.Tensor:
    """``z [..., 4] -> R [..., 2, 2] = M Mᵀ + r_floor·I``, ``M = M_MAX·tanh(z / M_MAX)`` as 2×2
    (row-major). Symmetric positive definite with ``λ_min ≥ r_floor`` for any input."""
    m = (M_MAX * torch.tanh(z / M_MAX)).unflatten(-1, (2, 2))
    eye = torch.eye(2, dtype=z.dtype, device=z.device)
    r = m @ m.transpose(-1, -2) + r_floor * eye
    return 0.5 * (r + r.transpose(-1, -2))  # exactly symmetric after rounding


class CostMap(nn.Module):
    """MLP ``F_r [N, C] -> Z [N, T, 14]`` and the MPC weights (module docstring).

    Args:
        channels: C of F_r.
        steps: T, control steps (7: t … t + 3 s at 0.5 s).
        hidden: width of the two hidden layers.
        r_floor: smallest eigenvalue of every R_k (> 0).
        q_floor: added to Q's diagonal (≥ 0).
        extra: width of an optional per-vehicle input concatenated to F_r (speed, route
            command, where the risk map looks; 0: F_r alone, the paper).
        param: ``"absolute"`` (g, h as decoded, the paper) or ``"residual"``: the g outputs are
            offsets Δ from the constant-velocity state ``x_cv,k = [v0·k·dt, v0, 0, 0]`` and
            ``g_k = −Q_k (x_cv,k + scale·Δ_k)``, i.e. the MPC tracks ``x_cv + scale·Δ`` with
            weights Q (the untrained planner is exactly constant velocity).
        scale: the offsets' unit (m, m/s, m, rad per unit of the MLP's output).
        dt: the MPC step (s), for ``x_cv``.

    ``forward(F_r [N, C], extra [N, k] | None, speed [N] | None (needed by "residual")) ->
    dict(Q [N, T, 4, 4], R [N, T, 2, 2], g [N, T, 4], h [N, T, 2], Z [N, T, 14])``.
    """

    def __init__(
        self,
        channels: int,
        steps: int = 7,
        hidden: int = 64,
        r_floor: float = 1e-3,
        q_floor: float = 0.0,
        *,
        extra: int = 0,
        param: str = "absolute",
        scale: float = 1.0,
        dt: float = 0.5,
    ):
        super().__init__()
        if param not in ("absolute", "residual"):
            raise ValueError(f"param: expected 'absolute' or 'residual', got {param!r}")
        self.extra, self.param, self.scale, self.dt = int(extra), param, float(scale), float(dt)
        if not r_floor > 0:
            raise ValueError(f"r_floor: must be > 0, got {r_floor!r}")
        if not q_floor >= 0:
            raise ValueError(f"q_floor: must be >= 0, got {q_floor!r}")
        self.steps, self.r_floor, self.q_floor = steps, float(r_floor), float(q_floor)
        self.mlp = nn.Sequential(
            nn.LayerNorm(channels + self.extra),
            nn.Linear(channels + self.extra, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, steps * N_PARAMS),
        )
        last = self.mlp[-1]
        with torch.no_grad():
            # residual: zero, so the untrained planner is exactly constant velocity
            last.weight.mul_(0.0 if param == "residual" else INIT_GAIN)
            bias = torch.zeros(N_PARAMS)
            init_q = _INIT_Q_RESIDUAL if param == "residual" else _INIT_Q
            bias[0:4] = torch.tensor([_softplus_inv(q) for q in init_q])
            bias[4:8] = torch.tensor(_INIT_M).mul(1 / M_MAX).atanh().mul(M_MAX)
            last.bias.copy_(bias.repeat(steps))

    @float32_island  # float32 Q, R, g, h for ops.mpc_solve (riskmm.models.islands)
    def forward(
        self,
        f_r: torch.Tensor,
        extra: torch.Tensor | None = None,
        speed: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        if self.extra:
            if extra is None or extra.shape[-1] != self.extra:
                raise ValueError(f"extra: expected [N, {self.extra}] per-vehicle inputs")
            f_r = torch.cat([f_r, extra.to(f_r.dtype)], -1)
        z = self.mlp(f_r).unflatten(-1, (self.steps, N_PARAMS))  # [N, T, 14]
        q_diag = nn.functional.softplus(z[..., 0:4]) + self.q_floor
        g = z[..., 8:12]
        if self.param == "residual":
            if speed is None:
                raise ValueError("speed: the residual cost map needs each vehicle's speed")
            v0 = speed.to(z.dtype)[:, None]
            k = torch.arange(self.steps, dtype=z.dtype, device=z.device)[None]
            zero = torch.zeros_like(k * v0)
            x_cv = torch.stack([v0 * k * self.dt, v0.expand_as(zero), zero, zero], -1)
            g = -q_diag * (x_cv + self.scale * g)
        return {
            "Q": torch.diag_embed(q_diag),
            "R": r_from_params(z[..., 4:8], self.r_floor),
            "g": g,
            "h": z[..., 12:14],
            "Z": z,
        }


__all__ = ["CostMap", "M_MAX", "q_from_params", "r_from_params"]
