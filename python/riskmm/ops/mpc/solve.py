"""``mpc_solve``: validates its arguments, picks the backend (:data:`BACKENDS`; for device
tensors ``"auto"`` follows :data:`AUTO_DEVICE_BACKEND`), and counts and reports the outcome
(package docstring)."""

from __future__ import annotations

import torch

from riskmm.ops.mpc.rust import pack_to, solve_rust, to_host
from riskmm.ops.mpc.status import record_status, warn_status
from riskmm.ops.mpc.twin import solve_torch
from riskmm.ops.mpc.validate import check_bounds, check_dt, check_inputs, check_max_iter

DEFAULT_MAX_ITER = 100
BACKENDS = ("auto", "rust", "torch")

# What ``backend="auto"`` runs for tensors on a device other than the CPU (CUDA): "rust", a round
# trip through the Rust solver (the inputs go to the host in one packed copy, are solved there, X
# and U come back in one copy; the backward pass likewise), or "torch", the twin on the device.
# "rust" because the planner's problems are small (B ~ 100 vehicles, T = 7): the twin's cost there
# is not arithmetic but some hundreds of tiny kernel launches per call (a Python loop over T,
# forward and backward, plus the bounded problems' active set, one host synchronisation per
# step), about milliseconds, against ~0.1 ms of Rust solve plus two small copies. Decided by that
# estimate only (no GPU where this was written): benches/gpu.py measures both at B = 100, T = 7
# ("MPC: twin on the GPU vs CPU round trip") and must confirm it; if the twin wins there, set
# this to "torch".
AUTO_DEVICE_BACKEND = "rust"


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
        backend: ``"rust"``: the Rust solver, for device (CUDA) tensors by a round trip
            through the host (one packed copy each way, forward and backward; X, U, status come
            back on the inputs' device); ``"torch"``: the pure-torch twin on the inputs' device;
            ``"auto"`` (default): Rust for CPU tensors, :data:`AUTO_DEVICE_BACKEND` for others
            (the round trip; to be confirmed by ``benches/gpu.py`` at B ≈ 100, T = 7). Anything
            else is a ValueError naming it.
        max_iter: cap on active-set steps per problem.
        return_status: also return ``status [B]`` uint8 (``STATUS_*``): which problems were not
            solved (their outputs are the last iterate and their gradients are zero).

    Returns:
        ``X [B, T, 4]`` with ``X[:, 0] = x0`` and ``U [B, T, 2]`` (plus ``status`` if asked), all
        float32 or float64 as the inputs and on their device (every input must have the same
        dtype and device); always finite for finite inputs. Outcomes are also counted in
        :func:`mpc_failures`.
    """
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"backend: expected 'auto', 'rust' or 'torch', got {backend!r}")
    raw = {"x0": x0, "Q": Q, "R": R, "g": g, "h": h, "v_ref": v_ref, "wheelbase": wheelbase}
    x0_dev = x0.device if isinstance(x0, torch.Tensor) else torch.device("cpu")
    if backend == "auto":
        backend = "rust" if x0_dev.type == "cpu" else AUTO_DEVICE_BACKEND
    # The Rust core checks the values itself (after the copy to the host, for device tensors).
    ts = check_inputs(raw, values=backend == "torch")
    dt = check_dt(dt)
    max_iter = check_max_iter(max_iter)
    device = ts["x0"].device
    round_trip = backend == "rust" and device.type != "cpu"
    if round_trip:
        ts = to_host(ts)  # differentiable: the gradients go back to the device the same way
    b, t = ts["Q"].shape[:2]
    bounds = check_bounds(v_max, u_min, u_max, b, t, ts["x0"])
    if backend == "torch":
        x, u, status = solve_torch(ts, dt, bounds, max_iter)
    else:
        x, u, status = solve_rust(ts, dt, bounds, max_iter)
    record_status(status)
    warn_status(status)
    if round_trip:
        x, u = pack_to([x, u], device)
        status = status.to(device)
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
