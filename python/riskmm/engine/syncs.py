"""A CPU stand-in for CUDA's sync debug mode: counts the aten calls that make the host wait for
the device when the tensors are on a GPU (data-dependent output sizes, and scalar reads such as
``.item()``, ``int()``, ``bool()``). ``.tolist()`` does not dispatch on the CPU, so it is not
counted; the numbers are a lower bound, good for "does it grow with the input?" checks."""

from __future__ import annotations

import collections

import torch
from torch.utils._python_dispatch import TorchDispatchMode

_SYNCING = {
    "nonzero",
    "_local_scalar_dense",
    "unique",
    "_unique2",
    "unique_dim",
    "unique_consecutive",
    "masked_select",
    "repeat_interleave",
    "bincount",
    "equal",
    "is_nonzero",
}


class CountSyncs(TorchDispatchMode):
    """``with CountSyncs() as c: ...``; then ``c.total`` and ``c.by_op``."""

    def __init__(self):
        super().__init__()
        self.by_op: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        if name in _SYNCING:
            self.by_op[name] += 1
        elif name in ("index", "index_put", "index_put_") and any(
            torch.is_tensor(t) and t.dtype == torch.bool for t in (args[1] or ())
        ):
            self.by_op["boolean index"] += 1
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        return sum(self.by_op.values())
