"""How khop scales: set-up, step times, memory and bandwidth against n.

On a random geometric graph in the unit square with mean degree 8 (its
largest component: at a fixed mean degree a random geometric graph is
connected only up to a few thousand agents, but over 99.8% of the agents
form one giant component), k = 3, N = 2, consensus on generated task
partners 2 and 3 hops away (one each), it prints per n:

* the number of (estimator, target) pairs;
* the set-up time (``khop.build_system``, the plant's step bound included),
  after a 200-agent build in the same process has paid for the imports;
* the median time of a forward-Euler step, the error norms a recorded step
  costs beside it (``norms/step``: ``||x~_l||`` and ``||u~_l||`` of every agent,
  as the recorder computes them), and the median time of an implicit step once every
  error is exactly zero (started from the settled state: every estimate equal
  to the truth, which the implicit method keeps exactly; see ``settled_state``);
* the peak resident memory of the process that did it (each n runs in its
  own process, so the peaks are per size), before the triad below allocates
  its own arrays;
* the Euler step's effective bandwidth as a fraction of a numpy triad
  ``a = b + s * c`` on arrays of the same total size, measured in that process.

Bytes an Euler step must move, at the least (stated so that the fraction
means something): the estimates read and written, ``2 x 2N x 8`` bytes per
pair (states and inputs), plus per innovation term one gathered source row
and its index, ``2N x 8 + 8`` bytes.  Everything else (the controller, the
plant) is O(n) and left out.

Then the log-log slopes of set-up and step times against pairs (linear is 1).

Usage::

    python benchmarks/scale.py                  # n = 10^3, 10^4, 10^5
    python benchmarks/scale.py --big            # and 10^6 (about 20 minutes, 16 GB)
    python benchmarks/scale.py --sizes 1000 3000 --steps 20
    python benchmarks/scale.py --ranks 2        # and the MPI step speed-up at the largest n
    python benchmarks/scale.py --memory --sizes 10000 100000 1000000
    python benchmarks/scale.py --mpi-setup --sizes 100000 1000000 [--ranks 2]

``--memory`` checks the memory model of :mod:`khop.stepping.budget` instead:
per n, one ``khop run`` of the scenario (3 Euler steps, agents 1, 2, 3
recorded in full) in its own process, its estimate as printed before the
set-up against the peak resident set the kernel measured for that process
(``wait4``), and the model's constants fitted (least squares) to the peaks.

``--mpi-setup`` compares ``khop run`` of the scenario (2 Euler steps, agents
1, 2, 3 recorded in full: set-up dominates) on one process and on R ranks
(``--ranks``, default 2), each in its own process tree: the largest peak
resident set of the ranks (``wait4`` on the launcher gives the largest of
its descendants) against the one process's, the set-up time (the summary's
``engine.setup_s``, ``build_system``; on ranks ``engine.rank_setup_s``, each
rank's build of its share and its part's layout, the largest; the method's
own set-up and the premise monitor are the run's on both sides) and whether every
recorded array of ``results.nc`` is equal bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))

import khop  # noqa: E402
from khop.stepping.methods import METHODS, LoopState  # noqa: E402

MEAN_DEGREE = 8


def scenario_text(
    n: int, T: float = 1.0, dt: float = 1e-4, method: str = "euler", output: str = ""
) -> str:
    """The benchmark's scenario: ten lines of TOML (and an ``[output]`` table's lines)."""
    generator = (
        f'type = "random_geometric", n = {n}, mean_degree = {MEAN_DEGREE}, seed = 1, '
        'component = "largest"'
    )
    return f"""
