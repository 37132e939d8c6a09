"""How khop scales today: set-up, step times, memory and bandwidth against n.

On a connected random geometric graph in the unit square (mean degree
``max(8, 2.5 ln n)``: a random geometric graph is connected only above about
``ln n``, so a fixed degree of 8 stops being connected near n = 3,000),
k = 3, N = 2, consensus on task partners 2 and 3 hops away (one each), it
prints per n:

* the number of (estimator, target) pairs;
* the set-up time (``khop.build_system`` plus the plant's step bound);
* the median time of a forward-Euler step and of an implicit step once the
  errors are exactly zero (after a short run from the scenario's x0);
* the peak resident memory of this process so far;
* the Euler step's effective bandwidth as a fraction of a numpy triad
  ``a = b + s * c`` on arrays of the same total size, measured in this run.

Bytes an Euler step must move, at the least (stated so the fraction means
something): the estimates read and written, ``2 x 2N x 8`` bytes per pair
(states and inputs), plus per innovation term one gathered source row and
its index, ``2N x 8 + 8`` bytes.  Everything else (the controller, the plant)
is O(n) and left out.

The scale work is under way (issue 9): the pair structure and the plant's
bound are built from sparse operations; the step is not yet a fused kernel.

Usage::

    python benchmarks/scale.py [--sizes 1000 3000 10000] [--steps 30]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

import khop  # noqa: E402
from khop.integrate import METHODS  # noqa: E402


def mean_degree(n: int) -> float:
    return max(8.0, 2.5 * float(np.log(n)))


def scenario(n: int):
    return khop.parse_scenario(
        f"""
name = "scale-{n}"
[network]
generator = {{ type = "random_geometric", n = {n}, mean_degree = {mean_degree(n)}, seed = 1 }}
k = 3
[controller]
task = {{ type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }}
[simulation]
T = 1.0
dt = 1e-3
"""
    )


def connected_scenario(n: int):
    """The first seed whose random geometric graph is connected."""
    for seed in range(1, 50):
        sc = scenario(n).replace(
            network={
                "generator": {
                    "type": "random_geometric",
                    "n": n,
                    "mean_degree": mean_degree(n),
                    "seed": seed,
                }
            }
        )
        try:
            return khop.build_system(sc), sc
        except khop.KhopInputError:
            continue
    raise SystemExit(f"no connected random geometric graph with n = {n} in 50 seeds")


def step_times(system, method: str, steps: int, warm: int) -> float:
    loop, dt = system.loop, system.scenario.simulation.dt
    chosen = METHODS[method]
    aux = chosen.init(loop, dt)
    state = system.initial_state()
    for _ in range(warm):  # past the transient (the implicit errors reach exact zero)
        u = loop.input(state.x, state.xhat) if state.u is None else state.u
        state = chosen.step(loop, aux, state, dt, u)
    times = []
    for _ in range(steps):
        u = loop.input(state.x, state.xhat) if state.u is None else state.u
        start = time.perf_counter()
        state = chosen.step(loop, aux, state, dt, u)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def triad_bandwidth(total_bytes: int, repeats: int = 5) -> float:
    """Bytes per second of ``a = b + s * c`` over three arrays of ``total_bytes`` together."""
    m = max(1, total_bytes // 24)
    b, c, a = np.random.rand(m), np.random.rand(m), np.empty(m)
    best = []
    for _ in range(repeats):
        start = time.perf_counter()
        np.multiply(c, 3.0, out=a)
        a += b
        best.append(time.perf_counter() - start)
    return 24 * m / statistics.median(best)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000])
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args()
    warnings.simplefilter("ignore", khop.KhopWarning)
    print(
        f"{'n':>7} {'pairs':>9} {'set-up s':>9} {'euler ms':>9} {'implicit ms':>11}"
        f" {'peak MiB':>9} {'bandwidth':>10}"
    )
    rows = []
    for n in args.sizes:
        start = time.perf_counter()
        system, _ = connected_scenario(n)
        system.plant_dt_max()
        setup = time.perf_counter() - start
        st, dim = system.structure, system.model.dim
        euler = step_times(system, "euler", args.steps, warm=5)
        implicit = step_times(system, "implicit", args.steps, warm=1000)
        terms = len(st.terms.source)
        moved = 8 * 2 * dim * 2 * st.n_pairs + terms * (8 * 2 * dim + 8)
        fraction = moved / euler / triad_bandwidth(moved)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        rows.append((n, st.n_pairs, setup, euler))
        print(
            f"{n:>7} {st.n_pairs:>9} {setup:>9.2f} {euler * 1e3:>9.3f} {implicit * 1e3:>11.3f}"
            f" {peak:>9.0f} {fraction:>9.0%}"
        )
    if len(rows) > 1:
        pairs = np.log([r[1] for r in rows])
        for name, column in (("set-up", 2), ("euler step", 3)):
            slope = np.polyfit(pairs, np.log([r[column] for r in rows]), 1)[0]
            print(f"{name} time grows as pairs^{slope:.2f}")


if __name__ == "__main__":
    main()
