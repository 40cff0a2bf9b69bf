"""Why the learned MPC loses, and what each planner lever does: scored on the VALIDATE split only.

The protocol (DESIGN §8): everything that chooses reads validate; this script never builds a test
sample (it has no option to), so its tables may be used to choose levers.

Every variant starts stage 2 from the same stage-1 checkpoint (frozen perception, F_p of every
train sample computed once: ``train.freeze_perception`` + ``train.feature_cache``), trains the
planning stage for ``--steps`` steps through the real loop (``riskmm.engine.train``) for every
``--seeds`` seed, and is evaluated on validate by :func:`riskmm.engine.evaluate` (the same code as
``riskmm eval``) with the validate perception computed once and shared:

* ``ADE`` (m) of the ego, ``CR``; ``mean map``: its ADE with W_r replaced at test time by its own
  mean ego map over the train split (carried to every vehicle's pose), the ablation "does the plan
  read the scene through the map"; ``lift``: risk_lift of the learned map and of that mean map;
* the diagnosis columns (per validate sample, the ego's plan against its GT future): the error
  along the GT path's heading and across it, and the ADE on the samples whose ego command is a
  turn, on those starting (nearly) at rest (v0 < 1 m/s), and on the rest;
* references on the same samples: constant velocity, ``route_cv``.

``--floors`` also prints what each planning frame can represent at all (no learning): the MPC of
``model.plan_frame`` tracking the GT future with large weights (a lower bound of the ADE that any
cost map can reach in that frame).

Run: ``python benches/planner_levers.py --data runs/demo/data --stage1
runs/demo/runs/riskmm/checkpoints/stage1.pt --seeds 0 1 2`` (writes the "planner levers"
section of benches/RESULTS.md; ``--no-write`` to only print).
"""

from __future__ import annotations

import argparse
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
from riskmm.data import V2XSampleDataset  # noqa: E402
from riskmm.engine import SampleSource, evaluate, load_checkpoint, load_split, train  # noqa: E402
from riskmm.engine.evaluation import (  # noqa: E402
    _batch_key,
    gaussian_map,
    mean_ego_risk_map,
    perception_outputs,
)
from riskmm.engine.loop import FeatureCache  # noqa: E402
from riskmm.frames import KEY_DT, ROUTE_SPACING  # noqa: E402
from riskmm.frenet import cartesian_to_frenet  # noqa: E402
from riskmm.models import build_model  # noqa: E402

SPLIT = "validate"  # the only split scored here (module docstring)
BASE = [
    "model.route_command=true",
    "model.cost_param=residual",
    "model.risk_feature=attention",
    "model.risk_geometry=true",
    "model.risk_supervision=0.1",
]
VARIANTS = {
    "demo (ego frame)": BASE,
    "route frame": [*BASE, "model.plan_frame=route"],
    "cnn_residual": ["model.planner=cnn_residual", "model.route_command=true"],
    "cnn_planner (direct)": ["model.planner=cnn", "model.route_command=true"],
}


@torch.no_grad()
def breakdown(model, source: SampleSource, perception: dict, risk_override=None) -> dict:
    """Per validate sample (ego future fully valid): the ego's errors, split as the module
    docstring says."""
    model.eval()
    rm = getattr(model, "risk_map", None)
    old = getattr(rm, "override", None)
    if rm is not None:
        rm.override = risk_override
    rows_out = {"ade": [], "along": [], "across": [], "turn": [], "rest": []}
    try:
        for start in range(0, len(source), 8):
            idx = list(range(start, min(start + 8, len(source))))
            batch = source.batch(idx)
            key = _batch_key(batch)  # the shared-perception key of riskmm.engine.evaluation
            if key not in perception:
                perception[key] = perception_outputs(model, batch)
            out = model(batch, stage=2, features=perception[key])
            rows = ego_rows(batch)
            plan = out["plan"][rows].double()
            b = torch.arange(len(rows))
            ego = batch["veh_is_ego"].float().argmax(1)
            gt = batch["veh_future"][b, ego].double()
            ok = batch["veh_future_valid"][b, ego].all(1)
            e = plan[..., :2] - gt[..., :2]
            c, s = gt[..., 2].cos(), gt[..., 2].sin()
            along = (e[..., 0] * c + e[..., 1] * s).abs().mean(1)
            across = (-e[..., 0] * s + e[..., 1] * c).abs().mean(1)
            ade = e.norm(dim=-1).mean(1)
            cmd = batch["veh_command"][b, ego].argmax(-1)
            v0 = batch["veh_speed"][b, ego]
            for i in torch.nonzero(ok).flatten().tolist():
                rows_out["ade"].append(float(ade[i]))
                rows_out["along"].append(float(along[i]))
                rows_out["across"].append(float(across[i]))
                rows_out["turn"].append(bool(cmd[i] != 1))
                rows_out["rest"].append(bool(v0[i] < 1.0))
    finally:
        if rm is not None:
            rm.override = old
    a = {k: np.asarray(v) for k, v in rows_out.items()}

    def m(mask):
        return float(a["ade"][mask].mean()) if mask.any() else float("nan")

    turn, rest = a["turn"], a["rest"]
    return {
        "along": float(a["along"].mean()),
        "across": float(a["across"].mean()),
        "ade_turn": m(turn),
        "ade_start": m(rest),
        "ade_other": m(~turn & ~rest),
        "n_turn": int(turn.sum()),
        "n_start": int(rest.sum()),
        "n": len(a["ade"]),
    }