name = "scale-{n}"
[network]
generator = {{ {generator} }}
k = 3
[controller]
task = {{ type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }}
[simulation]
T = {T}
dt = {dt}
method = "{method}"
{output}"""


def build(n: int):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        return khop.build_system(khop.parse_scenario(scenario_text(n)))


def median_step(system, method: str, state: LoopState, steps: int, warm: int):
    """Median seconds of one step of ``method`` from ``state``, after ``warm`` steps."""
    loop, dt = system.loop, system.scenario.simulation.dt
    chosen = METHODS[method]
    aux = chosen.init(loop, dt)
    times = []
    for k in range(warm + steps):
        u = loop.input(state.x, state.xhat) if state.u is None else state.u
        start = time.perf_counter()
        state = chosen.step(loop, aux, state, dt, u)
        if k >= warm:
            times.append(time.perf_counter() - start)
    return statistics.median(times), state


def median_norms(system, state: LoopState, repeats: int = 7) -> float:
    """Median seconds of a recorded sample's two error norms (``||x~_l||``, ``||u~_l||``).

    With the kernel the run's recorder picks (:func:`khop.results.recording.measure`).
    """
    from khop.network.norms import error_norms
    from khop.stepping.methods import kernel_choice

    st, kernel = system.structure, kernel_choice(system.structure.n_pairs)
    u = system.loop.input(state.x, state.xhat)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        error_norms(st, state.x[None], state.xhat[None], kernel=kernel)
        error_norms(st, u[None], state.uhat[None], kernel=kernel)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def settled_state(system) -> LoopState:
    """Every estimate equal to the truth: the state the implicit method reaches and keeps.

    The states are the scenario's ``x0`` divided by 100: at ``x0`` itself the
    controller's inputs change faster, in a few hundred of the 10^5 blocks,
    than the design's ``input_rate_bound`` (Theorem 2's assumption), and there
    the input errors cannot stay exactly zero; the step would re-solve them.
    """
    x = system.x0 / 100.0
    target = system.structure.target
    u = system.loop.input(x, np.take(x, target, axis=0))
    return LoopState(x=x, xhat=np.take(x, target, axis=0), uhat=np.take(u, target, axis=0))


def triad_seconds(m: int, repeats: int = 7) -> float:
    """Median seconds of ``a = b + s * c`` over three float64 arrays of ``m`` entries."""
    b, c, a = np.random.rand(m), np.random.rand(m), np.empty(m)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        np.multiply(c, 3.0, out=a)
        a += b
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def triad_bandwidth(total_bytes: int, repeats: int = 7) -> float:
    """Bytes per second of the triad over three arrays of ``total_bytes`` together.

    numpy's two passes move 5 arrays' worth (c read, a written, a and b read, a
    written); the triad's bandwidth is quoted, as STREAM does, for 3 arrays.
    """
    m = max(1, total_bytes // 24)
    return 24 * m / triad_seconds(m, repeats)


def measure_one(n: int, steps: int) -> dict:
    """Everything for one n, in this process."""
    build(200)  # imports and first calls: a one-off cost of the process, not of n
    start = time.perf_counter()
    system = build(n)
    setup = time.perf_counter() - start
    st, dim = system.structure, system.model.dim
    # Only the time: the last state's estimates are views of the Euler kernel's
    # buffers, which would otherwise stay alive through the implicit measurement.
    euler, state = median_step(system, "euler", system.initial_state(), steps, warm=3)
    norms = median_norms(system, state)
    del state
    implicit, after = median_step(system, "implicit", settled_state(system), steps, warm=3)
    settled = bool(
        np.array_equal(after.xhat, np.take(after.x, st.target, axis=0)) and after.resolved == 0
    )
    # The run's peak, before the triad's own arrays (as large as the step's bytes) exist.
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    terms = len(st.terms.source)
    moved = 8 * 2 * dim * 2 * st.n_pairs + terms * (8 * 2 * dim + 8)
    triad = triad_bandwidth(moved)
    return {
        "n": st.network.n,
        "pairs": st.n_pairs,
        "setup_s": setup,
        "setup_phases": dict(system.setup_seconds),
        "euler_ms": euler * 1e3,
        "norms_ms": norms * 1e3,
        "implicit_ms": implicit * 1e3,
        "implicit_settled": settled,
        "peak_mib": peak,
        "moved_bytes": moved,
        "triad_gb_s": triad / 1e9,
        "bandwidth_fraction": moved / euler / triad,
    }


def memory_one(n: int, folder: Path) -> dict:
    """One ``khop run`` of 3 Euler steps at ``n``: its printed estimate and its peak RSS."""
    scenario = folder / f"scale-{n}.toml"
    scenario.write_text(scenario_text(n, T=3e-4, output="[output]\nagents = [1, 2, 3]\n"))
    start = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "khop", "run", str(scenario), "--out", str(folder / f"out-{n}")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    stderr = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    line = next((ln for ln in stderr.splitlines() if " pairs: about " in ln), None)
    if line is None or status:
        raise SystemExit(f"n = {n}: khop run failed or printed no estimate:\n{stderr[-2000:]}")
    # "khop: 99893 agents, 3160180 pairs: about 1.9 GiB of memory of 20 GiB; writes ..."
    agents, pairs = (int(w) for w in re.findall(r"(\d+) (?:agents|pairs)", line))
    amount, unit = re.search(r"about ([\d.]+) (GiB|MiB|KiB) of memory", line).groups()
    scale = {"GiB": 2**30, "MiB": 2**20, "KiB": 2**10}[unit]
    return {
        "n": agents,
        "pairs": pairs,
        "estimate_mib": float(amount) * scale / 2**20,
        "peak_mib": usage.ru_maxrss / 1024,
        "wall_s": time.perf_counter() - start,
    }


def memory_report(sizes: list[int]) -> None:
    """``--memory``: the model's estimate against the measured peak, per n."""
    from khop.stepping import budget

    print(f"{'n':>9} {'pairs':>11} {'estimate MiB':>12} {'peak MiB':>9} {'ratio':>6} {'wall s':>7}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            r = memory_one(n, Path(tmp))
            rows.append(r)
            print(
                f"{r['n']:>9,} {r['pairs']:>11,} {r['estimate_mib']:>12,.0f} "
                f"{r['peak_mib']:>9,.0f} {r['estimate_mib'] / r['peak_mib']:>6.2f} "
                f"{r['wall_s']:>7.1f}"
            )
    # The base and the per-pair bytes fitted to the peaks (N = m = 2 here), the model's
    # per-agent bytes taken as they are: at a fixed mean degree pairs / n hardly moves,
    # so the peaks cannot tell the two apart.
    per_pair = budget.PAIR_BYTES + 4 * budget.PAIR_COMPONENT_BYTES
    if len(rows) >= 2:
        a = np.array([[1.0, r["pairs"]] for r in rows])
        b = np.array([r["peak_mib"] * 2**20 - budget.AGENT_BYTES * r["n"] for r in rows])
        (base, pair), *_ = np.linalg.lstsq(a, b, rcond=None)
        print(
            f"fitted: base {base / 2**20:,.0f} MiB, {pair:,.0f} bytes per pair (N = m = 2), "
            f"beside {budget.AGENT_BYTES:,} per agent; the model: "
            f"{budget.BASE_BYTES / 2**20:,.0f} MiB and {per_pair:,}"
        )


def khop_run(scenario: Path, out: Path, *extra: str) -> dict:
    """One ``khop run`` in its own process tree: its summary, peak RSS and wall time."""
    start = time.perf_counter()
    command = [sys.executable, "-m", "khop", "run", str(scenario), "--out", str(out)]
    proc = subprocess.Popen(
        [*command, "--quiet", "--no-figures", *extra], stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    stderr = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    if status:
        raise SystemExit(f"khop run {' '.join(extra)} failed:\n{stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    return {
        "summary": summary,
        "peak_mib": usage.ru_maxrss / 1024,  # the largest of the process and its descendants
        "wall_s": time.perf_counter() - start,
    }


def same_arrays(a: Path, b: Path) -> tuple[bool, int]:
    """Whether two runs' recorded arrays are equal bit for bit, and the agents."""
    import xarray as xr

    with xr.open_dataset(a) as x, xr.open_dataset(b) as y:
        names = ("time", "x", "u", "xhat", "uhat", "state_error", "input_error")
        return all(np.array_equal(x[v].values, y[v].values) for v in names), x.sizes["agent"]


def mpi_setup_report(sizes: list[int], ranks: int) -> None:
    """``--mpi-setup``: one process against ``ranks`` ranks, per n (module docstring)."""
    print(
        f"{'n':>9} {'pairs':>11} {'peak 1p MiB':>11} {'rank peak MiB':>13} {'ratio':>6}"
        f" {'set-up 1p s':>11} {'set-up ranks s':>14} {'ratio':>6}"
        f" {'wall 1p s':>9} {'wall ranks s':>12} {'bit for bit':>11}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for n in sizes:
            scenario = folder / f"scale-{n}.toml"
            T = 2e-4  # two steps of 1e-4
            scenario.write_text(scenario_text(n, T=T, output="[output]\nagents = [1, 2, 3]\n"))
            one = khop_run(scenario, folder / f"one-{n}")
            many = khop_run(scenario, folder / f"ranks-{n}", "--ranks", str(ranks))
            setup_one = one["summary"]["engine"]["setup_s"]
            engine = many["summary"]["engine"]
            setup_many = max(engine["rank_setup_s"])
            files = [folder / f"{kind}-{n}" / "results.nc" for kind in ("one", "ranks")]
            equal, agents = same_arrays(*files)
            pairs = sum(engine["rank_pairs"])
            print(
                f"{agents:>9,} {pairs:>11,} {one['peak_mib']:>11,.0f}"
                f" {many['peak_mib']:>13,.0f} {many['peak_mib'] / one['peak_mib']:>6.2f}"
                f" {setup_one:>11.1f} {setup_many:>14.1f} {setup_many / setup_one:>6.2f}"
                f" {one['wall_s']:>9.1f} {many['wall_s']:>12.1f} {str(equal):>11}"
            )
            each = zip(engine["rank_pairs"], engine["rank_setup_s"], strict=True)
            shares = ", ".join(f"rank {r}: {p:,} pairs, {s:.1f} s" for r, (p, s) in enumerate(each))
            print(f"{'':>9} {shares}", flush=True)


def slope(xs, ys) -> float:
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000])
    parser.add_argument("--big", action="store_true", help="add n = 10^6")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--ranks", type=int, help="also the MPI step speed-up on R ranks")
    parser.add_argument("--memory", action="store_true", help="the memory model against khop run")
    parser.add_argument(
        "--mpi-setup", action="store_true", help="khop run on one process against --ranks ranks"
    )
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)  # a child's size
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(measure_one(args.one, args.steps)))
        return
    sizes = args.sizes + ([1_000_000] if args.big else [])
    if args.memory:
        memory_report(sizes)
        return
    if args.mpi_setup:
        mpi_setup_report(sizes, args.ranks or 2)
        return
    print(
        f"{'n':>9} {'pairs':>11} {'set-up s':>9} {'euler ms':>9} {'norms/step':>10}"
        f" {'implicit ms':>11}"
        f" {'peak MiB':>9} {'triad GB/s':>10} {'bandwidth':>10}"
    )
    rows = []
    for n in sizes:
        child = subprocess.run(
            [sys.executable, __file__, "--one", str(n), "--steps", str(args.steps)],
            capture_output=True,
            text=True,
        )
        if child.returncode:
            print(f"{n:>9} failed: {child.stderr.strip().splitlines()[-1:]}")
            continue
        r = json.loads(child.stdout.strip().splitlines()[-1])
        rows.append(r)
        settled = "" if r["implicit_settled"] else " (not settled!)"
        print(
            f"{r['n']:>9,} {r['pairs']:>11,} {r['setup_s']:>9.1f} {r['euler_ms']:>9.2f}"
            f" {r['norms_ms'] / r['euler_ms']:>10.0%} {r['implicit_ms']:>11.2f}{settled}"
            f" {r['peak_mib']:>9,.0f}"
            f" {r['triad_gb_s']:>10.1f} {r['bandwidth_fraction']:>10.0%}"
        )
    if len(rows) > 1:
        pairs = [r["pairs"] for r in rows]
        for name, key in (
            ("set-up", "setup_s"),
            ("euler step", "euler_ms"),
            ("implicit step", "implicit_ms"),
        ):
            print(f"{name} time grows as pairs^{slope(pairs, [r[key] for r in rows]):.2f}")
    for r in rows:
        phases = ", ".join(f"{k} {v:.1f}" for k, v in r["setup_phases"].items())
        print(f"set-up at n = {r['n']:,} [s]: {phases}")
    if args.ranks:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from mpi_step import measure, report

        n = max(sizes)
        print(f"\nThe Euler step on 1 and {args.ranks} MPI ranks, n = {n:,}, in one mpiexec job:")
        report(measure(scenario_text(n), args.ranks, steps=args.steps))


if __name__ == "__main__":
    main()
