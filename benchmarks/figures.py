"""How long the figures of a run take: each one drawn and rendered to PNG, per figure.

Reads a ``results.nc`` (lazily, as ``khop plot`` does) and times, ``--repeat``
times over, :func:`khop.plotting.plot_run` of every figure plus
:func:`khop.plotting.figure_png` of each, and prints the median per figure and
of the whole.  The budget is every figure of a 10^4-agent run in 5 s.

Usage::

    khop run examples/big.toml --out /tmp/big     # after setting n = 10000 in a copy
    python benchmarks/figures.py /tmp/big/results.nc
    python benchmarks/figures.py /tmp/big/results.nc --repeat 5
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    import xarray as xr

    from khop import plotting

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", help="a results.nc written by 'khop run'")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    per: dict[str, list[float]] = {}
    totals = []
    for _ in range(args.repeat):
        with xr.open_dataset(args.results) as ds:
            start = time.perf_counter()
            reads = plotting.run.RunReads(ds)  # shared, as plot_run shares it
            for name in plotting.RUN_FIGURES:
                t0 = time.perf_counter()
                fig = _draw(plotting, name, ds, reads)
                if fig is not None:
                    plotting.figure_png(fig)
                per.setdefault(name, []).append(time.perf_counter() - t0)
            totals.append(time.perf_counter() - start)
        sizes = dict(ds.sizes)
    print(f"{args.results}: {sizes.get('agent')} agents, {sizes.get('time')} samples")
    for name, times in per.items():
        print(f"  {name:<10} {statistics.median(times):7.3f} s")
    print(f"  {'all':<10} {statistics.median(totals):7.3f} s (median of {args.repeat})")


def _draw(plotting, name, ds, reads):
    """One figure as :func:`khop.plotting.plot_run` draws it, or None when it cannot."""
    from khop.plotting.run import _drawable

    if not _drawable(name, ds, reads):
        return None
    if name == "objective":
        return plotting.plot_run_objective(ds)
    return getattr(plotting, f"plot_run_{name}")(ds, reads=reads)


if __name__ == "__main__":
    main()
