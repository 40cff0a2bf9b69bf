"""The planner's differentiable MPC (DESIGN §3 ``mpc_solve``; paper Eq. 6-9).

Per vehicle (batch B, horizon T, states ``X = [s, v, l, φ]`` in m, m/s, m, rad in the vehicle's
own frame, controls ``U = [a, δ]`` in m/s², rad)::

    min  Σ_{k=0}^{T-1} ½ X_kᵀ Q_k X_k + ½ U_kᵀ (R_k + ε I) U_k + g_k·X_k + h_k·U_k
    s.t. X_0 = x0,  X_{k+1} = A_k X_k + B_k U_k        (k = 0 … T-2)
         A_k = I + dt·[[0,1,0,0],[0,0,0,0],[0,0,0,v_ref,k],[0,0,0,0]]
         B_k = dt·[[0,0],[1,0],[0,0],[0,v_ref,k / wheelbase]]
         optional: |v_k| ≤ v_max (k ≥ 1),  u_min ≤ U_k ≤ u_max

Decisions this module documents (DESIGN leaves them open):

* Only the symmetric parts of ``Q_k`` and ``R_k`` enter (the cost is a quadratic form), and the
  gradients returned for them are the symmetric ``½(dX Xᵀ + X dXᵀ)``: they are the exact gradients
  of the solution as a function of the full (possibly non-symmetric) input matrices.
* ``ε = RIDGE = 1e-12`` is the only regularisation (keeps the stage control Hessian invertible when
  ``v_ref = 0`` and R is nearly singular). Against the ridge-free problem it moves the solution by
  about ``ε / λ_min(R)`` relative (≤ 1e-10 for λ_min(R) ≥ 1e-2). ``v_ref[:, T-1]`` is unused (its
  gradient is 0).
* Precision: all internal arithmetic is float64, for float32 inputs too (both backends: the inputs
  are widened, solved, and X, U and the gradients rounded back once). The QP condensed onto U is
  badly conditioned (cond ~1e10 at T = 20 with small R), which a float32 factorisation does not
  survive; at this problem size the widening is cheap.
* Bounds: ``v_max`` is a number or a tensor broadcastable to ``[B]`` (m/s, > 0); ``u_min`` /
  ``u_max`` are numbers, per-control ``[2]`` or anything broadcastable to ``[B, T, 2]``; each may
  be None (that bound is absent); they are cast to the inputs' dtype and device (±inf is not
  accepted: leave the bound out instead). Bounds are not differentiated (their gradient is None).
  The solution is exact: problems whose unconstrained solution satisfies the bounds keep it; the
  others are solved by a dual active-set method (Goldfarb-Idnani) on the QP condensed onto U (2T
  variables), and the gradient is the implicit one at the final active set. The final working set
  is re-solved exactly, active box-bounded controls are set exactly to their bound, and every bound
  is checked again at the output dtype's tolerance (``1e-10·(1 + |bound|)`` in float64,
  ``1e-6·(1 + |bound|)`` in float32; the active set itself works at the float64 one); a violation
  resumes the iteration (Rust) or is flagged ``STATUS_MAX_ITER`` (twin), never returned as OK.
* Training safety. A problem that hits ``max_iter`` active-set steps, is infeasible, or whose
  Hessian is not positive definite (Q not PSD / R not PD) was not solved. Its outputs are still
  finite: the best iterate (the last active-set iterate; for ``STATUS_NOT_PD`` the last finite
  control iterate, else U = 0, and its rollout), marked by its status. Its gradient is exactly
  zero (whatever its incoming gradient): its point is not an optimum, so it has no implicit
  gradient, and a NaN one would reach every shared weight through the optimiser step. The same
  holds for a solved problem whose adjoint system turns out singular (a degenerate active set).
  Every other problem's gradient is unchanged (the problems are independent). The signals:
  ``return_status=True`` returns the per-problem code (``STATUS_*`` below); :func:`mpc_failures`
  counts the outcomes of every call in the process (for the training log); and a
  ``RuntimeWarning`` gives the counts of a call with failures.
* NaN / inf in the incoming gradients propagate to the gradients of their problem (as in any torch
  op), on both backends; they are not an error. (An unsolved problem's gradient is zero even
  then.)
* Backends: CPU tensors run in Rust (Riccati recursion + analytic adjoint, GIL released, rayon);
  other devices, or ``backend="torch"``, run :func:`mpc_solve_torch`, the pure-torch twin (batched
  Riccati over T differentiated by autograd; the bounded problems by the same dual active set,
  vectorised over the batch on the condensed QP, then one differentiable KKT solve at the active
  set, so its gradient is the same implicit one). Double backward through the Rust path raises
  a RuntimeError (use ``backend="torch"`` for higher-order gradients).
* Validation: shapes, dtypes (float32 / float64, all the same) and devices are checked here; the
  finiteness of every input and of the incoming gradients, ``wheelbase > 0`` and the bound ranges
  are checked in one pass by the Rust core on the Rust path (here on the torch path), always as a
  ValueError that names the argument. ``dt`` is a number (or a 0-d float tensor) in ``(0, 1e4]``
  seconds, ``max_iter`` an int in ``[1, 1e6]``, bounds are numbers or float tensors (a bool is a
  TypeError).
"""

