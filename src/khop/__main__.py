"""``python -m khop``: the ``khop`` command (what ``khop run --ranks R`` hands to mpiexec)."""

import sys

from khop.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
