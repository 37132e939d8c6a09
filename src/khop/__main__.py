"""``python -m khop``: the ``khop`` command (what ``khop run --ranks R`` hands to mpiexec)."""

from khop.cli.main import entry

if __name__ == "__main__":
    entry()