from __future__ import annotations

import numbers
import threading
import warnings

import torch

from riskmm import _core
from riskmm.ops._checks import as_tensor, check_finite

RIDGE = 1e-12
MAX_DT = 1e4
MAX_MAX_ITER = 1_000_000
DEFAULT_MAX_ITER = 100
STATUS_OK, STATUS_MAX_ITER, STATUS_INFEASIBLE, STATUS_NOT_PD = 0, 1, 2, 3

# Cumulative outcomes of every mpc_solve in this process (mpc_failures).
_STATS_LOCK = threading.Lock()
_STATS_KEYS = ("problems", "max_iter", "infeasible", "not_pd", "adjoint_failed")
_STATS = dict.fromkeys(_STATS_KEYS, 0)


def mpc_failures(*, reset: bool = False) -> dict[str, int]:
    """Counts of planner outcomes since the process started (or the last reset), for logging.

    Returns:
        ``{"problems": solved + unsolved problems seen by ``mpc_solve``, "max_iter": problems
        that hit the active-set iteration cap, "infeasible": problems whose bounds cannot all hold,
        "not_pd": problems with a Hessian that is not positive definite, "adjoint_failed": solved
        problems whose backward adjoint was singular}``. Every problem counted in the last four got
        a zero gradient (module docstring). With ``reset=True`` the counters restart at zero after
        this read, so ``mpc_failures(reset=True)`` once per optimiser step gives per-step counts.

    Counts are per process (each DataLoader / DDP process has its own) and cover every call,
    with or without autograd, on both backends.
    """
    with _STATS_LOCK:
        out = dict(_STATS)
        if reset:
            for k in _STATS_KEYS:
                _STATS[k] = 0
    return out


def _record(**counts: int) -> None:
    with _STATS_LOCK:
        for k, n in counts.items():
            _STATS[k] += int(n)


def _record_status(status: torch.Tensor) -> None:
    _record(
        problems=status.numel(),
        max_iter=int((status == STATUS_MAX_ITER).sum()),
        infeasible=int((status == STATUS_INFEASIBLE).sum()),
        not_pd=int((status == STATUS_NOT_PD).sum()),
    )


_FEAS_TOL = {torch.float64: 1e-10, torch.float32: 1e-6}

_SHAPES = {
    "x0": "[B, 4]",
    "Q": "[B, T, 4, 4]",
    "R": "[B, T, 2, 2]",
    "g": "[B, T, 4]",
    "h": "[B, T, 2]",
    "v_ref": "[B, T]",
    "wheelbase": "[B]",
}


def _shape_of(name: str, b: int, t: int) -> tuple[int, ...]:
    return {
        "x0": (b, 4),
        "Q": (b, t, 4, 4),
        "R": (b, t, 2, 2),
        "g": (b, t, 4),
        "h": (b, t, 2),
        "v_ref": (b, t),
        "wheelbase": (b,),
    }[name]


