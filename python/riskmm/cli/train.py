"""``riskmm train`` (and ``torchrun --nproc_per_node=N -m riskmm train``)."""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from riskmm.cli._errors import add_overrides, guarded
from riskmm.config import Config, load_config


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train RiskMM (stage 1 then stage 2) on a V2XPnP-Seq-layout data set",
        description="Trains stage 1 (scenario awareness) then stage 2 (the whole pipeline), or "
        "end to end (train.end_to_end), on DIR/train. Writes RUN/config.yaml, RUN/log.jsonl, "
        "RUN/tb/ and RUN/checkpoints/{last,stage1,stage2}.pt. Exit codes: 2 bad input, 3 "
        "non-finite loss (last.pt stays the last good checkpoint), 143 stopped by SIGTERM "
        "(continue with --resume). With train.eval_every=N the validate split is evaluated "
        "every N steps and RUN/checkpoints/best.pt kept by train.select_metric. Multi-GPU / "
        "multi-process: torchrun --nproc_per_node=N -m riskmm train ...",
    )
    p.add_argument("--config", default="demo", help="shipped config name (demo, paper) or YAML")
    p.add_argument("--data", required=True, metavar="DIR", help="data set root")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder")
    add_overrides(p, "train.lr=1e-3")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue RUN from checkpoints/last.pt (its config; --set still applies)",
    )
    p.add_argument(
        "--init",
        default=None,
        metavar="CKPT",
        help="start a fresh run from CKPT's model weights only (fresh optimiser and schedule, "
        "step 0; the config is --config / --set's, and CKPT's weights must fit its model)",
    )
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if present)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(handler=run_cli)


def run_cli(args, model_factory: Callable[[Config], nn.Module] | None = None) -> int:
    """The ``riskmm train`` command (``model_factory`` lets tests train a small model)."""
    from riskmm.models import build_model

    return guarded(
        "train",
        lambda: _run(args, model_factory or build_model),
        resume_hint=f"continue with: riskmm train --data {args.data} --out {args.out} --resume",
    )


def _run(args, model_factory) -> int:
    from riskmm.engine import resume_config, setup_distributed, train

    if args.resume and args.init is not None:
        raise ValueError("--init CKPT starts a fresh run: it cannot be combined with --resume")
    if args.resume:
        cfg = resume_config(args.out, args.set)
    else:
        cfg = load_config(args.config, args.set)
    dist = setup_distributed(args.device, timeout_s=cfg.train.dist_timeout_s)
    try:
        train(
            cfg,
            args.out,
            data_dir=args.data,
            resume=args.resume,
            init_checkpoint=args.init,
            model_factory=model_factory,
            progress=not args.no_progress,
            dist=dist,
        )
    finally:
        if dist.active:
            import torch.distributed as td

            if td.is_initialized():
                td.destroy_process_group()
    return 0
