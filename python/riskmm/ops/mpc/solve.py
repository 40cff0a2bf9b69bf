"""``mpc_solve``: validates its arguments, picks the backend (Rust on CPU, the torch twin
elsewhere or on request), and counts and reports the outcome (package docstring)."""

from __future__ import annotations

import torch

from riskmm.ops.mpc.rust import solve_rust
from riskmm.ops.mpc.status import record_status, warn_status
from riskmm.ops.mpc.twin import solve_torch
from riskmm.ops.mpc.validate import check_bounds, check_dt, check_inputs, check_max_iter

DEFAULT_MAX_ITER = 100


def mpc_solve(
    x0: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    g: torch.Tensor,
    h: torch.Tensor,
    v_ref: torch.Tensor,
    wheelbase: torch.Tensor,
    *,
    dt: float = 0.5,
    v_max=None,
    u_min=None,
    u_max=None,
    backend: str = "auto",
    max_iter: int = DEFAULT_MAX_ITER,
    return_status: bool = False,
):
    """Solves the batched planner problem (package docstring), differentiably.

    Args:
        x0: ``[B, 4]`` initial state ``[s, v, l, φ]``.
        Q: ``[B, T, 4, 4]`` state weights (Q ⪰ 0 is the caller's job), T ≥ 2.
        R: ``[B, T, 2, 2]`` control weights (R ≻ 0 is the caller's job).
        g: ``[B, T, 4]``, h: ``[B, T, 2]`` linear cost terms.
        v_ref: ``[B, T]`` reference speed (m/s) of the linearised dynamics.
        wheelbase: ``[B]`` metres, > 0.
        dt: step in seconds, > 0.
        v_max, u_min, u_max: optional bounds (package docstring for accepted shapes).
        backend: ``"auto"`` (Rust on CPU, torch twin elsewhere), ``"rust"`` or ``"torch"``.
        max_iter: cap on active-set steps per problem.
        return_status: also return ``status [B]`` uint8 (``STATUS_*``): which problems were not
            solved (their outputs are the last iterate and their gradients are zero).

    Returns:
        ``X [B, T, 4]`` with ``X[:, 0] = x0`` and ``U [B, T, 2]`` (plus ``status`` if asked), all
        float32 or float64 as the inputs (every input must have the same dtype and device);
        always finite for finite inputs. Outcomes are also counted in :func:`mpc_failures`.
    """
    if backend not in ("auto", "rust", "torch"):
        raise ValueError(f"backend: expected 'auto', 'rust' or 'torch', got {backend!r}")
    raw = {"x0": x0, "Q": Q, "R": R, "g": g, "h": h, "v_ref": v_ref, "wheelbase": wheelbase}
    x0_dev = x0.device if isinstance(x0, torch.Tensor) else torch.device("cpu")
    to_rust = backend == "rust" or (backend == "auto" and x0_dev.type == "cpu")
    ts = check_inputs(raw, values=not to_rust)
    dt = check_dt(dt)
    max_iter = check_max_iter(max_iter)
    b, t = ts["Q"].shape[:2]
    bounds = check_bounds(v_max, u_min, u_max, b, t, ts["x0"])
    on_cpu = ts["x0"].device.type == "cpu"
    if backend == "rust" and not on_cpu:
        raise ValueError(f"backend: 'rust' needs CPU tensors, got {ts['x0'].device}")
    if backend == "torch" or (backend == "auto" and not on_cpu):
        x, u, status = solve_torch(ts, dt, bounds, max_iter)
    else:
        x, u, status = solve_rust(ts, dt, bounds, max_iter)
    record_status(status)
    warn_status(status)
    return (x, u, status) if return_status else (x, u)


def mpc_solve_torch(
    x0,
    Q,
    R,
    g,
    h,
    v_ref,
    wheelbase,
    *,
    dt=0.5,
    v_max=None,
    u_min=None,
    u_max=None,
    max_iter=DEFAULT_MAX_ITER,
    return_status=False,
):
    """The pure-torch twin of :func:`mpc_solve` (any device; differentiable by autograd)."""
    return mpc_solve(
        x0,
        Q,
        R,
        g,
        h,
        v_ref,
        wheelbase,
        dt=dt,
        v_max=v_max,
        u_min=u_min,
        u_max=u_max,
        backend="torch",
        max_iter=max_iter,
        return_status=return_status,
    )