def _check_inputs(tensors: dict[str, object], *, values: bool = True) -> dict[str, torch.Tensor]:
    """Types, devices and shapes; with ``values`` also finiteness and wheelbase > 0 (the Rust
    core checks those itself in one pass, naming the argument the same way)."""
    ts = {k: as_tensor(v, k) for k, v in tensors.items()}
    dtype = ts["x0"].dtype
    for k, t in ts.items():
        if not t.dtype.is_floating_point or t.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"{k}: expected dtype float32 or float64, got {t.dtype}")
        if t.dtype != dtype:
            raise TypeError(f"{k}: dtype {t.dtype} differs from x0's {dtype} (mixed dtypes)")
        if t.device != ts["x0"].device:
            raise ValueError(f"{k}: is on {t.device}, x0 on {ts['x0'].device}")
    if ts["x0"].dim() != 2 or ts["x0"].shape[1] != 4:
        raise ValueError(f"x0: expected shape [B, 4], got {tuple(ts['x0'].shape)}")
    if ts["Q"].dim() != 4:
        raise ValueError(f"Q: expected shape [B, T, 4, 4], got {tuple(ts['Q'].shape)}")
    b, t = ts["x0"].shape[0], ts["Q"].shape[1]
    _check_batch(ts)
    for k, v in ts.items():
        want = _shape_of(k, b, t)
        if tuple(v.shape) != want:
            raise ValueError(
                f"{k}: expected shape {_SHAPES[k]} = {list(want)} (B = {b} from x0, T = {t} from "
                f"Q), got {tuple(v.shape)}"
            )
    if t < 2:
        raise ValueError(f"Q: horizon T must be >= 2, got T = {t}")
    if not values:
        return ts
    for k, v in ts.items():
        check_finite(v, k)
    if bool((ts["wheelbase"] <= 0).any()):
        raise ValueError("wheelbase: every wheelbase must be > 0 (metres)")
    return ts


def _check_dt(dt) -> float:
    """``dt`` as a float: a real number or a 0-d float tensor (TypeError otherwise), in
    ``(0, MAX_DT]`` seconds (ValueError otherwise; checked here, so both backends agree)."""
    if isinstance(dt, torch.Tensor):
        if dt.dim() != 0 or not dt.dtype.is_floating_point:
            raise TypeError(f"dt: expected a number or a 0-d float tensor, got {dt!r}")
        dt = float(dt)
    elif isinstance(dt, bool) or not isinstance(dt, numbers.Real):
        raise TypeError(f"dt: expected a number, got {type(dt).__name__}")
    dt = float(dt)
    if not 0 < dt <= MAX_DT:
        raise ValueError(f"dt: must be a finite number in (0, {MAX_DT:g}] seconds, got {dt!r}")
    return dt


def _check_batch(ts: dict[str, torch.Tensor]) -> None:
    """A batch-size mismatch names the disagreeing argument and the sizes of both sides."""
    sizes = {k: int(v.shape[0]) for k, v in ts.items() if v.dim() >= 1}
    if len(set(sizes.values())) <= 1:
        return
    counts: dict[int, int] = {}
    for n in sizes.values():
        counts[n] = counts.get(n, 0) + 1
    # Majority size (ties go to x0's).
    major = max(counts, key=lambda n: (counts[n], n == sizes["x0"]))
    odd = [k for k, n in sizes.items() if n != major]
    if "x0" in odd:
        others = ", ".join(k for k, n in sizes.items() if n == major)
        raise ValueError(
            f"x0: batch size mismatch: x0 has B={sizes['x0']} but {others} have B={major}"
        )
    k = odd[0]
    raise ValueError(
        f"{k}: batch size mismatch: x0 has B={sizes['x0']} but {k} has B={sizes[k]} "
        f"(dim 0 of {k} {_SHAPES[k]})"
    )


def _check_bounds(v_max, u_min, u_max, b: int, t: int, ref: torch.Tensor):
    """Broadcasts the bounds to ``v_max [B]``, ``u_min / u_max [B, T, 2]`` (or None)."""

    def conv(x, name, shape):
        if x is None:
            return None
        if isinstance(x, bool):
            raise TypeError(f"{name}: expected a number or float tensor, got a bool")
        if isinstance(x, numbers.Real):
            x = torch.tensor(float(x), dtype=ref.dtype, device=ref.device)
        elif isinstance(x, torch.Tensor):
            if not x.dtype.is_floating_point:
                raise TypeError(f"{name}: expected a float tensor, got {x.dtype}")
            x = x.to(device=ref.device, dtype=ref.dtype)
        else:
            try:
                is_bool = torch.as_tensor(x).dtype == torch.bool
                x = torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
            except (TypeError, ValueError, RuntimeError) as e:
                raise TypeError(f"{name}: expected a number or tensor, got {type(x)}") from e
            if is_bool:
                raise TypeError(f"{name}: expected numbers, got bools")
        check_finite(x, name)
        try:
            return torch.broadcast_to(x.detach(), shape).contiguous()
        except RuntimeError as e:
            raise ValueError(
                f"{name}: shape {tuple(x.shape)} does not broadcast to {list(shape)}"
            ) from e

    vm = conv(v_max, "v_max", (b,))
    lo = conv(u_min, "u_min", (b, t, 2))
    hi = conv(u_max, "u_max", (b, t, 2))
    if vm is not None and bool((vm <= 0).any()):
        raise ValueError("v_max: must be > 0 (m/s)")
    if lo is not None and hi is not None and bool((lo > hi).any()):
        raise ValueError("u_min: must be <= u_max everywhere")
    return vm, lo, hi


