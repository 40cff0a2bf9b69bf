"""The Rust path of ``mpc_solve``: a ``torch.autograd.Function`` over ``riskmm._core``.

The forward (``_core.mpc_solve_f32`` / ``_f64``: Riccati recursion, active set for the bounded
problems; GIL released, rayon over the batch) returns ``X``, ``U``, ``status`` and an opaque
``_core.MpcFactorization``. That object keeps, in Rust, everything the backward reuses (the
solver's float64 state and the forward's inputs and solution), and its ``backward(grad_X, grad_U)``
is the analytic adjoint; Python only holds it on ``ctx``. Inputs arrive validated
(:mod:`riskmm.ops.mpc.validate`; the core checks finiteness and ranges itself)."""

from __future__ import annotations

import warnings

import torch

from riskmm import _core
from riskmm.ops.mpc.status import record
from riskmm.ops.mpc.validate import SHAPES


def _np(t: torch.Tensor):
    return t.detach().contiguous().numpy()


class MpcRust(torch.autograd.Function):
    """Rust forward (Riccati / active set) and analytic adjoint backward."""

    @staticmethod
    def forward(ctx, x0, Q, R, g, h, v_ref, wheelbase, dt, v_max, u_min, u_max, max_iter):
        solve = _core.mpc_solve_f64 if x0.dtype == torch.float64 else _core.mpc_solve_f32
        ins = [_np(t) for t in (x0, Q, R, g, h, v_ref, wheelbase)]
        bnd = [None if t is None else _np(t) for t in (v_max, u_min, u_max)]
        x, u, status, factorization = solve(*ins, dt, *bnd, max_iter)
        x, u, status = torch.from_numpy(x), torch.from_numpy(u), torch.from_numpy(status)
        ctx.factorization = factorization
        # The adjoint reads the factorisation's own copies, but torch's contract stays: a backward
        # pass after an in-place edit of an input or an output is refused (``backward`` unpacks
        # these only for that version check).
        ctx.save_for_backward(x0, Q, R, g, h, v_ref, wheelbase, x, u)
        ctx.mark_non_differentiable(status)
        return x, u, status

    @staticmethod
    def backward(ctx, grad_x, grad_u, _grad_status):
        if torch.is_grad_enabled():
            # create_graph=True: the adjoint is computed in Rust, so it has no graph of its own.
            raise RuntimeError(
                "mpc_solve: double backward (create_graph=True through the Rust MPC) is not "
                "supported; use backend='torch' for higher-order gradients"
            )
        _ = ctx.saved_tensors  # raises if one was edited in place since the forward
        # None (no gradient reached that output) is a zero gradient in Rust; problems whose status
        # is not OK get exactly zero gradients in the Rust adjoint itself.
        *grads, adjoint_failed = ctx.factorization.backward(
            None if grad_x is None else _np(grad_x), None if grad_u is None else _np(grad_u)
        )
        n_failed = int(adjoint_failed.sum())
        if n_failed:
            record(adjoint_failed=n_failed)
            warnings.warn(
                f"mpc_solve backward: the adjoint of {n_failed} of {len(adjoint_failed)} solved "
                "problems is singular (degenerate active set); their gradients are zero",
                RuntimeWarning,
                stacklevel=2,
            )
        grads = [torch.from_numpy(a) for a in grads]
        return (*grads, None, None, None, None, None)


def solve_rust(ts: dict[str, torch.Tensor], dt: float, bounds, max_iter: int):
    """``(X, U, status)`` of the validated problem tensors ``ts`` (CPU) by the Rust core;
    differentiable through :class:`MpcRust`."""
    args = [ts[k] for k in SHAPES]
    return MpcRust.apply(*args, float(dt), *bounds, int(max_iter))


def pack_to(tensors, device: torch.device) -> list[torch.Tensor]:
    """``tensors`` (one dtype, one device) on ``device`` through ONE copy: flattened and
    concatenated, copied, split and reshaped back (views of one contiguous buffer). Differentiable:
    the backward pass is one copy back the same way. Seven small host <-> device copies cost seven
    latencies (and, device -> host, seven synchronisations); one costs one."""
    flat = torch.cat([t.reshape(-1) for t in tensors]).to(device)
    parts = flat.split([t.numel() for t in tensors])
    return [p.view(t.shape) for p, t in zip(parts, tensors, strict=True)]


def to_host(ts: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The problem tensors ``ts`` (any device) on the CPU, by :func:`pack_to` (the round trip of
    ``mpc_solve``'s Rust path for device tensors; package docstring, "Backends")."""
    return dict(zip(ts, pack_to(list(ts.values()), torch.device("cpu")), strict=True))
