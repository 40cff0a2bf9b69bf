"""``python -m riskmm.cli …``: the same as ``riskmm …``."""

import sys

from riskmm.cli import main

if __name__ == "__main__":
    sys.exit(main())