def _np(t: torch.Tensor):
    return t.detach().contiguous().numpy()


def _warn_status(status: torch.Tensor) -> None:
    if bool((status != STATUS_OK).any()):
        counts = {
            "hit the active-set iteration cap": int((status == STATUS_MAX_ITER).sum()),
            "are infeasible": int((status == STATUS_INFEASIBLE).sum()),
            "have a Hessian that is not positive definite": int((status == STATUS_NOT_PD).sum()),
        }
        msg = "; ".join(f"{n} of {status.numel()} problems {k}" for k, n in counts.items() if n)
        warnings.warn(
            f"mpc_solve: {msg} (their outputs are the last iterate and their gradients are zero; "
            "see return_status=True and riskmm.ops.mpc_failures())",
            RuntimeWarning,
            stacklevel=3,
        )


class _MpcRust(torch.autograd.Function):
    """Rust forward (Riccati / active set) and analytic adjoint backward."""

    @staticmethod
    def forward(ctx, x0, Q, R, g, h, v_ref, wheelbase, dt, v_max, u_min, u_max, max_iter):
        f64 = x0.dtype == torch.float64
        solve = _core.mpc_solve_f64 if f64 else _core.mpc_solve_f32
        ins = [_np(t) for t in (x0, Q, R, g, h, v_ref, wheelbase)]
        bnd = [None if t is None else _np(t) for t in (v_max, u_min, u_max)]
        x, u, lam, factor, _mu, active, status, cond = solve(*ins, dt, *bnd, max_iter)
        x, u, status = torch.from_numpy(x), torch.from_numpy(u), torch.from_numpy(status)
        ctx.dt = dt
        # save_for_backward: torch then refuses a backward pass after an in-place edit of an input
        # or an output (the numpy views share their memory).
        ctx.save_for_backward(x0, Q, R, g, h, v_ref, wheelbase, x, u)
        ctx.sol = (lam, factor, active, cond)
        ctx.status = status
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
        f64 = grad_x.dtype == torch.float64 if grad_x is not None else grad_u.dtype == torch.float64
        saved = [_np(t) for t in ctx.saved_tensors]
        ins, (xs, us) = saved[:7], saved[7:]
        b, t = ins[1].shape[:2]
        dtype = torch.float64 if f64 else torch.float32
        gx = torch.zeros((b, t, 4), dtype=dtype) if grad_x is None else grad_x
        gu = torch.zeros((b, t, 2), dtype=dtype) if grad_u is None else grad_u
        bw = _core.mpc_backward_f64 if f64 else _core.mpc_backward_f32
        # Problems whose status is not OK get exactly zero gradients in the Rust adjoint itself.
        *grads, adjoint_failed = bw(
            *ins, ctx.dt, xs, us, *ctx.sol, _np(ctx.status), _np(gx), _np(gu)
        )
        n_failed = int(adjoint_failed.sum())
        if n_failed:
            _record(adjoint_failed=n_failed)
            warnings.warn(
                f"mpc_solve backward: the adjoint of {n_failed} of {len(adjoint_failed)} solved "
                "problems is singular (degenerate active set); their gradients are zero",
                RuntimeWarning,
                stacklevel=2,
            )
        grads = [torch.from_numpy(a) for a in grads]
        return (*grads, None, None, None, None, None)


class _Gate:
    """Which problems the twin's backward pass must cut out (``bad [B]`` bool), known only after
    the forward solve."""

    bad: torch.Tensor | None = None


