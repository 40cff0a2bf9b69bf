"""Outcomes of the planner's MPC: the per-problem status codes, the process-wide counters behind
:func:`mpc_failures` (one counter for the run log), and the warning a call with failures gives.

A problem that is not ``STATUS_OK`` was not solved: its outputs are the last iterate and its
gradient is exactly zero (package docstring, "Training safety")."""

from __future__ import annotations

import threading
import warnings

import torch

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
        a zero gradient (package docstring). With ``reset=True`` the counters restart at zero after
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


def record(**counts: int) -> None:
    """Adds ``counts`` (keys of :func:`mpc_failures`) to the process-wide counters."""
    with _STATS_LOCK:
        for k, n in counts.items():
            _STATS[k] += int(n)


def record_status(status: torch.Tensor) -> None:
    """Counts one call's ``status [B]``: its problems and each kind of failure."""
    record(
        problems=status.numel(),
        max_iter=int((status == STATUS_MAX_ITER).sum()),
        infeasible=int((status == STATUS_INFEASIBLE).sum()),
        not_pd=int((status == STATUS_NOT_PD).sum()),
    )


def warn_status(status: torch.Tensor) -> None:
    """A ``RuntimeWarning`` with the failure counts of one call's ``status [B]``, if it has any;
    called from ``mpc_solve`` itself (``stacklevel`` names its caller)."""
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
