"""``khop run`` on the paper's scenario, this tree against an older commit, interleaved.

The first thing a user times.  Each round runs the old tree's ``khop run``
and this tree's, in turn, as fresh processes (imports included), and the
script prints each side's median wall time and the ratio new / old.  The
old tree is ``git archive``'d from ``--old`` into a temporary folder and put
first on ``PYTHONPATH``; both use this interpreter and its packages.

    python benchmarks/paper_run.py [--old 8b0cb18] [--rounds 5] [--no-figures]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(src: Path, out: Path, figures: bool) -> float:
    env = dict(os.environ, PYTHONPATH=str(src), MPLBACKEND="Agg")
    cmd = [sys.executable, "-m", "khop", "run", "--out", str(out), "--quiet"]
    if not figures:
        cmd.append("--no-figures")
    start = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, cwd=out.parent)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", default="8b0cb18", help="the commit to compare with")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--no-figures", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        archive = subprocess.run(
            ["git", "archive", args.old, "src"], cwd=ROOT, check=True, capture_output=True
        ).stdout
        (tmp / "old.tar").write_bytes(archive)
        with tarfile.open(tmp / "old.tar") as tar:
            tar.extractall(tmp / "old", filter="data")
        trees = {"old": tmp / "old" / "src", "new": ROOT / "src"}
        times: dict[str, list[float]] = {name: [] for name in trees}
        for r in range(args.rounds + 1):  # round 0 warms the file cache, not counted
            for name, src in trees.items():
                took = _run(src, tmp / f"{name}-{r}", not args.no_figures)
                if r:
                    times[name].append(took)
    old, new = (statistics.median(times[k]) for k in ("old", "new"))
    print(f"khop run (paper{'' if not args.no_figures else ', --no-figures'}), "
          f"median of {args.rounds} interleaved rounds")  # fmt: skip
    print(f"  {args.old}: {old:.3f} s   this tree: {new:.3f} s   new / old = {new / old:.3f}")


if __name__ == "__main__":
    main()