class _ZeroRows(torch.autograd.Function):
    """Identity on the twin's inputs whose backward sets the gradient rows of the problems that
    ``gate.bad`` marks to exactly zero. Zeroing the incoming gradients instead would not do: the
    backward pass of a failed problem's graph can turn 0 into NaN (0 · inf, 0 / 0)."""

    @staticmethod
    def forward(ctx, gate, *ts):
        ctx.gate = gate
        return tuple(t.view_as(t) for t in ts)

    @staticmethod
    def backward(ctx, *grads):
        bad = ctx.gate.bad
        out = []
        for gr in grads:
            if gr is None or bad is None or not bool(bad.any()):
                out.append(gr)
                continue
            m = bad.to(gr.device).reshape((-1,) + (1,) * (gr.dim() - 1))
            out.append(torch.where(m, torch.zeros_like(gr), gr))
        return (None, *out)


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
    """Solves the batched planner problem (module docstring), differentiably.

    Args:
        x0: ``[B, 4]`` initial state ``[s, v, l, φ]``.
        Q: ``[B, T, 4, 4]`` state weights (Q ⪰ 0 is the caller's job), T ≥ 2.
        R: ``[B, T, 2, 2]`` control weights (R ≻ 0 is the caller's job).
        g: ``[B, T, 4]``, h: ``[B, T, 2]`` linear cost terms.
        v_ref: ``[B, T]`` reference speed (m/s) of the linearised dynamics.
        wheelbase: ``[B]`` metres, > 0.
        dt: step in seconds, > 0.
        v_max, u_min, u_max: optional bounds (module docstring for accepted shapes).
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
    ts = _check_inputs(raw, values=not to_rust)
    dt = _check_dt(dt)
    if isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral):
        raise TypeError(f"max_iter: must be an int, got {type(max_iter).__name__}")
    if not 1 <= max_iter <= MAX_MAX_ITER:
        raise ValueError(f"max_iter: must be an int in [1, {MAX_MAX_ITER}], got {max_iter!r}")
    b, t = ts["Q"].shape[:2]
    bounds = _check_bounds(v_max, u_min, u_max, b, t, ts["x0"])
    on_cpu = ts["x0"].device.type == "cpu"
    if backend == "rust" and not on_cpu:
        raise ValueError(f"backend: 'rust' needs CPU tensors, got {ts['x0'].device}")
    if backend == "torch" or (backend == "auto" and not on_cpu):
        gate = None
        if torch.is_grad_enabled() and any(v.requires_grad for v in ts.values()):
            gate = _Gate()
            ts = dict(zip(ts, _ZeroRows.apply(gate, *ts.values()), strict=True))
        x, u, status = _solve_torch(ts, float(dt), bounds, int(max_iter))
        if gate is not None:
            gate.bad = status != STATUS_OK
    else:
        args = [ts[k] for k in _SHAPES]
        x, u, status = _MpcRust.apply(*args, float(dt), *bounds, int(max_iter))
    _record_status(status)
    _warn_status(status)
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


# ------------------------------------------------------------------------------------------------
# pure-torch twin
# ------------------------------------------------------------------------------------------------


def _dynamics(v_ref, wheelbase, dt):
    """``A [B, T-1, 4, 4]``, ``B [B, T-1, 4, 2]`` (differentiable in v_ref and wheelbase)."""
    b, t = v_ref.shape
    v = v_ref[:, : t - 1]
    z = torch.zeros_like(v)
    o = torch.ones_like(v)
    a = torch.stack([o, dt * o, z, z, z, o, z, z, z, z, o, dt * v, z, z, z, o], dim=-1).reshape(
        b, t - 1, 4, 4
    )
    bm = torch.stack([z, z, dt * o, z, z, z, z, dt * v / wheelbase[:, None]], dim=-1).reshape(
        b, t - 1, 4, 2
    )
    return a, bm


def _inv2(m):
    det = m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]
    adj = torch.stack([m[..., 1, 1], -m[..., 0, 1], -m[..., 1, 0], m[..., 0, 0]], -1)
    return adj.reshape(m.shape) / det[..., None, None], det


def _riccati(x0, qs, rr, g, h, a, bm):
    """Batched Riccati with linear terms -> X [B, T, 4], U [B, T, 2], positive-definite flag [B]."""
    t = qs.shape[1]
    mv = lambda m, v: (m @ v.unsqueeze(-1)).squeeze(-1)  # noqa: E731
    inv, det = _inv2(rr[:, t - 1])
    pd = (rr[:, t - 1, 0, 0] > 0) & (det > 0)
    ks = [None] * t
    kff = [None] * t
    ks[t - 1] = torch.zeros_like(qs[:, 0, :2, :])
    kff[t - 1] = -mv(inv, h[:, t - 1])
    p_mat, p_vec = qs[:, t - 1], g[:, t - 1]
    for k in reversed(range(t - 1)):
        ak, bk = a[:, k], bm[:, k]
        pa = p_mat @ ak
        qxx = qs[:, k] + ak.transpose(-1, -2) @ pa
        qux = bk.transpose(-1, -2) @ pa
        quu = rr[:, k] + bk.transpose(-1, -2) @ p_mat @ bk
        qu = h[:, k] + mv(bk.transpose(-1, -2), p_vec)
        qx = g[:, k] + mv(ak.transpose(-1, -2), p_vec)
        inv, det = _inv2(quu)
        pd = pd & (quu[..., 0, 0] > 0) & (det > 0)
        ks[k] = -inv @ qux
        kff[k] = -mv(inv, qu)
        p_mat = qxx + qux.transpose(-1, -2) @ ks[k]
        p_mat = 0.5 * (p_mat + p_mat.transpose(-1, -2))
        p_vec = qx + mv(qux.transpose(-1, -2), kff[k])
    xs, us = [x0], []
    for k in range(t):
        uk = mv(ks[k], xs[-1]) + kff[k]
        us.append(uk)
        if k + 1 < t:
            xs.append(mv(a[:, k], xs[-1]) + mv(bm[:, k], uk))
    return torch.stack(xs, 1), torch.stack(us, 1), pd


def _rollout(x0, u, a, bm):
    xs = [x0]
    for k in range(u.shape[1] - 1):
        xs.append((a[:, k] @ xs[-1].unsqueeze(-1) + bm[:, k] @ u[:, k].unsqueeze(-1)).squeeze(-1))
    return torch.stack(xs, 1)


def _condense(x0, qs, rr, g, h, a, bm):
    """G [B, n, n] and q [B, n] of the QP in U (n = 2T), from the states' affine map X(U)."""
    b, t = qs.shape[:2]
    n = 2 * t
    phi = [torch.eye(4, dtype=x0.dtype, device=x0.device).expand(b, 4, 4)]
    su = [x0.new_zeros(b, 4, n)]
    for k in range(t - 1):
        phi.append(a[:, k] @ phi[-1])
        nxt = a[:, k] @ su[-1]
        col = torch.nn.functional.pad(bm[:, k], (2 * k, n - 2 * k - 2))
        su.append(nxt + col)
    phi_t, su_t = torch.stack(phi, 1), torch.stack(su, 1)  # [B, T, 4, 4], [B, T, 4, n]
    qsu = qs @ su_t
    eye_t = torch.eye(t, dtype=x0.dtype, device=x0.device)
    r_bd = torch.einsum("bkac,kl->bkalc", rr, eye_t).reshape(b, n, n)
    gmat = torch.einsum("btin,btim->bnm", su_t, qsu) + r_bd
    xfree = (phi_t @ x0[:, None, :, None]).squeeze(-1)  # [B, T, 4]
    lin = (qs @ xfree.unsqueeze(-1)).squeeze(-1) + g
    qc = torch.einsum("btin,bti->bn", su_t, lin) + h.reshape(b, n)
    return 0.5 * (gmat + gmat.transpose(-1, -2)), qc


