"""What measuring the premises at every step costs, beside the step itself.

On the scaling benchmark's scenario (``benchmarks/scale.py``: a random
geometric graph of mean degree 8, k = 3, N = 2, consensus), per n it prints
the median time of a forward-Euler step (the kernel a run would choose) and
of one :meth:`khop.results.premises.PremiseMonitor.update` on the same
arrays (the amortised cost of its batches: the monitor is handed one step
at a time, as a run hands it), the kernels (step/monitor), and their ratio.  The paper's scenario is
timed the same way first.

Usage::

    python benchmarks/premises.py                    # paper, n = 300, 10^3, 10^4, 10^5
    python benchmarks/premises.py --sizes 1000 --steps 200
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for path in (ROOT / "src", ROOT / "benchmarks"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from scale import build  # noqa: E402

import khop  # noqa: E402
from khop.results.premises import monitor_for  # noqa: E402
from khop.results.trajectory import run_length  # noqa: E402
from khop.stepping.methods import kernel_choice, method_for  # noqa: E402


def timed(system, steps: int) -> tuple[float, float, str]:
    """Median seconds of one Euler step, mean seconds of one monitor update (its batches
    spread over the steps), over ``steps`` steps, and the kernels (step/monitor)."""
    sim = system.scenario.simulation
    loop = system.loop
    method = method_for(loop, "euler")
    aux = method.init(loop, sim.dt)
    state = system.initial_state()
    _, record_at = run_length(sim.T, sim.dt, sim.record_every)
    warm = monitor_for(system, record_at)  # loads (or compiles) the numba kernel, if chosen
    warm.update(0, state.x, state.x, state.xhat, state.uhat)
    warm.finish()
    monitor = monitor_for(system, record_at)
    step_times, monitor_times = [], []
    for k in range(steps):
        t0 = time.perf_counter()
        u = method.control(loop, aux, state)
        t1 = time.perf_counter()
        monitor.update(k, state.x, u, state.xhat, state.uhat)
        t2 = time.perf_counter()
        state = method.step(loop, aux, state, sim.dt, u)
        t3 = time.perf_counter()
        step_times.append((t1 - t0) + (t3 - t2))
        monitor_times.append(t2 - t1)
    t0 = time.perf_counter()
    monitor.finish()  # the last partial batch, spread over the steps
    tail = (time.perf_counter() - t0) / steps
    # The batches land on a few steps: the mean is the amortised cost per step.
    return (
        statistics.median(step_times[5:]),
        statistics.fmean(monitor_times) + tail,
        f"{kernel_choice(system.structure.n_pairs)}/{monitor.kernel}",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[300, 1000, 10_000, 100_000])
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()
    print(
        f"{'scenario':>12} {'pairs':>10} {'kernels':>12} {'step [ms]':>10} {'monitor [ms]':>13} "
        f"{'ratio':>7}"
    )
    paper = khop.build_system(khop.builtin_scenario("paper"))
    rows = [("paper", paper, max(args.steps, 2000))]
    rows += [(f"n = {n}", None, args.steps) for n in args.sizes]
    for name, system, steps in rows:
        if system is None:
            system = build(int(name.split()[-1]))
        step, monitor, kernel = timed(system, steps)
        print(
            f"{name:>12} {system.structure.n_pairs:>10} {kernel:>12} {1e3 * step:>10.4f} "
            f"{1e3 * monitor:>13.4f} {monitor / step:>7.2f}"
        )


if __name__ == "__main__":
    main()
