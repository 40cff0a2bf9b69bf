"""A CPU stand-in for CUDA's sync debug mode (``torch.cuda.set_sync_debug_mode``): counts the aten
calls that make the host wait for the device when the tensors are on a GPU: data-dependent output
sizes (``nonzero``, ``unique``, boolean indexing, ...) and scalar reads (``.item()``, ``int()``,
``bool()``, ``float()`` of a tensor) and ``.tolist()`` (wrapped, it does not dispatch). Blind
spots: ``.numpy()`` and ``.cpu()`` of a CPU tensor do not dispatch (the Rust ops' host copies,
which CUDA tensors avoid by taking the torch twins, are not counted), and a scalar read of a
tensor that lives on the CPU even under CUDA (AdamW's step counts) is counted.
The count is for "does it grow with the input?" checks and before / after comparisons, not a GPU
measurement (``benches/gpu.py`` makes that).

    with CountSyncs(sites=True) as c:
        step()
    c.total, c.by_op, c.sites.most_common(5)
"""

from __future__ import annotations

import collections
import traceback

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
}


class CountSyncs(TorchDispatchMode):
    """``with CountSyncs() as c: ...``; then ``c.total``, ``c.by_op`` and (with ``sites=True``)
    ``c.sites``: the counts per riskmm source line (``path:line``) that made the call.

    ``.tolist()`` does not dispatch, so it is counted by wrapping ``torch.Tensor.tolist`` while
    the mode is active (kind ``"tolist"``): every call, one device-to-host copy on a GPU."""

    def __init__(self, *, sites: bool = False):
        super().__init__()
        self.by_op: collections.Counter = collections.Counter()
        self.sites: collections.Counter = collections.Counter()
        self._sites = sites
        self._tolist = None

    def __enter__(self):
        real = torch.Tensor.tolist
        counter = self

        def tolist(t, *args, **kwargs):
            counter._count("tolist")
            return real(t, *args, **kwargs)

        entered = super().__enter__()
        self._tolist = real
        torch.Tensor.tolist = tolist  # after the mode is on: a failed enter leaves it alone
        return entered

    def __exit__(self, *exc):
        try:
            return super().__exit__(*exc)
        finally:
            torch.Tensor.tolist = self._tolist

    def _count(self, kind: str) -> None:
        self.by_op[kind] += 1
        if self._sites:
            self.sites[_caller()] += 1

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        kind = None
        if name in _SYNCING:
            kind = name
        elif name in ("index", "index_put", "index_put_") and any(
            torch.is_tensor(t) and t.dtype == torch.bool for t in (args[1] or ())
        ):
            kind = "boolean index"
        if kind is not None:
            self._count(kind)
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        return sum(self.by_op.values())


def _caller() -> str:
    """The innermost riskmm source line on the stack (outside this module)."""
    for frame in reversed(traceback.extract_stack()):
        path = frame.filename.replace("\\", "/")
        if "/riskmm/" in path and not path.endswith("engine/syncs.py"):
            return f"{path.rsplit('/riskmm/', 1)[1]}:{frame.lineno}"
    return "?"


__all__ = ["CountSyncs"]
