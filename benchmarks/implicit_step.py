"""Cost of the implicit (chattering-free) step against the explicit Euler step.

Measured in one run on one machine, per step, separately for the reaching
phase (some estimation error is still nonzero, so some per-target l1 problems
must be re-solved) and after it (every error is exactly zero: the warm start
is exact and one vectorised optimality check settles every block).

Cases: the paper's scenario, and a 200-agent random geometric graph (k = 3,
N = 2, consensus on a task graph with edges up to 3 hops).  Prints medians
and the ratios implicit / explicit.

With ``--scale``, the large networks instead, each n in its own process (so
that the peak memory is that size's): the random geometric graph of
``benchmarks/scale.py`` (mean degree 8, its largest component, k = 3, N = 2,
consensus on generated partners 2 and 3 hops away, dt = 1e-3).  Per n it
prints the set-up (``build_system``, then the implicit blocks), the median
implicit step while reaching (from the scenario's initial state, estimates
zero: every problem re-solves), the median implicit and Euler steps after
convergence, and the peak resident memory after the build alone and at the
end.  After convergence means every estimate equal to the truth with the
states scaled by 1/100, so that the inputs change no faster than the design
bound ``d_udot`` that ``pi`` is made for (at the scenario's own states some
inputs change faster, and those agents' input estimates cannot stay exact).

With ``--reference``, the small cases against the dense per-block solver
khop had before (``tests/reference/dense_implicit.py``): each method along
its own trajectory, every step timed in turns, the minimum of three rounds.

    python benchmarks/implicit_step.py [--quick] [--reference]
    python benchmarks/implicit_step.py --scale 10000 100000 [--reaching 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import warnings
from pathlib import Path

import networkx as nx
import numpy as np

import khop
from khop.stepping.methods import METHODS, LoopState

sys.path.insert(0, str(Path(__file__).resolve().parent))
from observer_step import geometric_graph  # noqa: E402  (the same graph as that benchmark)
from scale import scenario_text  # noqa: E402  (the same large network)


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


def against_reference(name: str, scenario: khop.Scenario, steps: int, rounds: int = 3) -> None:
    """Per-step times of the dense per-block solver (before) and the current one (now)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.reference.dense_implicit import reference_init, reference_step

    system = khop.build_system(scenario)
    loop, dt, target = system.loop, scenario.simulation.dt, system.structure.target
    methods = {
        "before": (reference_init, reference_step),
        "now": (METHODS["implicit"].init, METHODS["implicit"].step),
    }
    runs = {}
    for label, (init, step) in methods.items():
        aux, state, states = init(loop, dt), system.initial_state(), []
        for _ in range(steps):
            u = loop.input(state.x, state.xhat) if state.u is None else state.u
            states.append((state, u))
            state = step(loop, aux, state, dt, u)
        runs[label] = (step, aux, states, np.full(steps, np.inf))
    for _ in range(rounds):
        for step, aux, states, best in runs.values():
            for k, (state, u) in enumerate(states):
                start = time.perf_counter()
                step(loop, aux, state, dt, u)
                best[k] = min(best[k], time.perf_counter() - start)
    exact = [
        np.array_equal(s.xhat, s.x[target]) and np.array_equal(s.uhat, u[target])
        for s, u in runs["now"][2]
    ]
    first = steps - int(np.argmin(exact[::-1])) if not all(exact) else 0  # exact from here on
    parts = {"reaching": slice(0, first), "after": slice(first, steps), "all": slice(0, steps)}
    line = [f"{name:<10} ({first} reaching steps of {steps})"]
    for part, at in parts.items():
        before, now = (np.median(runs[k][3][at]) * 1e3 for k in ("before", "now"))
        line.append(f"{part} {before:.4f} -> {now:.4f} ms ({now / before:.2f}x)")
    total = {k: runs[k][3].sum() for k in runs}
    line.append(f"total {total['before']:.3f} -> {total['now']:.3f} s")
    print(" | ".join(line))


def scale_scenario(n: int) -> khop.Scenario:
    """``benchmarks/scale.py``'s network, implicit, at dt = 1e-3."""
    return khop.parse_scenario(scenario_text(n, T=0.05, dt=1e-3, method="implicit"))


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _steps(loop, method: str, aux, state, dt: float, steps: int):
    """Median wall and CPU seconds of a step (CPU: the machine may be shared), the last state."""
    times, cpu = [], []
    for _ in range(steps):
        u = loop.input(state.x, state.xhat) if state.u is None else state.u
        start, start_cpu = time.perf_counter(), time.process_time()
        state = METHODS[method].step(loop, aux, state, dt, u)
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return float(np.median(times)), float(np.median(cpu)), state


