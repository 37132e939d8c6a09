"""``python -m khop``: the ``khop`` command (what ``khop run --ranks R`` hands to mpiexec)."""

try:
    from khop.cli.main import entry
except KeyboardInterrupt:  # Ctrl-C while khop itself loads, before any command has begun
    import sys

    print("khop: interrupted before it began; nothing was written", file=sys.stderr)
    raise SystemExit(130) from None

if __name__ == "__main__":
    entry()
