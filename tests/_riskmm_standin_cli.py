"""``riskmm`` CLI with the test stand-in model (tests/_standin.py) in place of RiskMM.

Usage: ``python tests/_riskmm_standin_cli.py [--slow S] [--save-params PREFIX] <riskmm args>``.
``--save-params`` (train only) trains through :func:`riskmm.train.train` and saves each process's
final parameters to ``PREFIX<rank>.pt`` (the DDP test compares them).
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402

from _standin import StandIn, standin_factory  # noqa: E402
from riskmm.cli import build_parser  # noqa: E402


def main(argv: list[str]) -> int:
    save = None
    while argv and argv[0] in ("--slow", "--save-params"):
        if argv[0] == "--slow":
            StandIn.slow = float(argv[1])
        else:
            save = argv[1]
        argv = argv[2:]
    args = build_parser().parse_args(argv)
    if save is None:
        return int(args.handler(args, model_factory=standin_factory) or 0)
    from riskmm.config import load_config
    from riskmm.train import setup_distributed, train

    dist = setup_distributed("cpu")
    res = train(
        load_config(args.config, args.set),
        args.out,
        data_dir=args.data,
        model_factory=standin_factory,
        progress=False,
        dist=dist,
    )
    torch.save(res.model.state_dict(), f"{save}{dist.rank}.pt")
    if dist.active:
        torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
