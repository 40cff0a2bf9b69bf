"""This process's place in a torchrun job, and the collectives the training loop uses.

``torchrun --nproc_per_node=N -m riskmm train ...``: gloo on the CPU (bound to the loopback
interface when every process is on this host), nccl on GPUs. Every process builds the same model
from the same seed, parameters are broadcast from rank 0 (:func:`broadcast_parameters`), and after
backward the gradients are averaged with one all-reduce of their concatenation
(:func:`average_gradients`).

Failures: an exception on one process must stop every process (not leave the others waiting in
the next collective until its timeout). The loop meets at fixed points, each a collective every
process reaches: after start-up, after each step's forward (:func:`agree_on_failure`, a 1-value
all-reduce), in the gradient all-reduce (a failure flag rides on it, for an exception in
backward) and after the last step. A process that fails anywhere between two such points takes
its error to the next one; there every process learns that one failed, the failed ones share
their first message (:func:`raise_agreed`) and every process raises: the failed process its own
error, the others the first failed process's, as :class:`riskmm.errors.NonFiniteLoss` (a
diverged model), ``ValueError`` (bad input, exit 2) or :class:`PeerFailure` (anything else).
An error raised by a collective itself (a dead peer, a timeout) is not shared again.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from riskmm.errors import NonFiniteLoss


def exists(v) -> bool:
    return v is not None


@dataclass
class Dist:
    """This process's place in a torchrun job (rank 0 of 1 when not distributed)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def _gloo_on_loopback_for_one_host(world: int) -> None:
    """A gloo job whose processes all run on this host (``LOCAL_WORLD_SIZE == WORLD_SIZE``, as
    under ``torchrun --standalone``) talks over the loopback interface unless the user chose one
    with ``GLOO_SOCKET_IFNAME``: gloo otherwise binds to what the host name resolves to, which in
    some containers is an address other processes cannot reach."""
    if "GLOO_SOCKET_IFNAME" in os.environ or int(os.environ.get("LOCAL_WORLD_SIZE", "0")) != world:
        return
    import socket

    try:
        names = [name for _, name in socket.if_nameindex()]
    except OSError:
        return
    loop = next((n for n in names if n in ("lo", "lo0")), None)
    if loop is not None:
        os.environ["GLOO_SOCKET_IFNAME"] = loop


def parse_device(device: str | None) -> torch.device:
    """``--device``: None (a GPU when there is one, else the CPU), ``cpu``, ``cuda`` or
    ``cuda:N``; ValueError naming the flag for anything else or for a GPU that is not there."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"--device: expected cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"--device: expected cpu, cuda or cuda:N, got {device!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device: {device} asked for, but no GPU is available here")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"--device: {device} asked for, but there are {torch.cuda.device_count()} GPU(s)"
            )
    return dev


def setup_distributed(device: str | None = None, timeout_s: float | None = None) -> Dist:
    """Joins the torchrun job given by ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK`` (gloo on the
    CPU, nccl on GPUs), or returns a single-process :class:`Dist`. ``timeout_s``: the process
    group's collective timeout (``train.dist_timeout_s``; None: torch's default)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device is not None:
        parse_device(device)  # a clear ValueError for a bad or absent device
    want_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if want_cuda:
        dev = torch.device("cuda", local) if device in (None, "cuda") else torch.device(device)
    else:
        dev = torch.device("cpu")
    if world > 1:
        import torch.distributed as td

        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        if not td.is_initialized():
            if dev.type == "cpu":
                _gloo_on_loopback_for_one_host(world)
            kw = {}
            if timeout_s is not None:
                import datetime

                kw["timeout"] = datetime.timedelta(seconds=float(timeout_s))
            td.init_process_group("nccl" if dev.type == "cuda" else "gloo", **kw)
    return Dist(rank, world, local, dev)


def to_device(batch: dict, device: torch.device) -> dict:
    if device.type == "cpu":
        return batch
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }


def all_reduce_sum(t: torch.Tensor, dist: Dist) -> torch.Tensor:
    if dist.active:
        import torch.distributed as td

        td.all_reduce(t, op=td.ReduceOp.SUM)
    return t


