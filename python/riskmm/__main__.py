"""``python -m riskmm …`` (and ``torchrun --nproc_per_node=N -m riskmm train …``): the CLI."""

import sys

from riskmm.cli import main

if __name__ == "__main__":
    sys.exit(main())