def measure_scale(n: int, reaching: int, after: int) -> dict:
    """One size, in this process."""
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        system = khop.build_system(scale_scenario(n))
    build_s, build_mib = time.perf_counter() - start, _peak_mib()
    loop, st, dt = system.loop, system.structure, system.scenario.simulation.dt
    start = time.perf_counter()
    aux = METHODS["implicit"].init(loop, dt)
    init_s = time.perf_counter() - start
    reach_s, reach_cpu, _ = _steps(loop, "implicit", aux, system.initial_state(), dt, reaching)
    reach_mib = _peak_mib()
    x = system.x0 / 100
    xhat = np.take(x, st.target, axis=0)
    uhat = np.take(loop.input(x, xhat), st.target, axis=0)
    settled = LoopState(x, xhat, uhat)
    implicit_s, implicit_cpu, end = _steps(loop, "implicit", aux, settled, dt, after)
    exact = bool(
        np.array_equal(end.xhat, np.take(end.x, st.target, axis=0))
        and np.array_equal(end.uhat, np.take(end.u, st.target, axis=0))
    )
    euler_aux = METHODS["euler"].init(loop, dt)
    euler_s, euler_cpu, _ = _steps(loop, "euler", euler_aux, settled, dt, after)
    return {
        "n": st.network.n,
        "pairs": st.n_pairs,
        "build_s": build_s,
        "build_mib": build_mib,
        "init_s": init_s,
        "reaching_s": reach_s,
        "reaching_cpu_s": reach_cpu,
        "reaching_mib": reach_mib,
        "implicit_ms": implicit_s * 1e3,
        "implicit_cpu_ms": implicit_cpu * 1e3,
        "euler_ms": euler_s * 1e3,
        "euler_cpu_ms": euler_cpu * 1e3,
        "exact": exact,
        "peak_mib": _peak_mib(),
    }


def scale(sizes, reaching: int, after: int) -> None:
    print("per step: wall time (CPU time); after = every error exactly zero, ratio implicit/euler")
    print(
        f"{'n':>8} {'pairs':>10} {'build s':>8} {'MiB':>6} {'init s':>7} {'reaching s':>13}"
        f" {'MiB':>6} {'after: implicit ms':>19} {'euler ms':>13} {'ratio':>6} {'peak MiB':>9}"
    )
    for n in sizes:
        child = subprocess.run(
            [sys.executable, __file__, "--one", str(n), "--reaching", str(reaching),
             "--after", str(after)],
            capture_output=True,
            text=True,
        )  # fmt: skip
        if child.returncode:
            print(f"{n:>8} failed: {child.stderr.strip().splitlines()[-1:]}")
            continue
        r = json.loads(child.stdout.strip().splitlines()[-1])
        exact = "" if r["exact"] else " (not exact!)"
        reach = f"{r['reaching_s']:.2f} ({r['reaching_cpu_s']:.2f})"
        implicit = f"{r['implicit_ms']:.1f} ({r['implicit_cpu_ms']:.1f})"
        euler = f"{r['euler_ms']:.1f} ({r['euler_cpu_ms']:.1f})"
        print(
            f"{r['n']:>8,} {r['pairs']:>10,} {r['build_s']:>8.1f} {r['build_mib']:>6,.0f}"
            f" {r['init_s']:>7.2f} {reach:>13} {r['reaching_mib']:>6,.0f} {implicit:>19}"
            f" {euler:>13} {r['implicit_cpu_ms'] / r['euler_cpu_ms']:>6.2f}{exact}"
            f" {r['peak_mib']:>9,.0f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps, for a smoke run")
    parser.add_argument("--scale", type=int, nargs="+", help="the large networks of these sizes")
    parser.add_argument("--reaching", type=int, default=3, help="reaching steps timed (--scale)")
    parser.add_argument("--after", type=int, default=10, help="settled steps timed (--scale)")
    parser.add_argument("--reference", action="store_true", help="against the dense solver")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)  # a child's size
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(measure_scale(args.one, args.reaching, args.after)))
        return
    if args.scale:
        scale(args.scale, args.reaching, args.after)
        return
    if args.reference:
        print("median wall time per step, dense per-block solver -> now (minimum of 3 rounds)")
        against_reference("paper", khop.builtin_scenario("paper"), 2000 if args.quick else 3000)
        against_reference("geometric", geometric_scenario(), 1500 if args.quick else 2500)
        return
    print("median wall time per step (both observers and the plant); ratio = implicit / explicit")
    paper = khop.builtin_scenario("paper")
    report("paper", paper, 2000 if args.quick else 3000)
    report("geometric", geometric_scenario(), 1500 if args.quick else 2500)


if __name__ == "__main__":
    main()
