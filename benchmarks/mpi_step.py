"""The forward-Euler step on R MPI ranks against 1 rank, and the memory bandwidth beside it.

One ``mpiexec -n R`` job (so both numbers come from the same run, machine
and moment) in which every rank builds the scenario, then:

1. rank 0 alone times the 1-process step (``loop.input`` and
   ``METHODS["euler"].step`` on the whole system), half of its steps before
   the distributed ones and half after, while the other ranks sleep (they
   wait on a non-blocking barrier, polled every 10 ms, so they do not take a
   core from it);
2. all ranks time the distributed step (the halo exchange, the control law
   on the rank's agents, the Euler step on its target blocks), each step
   between barriers; a step's time is the slowest rank's;
3. the triad ``a = b + s * c`` on arrays of ``--triad-mib`` MiB each,
   first on rank 0 alone, then on all R ranks at once: the machine's memory
   bandwidth for 1 and R processes.  A step that streams its pairs from
   memory cannot speed up by more than the triad's ratio.

It prints medians and ratios: the speed-up of the step, and the triad's.
``measure()`` is what ``benchmarks/scale.py --ranks R`` calls.

Usage::

    python benchmarks/mpi_step.py [--n 100000] [--ranks 2] [--steps 30]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

from scale import scenario_text, triad_seconds  # noqa: E402  (the same folder)

import khop  # noqa: E402


def measure(text: str, ranks: int, *, steps: int = 30, warm: int = 5, triad_mib: int = 256) -> dict:
    """Run the benchmark job on ``ranks`` MPI processes; its measurements.

    Parameters
    ----------
    text : str
        Scenario TOML (forward Euler is timed whatever its method).
    ranks : int
    steps, warm : int
        Steps timed, after ``warm`` untimed ones.
    triad_mib : int
        Size of each triad array per process, MiB (well above the caches).

    Returns
    -------
    dict
        ``n, pairs, ranks, setup_s, step_1_s, step_r_s, speedup, best_speedup, halo_rows,
        peak_mib_per_rank, triad_1_gbs, triad_r_gbs, triad_ratio``.
    """
    from khop.cli.mpi import mpiexec_path

    with tempfile.TemporaryDirectory() as tmp:
        path, out = Path(tmp) / "scenario.toml", Path(tmp) / "out.json"
        path.write_text(text)
        command = [str(mpiexec_path()), "-n", str(ranks), sys.executable, __file__, "--worker"]
        command += [str(path), str(out), str(steps), str(warm), str(triad_mib)]
        env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
        subprocess.run(command, check=True, env=env)
        return json.loads(out.read_text())


# ----------------------------------------------------------------- inside the MPI job
def _sleep_until_all(comm) -> None:
    """A barrier that sleeps instead of spinning (MPICH's blocking wait polls a core)."""
    request = comm.Ibarrier()
    while not request.Test():
        time.sleep(0.01)


def _triad(mib: int, repeats: int = 7) -> float:
    """Median seconds of the triad over arrays of ``mib`` MiB each (``scale.triad_seconds``)."""
    return triad_seconds(mib * 2**20 // 8, repeats)


def _worker(path: str, out: str, steps: int, warm: int, triad_mib: int) -> None:
    from mpi4py import MPI

    from khop.engines.mpi import mpi_transport
    from khop.engines.mpi.engine import prepare_rank
    from khop.stepping.methods import METHODS

    comm = MPI.COMM_WORLD
    rank, size = comm.Get_rank(), comm.Get_size()
    warnings.simplefilter("ignore", khop.KhopWarning)
    start = time.perf_counter()
    system = khop.build_system(khop.load_scenario(path)).with_simulation(method="euler")
    setup = time.perf_counter() - start
    euler = METHODS["euler"]
    dt = system.scenario.simulation.dt
    _sleep_until_all(comm)  # nobody still building while rank 0 times

    def timed(loop, aux, state, count, sync=None):
        times = []
        for _ in range(count):
            if sync is not None:
                sync.Barrier()
            begin = time.perf_counter()
            state = euler.step(loop, aux, state, dt, loop.input(state.x, state.xhat))
            elapsed = time.perf_counter() - begin
            times.append(elapsed if sync is None else sync.allreduce(elapsed, op=MPI.MAX))
        return state, times

    # 1: the whole system on one process, the others asleep: half the steps before the
    # distributed ones and half after, so that a change in the machine's load shows in both.
    one = []
    if rank == 0:
        whole = system.loop
        whole_aux = euler.init(whole, dt)
        whole_state, _ = timed(whole, whole_aux, system.initial_state(), warm)
        whole_state, one = timed(whole, whole_aux, whole_state, steps - steps // 2)
    _sleep_until_all(comm)

    # 2: every rank its part, each step between barriers, the slowest rank's time
    ranked = prepare_rank(system, mpi_transport(comm))
    state, _ = timed(ranked.loop, ranked.aux, ranked.initial, warm, comm)
    state, times = timed(ranked.loop, ranked.aux, state, steps, comm)
    halo = comm.allreduce(
        sum(len(a) for a in ranked.part.recv_agents) + sum(len(p) for p in ranked.part.recv_pairs)
    )
    del state, ranked
    if rank == 0:
        whole_state, more = timed(whole, whole_aux, whole_state, steps // 2)
        one += more
        del whole, whole_aux, whole_state
    _sleep_until_all(comm)

    # 3: the triad, rank 0 alone, then all at once
    triad_1 = _triad(triad_mib) if rank == 0 else None
    _sleep_until_all(comm)
    comm.Barrier()
    together = comm.allreduce(_triad(triad_mib), op=MPI.MAX)
    peak = comm.allreduce(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, op=MPI.MAX)
    if rank == 0:
        best_1, best_r = min(one), min(times)
        one = statistics.median(one)
        moved = 3 * triad_mib * 2**20  # bytes of a, b and c, as benchmarks/scale.py counts
        step_r = statistics.median(times)
        result = {
            "n": system.network.n,
            "pairs": system.structure.n_pairs,
            "ranks": size,
            "setup_s": setup,
            "step_1_s": one,
            "step_r_s": step_r,
            "speedup": one / step_r,
            "best_speedup": best_1 / best_r,  # fastest steps: what other load leaves alone
            "halo_rows": int(halo),
            "peak_mib_per_rank": peak,
            "triad_1_gbs": moved / triad_1 / 1e9,
            "triad_r_gbs": size * moved / together / 1e9,
            "triad_ratio": size * triad_1 / together,
        }
        Path(out).write_text(json.dumps(result))


def report(result: dict) -> None:
    """Print one measurement as a table row and its ratios."""
    r = result
    print(
        f"{'n':>7} {'pairs':>9} {'ranks':>5} {'1 rank ms':>10} {'R ranks ms':>10} "
        f"{'speed-up':>8} {'triad 1 GB/s':>12} {'triad R GB/s':>12} {'triad ratio':>11}"
    )
    print(
        f"{r['n']:>7} {r['pairs']:>9} {r['ranks']:>5} {r['step_1_s'] * 1e3:>10.1f} "
        f"{r['step_r_s'] * 1e3:>10.1f} {r['speedup']:>7.2f}x {r['triad_1_gbs']:>12.1f} "
        f"{r['triad_r_gbs']:>12.1f} {r['triad_ratio']:>10.2f}x"
    )
    print(
        f"halo: {r['halo_rows']} rows a step in all; set-up {r['setup_s']:.1f} s and peak "
        f"{r['peak_mib_per_rank']:.0f} MiB per rank; "
        f"the step's speed-up is {r['speedup'] / r['triad_ratio']:.0%} of the triad's; "
        f"fastest step against fastest step: {r['best_speedup']:.2f}x"
    )


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        path, out, steps, warm, triad_mib = sys.argv[2:7]
        _worker(path, out, int(steps), int(warm), int(triad_mib))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="agents (default 10^5)")
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warm", type=int, default=5)
    parser.add_argument("--triad-mib", type=int, default=256)
    args = parser.parse_args()
    result = measure(
        scenario_text(args.n),
        args.ranks,
        steps=args.steps,
        warm=args.warm,
        triad_mib=args.triad_mib,
    )
    report(result)


if __name__ == "__main__":
    main()
