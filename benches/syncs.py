"""Host synchronisations per training step, counted on the CPU: ``riskmm.engine.syncs.CountSyncs``
(the aten calls that would make the host wait for a GPU: data-dependent sizes and scalar reads)
around each ``riskmm.engine.loop.train_step`` of a short run of a config, per stage, with the
call sites that make most of them. A stand-in for ``benches/gpu.py``'s CUDA count where there is
no GPU: the CPU runs the Rust ops, not the torch twins CUDA tensors take, so the twins' own
syncs are not in it (tests check that they do not grow with the clouds or boxes); AdamW's
per-parameter ``step.item()`` is a CPU read even under CUDA (and gone with the fused kernel the
loop uses there). Writes the "syncs" section of RESULTS.md.

    PYTHONPATH=python python benches/syncs.py [--config demo] [--steps 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import machine, write_section  # noqa: E402
from riskmm.config import load_config  # noqa: E402
from riskmm.engine import loop  # noqa: E402
from riskmm.engine.syncs import CountSyncs  # noqa: E402

OPTIMIZER_SITE = "engine/precision.py"  # GradScalerLike.step -> optimizer.step()


def count(config: str, steps: int, data: Path) -> dict[int, list[CountSyncs]]:
    per_stage: dict[int, list[CountSyncs]] = {1: [], 2: []}
    real = loop.train_step

    def counted(state, batch, stage, *args, **kwargs):
        with CountSyncs(sites=True) as c:
            out = real(state, batch, stage, *args, **kwargs)
        per_stage[stage].append(c)
        return out

    cfg = load_config(
        config,
        [f"train.steps_stage1={steps}", f"train.steps_stage2={steps}", "train.feature_cache=false"],
    )
    loop.train_step = counted
    try:
        with tempfile.TemporaryDirectory() as run:
            loop.train(cfg, run, data_dir=data, progress=False)
    finally:
        loop.train_step = real
    return per_stage


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default="demo")
    ap.add_argument("--steps", type=int, default=3, help="steps per stage")
    args = ap.parse_args()
    from riskmm.data.synth import SynthConfig, generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        syn = SynthConfig(split=(1.0, 0.0, 0.0), duration_s=6.0)
        syn = replace(
            syn,
            cav_lidar=replace(syn.cav_lidar, beams=16, azimuths=512),
            infra_lidar=replace(syn.infra_lidar, beams=16, azimuths=512),
        )
        generate_dataset(Path(tmp), 2, 0, config=syn, progress=False)
        per_stage = count(args.config, args.steps, Path(tmp))
    lines = [
        "## syncs: host synchronisations per training step (CPU count)",
        "",
        f"Command: `PYTHONPATH=python python benches/syncs.py --config {args.config} --steps "
        f"{args.steps}`  ",
        f"Machine: {machine()}  ",
        f"Run: `riskmm.engine.train` of the `{args.config}` config, {args.steps} steps per stage "
        "(stage 2 without the feature cache), on a 2-scene synthetic set; every "
        "`train_step` under `riskmm.engine.syncs.CountSyncs` (module docstring: what counts).",
        "",
        "| stage | per step (min - max) | without the optimiser's step-count reads | by kind |",
        "|---|---:|---:|---|",
    ]
    sites_text = []
    for stage, runs in per_stage.items():
        if not runs:
            continue
        totals = [c.total for c in runs]
        opt = [sum(n for s, n in c.sites.items() if s.startswith(OPTIMIZER_SITE)) for c in runs]
        rest = [t - o for t, o in zip(totals, opt, strict=True)]
        kinds = ", ".join(f"{k} {n}" for k, n in runs[-1].by_op.most_common())
        lines.append(
            f"| {stage} | {min(totals)} - {max(totals)} | {min(rest)} - {max(rest)} | {kinds} |"
        )
        top = [
            f"`{s}` ×{n}"
            for s, n in runs[-1].sites.most_common(9)
            if not s.startswith(OPTIMIZER_SITE)
        ]
        sites_text.append(f"Stage {stage}, most frequent call sites: {', '.join(top)}.")
    lines += ["", *sites_text]
    body = "\n".join(lines)
    print(body)
    write_section("syncs", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
