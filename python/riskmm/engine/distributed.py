"""This process's place in a torchrun job, and the collectives the training loop uses.

``torchrun --nproc_per_node=N -m riskmm train ...``: gloo on the CPU (bound to the loopback
interface when every process is on this host), nccl on GPUs. Every process builds the same model
from the same seed, parameters are broadcast from rank 0 (:func:`broadcast_parameters`), and after
backward the gradients are averaged with one all-reduce of their concatenation
(:func:`average_gradients`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn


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


def setup_distributed(device: str | None = None) -> Dist:
    """Joins the torchrun job given by ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK`` (gloo on the
    CPU, nccl on GPUs), or returns a single-process :class:`Dist`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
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
            td.init_process_group("nccl" if dev.type == "cuda" else "gloo")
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


def average_gradients(params: Sequence[nn.Parameter], dist: Dist) -> None:
    """Averages ``.grad`` over the processes with one all-reduce of their concatenation; a
    parameter that has no gradient on any process keeps ``grad = None``."""
    if not dist.active:
        return
    flat = [p.grad.reshape(-1) if exists(p.grad) else p.new_zeros(p.numel()) for p in params]
    has = torch.tensor([exists(p.grad) for p in params], dtype=flat[0].dtype, device=flat[0].device)
    buf = all_reduce_sum(torch.cat([*flat, has]), dist)
    seen = buf[-len(params) :]
    offset = 0
    for i, p in enumerate(params):
        n = p.numel()
        if seen[i] > 0:
            p.grad = (buf[offset : offset + n] / dist.world).view_as(p).clone()
        offset += n


def broadcast_parameters(model: nn.Module, dist: Dist) -> None:
    if dist.active:
        import torch.distributed as td

        for t in [*model.parameters(), *model.buffers()]:
            td.broadcast(t.data, 0)


_all_reduce_sum = all_reduce_sum  # the name the loop used before the move

__all__ = [
    "Dist",
    "all_reduce_sum",
    "average_gradients",
    "broadcast_parameters",
    "setup_distributed",
    "to_device",
]