def _constraints(b, t, dt, x0, bounds):
    """Normals N [n, m], right-hand sides b [B, m], enabled [m] for ``Nᵀ U ≥ b`` (layout as the
    Rust core: lower / upper control bounds, then lower / upper speed bounds for k = 1 … T-1)."""
    vm, lo, hi = bounds
    n, dev, dt_ = 2 * t, x0.device, x0.dtype
    eye = torch.eye(n, dtype=dt_, device=dev)
    cum = torch.zeros(n, t - 1, dtype=dt_, device=dev)
    for k in range(1, t):
        cum[0 : 2 * k : 2, k - 1] = dt
    normals = torch.cat([eye, -eye, cum, -cum], dim=1)
    v0 = x0[:, 1:2]
    zu = x0.new_zeros(b, n)
    zv = x0.new_zeros(b, t - 1)
    rhs = torch.cat(
        [
            zu if lo is None else lo.reshape(b, n),
            zu if hi is None else -hi.reshape(b, n),
            zv if vm is None else (-vm[:, None] - v0).expand(b, t - 1),
            zv if vm is None else (v0 - vm[:, None]).expand(b, t - 1),
        ],
        dim=1,
    )
    en = torch.tensor(
        [lo is not None] * n + [hi is not None] * n + [vm is not None] * (2 * (t - 1)),
        device=dev,
    )
    return normals, rhs, en


