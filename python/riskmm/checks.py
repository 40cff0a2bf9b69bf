"""The argument checks every module uses: each failure is a ``ValueError`` / ``TypeError`` whose
message starts with the name of the argument or config key, as the user wrote it.

Numbers (config fields, model and op keyword arguments): :func:`check_int`, :func:`check_real`,
:func:`check_positive`. This module imports nothing (the config uses it without torch). The
tensor checks of the ops (``as_tensor``, ``check_dtype``, ``check_ndim``, ``check_finite``, which
raises :class:`riskmm.errors.NonFiniteError`) live beside the ops in ``riskmm.ops._checks``, the
metrics' array checks in ``riskmm.metrics._inputs``: each takes its own input kind (torch tensors
vs numpy arrays), so they are two small sets, deliberately.
"""

from __future__ import annotations

import math
from typing import Any


def check_int(name: str, v: Any, low: int) -> None:
    """``v`` is an int (not a bool) ``>= low``."""
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"{name}: must be an int >= {low}, got {v!r}")


def check_real(name: str, v: Any, low: float, strict: bool = False) -> None:
    """``v`` is a finite real (not a bool) ``>= low`` (``> low`` with ``strict``)."""
    ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or v < low or (strict and v == low):
        rel = ">" if strict else ">="
        raise ValueError(f"{name}: must be a finite number {rel} {low:g}, got {v!r}")


def check_positive(name: str, v: Any, n: int | None = None) -> None:
    """``v`` is a finite number > 0, or (``n`` given) a sequence of ``n`` of them."""
    vals = list(v) if n is not None else [v]
    if (n is not None and len(vals) != n) or not all(
        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x > 0
        for x in vals
    ):
        what = f"{n} finite numbers > 0" if n is not None else "a finite number > 0"
        raise ValueError(f"{name}: must be {what}, got {v!r}")


__all__ = ["check_int", "check_positive", "check_real"]
