"""The synthetic V2X scene generator (DESIGN §5 "Synthetic scenes"): the embedded default data.

It writes scenes in exactly the V2XPnP-Seq layout and format, so the real reader
(:mod:`riskmm.data`) is what training and the demo use:

* road networks (:mod:`.roads`): crossroad, T-junction, roundabout, as lane graphs written as the
  scenario's vector map (``<split>/<scenario>/map.pkl``);
* traffic (:mod:`.traffic`): cars, vans, trucks and buses on lane routes with IDM car following
  and yielding at conflict points (braking, waiting, merging, crossing), pedestrians on
  crosswalks, parked vehicles; buildings as unlabelled occluders;
* sensors (:mod:`.scene`): two CAVs in the traffic (agent ids 1, 2) and two infrastructure
  LiDARs on the junction's corners (-1, -2), ray-cast with :func:`riskmm.ops.raycast_lidar`
  against every object, so occlusion is physical and cooperation removes some of it;
* key frames at 2 Hz, timestamps stepping by 5; train / validate / test split by scene.

Deterministic: the same ``seed`` (and settings) gives byte-identical files; scene ``i`` depends
only on ``(seed, i)``, so scenes can be generated in parallel.
"""

from __future__ import annotations

import os
import re
from dataclasses import replace
from pathlib import Path

import numpy as np

from riskmm.data.synth.roads import KINDS, RoadNetwork, build_network
from riskmm.data.synth.scene import SensorConfig, SynthConfig, generate_scene, simulate_scene
from riskmm.data.synth.stats import occlusion_stats
from riskmm.data.synth.traffic import Traffic, TrafficConfig

__all__ = [
    "KINDS",
    "RoadNetwork",
    "SensorConfig",
    "SynthConfig",
    "Traffic",
    "TrafficConfig",
    "build_network",
    "generate_dataset",
    "generate_scene",
    "occlusion_stats",
    "scene_plan",
    "simulate_scene",
]


def scene_plan(num_scenes: int, seed: int, cfg: SynthConfig) -> list[tuple[int, str, str, str]]:
    """``(index, split, scenario name, kind)`` of every scene: kinds cycle over the scenes,
    splits are a seeded permutation with ``round(fraction * n)`` validate and test scenes."""
    if isinstance(num_scenes, bool) or not isinstance(num_scenes, int) or num_scenes < 1:
        raise ValueError(f"num_scenes: must be a positive int, got {num_scenes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: must be a non-negative int, got {seed!r}")
    if not cfg.kinds or any(k not in KINDS for k in cfg.kinds):
        raise ValueError(f"kinds: expected a non-empty subset of {KINDS}, got {cfg.kinds!r}")
    if not cfg.duration_s > 0:
        raise ValueError(f"duration_s: must be > 0, got {cfg.duration_s!r}")
    if not cfg.warmup_s >= 0:
        raise ValueError(f"warmup_s: must be >= 0, got {cfg.warmup_s!r}")
    fr = [float(f) for f in cfg.split]
    if len(fr) != 3 or any(f < 0 for f in fr) or sum(fr) <= 0:
        raise ValueError(f"split: expected three non-negative fractions, got {cfg.split!r}")
    total = sum(fr)
    n_val = int(round(fr[1] / total * num_scenes))
    n_test = int(round(fr[2] / total * num_scenes))
    n_train = max(num_scenes - n_val - n_test, 0)
    splits = ["train"] * n_train + ["validate"] * n_val + ["test"] * n_test
    splits = splits[:num_scenes]
    perm = np.random.default_rng([seed, 2**31 - 1]).permutation(num_scenes)
    plan = []
    for i in range(num_scenes):
        kind = cfg.kinds[i % len(cfg.kinds)]
        plan.append((i, splits[int(perm[i])], f"synth_{seed}_{i:04d}_{kind}", kind))
    return plan


