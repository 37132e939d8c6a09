"""The ``khop`` command (``python -m khop``, and the console script: :func:`main`).

``khop run --ranks R`` hands ``python -m khop`` to mpiexec.
"""


def main() -> None:
    """:func:`khop.cli.main.entry`, imported under a guard: a Ctrl-C while khop itself
    loads, before any command has begun, is one line and status 130, not a traceback."""
    try:
        from khop.cli.main import entry
    except KeyboardInterrupt:
        import sys

        print("khop: interrupted before it began; nothing was written", file=sys.stderr)
        raise SystemExit(130) from None
    entry()


if __name__ == "__main__":
    main()
