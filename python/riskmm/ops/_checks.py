"""Argument checks shared by the ops: every failure names the argument as the user passed it."""

from __future__ import annotations

import math
import numbers
import sys
from collections.abc import Sequence

import numpy as np
import torch

from riskmm.errors import NonFiniteError


def as_tensor(x: object, name: str) -> torch.Tensor:
    """A torch tensor view of ``x`` (tensors pass through; numpy arrays are wrapped, no copy)."""
    if isinstance(x, torch.Tensor):
        return x
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x)
    raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")


def check_dtype(t: torch.Tensor, name: str, *dtypes: torch.dtype) -> None:
    if t.dtype not in dtypes:
        want = " or ".join(str(d).replace("torch.", "") for d in dtypes)
        got = str(t.dtype).replace("torch.", "")
        raise TypeError(f"{name}: expected dtype {want}, got {got}")


def check_ndim(t: torch.Tensor, name: str, ndim: int, shape_doc: str) -> None:
    if t.dim() != ndim:
        raise ValueError(f"{name}: expected shape {shape_doc}, got {tuple(t.shape)}")


def check_finite(t: torch.Tensor, name: str) -> None:
    """:class:`~riskmm.errors.NonFiniteError` (a ``ValueError``) if ``t`` holds NaN or inf: the
    type the Rust core's ``Error::NonFinite`` maps to, so both paths of an op raise the same."""
    if not bool(torch.isfinite(t).all()):
        raise NonFiniteError(f"{name}: contains NaN or inf")


def float_tuple(x: object, name: str, n: int) -> tuple[float, ...]:
    """``n`` finite floats from a sequence, tensor or array."""
    if isinstance(x, torch.Tensor | np.ndarray):
        x = x.tolist()
    if not isinstance(x, Sequence) or isinstance(x, str) or len(x) != n:
        raise ValueError(f"{name}: expected {n} numbers, got {x!r}")
    out = []
    for v in x:
        if not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
            raise ValueError(f"{name}: expected {n} finite numbers, got {x!r}")
        out.append(float(v))
    return tuple(out)


def positive_int(x: object, name: str) -> int:
    """An int in ``[1, 2**63 - 1]`` (the sizes the Rust core takes; a product of them that does
    not fit memory is a MemoryError there)."""
    if isinstance(x, bool) or not isinstance(x, numbers.Integral):
        raise TypeError(f"{name}: expected an int, got {type(x).__name__}")
    if int(x) < 1:
        raise ValueError(f"{name}: must be at least 1, got {int(x)}")
    if int(x) > sys.maxsize:
        raise ValueError(f"{name}: must be at most {sys.maxsize}, got {int(x)}")
    return int(x)
