"""``riskmm eval``: every metric of DESIGN §7 for a checkpoint, and the robustness sweep."""

from __future__ import annotations

import json
import os
from collections.abc import Callable

from torch import nn

from riskmm.cli._errors import add_overrides, guarded
from riskmm.config import Config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a checkpoint: every metric (AP, EPA, occupancy, ADE, CR, bits, latency)",
        description="Evaluates CKPT on DIR/SPLIT, prints a markdown table (with the constant-"
        "velocity and GT-trajectory references) and writes JSON. --sweep adds the paper's "
        "robustness grid (position / heading noise, delay) and its figure. A missing, truncated "
        "or foreign checkpoint exits 2.",
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT")
    p.add_argument("--data", required=True, metavar="DIR")
    p.add_argument("--split", default="test")
    add_overrides(p, "data.pos_noise_std=0.4")
    p.add_argument(
        "--out",
        default=None,
        metavar="F.json",
        help="JSON output (default: eval.json next to the checkpoint's run)",
    )
    p.add_argument(
        "--sweep",
        action="store_true",
        help="also run the robustness grid; writes F.sweep.json and F.sweep.png",
    )
    p.add_argument(
        "--batch-size",
        type=int,
        default=8,
        metavar="N",
        help="samples per forward (default 8; the metrics depend on it only through float "
        "rounding, latency_ms is the batch's time over its size: --batch-size 1 for the "
        "per-frame latency)",
    )
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if present)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=run_cli)


def run_cli(args, model_factory: Callable[[Config], nn.Module] | None = None) -> int:
    """The ``riskmm eval`` command (``model_factory`` lets tests evaluate a small model)."""
    return guarded("eval", lambda: _run(args, model_factory))


def _run(args, model_factory) -> int:

    from riskmm.data import V2XSampleDataset
    from riskmm.engine import SampleSource, evaluate, model_from_checkpoint, sweep
    from riskmm.engine.distributed import parse_device
    from riskmm.models import build_model
    from riskmm.report.figures import plot_sweep
    from riskmm.report.tables import json_safe, markdown_table, result_rows

    device = parse_device(args.device)
    model, cfg, ckpt = model_from_checkpoint(
        args.checkpoint, args.set, device=device, model_factory=model_factory or build_model
    )

    def make_source(c: Config) -> SampleSource:
        ds = V2XSampleDataset(
            args.data, args.split, c.data, progress=None if not args.no_progress else False
        )
        return SampleSource(ds, in_memory=False)

    source = make_source(cfg)
    if len(source) == 0:
        raise ValueError(f"{args.data}: no samples in split {args.split!r}")
    if args.batch_size < 1:
        raise ValueError(f"--batch-size: must be >= 1, got {args.batch_size}")
    result = evaluate(
        model,
        source,
        cfg,
        device=device,
        progress=not args.no_progress,
        batch_size=args.batch_size,
    )
    result["meta"].update(
        checkpoint=os.fspath(args.checkpoint),
        split=args.split,
        step=ckpt["step"],
        overrides=list(args.set),
    )
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(args.checkpoint)), "eval.json")
    result.pop("bootstrap", None)  # the resampled values (numpy), for paired comparisons
    result.pop("ratio_tables", None)  # per-scene sums (numpy), for the seeds × scenes bootstrap
    with open(out, "w") as f:
        json.dump(json_safe(result), f, indent=2)
    print(markdown_table(result_rows("model", result)))
    print(f"\nwrote {out}")
    if args.sweep:
        res = sweep(
            {"model": model},
            make_source,
            cfg,
            device=device,
            progress=not args.no_progress,
            batch_size=args.batch_size,
        )
        stem = out[: -len(".json")] if out.endswith(".json") else out
        with open(stem + ".sweep.json", "w") as f:
            json.dump(json_safe(res), f, indent=2)
        plot_sweep(res, stem + ".sweep.png")
        print(f"wrote {stem}.sweep.json and {stem}.sweep.png")
    return 0
