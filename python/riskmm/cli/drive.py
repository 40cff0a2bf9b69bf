"""``riskmm drive``: policies driving in the closed-loop world (DESIGN §9); writes
``closed_loop.json`` and GIFs."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from riskmm.cli._errors import guarded


def add_parser(sub) -> None:
    p = sub.add_parser(
        "drive",
        help="drive checkpoints / rule policies in closed loop; collisions, progress, score",
        description="Runs every policy on --scenes synthesised worlds (a seed no training scene "
        "used: --seed) in which the ego is driven by the policy and the traffic reacts; writes "
        "DIR/closed_loop.json (per episode and aggregated, 95 %% bootstrap intervals over "
        "episodes) and DIR/gifs/*.gif. The expert (the generator's own driver) always runs: "
        "progress is measured against it.",
    )
    p.add_argument(
        "--checkpoint",
        nargs="+",
        default=[],
        metavar="[NAME=]CKPT",
        help="checkpoints to drive (NAME defaults to the run folder's name)",
    )
    p.add_argument(
        "--policy",
        nargs="+",
        default=[],
        choices=("expert", "constant_velocity", "route_cv"),
        help="built-in policies to drive too",
    )
    p.add_argument("--scenes", type=int, default=12, metavar="N")
    p.add_argument("--seed", type=int, default=1000, metavar="S")
    p.add_argument("--delay-ms", type=float, default=0.0, metavar="D")
    p.add_argument("--horizon-s", type=float, default=15.0)
    p.add_argument("--beams", type=int, default=16, help="LiDAR beams (the demo's: 16)")
    p.add_argument("--azimuths", type=int, default=512, help="LiDAR azimuths (the demo's: 512)")
    p.add_argument("--gif", type=int, default=1, metavar="K", help="episodes animated per policy")
    p.add_argument("--out", default="runs/drive", metavar="DIR")
    p.add_argument("--device", default=None)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=run_cli)


def run_cli(args) -> int:
    return guarded("drive", lambda: _run(args))


def _checkpoints(specs) -> dict[str, str]:
    out = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep:
            path = spec
            p = Path(spec).resolve()
            name = p.parent.parent.name if p.parent.name == "checkpoints" else p.stem
        if not Path(path).is_file():
            raise ValueError(f"--checkpoint: {path}: no such file")
        out[name] = path
    return out


def _run(args) -> int:
    from riskmm.drive import Driver, DriverPolicy, RulePolicy
    from riskmm.drive.closed_loop import (
        CLOSED_LOOP_CLAIMS,
        animate,
        closed_loop_report,
        closed_loop_table,
        episode_scenes,
        run_policies,
        synth_for_drive,
    )

    if args.scenes < 1:
        raise ValueError(f"--scenes: must be >= 1, got {args.scenes}")
    if not (args.horizon_s > 0 and math.isfinite(args.horizon_s)):
        raise ValueError(f"--horizon-s: must be a finite number > 0, got {args.horizon_s}")
    if args.delay_ms < 0:
        raise ValueError(f"--delay-ms: must be >= 0, got {args.delay_ms}")
    ckpts = _checkpoints(args.checkpoint)
    if not ckpts and not args.policy:
        raise ValueError("give --checkpoint CKPT and / or --policy NAME")
    out = Path(args.out)
    try:
        (out / "gifs").mkdir(parents=True, exist_ok=True)
        probe = out / ".riskmm_write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise OSError(e.errno, f"--out: cannot write {out}: {e.strerror}") from None
    policies: dict[str, object] = {"expert": "expert"}
    for name in args.policy:
        if name != "expert":
            policies[name] = RulePolicy(name)
    overrides = [f"data.delay_ms={args.delay_ms}"] if args.delay_ms else []
    grid = None
    for name, path in ckpts.items():
        drv = Driver.from_checkpoint(path, device=args.device, overrides=overrides)
        grid = drv.model.grid
        policies[name] = DriverPolicy(drv)
    synth = synth_for_drive(args.beams, args.azimuths)
    scenes = episode_scenes(args.scenes, args.seed)
    settings = {
        "scenes": args.scenes,
        "seed": args.seed,
        "delay_ms": args.delay_ms,
        "horizon_s": args.horizon_s,
        "beams": args.beams,
        "azimuths": args.azimuths,
        "checkpoints": {k: os.fspath(v) for k, v in ckpts.items()},
    }
    done: dict = {}

    def keep(name, i):
        return i < args.gif and name in ckpts

    try:
        episodes = run_policies(
            scenes,
            policies,
            synth,
            args.horizon_s,
            progress=not args.no_progress,
            keep_frames=keep,
            done=done,
        )
    except KeyboardInterrupt:
        rep = closed_loop_report(done, {**settings, "interrupted": True}, CLOSED_LOOP_CLAIMS)
        (out / "closed_loop.json").write_text(json.dumps(rep, indent=2))
        raise
    rep = closed_loop_report(episodes, settings, CLOSED_LOOP_CLAIMS)
    (out / "closed_loop.json").write_text(json.dumps(rep, indent=2))
    for name, eps in episodes.items():
        for i, ep in enumerate(eps):
            if ep.frames and grid is not None:
                animate(ep, out / "gifs" / f"{name}_{i:02d}.gif", grid)
    print(closed_loop_table(rep))
    print(f"\nwrote {out / 'closed_loop.json'}")
    return 0
