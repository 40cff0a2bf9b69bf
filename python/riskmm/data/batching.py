"""Batching samples: ``collate`` (pad, concatenate, stack) and ``make_loader`` (its DataLoader).

The samples are ``riskmm.data.sample``'s; ``collate`` states each axis' convention, ``make_loader``
uses persistent workers."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch.utils.data import DataLoader, get_worker_info

from riskmm.batch import keys as batch_keys

if TYPE_CHECKING:
    from riskmm.data.sample import V2XSampleDataset

# The key groups collate batches, from the one schema (riskmm.batch.SCHEMA).
META_KEYS = batch_keys("list")
AGENT_KEYS = batch_keys("pad:agent")
GT_KEYS = batch_keys("pad:gt")
VEH_KEYS = batch_keys("pad:veh")
RASTER_KEYS = ("occupancy", "flow")


# The batch is assembled with numpy on views of the tensors: single-threaded and cheap, where
# torch's intra-op threads made collate several times slower on a busy machine.


def _empty(shape: Sequence[int], like: torch.Tensor) -> torch.Tensor:
    """An uninitialised tensor of ``like``'s dtype; inside a DataLoader worker it is allocated in
    shared memory, so sending the batch to the main process does not copy it once more (what
    torch's default_collate does)."""
    if get_worker_info() is None:
        return like.new_empty(shape)
    storage = like._typed_storage()._new_shared(math.prod(shape), device=like.device)
    return like.new(storage).view(tuple(shape))


def _cat(tensors: list[torch.Tensor]) -> torch.Tensor:
    out = _empty((sum(t.shape[0] for t in tensors), *tensors[0].shape[1:]), tensors[0])
    np.concatenate([t.numpy() for t in tensors], out=out.numpy())
    return out


def _stack(tensors: list[torch.Tensor]) -> torch.Tensor:
    out = _empty((len(tensors), *tensors[0].shape), tensors[0])
    np.stack([t.numpy() for t in tensors], out=out.numpy())
    return out


def _pad(tensors: list[torch.Tensor], fill: torch.Tensor | None = None):
    """``[B, n_max, ...]`` (zeros, or ``fill`` in padded rows) and the mask ``[B, n_max]``."""
    n = max(t.shape[0] for t in tensors)
    first = tensors[0]
    out = _empty((len(tensors), n, *first.shape[1:]), first)
    o = out.numpy()
    if fill is None:
        o[...] = 0
    else:
        o[...] = fill.to(first.dtype).numpy()
    mask = torch.zeros((len(tensors), n), dtype=torch.bool)
    for i, t in enumerate(tensors):
        o[i, : t.shape[0]] = t.numpy()
        mask[i, : t.shape[0]] = True
    return out, mask


def collate(samples: list[dict]) -> dict:
    """Batches B samples. One convention per kind of axis:

    * agents ``[A_b, ...]`` → padded ``[B, A, ...]`` (A = the largest A_b) with ``agent_mask
      [B, A]`` bool; the ego is at index 0 of every row. Padded rows are zeros, except
      ``agent_to_ego`` (the identity), so any batched transform stays valid.
    * GT objects ``[G_b, ...]`` → padded ``[B, G, ...]`` with ``gt_mask [B, G]`` (zeros).
    * planner vehicles ``[V_b, ...]`` → padded ``[B, V, ...]`` with ``veh_mask [B, V]`` (zeros;
      the ego at index 0).
    * points ``[N_b, 4]`` → concatenated ``points [ΣN, 4]``; ``point_cloud [ΣN]`` becomes the
      batch cloud index ``(b·A + a)·T_h + k`` with the padded A, so the batch has ``B·A·T_h``
      clouds (those of padded agents empty), cloud c belongs to sample ``c // (A·T_h)``, agent
      ``(c // T_h) % A``, history frame ``c % T_h``, and ``point_cloud`` stays non-decreasing.
    * dense rasters ``occupancy [B, F+1, H, W]``, ``flow [B, F, H, W, 2]`` → stacked.
    * map segments ``[S_b, ...]`` → concatenated ``map_polylines [ΣS, N_w, 8]``,
      ``map_polyline_mask [ΣS, N_w]``; ``map_cell_index [B, H_m, W_m, N_m]`` stacked with each
      sample's indices offset into the concatenation (``-1`` stays -1).
    * meta (``index``, ``scenario``, ``split``, ``ego_id``, ``timestamp``) → lists.

    Samples without the LiDAR (``points`` / ``point_cloud``), the rasters or the map keys give a
    batch without them (the training loop leaves them out when a frozen perception's features
    are cached: ``SampleSource.batch(drop=...)``).
    """
    if not samples:
        raise ValueError("samples: empty batch")
    out: dict = {k: [s[k] for s in samples] for k in META_KEYS}
    for keys, mask_name in (
        (AGENT_KEYS, "agent_mask"),
        (GT_KEYS, "gt_mask"),
        (VEH_KEYS, "veh_mask"),
    ):
        for k in keys:
            fill = torch.eye(4) if k == "agent_to_ego" else None
            out[k], mask = _pad([s[k] for s in samples], fill)
        out[mask_name] = mask
    n_a, th = out["agent_hist_valid"].shape[1:]
    first = samples[0]
    if "points" in first:  # (the LiDAR, the rasters, the map: each may be left out together)
        out["points"] = _cat([s["points"] for s in samples])
        out["point_cloud"] = _cat([s["point_cloud"] for s in samples])
        start, cloud = 0, out["point_cloud"].numpy()
        for b, s in enumerate(samples):
            n = len(s["point_cloud"])
            cloud[start : start + n] += b * n_a * th
            start += n
    for k in RASTER_KEYS:
        if k in first:
            out[k] = _stack([s[k] for s in samples])
    if "map_polylines" in first:
        out["map_polylines"] = _cat([s["map_polylines"] for s in samples])
        out["map_polyline_mask"] = _cat([s["map_polyline_mask"] for s in samples])
        out["map_cell_index"] = cells = _stack([s["map_cell_index"] for s in samples])
        offset, c = 0, cells.numpy()
        for b, s in enumerate(samples):
            c[b][c[b] >= 0] += offset
            offset += s["map_polylines"].shape[0]
    return out


def _keep_freed_memory() -> None:
    """glibc only: keep freed blocks of up to 32 MB in the heap instead of handing them back to
    the OS. A sample allocates and frees some 30 MB of clouds and rasters; by default each of those
    blocks is mmap'ed afresh and every page faulted in again, which costs about as much as the
    numpy work on a small VM. A no-op elsewhere."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 256 << 20)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        pass


class _WorkerInit:
    """A DataLoader worker's start: :func:`_keep_freed_memory`, then the caller's own init."""

    def __init__(self, then: Callable[[int], None] | None):
        self.then = then

    def __call__(self, worker_id: int) -> None:
        _keep_freed_memory()
        if self.then is not None:
            self.then(worker_id)


def make_loader(
    dataset: V2XSampleDataset,
    batch_size: int = 1,
    *,
    shuffle: bool = False,
    num_workers: int = 0,
    seed: int = 0,
    **kwargs,
) -> DataLoader:
    """A DataLoader with :func:`collate` and persistent workers (forked by default). Shuffling
    draws from a generator seeded with ``seed``. In each worker, freed memory is kept for reuse
    (``_keep_freed_memory``; glibc), then ``worker_init_fn`` runs if given. Other arguments go to
    DataLoader."""
    if num_workers > 0:
        kwargs.setdefault("persistent_workers", True)
        kwargs["worker_init_fn"] = _WorkerInit(kwargs.get("worker_init_fn"))
    gen = torch.Generator().manual_seed(seed) if shuffle else None
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=num_workers,
        collate_fn=collate,
        generator=gen,
        **kwargs,
    )