def average_gradients(params: Sequence[nn.Parameter], dist: Dist, failed: bool = False) -> bool:
    """Averages ``.grad`` over the processes with one all-reduce of their concatenation; a
    parameter that has no gradient on any process keeps ``grad = None``. ``failed``: this
    process's backward raised (its gradients are then not used); returns whether any process's
    did (the caller then calls :func:`raise_agreed` on every process)."""
    if not dist.active:
        return failed
    dtype = params[0].dtype if params else torch.float32
    flat = [
        _in_memory_order(p.grad, p).reshape(-1)
        if exists(p.grad) and not failed
        else p.new_zeros(p.numel())
        for p in params
    ]
    flags = [exists(p.grad) and not failed for p in params] + [failed]
    has = torch.tensor(flags, dtype=dtype, device=dist.device)
    buf = all_reduce_sum(torch.cat([*flat, has]), dist)
    seen = buf[-1 - len(params) :].tolist()  # the flags on the host: one sync, not one per tensor
    if seen[-1] > 0:
        return True
    buf[: -1 - len(params)].div_(dist.world)  # one kernel for every gradient
    offset = 0
    for i, p in enumerate(params):
        n = p.numel()
        if seen[i] > 0:
            # Written into a gradient in the parameter's own layout (its strides: channels_last
            # weights keep channels_last gradients, which the fused optimisers require).
            if not exists(p.grad) or p.grad.stride() != p.stride():
                p.grad = torch.empty_like(p, memory_format=torch.preserve_format)
            view = _in_memory_order(p.grad, p)
            view.copy_(buf[offset : offset + n].view(view.shape))
        offset += n
    return False


def _in_memory_order(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``t`` with its dimensions permuted into the memory order of ``like`` (largest stride
    first): for a ``t`` laid out as ``like`` the result is contiguous, so flattening it is a view
    and writing into it writes ``t`` itself."""
    order = sorted(range(like.dim()), key=lambda d: (-like.stride(d), d))
    return t.permute(order)


def broadcast_parameters(model: nn.Module, dist: Dist) -> None:
    if dist.active:
        import torch.distributed as td

        for t in [*model.parameters(), *model.buffers()]:
            td.broadcast(t.data, 0)


class PeerFailure(RuntimeError):
    """Another process of the torchrun job failed (the message names it and its error)."""


_AGREED = "_riskmm_agreed"


def agreed(error: BaseException) -> bool:
    """Whether every process raises ``error`` (or its counterpart) at this point."""
    return bool(getattr(error, _AGREED, False))


def mark_agreed(error: BaseException) -> BaseException:
    """Marks ``error`` as raised on every process (a decision all processes took together)."""
    setattr(error, _AGREED, True)
    return error


def is_collective_error(error: BaseException) -> bool:
    """An error of torch.distributed itself (a dead peer, a timeout): not shareable."""
    if not torch.distributed.is_available():
        return False
    return isinstance(error, getattr(torch.distributed, "DistError", ()))


def agree_on_failure(dist: Dist, error: BaseException | None = None) -> None:
    """A meeting point (module docstring): every process calls it at the same place, those that
    failed with their ``error``. Returns when none failed; otherwise raises on every process
    (:func:`raise_agreed`). Alone: raises ``error`` if given."""
    if not dist.active:
        if exists(error):
            raise mark_agreed(error)
        return
    flag = torch.tensor([0.0 if error is None else 1.0], device=dist.device)
    if all_reduce_sum(flag, dist).item() > 0:
        raise_agreed(dist, error)


def share_failure(error: BaseException, dist: Dist) -> None:
    """Called where ``error`` escapes the loop on this process: unless every process raised it
    already (:func:`agreed`) or a collective raised it, takes it to the next meeting point,
    where every process raises (this one ``error`` itself)."""
    if dist.active and not agreed(error) and not is_collective_error(error):
        agree_on_failure(dist, error)


def _error_line(error: BaseException) -> str:
    text = str(error).strip()
    return (text.splitlines()[0] if text else type(error).__name__)[:300]


def raise_agreed(dist: Dist, error: BaseException | None) -> None:
    """Every process calls this once all know that some process failed: the failed processes'
    first lines are gathered, and every process raises (module docstring)."""
    if not dist.active:
        raise mark_agreed(error)
    import torch.distributed as td

    mine = None
    if exists(error):
        kind = (
            "nonfinite"
            if isinstance(error, NonFiniteLoss)
            else "input"
            if isinstance(error, ValueError | OSError)
            else "error"
        )
        mine = (type(error).__name__, kind, _error_line(error))
    gathered: list = [None] * dist.world
    td.all_gather_object(gathered, mine)
    if exists(error):
        raise mark_agreed(error)
    rank, (name, kind, line) = next((r, g) for r, g in enumerate(gathered) if g is not None)
    where = f"process {rank} of {dist.world} failed"
    if kind == "nonfinite":
        raise mark_agreed(NonFiniteLoss(f"{where}: {line}"))
    if kind == "input":
        raise mark_agreed(ValueError(f"{where}: {line}"))
    raise mark_agreed(PeerFailure(f"{where}: {name}: {line}"))


_all_reduce_sum = all_reduce_sum  # the name the loop used before the move

__all__ = [
    "Dist",
    "parse_device",
    "PeerFailure",
    "agree_on_failure",
    "agreed",
    "all_reduce_sum",
    "average_gradients",
    "broadcast_parameters",
    "mark_agreed",
    "raise_agreed",
    "setup_distributed",
    "share_failure",
    "to_device",
]