def _active_set(gmat, qc, normals, rhs, en, max_iter, tol):
    """Goldfarb-Idnani dual active set, vectorised over the batch (no grad). Every step of every
    problem re-solves the KKT system of its working set (inactive rows pinned by identity rows).
    Returns the active mask [B, m] and status [B]."""
    bsz, n = qc.shape
    m = normals.shape[1]
    dev, dt_ = qc.device, qc.dtype
    eps = torch.finfo(dt_).eps
    u = torch.linalg.solve(gmat, -qc)
    act = torch.zeros(bsz, m, dtype=torch.bool, device=dev)
    mult = torch.zeros(bsz, m, dtype=dt_, device=dev)
    p = torch.full((bsz,), -1, dtype=torch.long, device=dev)
    up = torch.zeros(bsz, dtype=dt_, device=dev)
    done = torch.zeros(bsz, dtype=torch.bool, device=dev)
    status = torch.zeros(bsz, dtype=torch.uint8, device=dev)
    nnorm = normals.norm(dim=0)
    rows = torch.arange(bsz, device=dev)
    steps = torch.zeros(bsz, dtype=torch.long, device=dev)
    for _ in range(max_iter + m + 1):
        # Pick the most violated constraint where none is being added.
        slack = u @ normals - rhs
        viol = en & ~act & (slack < -tol * (1 + rhs.abs()))
        need = (p < 0) & ~done
        score = torch.where(viol, slack / nnorm, torch.full_like(slack, float("inf")))
        best = score.argmin(1)
        has = viol.any(1)
        done = done | (need & ~has)
        p = torch.where(need & has, best, p)
        up = torch.where(need & has, torch.zeros_like(up), up)
        run = ~done & (p >= 0)
        if not bool(run.any()):
            break
        steps = steps + run.long()
        over = run & (steps > max_iter)
        status = torch.where(over, torch.full_like(status, STATUS_MAX_ITER), status)
        done = done | over
        run = run & ~over
        if not bool(run.any()):
            break
        pc = p.clamp(min=0)
        n_p = normals[:, pc].T  # [B, n]
        na = normals[None] * act[:, None, :].to(dt_)  # [B, n, m]
        kkt = torch.cat(
            [
                torch.cat([gmat, na], 2),
                torch.cat([na.transpose(1, 2), torch.diag_embed((~act).to(dt_))], 2),
            ],
            1,
        )
        sol = torch.linalg.solve(kkt, torch.cat([n_p, u.new_zeros(bsz, m)], 1))
        z, r = sol[:, :n], sol[:, n:]  # G z + N_A r = n_p, N_Aᵀ z = 0
        ztn = (z * n_p).sum(1)
        sp = slack[rows, pc]
        ratio = torch.where(act & (r > eps), mult / r, torch.full_like(r, float("inf")))
        t1, drop = ratio.min(1)
        full_ok = ztn > 1e3 * eps * (n_p * n_p).sum(1).clamp(min=eps)
        t2 = torch.where(full_ok, -sp / ztn.clamp(min=eps), torch.full_like(ztn, float("inf")))
        infeasible = run & torch.isinf(t1) & torch.isinf(t2)
        status = torch.where(infeasible, torch.full_like(status, STATUS_INFEASIBLE), status)
        done = done | infeasible
        run = run & ~infeasible
        step = torch.minimum(t1, t2)
        step = torch.where(run, step, torch.zeros_like(step))
        primal = run & torch.isfinite(t2)
        u = u + torch.where(primal[:, None], step[:, None] * z, torch.zeros_like(z))
        mult = torch.where(run[:, None] & act, mult - step[:, None] * r, mult)
        up = up + step
        add = run & (t2 <= t1)
        rem = run & ~add
        act[rows[add], pc[add]] = True
        mult[rows[add], pc[add]] = up[add]
        act[rows[rem], drop[rem]] = False
        mult[rows[rem], drop[rem]] = 0
        p = torch.where(add, torch.full_like(p, -1), p)
    return act, status


