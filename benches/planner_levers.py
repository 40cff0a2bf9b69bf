"""What keeps the learned cost map near constant velocity, measured lever by lever (issue 15).

Every variant starts stage 2 from the same stage-1 checkpoint (frozen perception, F_p of every
sample computed once), trains the planning stage for ``--steps`` steps through the real training
loop (``riskmm.engine.train`` with ``train.freeze_perception`` and ``train.feature_cache``), and is
scored on the test split on the same cached features: the ego's ADE (m), its ADE with the risk map
replaced by a uniform one (``RiskMap.override = "uniform"``), ``risk_lift`` / ``risk_entropy`` of
the ego's map, and constant velocity's ADE on the same samples. Each variant is run for every
``--seeds`` seed; the table gives the mean and the per-seed values.

Run: ``python benches/planner_levers.py --data runs/demo/data --stage1
runs/demo/runs/riskmm/checkpoints/stage1.pt`` (writes the "planner levers" section of
benches/RESULTS.md; ``--no-write`` to only print).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _results import machine, write_section  # noqa: E402
from riskmm.batch import ego_rows  # noqa: E402
from riskmm.config import apply_overrides  # noqa: E402
from riskmm.data import V2XSampleDataset, collate  # noqa: E402
from riskmm.engine import SampleSource, load_checkpoint, train  # noqa: E402
from riskmm.engine.loop import FeatureCache  # noqa: E402
from riskmm.metrics import risk as risk_metrics  # noqa: E402
from riskmm.models import build_model  # noqa: E402

VARIANTS = {
    "paper (residual F_r, absolute g)": [],
    "+ route command": ["model.route_command=true"],
    "+ residual cost": ["model.route_command=true", "model.cost_param=residual"],
    "+ attention-only F_r": [
        "model.route_command=true",
        "model.cost_param=residual",
        "model.risk_feature=attention",
    ],
    "+ geometry": [
        "model.route_command=true",
        "model.cost_param=residual",
        "model.risk_feature=attention",
        "model.risk_geometry=true",
    ],
    "+ risk supervision": [
        "model.route_command=true",
        "model.cost_param=residual",
        "model.risk_feature=attention",
        "model.risk_geometry=true",
        "model.risk_supervision=0.1",
    ],
    # the CNN baselines on the same perception, with the same route command
    "cnn_residual (route command)": ["model.planner=cnn_residual", "model.route_command=true"],
    "cnn_planner, direct (route command)": ["model.planner=cnn", "model.route_command=true"],
}


def samples(root: Path, split: str, cfg, cache: Path) -> list[dict]:
    if cache.is_file():
        return torch.load(cache, weights_only=False)
    ds = V2XSampleDataset(root, split, cfg.data)
    out = [ds[i] for i in range(len(ds))]
    torch.save(out, cache)
    return out


@torch.no_grad()
def score(model, test: list[dict], feats: list[torch.Tensor], grid) -> dict:
    model.eval()
    centres = model.risk_map.centres if model.risk_map is not None else None
    ade, ade_u, cv, lifts, ents = [], [], [], [], []
    for i in range(0, len(test), 8):
        batch = collate(test[i : i + 8])
        f = torch.stack(feats[i : i + 8])
        rows = ego_rows(batch)
        out = model(batch, stage=2, features=f)
        plan = out["plan"][rows][..., :2]
        ego = batch["veh_is_ego"].float().argmax(1)
        b = torch.arange(len(rows))
        gt = batch["veh_future"][b, ego][..., :2]
        ok = batch["veh_future_valid"][b, ego].all(1)
        ade += (plan - gt).norm(dim=-1).mean(1)[ok].tolist()
        v0 = batch["veh_speed"][b, ego]
        t = 0.5 * torch.arange(1, gt.shape[1] + 1)
        cvp = torch.stack([v0[:, None] * t, torch.zeros_like(v0[:, None] * t)], -1)
        cv += (cvp - gt).norm(dim=-1).mean(1)[ok].tolist()
        if centres is not None:
            cells = risk_metrics.batch_conflict_cells(batch, centres)[rows]
            w = out["risk_map"][rows]
            lv = risk_metrics.lift(w, cells)
            lifts += lv[~torch.isnan(lv)].tolist()
            ents += risk_metrics.entropy(w).tolist()
            model.risk_map.override = "uniform"
            try:
                plan_u = model(batch, stage=2, features=f)["plan"][rows][..., :2]
            finally:
                model.risk_map.override = None
            ade_u += (plan_u - gt).norm(dim=-1).mean(1)[ok].tolist()
    mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
    return {
        "ade": mean(ade),
        "ade_uniform": mean(ade_u),
        "cv_ade": mean(cv),
        "risk_lift": mean(lifts),
        "risk_entropy": mean(ents),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--stage1", required=True, type=Path)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--only", nargs="*", default=None, help="variant names (default: all)")
    ap.add_argument("--extra", nargs="*", default=[], help="overrides for every variant")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/levers"))
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    ckpt = load_checkpoint(args.stage1)
    base = apply_overrides(ckpt["config"], [])
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train_s = samples(args.data, "train", base, args.out / "train_samples.pt")
    test_s = samples(args.data, "test", base, args.out / "test_samples.pt")
    print(f"{len(train_s)} train / {len(test_s)} test samples ({time.perf_counter() - t0:.0f} s)")

    # F_p of every sample under the frozen stage-1 perception, once.
    t0 = time.perf_counter()
    perception = build_model(base)
    perception.load_state_dict(ckpt["model"], strict=False)
    perception.eval()

    class Source(SampleSource):
        def __init__(self, s):
            self.samples, self.dataset, self.collate, self.num_workers = s, None, collate, 0

    src = Source(train_s)
    cache = FeatureCache()
    cache.fill(perception, src, torch.device("cpu"))
    with torch.no_grad():
        test_f = []
        for i in range(0, len(test_s), 8):
            test_f += list(perception.scene_feature(collate(test_s[i : i + 8]))["features"])
    print(f"features in {time.perf_counter() - t0:.0f} s")

    rows = {}
    names = args.only or list(VARIANTS)
    for name in names:
        per_seed = []
        for seed in args.seeds:
            cfg = apply_overrides(
                base,
                [
                    *VARIANTS[name],
                    *args.extra,
                    "train.steps_stage1=0",
                    f"train.steps_stage2={args.steps}",
                    f"train.batch_size={args.batch}",
                    f"train.lr={args.lr}",
                    f"train.seed={seed}",
                    "train.freeze_perception=true",
                    "train.feature_cache=true",
                    f"train.checkpoint_every={max(args.steps, 1)}",
                ],
            )
            t0 = time.perf_counter()
            res = train(
                cfg,
                args.out / "run",
                data=src,
                progress=False,
                init_state=ckpt["model"],
                feature_cache=cache,
            )
            dt = time.perf_counter() - t0
            sc = score(res.model, test_s, test_f, base.data.bev_grid())
            sc["train_s"] = dt
            per_seed.append(sc)
            print(name, seed, json.dumps({k: round(v, 4) for k, v in sc.items()}), flush=True)
        rows[name] = per_seed

    lines = [
        f"Stage 2 only, from `{args.stage1}` (frozen perception, cached F_p), {args.steps} steps "
        f"of batch {args.batch}, lr {args.lr}, seeds {args.seeds}; test split "
        f"({len(test_s)} samples); extra overrides {args.extra or 'none'}. Mean over seeds "
        "(per-seed values in brackets). ADE of the ego (m); `uniform` = the same model with its "
        "risk map replaced by the uniform one.",
        "",
        "| variant | ADE | ADE, uniform map | Δ uniform | risk_lift | risk_entropy | CV ADE "
        "| train s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, per in rows.items():

        def col(k, per=per):
            vals = [p[k] for p in per]
            m = statistics.fmean(vals)
            each = f" [{', '.join(f'{v:.3f}' for v in vals)}]" if len(vals) > 1 else ""
            return f"{m:.3f}{each}"

        rel = statistics.fmean(p["ade_uniform"] / p["ade"] - 1 for p in per) if per else 0.0
        lines.append(
            f"| {name} | {col('ade')} | {col('ade_uniform')} | {100 * rel:+.1f} % | "
            f"{col('risk_lift')} | {col('risk_entropy')} | {col('cv_ade')} | "
            f"{statistics.fmean(p['train_s'] for p in per):.0f} |"
        )
    table = "\n".join(lines)
    print(table)
    if not args.no_write:
        cmd = "python benches/planner_levers.py " + " ".join(sys.argv[1:])
        write_section("planner levers", f"`{cmd}` ({machine()})\n\n{table}\n")


if __name__ == "__main__":
    main()