def _prepare_root(root: Path, overwrite: bool) -> None:
    """Creates ``root``; refuses a non-empty one unless ``overwrite`` (see generate_dataset)."""
    import shutil

    from riskmm.data.synth.scene import MARKER

    if root.exists() and not root.is_dir():
        raise FileExistsError(f"out_dir: {root} exists and is not a folder")
    if root.is_dir() and any(root.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"out_dir: {root} is not empty (pass overwrite=True / --overwrite to replace a "
                "set riskmm synth wrote there)"
            )
        # Only what a previous run wrote: scene folders carrying the marker (or, from before the
        # marker, named and laid out exactly as a synth scene) inside the split folders; anything
        # else there refuses the whole overwrite before a file is removed.
        splits = ("train", "validate", "test")
        ours, left = [], []
        for entry in sorted(root.iterdir()):
            if entry.name not in splits or not entry.is_dir():
                left.append(entry.name)
                continue
            for scen in sorted(entry.iterdir()):
                if scen.is_dir() and _ours(scen, MARKER):
                    ours.append(scen)
                else:
                    left.append(f"{entry.name}/{scen.name}")
        if left:
            raise FileExistsError(
                f"out_dir: {root} holds files riskmm synth did not write ({left[:5]}); nothing "
                "was removed: remove them or choose another folder"
            )
        for scen in ours:
            shutil.rmtree(scen)
        for split in splits:
            if (root / split).is_dir():
                (root / split).rmdir()
    root.mkdir(parents=True, exist_ok=True)


def _ours(scen: Path, marker: str) -> bool:
    if (scen / marker).is_file():
        return True
    names = {p.name for p in scen.iterdir()}
    return bool(re.fullmatch(r"synth_\d+_\d{4}_(crossroad|t_junction|roundabout)", scen.name)) and (
        names == {"-2", "-1", "1", "2", "map.pkl"}
        and all(
            f.suffix in (".yaml", ".pcd") and f.stem.isdigit()
            for a in ("-2", "-1", "1", "2")
            for f in (scen / a).iterdir()
        )
    )


def _one(args) -> str:
    root, split, name, kind, seed, index, cfg = args
    return os.fspath(generate_scene(root, split, name, kind, seed, index, cfg))


def generate_dataset(
    out_dir: str | os.PathLike,
    num_scenes: int,
    seed: int = 0,
    *,
    config: SynthConfig | None = None,
    workers: int = 1,
    progress: bool = True,
    overwrite: bool = False,
) -> list[Path]:
    """Writes ``num_scenes`` synthetic scenes under ``out_dir`` in the V2XPnP-Seq layout.

    Args:
        out_dir: dataset root; ``<out_dir>/{train,validate,test}/<scenario>/...`` is created.
        num_scenes: number of scenes (each ``config.duration_s`` long).
        seed: master seed (non-negative int); same seed and config → byte-identical files.
        config: generator settings (:class:`SynthConfig`).
        workers: processes generating scenes in parallel (results do not depend on it).
        progress: show a tqdm progress bar.
        overwrite: ``out_dir`` must be missing or empty unless this is set (a folder holding an
            older set would keep its scenes, so a scene could land in two splits); with it, the
            scene folders a previous ``riskmm synth`` wrote (``<split>/<scenario>/`` holding the
            marker ``.riskmm_synth``, or named and laid out exactly as a synth scene) are
            removed first. Anything else in ``out_dir`` raises ``FileExistsError`` before any file
            is removed.

    Returns:
        The scenario folders, in scene order.
    """
    cfg = config or SynthConfig()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be a positive int, got {workers!r}")
    plan = scene_plan(num_scenes, seed, cfg)
    root = Path(os.fspath(out_dir))
    _prepare_root(root, overwrite)
    raw = replace(cfg, raw_frames=True)
    jobs = [
        (os.fspath(root), split, name, kind, seed, i, raw if split in cfg.raw_splits else cfg)
        for i, split, name, kind in plan
    ]
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="synth scenes", unit="scene", disable=not progress)
    out: list[Path] = []
    if workers == 1:
        for job in jobs:
            out.append(Path(_one(job)))
            bar.update(1)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for path in pool.imap(_one, jobs):
                out.append(Path(path))
                bar.update(1)
    bar.close()
    return out
