"""Time what ``khop run`` spends on the simulation and on its output, in one run.

``khop run`` on the paper scenario does three things after parsing its
arguments (see ``khop.cli.main._cmd_run``):

(a) ``khop.simulate(scenario)``;
(b) ``result.save(folder)``: ``results.nc``, ``summary.json`` and the PNG
    figures of :func:`khop.plotting.plot_run`;
(c) ``write_report(run_report(result, figures=...))``: ``report.html``,
    embedding the PNGs written in (b).

Each is timed here in this one process, as the median over ``--repeats``
rounds that run (a), (b) and (c) in turn, after a first round printed apart
(it pays the imports and first calls, as a single ``khop run`` does); the
ratio output / simulation = ((b) + (c)) / (a) is printed.  The target is at
most 1.5.  The figures' share of (b) is printed too, timed apart.

Usage::

    python benchmarks/cli_run.py [--repeats 5] [--scenario paper]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

os.environ.setdefault("MPLBACKEND", "Agg")

import khop  # noqa: E402
from khop.plotting import plot_run, save_figures  # noqa: E402
from khop.report.run import run_report, write_report  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--scenario", default="paper", help="a built-in scenario's name")
    args = p.parse_args(argv)

    scenario = khop.builtin_scenario(args.scenario)
    parts = ("simulate", "save", "figures", "report")
    times: dict[str, list[float]] = {k: [] for k in parts}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "run"
        # Round 0 is the warm-up (imports, fonts, first calls), which the CLI
        # pays once; the rounds interleave the parts, so that a change in the
        # machine's load falls on all of them alike.
        for _ in range(args.repeats + 1):
            t0 = time.perf_counter()
            result = khop.simulate(scenario)
            t1 = time.perf_counter()
            written = result.save(folder)
            t2 = time.perf_counter()
            figures = {k: v for k, v in written.items() if k.startswith("figures/")}
            write_report(run_report(result, figures=figures), folder / "report.html")
            t3 = time.perf_counter()
            # The figures alone, as save draws them, for their share of (b).
            ds = result.to_xarray()
            t4 = time.perf_counter()
            save_figures(plot_run(ds), Path(tmp) / "figures")
            t5 = time.perf_counter()
            for key, dt in zip(parts, (t1 - t0, t2 - t1, t5 - t4, t3 - t2), strict=True):
                times[key].append(dt)

    first = {k: v[0] for k, v in times.items()}
    med = {k: statistics.median(v[1:]) for k, v in times.items()}
    n_time, n_agents = ds.sizes["time"], ds.sizes["agent"]
    print(
        f"khop run {scenario.name}: {n_agents} agents, {n_time} saved samples, "
        f"{len(figures)} figures; median of {args.repeats} rounds (first round apart)"
    )
    print(f"  {'':26s}{'median':>10s}{'first':>10s}")
    rows = (
        ("(a) simulate", "simulate"),
        ("(b) result.save", "save"),
        ("    of which figures", "figures"),
        ("(c) report.html", "report"),
    )
    for title, key in rows:
        print(f"  {title:26s}{med[key] * 1e3:8.1f} ms{first[key] * 1e3:8.1f} ms")

    def ratio(t):
        return (t["save"] + t["report"]) / t["simulate"]

    print(
        f"  {'output / simulation':26s}{ratio(med):10.2f}{ratio(first):10.2f}"
        "   ((b) + (c)) / (a), target <= 1.5"
    )
    print(f"  {'figures / simulation':26s}{med['figures'] / med['simulate']:10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
