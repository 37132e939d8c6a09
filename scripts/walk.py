"""How far one `khop.simulate` walks: the khop source files it calls into, and the pairs
of them that call each other both ways.

A new engineer reads a run by following its calls; fewer files, and no pair
of files calling each other both ways, make that walk shorter.  The count is
taken with cProfile over a second `khop.simulate` of the paper's scenario,
after one warm-up call, so that lazy imports and first-call caches are not
counted.

    python scripts/walk.py [SCENARIO] [--show]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
from pathlib import Path

import khop

PACKAGE = Path(khop.__file__).resolve().parent


def _khop_file(filename: str) -> str | None:
    path = Path(filename).resolve()
    try:
        return str(path.relative_to(PACKAGE))
    except ValueError:
        return None


def walk(scenario) -> tuple[set[str], set[tuple[str, str]]]:
    """The khop files called into, and the (caller file, callee file) pairs, of one run."""
    khop.simulate(scenario)  # warm-up: imports, caches
    profile = cProfile.Profile()
    profile.enable()
    khop.simulate(scenario)
    profile.disable()
    stats = pstats.Stats(profile).stats  # (file, line, name) -> (cc, nc, tt, ct, callers)
    files, calls = set(), set()
    for (filename, _, _), (*_, callers) in stats.items():
        callee = _khop_file(filename)
        if callee is None:
            continue
        files.add(callee)
        for caller_filename, _, _ in callers:
            caller = _khop_file(caller_filename)
            if caller is not None and caller != callee:
                calls.add((caller, callee))
    return files, calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="paper")
    parser.add_argument("--show", action="store_true", help="list the files and the pairs")
    args = parser.parse_args()
    scenario = (
        khop.builtin_scenario(args.scenario)
        if args.scenario in khop.example_names()
        else khop.load_scenario(args.scenario)
    )
    files, calls = walk(scenario)
    both_ways = sorted((a, b) for a, b in calls if (b, a) in calls and a < b)
    print(f"khop source files called into: {len(files)}")
    print(f"pairs of files calling each other both ways: {len(both_ways)}")
    if args.show:
        for name in sorted(files):
            print(f"  {name}")
        for a, b in both_ways:
            print(f"  {a} <-> {b}")


if __name__ == "__main__":
    main()
