"""The planner's differentiable MPC (DESIGN §3 ``mpc_solve``; paper Eq. 6-9).

Per vehicle (batch B, horizon T, states ``X = [s, v, l, φ]`` in m, m/s, m, rad in the vehicle's
own frame, controls ``U = [a, δ]`` in m/s², rad)::

    min  Σ_{k=0}^{T-1} ½ X_kᵀ Q_k X_k + ½ U_kᵀ (R_k + ε I) U_k + g_k·X_k + h_k·U_k
    s.t. X_0 = x0,  X_{k+1} = A_k X_k + B_k U_k        (k = 0 … T-2)
         A_k = I + dt·[[0,1,0,0],[0,0,0,0],[0,0,0,v_ref,k],[0,0,0,0]]
         B_k = dt·[[0,0],[1,0],[0,0],[0,v_ref,k / wheelbase]]
         optional: |v_k| ≤ v_max (k ≥ 1),  u_min ≤ U_k ≤ u_max

Decisions this package documents (DESIGN leaves them open):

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
* Backends (``backend=``, the config's ``model.mpc_backend``): ``"rust"`` runs the Rust core
  (Riccati recursion + analytic adjoint, GIL released, rayon); the forward's factorisation stays in
  Rust, inside the opaque ``_core.MpcFactorization`` that the autograd context holds until the
  backward. For tensors on another device (CUDA) it is a round trip: the seven problem tensors go
  to the host in one packed copy, X and U come back in one, and the backward pass copies the same
  way (autograd's own copy nodes). ``"torch"`` runs :func:`mpc_solve_torch`, the pure-torch twin,
  on the inputs' device (batched Riccati over T differentiated by autograd; the bounded problems by
  the same dual active set, vectorised over the batch on the condensed QP, then one
  differentiable KKT solve at the active set, so its gradient is the same implicit one; every
  factorisation is a non-raising ``_ex`` call whose failure is ``STATUS_NOT_PD``). ``"auto"``
  (default) is Rust for CPU tensors and :data:`AUTO_DEVICE_BACKEND` (``"rust"``, the round trip)
  for the others: at the planner's size (B ~ 100, T = 7) the twin is launch-bound, and
  ``benches/gpu.py`` measures both to confirm the choice. Double backward through the Rust path
  raises a RuntimeError (use ``backend="torch"`` for higher-order gradients).
* Validation: shapes, dtypes (float32 / float64, all the same) and devices are checked in
  Python; the finiteness of every input, ``wheelbase > 0`` and the bound ranges are checked in one
  pass by the Rust core on the Rust path (in Python on the torch path), always as a ValueError that
  names the argument; a NaN or inf input is :class:`riskmm.errors.NonFiniteError` (a
  ``ValueError``) on both paths. ``dt`` is a number (or a 0-d float tensor) in ``(0, 1e4]``
  seconds, ``max_iter`` an int in ``[1, 1e6]``, bounds are numbers or float tensors (a bool is a
  TypeError).

Layout: :mod:`~riskmm.ops.mpc.solve` (``mpc_solve``: validate, pick the backend, count),
:mod:`~riskmm.ops.mpc.validate` (argument checks), :mod:`~riskmm.ops.mpc.rust` (the autograd
Function over ``riskmm._core``), :mod:`~riskmm.ops.mpc.twin` (the pure-torch twin),
:mod:`~riskmm.ops.mpc.status` (status codes, the process-wide counters of ``mpc_failures``).
"""

from riskmm.ops.mpc.solve import (
    AUTO_DEVICE_BACKEND,
    BACKENDS,
    DEFAULT_MAX_ITER,
    mpc_solve,
    mpc_solve_torch,
)
from riskmm.ops.mpc.status import (
    STATUS_INFEASIBLE,
    STATUS_MAX_ITER,
    STATUS_NOT_PD,
    STATUS_OK,
    mpc_failures,
)
from riskmm.ops.mpc.twin import RIDGE
from riskmm.ops.mpc.validate import MAX_DT, MAX_MAX_ITER

__all__ = [
    "AUTO_DEVICE_BACKEND",
    "BACKENDS",
    "DEFAULT_MAX_ITER",
    "MAX_DT",
    "MAX_MAX_ITER",
    "RIDGE",
    "STATUS_INFEASIBLE",
    "STATUS_MAX_ITER",
    "STATUS_NOT_PD",
    "STATUS_OK",
    "mpc_failures",
    "mpc_solve",
    "mpc_solve_torch",
]
