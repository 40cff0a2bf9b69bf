"""``riskmm demo``: the whole study on synthetic scenes (README's first command)."""

from __future__ import annotations

from pathlib import Path

from riskmm.cli._errors import add_overrides, guarded
from riskmm.config import load_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="synthesise scenes, train riskmm and its baselines, evaluate, write a report",
        description="Synthesises a V2X set (cached under DIR/data; train / validate / test), "
        "trains the riskmm and ego_only perceptions, then riskmm, riskmm_star, ego_only, "
        "cnn_planner and cnn_residual with three stage-2 seeds each, evaluates them on the test "
        "split with the route_cv, constant-velocity and GT-trajectory references, the reference "
        "maps and the mean-map / uniform-map ablations, decides the expected orderings by a "
        "paired bootstrap over test scenes and seeds, drives them in closed loop, and writes "
        "DIR/report.md, DIR/report.json, DIR/closed_loop.json and DIR/figures/. About 17 "
        "minutes on 2 CPU cores; --quick about 1. --seed is the synthesis seed.",
    )
    p.add_argument("--out", default="runs/demo", metavar="DIR")
    p.add_argument("--quick", action="store_true", help="a small CI-sized run")
    p.add_argument("--seed", type=int, default=0)
    add_overrides(p, "model.fusion=none")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=run_cli)


def run_cli(args, model_factory=None) -> int:
    """The ``riskmm demo`` command."""
    return guarded(
        "demo",
        lambda: _run(args, model_factory),
        resume_hint=f"run the same riskmm demo command again (the scenes under "
        f"{Path(args.out) / 'data'} are reused; training starts over)",
    )


def _run(args, model_factory) -> int:
    from riskmm.demo import run_demo

    load_config("demo", args.set)  # a bad --set fails before anything is written
    rep = run_demo(
        args.out,
        quick=args.quick,
        seed=args.seed,
        overrides=tuple(args.set),
        progress=not args.no_progress,
        model_factory=model_factory,
    )
    from riskmm.engine.evaluation import METRICS
    from riskmm.report.tables import markdown_table

    print(markdown_table(rep["rows"], METRICS))
    print(f"\nreport: {Path(args.out) / 'report.md'}")
    return 0
