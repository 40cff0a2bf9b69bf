"""``riskmm synth``: write synthetic V2X scenes in the V2XPnP-Seq layout."""

from __future__ import annotations

import argparse
import math

from riskmm.cli._errors import fail, first_line


def add_parser(sub) -> None:
    from riskmm.data.synth.roads import KINDS
    from riskmm.data.synth.traffic import TrafficConfig

    p = sub.add_parser(
        "synth",
        help="write synthetic V2X scenes in the V2XPnP-Seq layout",
        description="Writes NUM synthetic scenes (crossroad, T-junction, roundabout; 2 CAVs + 2 "
        "infrastructure LiDARs, ray-cast) under DIR/{train,validate,test}/<scenario>/ in the "
        "V2XPnP-Seq format. Same seed and options give byte-identical files.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="dataset root to write")
    p.add_argument("--scenes", type=int, default=20, metavar="NUM", help="number of scenes")
    p.add_argument("--seed", type=int, default=0, help="master seed (non-negative)")
    p.add_argument(
        "--duration",
        type=float,
        default=15.0,
        metavar="S",
        help="recorded seconds per scene (key frames every 0.5 s)",
    )
    p.add_argument(
        "--warmup", type=float, default=10.0, metavar="S", help="seconds simulated before recording"
    )
    p.add_argument(
        "--kinds",
        nargs="+",
        choices=KINDS,
        default=list(KINDS),
        help="road networks, cycled over the scenes",
    )
    p.add_argument(
        "--beams",
        type=int,
        default=32,
        help="LiDAR beams per sensor (e.g. 16 with --azimuths 512 for a small, fast demo set)",
    )
    p.add_argument("--azimuths", type=int, default=1024, help="LiDAR azimuth steps per turn")
    p.add_argument(
        "--spawn-rate",
        type=float,
        default=TrafficConfig.spawn_rate,
        metavar="R",
        help="new vehicles per second per arm (traffic density)",
    )
    p.add_argument(
        "--range",
        type=float,
        default=100.0,
        dest="max_range",
        metavar="M",
        help="LiDAR range in metres",
    )
    p.add_argument(
        "--split",
        type=float,
        nargs=3,
        default=[0.7, 0.15, 0.15],
        metavar=("TRAIN", "VAL", "TEST"),
        help="fractions of scenes per split",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes (scenes generated / frames counted in parallel)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a set riskmm synth wrote in DIR before (DIR must otherwise be empty)",
    )
    p.add_argument(
        "--raw-frames",
        action="store_true",
        help="also write the raw 10 Hz frames between key frames (timestamps stepping by 1), "
        "e.g. for the communication-delay sweep",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument(
        "--stats",
        action="store_true",
        help="print the occlusion statistic of the written set afterwards",
    )
    p.set_defaults(handler=run_cli)


def run_cli(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from riskmm.data.synth import SynthConfig, generate_dataset, occlusion_stats

    cfg = SynthConfig(
        duration_s=args.duration,
        warmup_s=args.warmup,
        kinds=tuple(args.kinds),
        split=tuple(args.split),
        raw_frames=args.raw_frames,
    )
    if not (args.spawn_rate > 0 and math.isfinite(args.spawn_rate)):
        return fail("synth", f"--spawn-rate: must be > 0, got {args.spawn_rate}")
    cfg = replace(cfg, traffic=replace(cfg.traffic, spawn_rate=args.spawn_rate))
    cfg = replace(
        cfg,
        cav_lidar=replace(
            cfg.cav_lidar, beams=args.beams, azimuths=args.azimuths, max_range=args.max_range
        ),
        infra_lidar=replace(
            cfg.infra_lidar, beams=args.beams, azimuths=args.azimuths, max_range=args.max_range
        ),
    )
    try:
        paths = generate_dataset(
            args.out,
            args.scenes,
            args.seed,
            config=cfg,
            workers=args.workers,
            progress=not args.no_progress,
            overwrite=args.overwrite,
        )
    except (ValueError, OSError) as e:  # FileExistsError, an --out that cannot be created
        return fail("synth", first_line(e))
    print(f"wrote {len(paths)} scenes under {args.out}")
    if args.stats:
        st = occlusion_stats(args.out, progress=not args.no_progress, workers=args.workers)
        print(
            f"GT vehicles within 50 m of an ego CAV: {int(st['vehicles'])}; without ego points: "
            f"{int(st['no_ego_points'])}; of those seen by another agent: "
            f"{int(st['seen_by_others_only'])} ({100 * st['fraction']:.1f}% of all)"
        )
    return 0
