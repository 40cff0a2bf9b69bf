"""``riskmm viz``: the paper's interpretation figures (Figs. 3 and 4) from a checkpoint."""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from riskmm.cli._errors import add_overrides, guarded
from riskmm.config import Config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "viz",
        help="draw the paper's interpretation figures (risk map, plan; learned MPC weights)",
        description="For the chosen samples of DIR/SPLIT writes fig3_<scene>_<t>.png (LiDAR of "
        "all agents, GT and detected boxes, predicted futures, the ego's risk map, planned vs GT "
        "path) and fig4_<scene>_<t>.png (the ego's learned Q, R, g, h over the horizon).",
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT")
    p.add_argument("--data", required=True, metavar="DIR")
    p.add_argument("--split", default="test")
    p.add_argument("--index", type=int, nargs="+", default=[0], help="sample indices")
    p.add_argument("--out", default="figures", metavar="DIR")
    add_overrides(p, "data.pos_noise_std=0.4")
    p.set_defaults(handler=run_cli)


def run_cli(args, model_factory: Callable[[Config], nn.Module] | None = None) -> int:
    """The ``riskmm viz`` command."""
    return guarded("viz", lambda: _run(args, model_factory))


def _run(args, model_factory) -> int:
    from riskmm.data import V2XSampleDataset, collate
    from riskmm.engine import model_from_checkpoint
    from riskmm.models import build_model
    from riskmm.report.figures import render

    model, cfg, _ = model_from_checkpoint(
        args.checkpoint, args.set, model_factory=model_factory or build_model
    )
    ds = V2XSampleDataset(args.data, args.split, cfg.data)
    bad = [i for i in args.index if not 0 <= i < len(ds)]
    if bad:
        raise ValueError(f"--index: {bad[0]} out of range for {len(ds)} samples")
    paths = render(model, [collate([ds[i]]) for i in args.index], cfg, args.out)
    for p in paths:
        print(p)
    return 0
