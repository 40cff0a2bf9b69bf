"""The samples of a split and the fixed data order (DESIGN §7).

``SampleSource``: ``len(source)`` samples, ``source.batch(indices)`` a collated batch; built once
in memory (the CPU demo) or per batch by a DataLoader. ``epoch_batches``: epoch ``e`` visits
``numpy.random.default_rng([seed, e]).permutation(n)``, split over the processes like
``DistributedSampler`` (padded by wrapping to a multiple of the world size, process ``r`` takes
every ``world``-th index from ``r``), in batches of ``train.batch_size`` (the last one may be
smaller).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence

import numpy as np

from riskmm.config import Config


def exists(v) -> bool:
    return v is not None


class SampleSource:
    """The samples of one split: ``len(source)`` samples, ``source.batch(indices)`` a collated
    batch of those samples (ordered as given), ``source.batches(lists)`` an iterator over several.

    ``in_memory=True`` builds every sample once (with a progress bar) and collates from the list;
    otherwise each batch is built when asked, by a DataLoader with ``num_workers`` workers when
    iterating with :meth:`batches`."""

    def __init__(
        self,
        dataset,
        *,
        in_memory: bool,
        num_workers: int = 0,
        progress: bool = False,
        pin_memory: bool = False,
    ):
        from riskmm.data import collate

        self.dataset = dataset
        self.collate = collate
        self.num_workers = num_workers
        self.pin_memory = bool(pin_memory)
        self._loader = None  # one DataLoader for every pass: its workers persist
        self.samples: list[dict] | None = None
        if in_memory:
            from tqdm import tqdm

            self.samples = [
                dataset[i]
                for i in tqdm(
                    range(len(dataset)),
                    desc="building samples",
                    unit="sample",
                    disable=not progress,
                )
            ]

    def __len__(self) -> int:
        return len(self.samples) if exists(self.samples) else len(self.dataset)

    def batch(self, indices: Sequence[int], drop: Sequence[str] = ()) -> dict:
        """The collated batch of ``indices``; ``drop``: sample keys left out (e.g. the LiDAR and
        the map when a frozen perception's features are cached: what the step never reads)."""
        samples = [self.samples[i] if exists(self.samples) else self.dataset[i] for i in indices]
        if drop:
            samples = [{k: v for k, v in s.items() if k not in drop} for s in samples]
        return self.collate(samples)

    def batches(self, lists: Sequence[Sequence[int]], drop: Sequence[str] = ()) -> Iterator[dict]:
        """The batches of ``lists`` in order (``drop`` as :meth:`batch`; with DataLoader workers
        the keys are built and dropped after the batch arrives)."""
        if exists(self.samples) or self.num_workers == 0:
            for indices in lists:
                yield self.batch(indices, drop)
            return
        if drop:
            for b in self.batches(lists):
                yield {k: v for k, v in b.items() if k not in drop}
            return
        if self._loader is None:
            from riskmm.data import make_loader

            self._sampler = _BatchLists()
            self._loader = make_loader(
                self.dataset,
                num_workers=self.num_workers,
                batch_sampler=self._sampler,
                pin_memory=self.pin_memory,
            )
        self._sampler.lists = [list(map(int, b)) for b in lists]
        yield from self._loader


class _BatchLists:
    """A batch sampler whose batches are set before each pass (the fixed data order), so one
    DataLoader with persistent workers serves every epoch."""

    def __init__(self):
        self.lists: list[list[int]] = []

    def __iter__(self):
        return iter(list(self.lists))

    def __len__(self) -> int:
        return len(self.lists)


def resolve_workers(num_workers: int | str) -> int:
    """``train.num_workers``: an int as given; ``"auto"`` = ``min(8, share − 2)`` where this
    process's share of the cores is more than 4 (its main process and the GPU feeder keep two),
    else 0. ``share`` = cores / ``LOCAL_WORLD_SIZE`` (torchrun's ranks on this node, 1 when
    unset), so 8 ranks on a node do not each start a node's worth of workers."""
    if num_workers != "auto":
        return int(num_workers)
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    try:
        ranks = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        ranks = 1
    share = cores // ranks
    return min(8, share - 2) if share > 4 else 0


def load_split(
    root: str | os.PathLike,
    split: str,
    cfg: Config,
    *,
    progress: bool = False,
    pin_memory: bool | None = None,
) -> SampleSource:
    """The samples of ``split`` under ``root`` (V2XPnP-Seq layout) for ``cfg.data``; batches
    built by workers go to pinned memory when a GPU is there (``pin_memory=None``), so the
    training loop's ``non_blocking`` copies overlap with compute."""
    import torch

    from riskmm.data import V2XSampleDataset

    dataset = V2XSampleDataset(root, split, cfg.data, progress=None if progress else False)
    if len(dataset) == 0:
        raise ValueError(f"{os.fspath(root)}: no samples in split {split!r}")
    return SampleSource(
        dataset,
        in_memory=cfg.train.in_memory,
        num_workers=resolve_workers(cfg.train.num_workers),
        progress=progress,
        pin_memory=torch.cuda.is_available() if pin_memory is None else pin_memory,
    )


def epoch_batches(
    n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1
) -> list[list[int]]:
    """The batches (lists of sample indices) process ``rank`` of ``world`` visits in ``epoch``
    (module docstring: a seeded permutation, split as ``DistributedSampler`` does)."""
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    total = math.ceil(n / world) * world
    if total > n:
        perm = np.concatenate([perm, np.resize(perm, total - n)])
    mine = perm[rank::world].tolist()
    return [mine[i : i + batch_size] for i in range(0, len(mine), batch_size)]


__all__ = ["SampleSource", "epoch_batches", "load_split"]
