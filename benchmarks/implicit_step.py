"""Cost of the implicit (chattering-free) step against the explicit Euler step.

Measured in one run on one machine, per step, separately for the reaching
phase (some estimation error is still nonzero, so some per-target l1 problems
must be re-solved) and after it (every error is exactly zero: the warm start
is exact and one vectorised optimality check settles every block).

Cases: the paper's scenario, and a 200-agent random geometric graph (k = 3,
N = 2, consensus on a task graph with edges up to 3 hops).  Prints medians
and the ratios implicit / explicit.

    python benchmarks/implicit_step.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import networkx as nx
import numpy as np

import khop
from khop.integrate import METHODS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from observer_step import geometric_graph  # noqa: E402  (the same graph as that benchmark)


def geometric_scenario(n: int = 200, seed: int = 3) -> khop.Scenario:
    """The observer benchmark's graph (about 5,000 pairs at k = 3), consensus on a task
    graph of the communication edges plus two random task edges 2-3 hops away per agent."""
    g = geometric_graph(n)
    rng = np.random.default_rng(seed)
    dist = dict(nx.all_pairs_shortest_path_length(g, cutoff=3))
    task = {tuple(sorted(e)) for e in g.edges()}
    for i in g.nodes():
        far = [j for j, d in dist[i].items() if d in (2, 3)]
        for j in rng.choice(far, size=min(2, len(far)), replace=False):
            task.add(tuple(sorted((i, int(j)))))
    return khop.Scenario.from_graph(
        g,
        k=3,
        task_edges=sorted(task),
        x0=rng.uniform(-5, 5, (n, 2)),
        name=f"rgg-{n}",
        simulation={"T": 3.0, "dt": 1e-3},
    )


def per_step_times(scenario: khop.Scenario, method: str, steps: int):
    """Time each step; return (seconds per step, whether all errors were exactly zero)."""
    system = khop.build_system(scenario)
    loop = system.loop
    chosen = METHODS[method]
    dt = scenario.simulation.dt
    aux = chosen.init(loop, dt)
    state = system.initial_state()
    st = system.structure
    times = np.empty(steps)
    settled = np.empty(steps, dtype=bool)
    for k in range(steps):
        u = loop.input(state.x, state.xhat)
        t0 = time.perf_counter()
        state = chosen.step(loop, aux, state, dt, u)
        times[k] = time.perf_counter() - t0
        exact_x = np.array_equal(state.xhat, state.x[st.target])
        u_now = loop.input(state.x, state.xhat)
        settled[k] = exact_x and np.array_equal(state.uhat, u_now[st.target])
    return times, settled


def report(name: str, scenario: khop.Scenario, steps: int) -> None:
    explicit, _ = per_step_times(scenario, "euler", steps)
    implicit, settled = per_step_times(scenario, "implicit", steps)
    if not settled.any():
        print(f"{name}: errors never reached exact zero in {steps} steps; run longer")
        return
    first = int(np.argmax(settled))
    reaching = implicit[:first]
    after = implicit[first:][settled[first:]]
    e_med = np.median(explicit)
    st = khop.build_system(scenario).structure
    print(
        f"{name:<14} n={st.network.n:<4} pairs={st.n_pairs:<6} explicit {e_med * 1e3:8.4f} ms"
        f" | reaching ({len(reaching)} steps) {np.median(reaching) * 1e3:8.4f} ms"
        f" = {np.median(reaching) / e_med:5.2f}x"
        f" | after ({len(after)} steps) {np.median(after) * 1e3:8.4f} ms"
        f" = {np.median(after) / e_med:5.2f}x"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps, for a smoke run")
    args = parser.parse_args()
    print("median wall time per step (both observers and the plant); ratio = implicit / explicit")
    paper = khop.builtin_scenario("paper")
    report("paper", paper, 2000 if args.quick else 3000)
    report("geometric", geometric_scenario(), 1500 if args.quick else 2500)


if __name__ == "__main__":
    main()
