"""``riskmm`` CLI with the test stand-in model (tests/_standin.py) in place of RiskMM.

Usage: ``python tests/_riskmm_standin_cli.py [--slow S] [--pause-at N FILE] [--save-params
PREFIX] [--exit-file PREFIX] <riskmm args>``. ``--pause-at``: the N-th training forward waits until
FILE exists (``StandIn.pause_at``). ``--save-params`` (train only) trains through
:func:`riskmm.engine.train` and saves each process's final parameters to ``PREFIX<rank>.pt`` (the
DDP tests compare them). ``--exit-file``: each process writes how it ended (``exit <code>`` or
``raised <type>: <first line>``) to ``PREFIX<rank>`` (the failure tests read them).
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402

from _standin import StandIn, standin_factory  # noqa: E402
from riskmm.cli import build_parser  # noqa: E402


def main(argv: list[str]) -> int:
    save = exit_file = None
    while argv and argv[0] in ("--slow", "--save-params", "--pause-at", "--exit-file"):
        if argv[0] == "--slow":
            StandIn.slow = float(argv[1])
        elif argv[0] == "--pause-at":
            StandIn.pause_at, StandIn.release = int(argv[1]), argv[2]
            argv = argv[1:]
        elif argv[0] == "--exit-file":
            exit_file = argv[1]
        else:
            save = argv[1]
        argv = argv[2:]
    if exit_file is None:
        return run(argv, save)
    where = f"{exit_file}{os.environ.get('RANK', '0')}"
    try:
        code = run(argv, save)
    except BaseException as e:
        with open(where, "w") as f:
            f.write(f"raised {type(e).__name__}: {(str(e).strip().splitlines() or [''])[0]}\n")
        raise
    with open(where, "w") as f:
        f.write(f"exit {code}\n")
    return code


def run(argv: list[str], save: str | None) -> int:
    args = build_parser().parse_args(argv)
    if save is None:
        return int(args.handler(args, model_factory=standin_factory) or 0)
    from riskmm.config import load_config
    from riskmm.engine import setup_distributed, train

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