@torch.no_grad()
def floors(source: SampleSource, frame: str) -> dict:
    """ADE of the MPC in ``frame`` tracking each ego's GT future (Q large on s, l, φ, a small R):
    what the frame's linearised dynamics can represent (module docstring)."""
    from riskmm.config import ModelConfig
    from riskmm.models.planner import MPCPlanner

    planner = MPCPlanner(ModelConfig(plan_frame=frame))
    ade, n_ok = [], 0
    for start in range(0, len(source), 16):
        batch = source.batch(list(range(start, min(start + 16, len(source)))))
        b = torch.arange(batch["veh_mask"].shape[0])
        ego = batch["veh_is_ego"].float().argmax(1)
        ok = batch["veh_future_valid"][b, ego].all(1)
        gt = batch["veh_future"][b, ego].double()[ok]
        v0 = batch["veh_speed"][b, ego].double()[ok]
        route = batch["veh_route"][b, ego].double()[ok]
        n = len(gt)
        if n == 0:
            continue
        n_ok += n
        if frame == "route":
            s, lat, phi = cartesian_to_frenet(route, gt, ROUTE_SPACING)
        else:
            s, lat, phi = gt[..., 0], gt[..., 1], gt[..., 2]
        t = gt.shape[1] + 1
        target = torch.zeros(n, t, 4, dtype=torch.float64)
        target[:, 1:, 0], target[:, 1:, 2], target[:, 1:, 3] = s, lat, phi
        target[:, :, 1] = v0[:, None]
        target[:, 1:, 1] = torch.cat([(s[:, :1]) / KEY_DT, s.diff(dim=1) / KEY_DT], 1)
        qd = torch.tensor([100.0, 1.0, 100.0, 10.0], dtype=torch.float64)
        q = torch.diag_embed(qd.expand(n, t, 4)).clone()
        cost = {
            "Q": q,
            "R": 1e-3 * torch.eye(2, dtype=torch.float64).expand(n, t, 2, 2).clone(),
            "g": -(qd * target),
            "h": torch.zeros(n, t, 2, dtype=torch.float64),
        }
        size = torch.tensor([[4.5, 1.9]], dtype=torch.float64).expand(n, 2)
        plan = planner(cost, v0, size, route if frame == "route" else None)["plan"]
        ade += (plan[..., :2] - gt[..., :2]).norm(dim=-1).mean(1).tolist()
    return {"ade": float(np.mean(ade)), "samples": n_ok}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--stage1", required=True, type=Path)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--lr", type=float, default=None, help="default: the checkpoint config's")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--only", nargs="*", default=None, help="variant names (default: all)")
    ap.add_argument("--variant", nargs="*", default=[], help="extra NAME=OVR,OVR,... variants")
    ap.add_argument("--extra", nargs="*", default=[], help="overrides for every variant")
    ap.add_argument("--floors", action="store_true", help="also the frames' tracking floors")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/levers"))
    ap.add_argument("--section", default="planner levers")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    variants = dict(VARIANTS)
    for v in args.variant:
        name, _, ovr = v.partition("=")
        variants[name] = [o for o in ovr.split(",") if o]

    ckpt = load_checkpoint(args.stage1)
    base = apply_overrides(ckpt["config"], ["train.in_memory=true", "train.num_workers=0"])
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train_src = load_split(args.data, "train", base)
    val_src = SampleSource(V2XSampleDataset(args.data, SPLIT, base.data), in_memory=True)
    print(f"{len(train_src)} train / {len(val_src)} {SPLIT} samples", flush=True)
    print(f"({time.perf_counter() - t0:.0f} s)", flush=True)

    lines_floor = []
    if args.floors:
        for frame in ("ego", "route"):
            f = floors(val_src, frame)
            lines_floor.append(f"| {frame} | {f['ade']:.3f} | {f['samples']} |")
            print("floor", frame, f, flush=True)

    perception = build_model(base)
    perception.load_state_dict(ckpt["model"], strict=False)
    perception.eval()
    cache = FeatureCache()
    cache.fill(perception, train_src, torch.device("cpu"))
    val_perc: dict = {}
    gauss = gaussian_map(base.data.bev_grid())

    rows = {}
    refs = None
    for name in args.only or list(variants):
        per_seed = []
        for seed in args.seeds:
            lr = [] if args.lr is None else [f"train.lr={args.lr}"]
            cfg = apply_overrides(
                base,
                [
                    *lr,
                    "train.steps_stage1=0",
                    f"train.steps_stage2={args.steps}",
                    f"train.batch_size={args.batch}",
                    f"train.checkpoint_every={max(args.steps, 1)}",
                    *variants[name],  # a variant may set steps, batch, lr
                    *args.extra,
                    f"train.seed={seed}",
                    "train.freeze_perception=true",
                    "train.feature_cache=true",
                ],
            )
            t0 = time.perf_counter()
            res = train(
                cfg,
                args.out / "run",
                data=train_src,
                progress=False,
                init_state=ckpt["model"],
                feature_cache=cache,
            )
            dt = time.perf_counter() - t0
            model = res.model
            has_map = getattr(model, "risk_map", None) is not None
            ref_maps = {}
            if has_map:
                ref_maps = {
                    "mean_map": mean_ego_risk_map(model, train_src, features=cache),
                    "gaussian": gauss,
                }
            r = evaluate(
                model, val_src, cfg, perception=val_perc, n_boot=0, reference_maps=ref_maps
            )
            sc = {
                "ade": r["metrics"]["ade"],
                "cr": r["metrics"]["cr"],
                "train_s": dt,
                **breakdown(model, val_src, val_perc),
            }
            refs = r["references"]
            if has_map:
                rm = evaluate(
                    model,
                    val_src,
                    cfg,
                    perception=val_perc,
                    n_boot=0,
                    risk_override=ref_maps["mean_map"],
                )
                sc["ade_mean_map"] = rm["metrics"]["ade"]
                sc["lift"] = r["metrics"]["risk_lift"]
                sc["lift_mean_map"] = r["reference_maps"]["mean_map"]["risk_lift"]
                sc["lift_gaussian"] = r["reference_maps"]["gaussian"]["risk_lift"]
            per_seed.append(sc)
            print(name, seed, {k: round(v, 3) for k, v in sc.items()}, flush=True)
        rows[name] = per_seed

    def col(per, k, digits=3):
        vals = [p.get(k, float("nan")) for p in per]
        m = statistics.fmean(vals)
        each = f" [{', '.join(f'{v:.{digits}f}' for v in vals)}]" if len(vals) > 1 else ""
        return f"{m:.{digits}f}{each}"

    n = next(iter(rows.values()))[0]
    lines = [
        f"Stage 2 only, from `{args.stage1}` (frozen perception, cached F_p), {args.steps} steps "
        f"of batch {args.batch}, seeds {args.seeds}; scored on the **{SPLIT}** split "
        f"({len(val_src)} samples, {n['n']} with a full ego future: {n['n_turn']} with a turn "
        f"command, {n['n_start']} starting at < 1 m/s); extra overrides {args.extra or 'none'}. "
        "Mean over seeds, per-seed values in brackets. ADE of the ego (m); `mean map`: the same "
        "model with W_r replaced by its mean train ego map; `along` / `across`: mean absolute "
        "error along / across the GT heading; `turn`, `start`, `other`: ADE on turn-command "
        "samples, on samples starting below 1 m/s, on the rest.",
        "",
        "| variant | ADE | ADE, mean map | CR | along | across | turn | start | other "
        "| lift (mean map, gaussian) | train s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, per in rows.items():
        lift = (
            f"{col(per, 'lift', 2)} ({col(per, 'lift_mean_map', 2)}, "
            f"{col(per, 'lift_gaussian', 2)})"
            if "lift" in per[0]
            else "–"
        )
        mean_map = col(per, "ade_mean_map") if "ade_mean_map" in per[0] else "–"
        lines.append(
            f"| {name} | {col(per, 'ade')} | {mean_map} | {col(per, 'cr')} | "
            f"{col(per, 'along')} | {col(per, 'across')} | {col(per, 'ade_turn')} | "
            f"{col(per, 'ade_start')} | {col(per, 'ade_other')} | {lift} | "
            f"{statistics.fmean(p['train_s'] for p in per):.0f} |"
        )
    if refs:
        lines += [
            "",
            f"References on the same samples: constant velocity ADE "
            f"{refs['constant_velocity']['ade']:.3f} m, route_cv ADE {refs['route_cv']['ade']:.3f}"
            f" m (CR {refs['constant_velocity']['cr']:.3f} / {refs['route_cv']['cr']:.3f}).",
        ]
    if lines_floor:
        lines += [
            "",
            "What each planning frame can represent (the MPC tracking the GT future with large "
            "weights, no learning):",
            "",
            "| plan_frame | ADE floor (m) | samples |",
            "|---|---|---|",
            *lines_floor,
        ]
    table = "\n".join(lines)
    print(table)
    if not args.no_write:
        cmd = "python benches/planner_levers.py " + " ".join(sys.argv[1:])
        write_section(args.section, f"`{cmd}` ({machine()})\n\n{table}\n")


if __name__ == "__main__":
    main()