def _solve_torch(ts, dt, bounds, max_iter):
    """The twin, computed in float64 (module docstring); X, U are cast back to the inputs' dtype
    (differentiably) and the bounds are checked again at that dtype's tolerance."""
    out_dtype = ts["x0"].dtype
    ts = {k: v.to(torch.float64) for k, v in ts.items()}
    bounds = tuple(None if v is None else v.to(torch.float64) for v in bounds)
    x, u, status = _solve_torch_f64(ts, dt, bounds, max_iter, _FEAS_TOL[out_dtype])
    return x.to(out_dtype), u.to(out_dtype), status


def _solve_torch_f64(ts, dt, bounds, max_iter, out_tol):
    x0, q, r, g, h = ts["x0"], ts["Q"], ts["R"], ts["g"], ts["h"]
    b, t = q.shape[:2]
    qs = 0.5 * (q + q.transpose(-1, -2))
    rr = 0.5 * (r + r.transpose(-1, -2)) + RIDGE * torch.eye(2, dtype=r.dtype, device=r.device)
    a, bm = _dynamics(ts["v_ref"], ts["wheelbase"], dt)
    x, u, pd = _riccati(x0, qs, rr, g, h, a, bm)
    status = torch.where(pd, STATUS_OK, STATUS_NOT_PD).to(torch.uint8)
    if any(v is not None for v in bounds):
        normals, rhs, en = _constraints(b, t, dt, x0.detach(), bounds)
        tol = _FEAS_TOL[x0.dtype]
        slack = u.detach().reshape(b, 2 * t) @ normals - rhs
        viol = (en & (slack < -tol * (1 + rhs.abs()))).any(1) & pd
        idx = viol.nonzero().squeeze(1)
        if idx.numel():
            sub = lambda v: v[idx]  # noqa: E731
            gmat, qc = _condense(sub(x0), sub(qs), sub(rr), sub(g), sub(h), sub(a), sub(bm))
            with torch.no_grad():
                act, st = _active_set(
                    gmat.detach(), qc.detach(), normals, rhs[idx], en, max_iter, tol
                )
            # Differentiable KKT solve at the active set: G U + q = N_A w, N_Aᵀ U = b_A.
            n = 2 * t
            na = normals[None] * act[:, None, :].to(x0.dtype)
            kkt = torch.cat(
                [
                    torch.cat([gmat, -na], 2),
                    torch.cat([na.transpose(1, 2), torch.diag_embed((~act).to(x0.dtype))], 2),
                ],
                1,
            )
            # b_A depends on x0 (speed bounds) differentiably.
            sub_bounds = [None if v is None else v[idx] for v in bounds]
            _, rhs_d, _ = _constraints(len(idx), t, dt, sub(x0), sub_bounds)
            sol = torch.linalg.solve(kkt, torch.cat([-qc, rhs_d * act.to(x0.dtype)], 1))
            u_flat = sol[:, :n]
            # Active box bounds hold exactly (their implicit gradient is 0 there anyway).
            vm, lo, hi = sub_bounds
            if lo is not None:
                u_flat = torch.where(act[:, :n], lo.reshape(-1, n), u_flat)
            if hi is not None:
                u_flat = torch.where(act[:, n : 2 * n], hi.reshape(-1, n), u_flat)
            # Re-check every bound at the output dtype's tolerance: never a violated "OK".
            with torch.no_grad():
                slack_c = u_flat.detach() @ normals - rhs_d.detach()
                bad = (en & (slack_c < -out_tol * (1 + rhs_d.detach().abs()))).any(1)
                st = torch.where(bad & (st == STATUS_OK), STATUS_MAX_ITER, st).to(torch.uint8)
            u_c = u_flat.reshape(-1, t, 2)
            u = u.index_put((idx,), u_c)
            x = x.index_put((idx,), _rollout(sub(x0), u_c, sub(a), sub(bm)))
            status = status.index_put((idx,), st)
    if not bool(pd.all()):
        # No optimum: U = 0 and its rollout (as the Rust core), finite, marked STATUS_NOT_PD.
        coast = torch.zeros_like(u)
        keep = pd[:, None, None]
        x = torch.where(keep, x, _rollout(x0, coast, a, bm))
        u = torch.where(keep, u, coast)
    return x, u, status
