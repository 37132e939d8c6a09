"""Time one observer step: numpy against the literal P-hat form, and the fused kernel.

Part 1.  One step = the right-hand sides of both observers (the state
observer, eq. (12) of the paper's source, and the input observer, eq. (44))
plus the forward-Euler update of all estimates.  The literal side is
``tests/reference/phat.py``: dense selection matrices built once, every
product evaluated right to left as matrix-vector products.  Cases: the
paper's path 1-2-3-4 (k = 3, N = 2) and a connected random geometric graph of
200 agents with about 5,000 (estimator, target) pairs at k = 3, N = 2.

Part 2.  A whole forward-Euler step (``khop.stepping.methods.euler_step``, the
controller's input held fixed) on the numpy path and with the fused numba
kernel (:mod:`khop.stepping.kernels`), on random geometric graphs (mean degree 8, the
largest component, k = 3, N = 2, task partners 2 and 3 hops away) of
``--sizes`` agents, from perturbed estimates.  It prints both median step
times, their ratio, whether the two steps are identical, and each path's
effective bandwidth as a fraction of a numpy triad ``a = b + s * c`` on arrays
of the same total size, timed interleaved with the steps.  Bytes a step must
move, at the least (as in ``benchmarks/scale.py``): estimates read and
written, ``2 x 2N x 8`` per pair, plus per innovation term one gathered
source row and its index, ``2N x 8 + 8``.  It also prints what choosing numba
costs once per process (``import numba`` and loading the cached kernel), the
cost that ``khop.stepping.kernels.NUMBA_MIN_PAIRS`` weighs.

Part 3 (``--teams``).  A heterogeneous team against a homogeneous one on the
same graph (``--team-size`` agents, 10^4 by default, so the same pairs):
planar double integrators ``x = [p, v]`` (N = 4) pushed through their
velocities, ``B = [0; I / m]`` (m = 2 inputs).  Homogeneous: one mass and
damping; heterogeneous: three groups of three masses and dampings (each
agent's plant and every estimate of it with its own ``A_l``, ``B_l``).  Both
with a linear law ``u_i = K_i e_i``.  It prints the median whole Euler step of
each team on the numpy path and with the fused kernel, and the ratios
heterogeneous / homogeneous.

Every number is a median over ``--repeats`` repeats in this one run, after a
warm-up; the paths and the triad take turns within each repeat, so that load
from other processes falls on all of them alike.

Usage::

    python benchmarks/observer_step.py [--repeats 15] [--quick]
        [--sizes 1000 10000 100000] [--teams [--team-size 10000]]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import networkx as nx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for path in (ROOT, ROOT / "src"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

import khop  # noqa: E402
from khop.control.dynamics import make_model  # noqa: E402
from khop.control.observer import ObserverGains, observer_rates  # noqa: E402
from khop.network.graph import Network, pair_structure  # noqa: E402
from khop.stepping.methods import LoopState, euler_init, euler_step  # noqa: E402
from tests.reference.phat import LiteralObserver  # noqa: E402

DT = 1e-3
K = 3
DIM = 2


def count_pairs(graph: nx.Graph, k: int) -> int:
    """Number of (estimator, target) pairs: ordered pairs at hop distance 2..k."""
    total = 0
    for _, lengths in nx.all_pairs_shortest_path_length(graph, cutoff=k):
        total += sum(1 for d in lengths.values() if d >= 2)
    return total


def geometric_graph(n: int = 200, k: int = K, target: int = 5000, tol: float = 0.05) -> nx.Graph:
    """A connected random geometric graph with about ``target`` pairs at hop radius ``k``.

    For seeds 0, 1, ... the radius grows from 0.09 in steps of 0.0025 until
    the graph is connected; the first seed whose pair count then lies within
    ``tol * target`` of ``target`` wins (deterministic).
    """
    best = None
    for seed in range(50):
        pos = nx.random_geometric_graph(n, 0.0, seed=seed).nodes(data="pos")
        pos = dict(pos)
        for radius in np.arange(0.09, 0.3, 0.0025):
            g = nx.random_geometric_graph(n, float(radius), pos=pos)
            if not nx.is_connected(g):
                continue
            pairs = count_pairs(g, k)
            if best is None or abs(pairs - target) < abs(best[0] - target):
                best = (pairs, g)
            if pairs > (1 + tol) * target:
                break
            if abs(pairs - target) <= tol * target:
                return g
    assert best is not None
    return best[1]


def build_case(graph: nx.Graph, omega, theta, pi, g: float, seed: int):
    """Both implementations on one graph, with the same state, input, estimates and gains."""
    n = graph.number_of_nodes()
    graph = nx.convert_node_labels_to_integers(graph)
    net = Network.from_edges(list(graph.edges()), nodes=list(range(n)))
    st = pair_structure(net, K)
    model = make_model("single_integrator", DIM)
    G = g * np.eye(DIM)
    omega, theta, pi = (np.asarray(a, dtype=float) for a in (omega, theta, pi))
    gains = ObserverGains(
        G=G,
        omega=omega[st.target][:, None],
        theta=theta[st.target][:, None],
        pi=pi[st.target][:, None],
    )
    lit = LiteralObserver(nx.to_numpy_array(graph, nodelist=range(n), dtype=int), K, DIM)
    pair_idx = [
        np.array([st.pair_index(i, int(l)) for l in lit.khop[i]], dtype=int) for i in range(n)
    ]

    rng = np.random.default_rng(seed)
    x = rng.uniform(-5, 5, size=(n, DIM))
    u = rng.uniform(-1, 1, size=(n, DIM))
    xhat = rng.uniform(-5, 5, size=(st.n_pairs, DIM))
    uhat = rng.uniform(-1, 1, size=(st.n_pairs, DIM))
    xs, us = x.reshape(-1), u.reshape(-1)

    def khop_step(state):
        xh, uh = state
        xd, ud = observer_rates(st, model, gains, x, u, xh, uh)
        return xh + DT * xd, uh + DT * ud

    def literal_step(state):
        xh, uh = state
        return lit.euler_step(xs, us, xh, uh, DT, omega, theta, pi, G)

    khop_state = (xhat, uhat)
    literal_state = (
        [xhat[p].reshape(-1) for p in pair_idx],
        [uhat[p].reshape(-1) for p in pair_idx],
    )

    # Sanity: one step from the same point agrees.
    k1 = khop_step(khop_state)
    l1 = literal_step(literal_state)
    diff = 0.0
    for a, b in zip(k1, l1, strict=True):
        for p, v in zip(pair_idx, b, strict=True):
            if len(p):
                diff = max(diff, float(np.max(np.abs(a[p].reshape(-1) - v))))
    return st, khop_step, khop_state, literal_step, literal_state, diff


def time_step(step: Callable, state, repeats: int, min_time: float) -> float:
    """Median seconds per step over ``repeats`` repeats; each repeat runs ``inner`` steps."""
    # Warm-up, and choose how many steps one repeat runs.
    inner = 1
    while True:
        s = state
        t0 = time.perf_counter()
        for _ in range(inner):
            s = step(s)
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time:
            break
        inner *= 2 if elapsed <= 0 else max(2, min(10, int(1.5 * min_time / elapsed) + 1))
    samples = []
    for _ in range(repeats):
        s = state
        t0 = time.perf_counter()
        for _ in range(inner):
            s = step(s)
        samples.append((time.perf_counter() - t0) / inner)
    return statistics.median(samples)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15, help="timed repeats (median)")
    parser.add_argument("--quick", action="store_true", help="fast smoke run (3 repeats)")
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=None, help="agents in part 2 (1000 10000 100000)"
    )
    parser.add_argument(
        "--teams", action="store_true", help="only part 3: heterogeneous against homogeneous"
    )
    parser.add_argument("--team-size", type=int, default=10_000, help="agents in part 3")
    args = parser.parse_args(argv)
    repeats = 3 if args.quick else max(1, args.repeats)
    if args.teams:
        teams_part(args.team_size, repeats)
        return 0
    min_time = 0.002 if args.quick else 0.02

    cases = []
    # The paper's scenario: path 1-2-3-4, k = 3, G = 20 I, its gains.
    cases.append(
        (
            "paper path",
            nx.path_graph(4),
            (2.62, 1.0, 1.0, 2.62),
            (3.4, 0.5, 0.5, 3.4),
            (9.7, 1.0, 1.0, 9.7),
        )
    )
    g200 = geometric_graph(200)
    rng = np.random.default_rng(0)
    cases.append(
        (
            "geometric",
            g200,
            rng.uniform(1.0, 3.0, 200),
            rng.uniform(0.5, 3.5, 200),
            rng.uniform(1.0, 10.0, 200),
        )
    )

    print(
        f"k = {K}, N = {DIM}, dt = {DT}, median of {repeats} repeats, "
        f"numpy {np.__version__}, python {sys.version.split()[0]}"
    )
    header = (
        f"{'case':<12} {'n':>5} {'pairs':>7} {'khop ms/step':>13} "
        f"{'literal ms/step':>16} {'ratio':>9} {'max |diff|':>11}"
    )
    print(header)
    print("-" * len(header))
    for name, graph, omega, theta, pi in cases:
        st, ks, kst, ls, lst, diff = build_case(graph, omega, theta, pi, 20.0, seed=1)
        t_khop = time_step(ks, kst, repeats, min_time)
        t_lit = time_step(ls, lst, repeats, min_time)
        print(
            f"{name:<12} {st.network.n:>5} {st.n_pairs:>7} {1e3 * t_khop:>13.4f} "
            f"{1e3 * t_lit:>16.3f} {t_lit / t_khop:>8.1f}x {diff:>11.1e}"
        )
    sizes = args.sizes or ([1000] if args.quick else [1000, 10_000, 100_000])
    fused_part(sizes, repeats)
    return 0


def big_system(n: int):
    """The random geometric benchmark scenario with ``n`` agents, built."""
    sc = khop.parse_scenario(
        f"""
name = "big-{n}"
[network]
k = {K}
generator = {{type = "random_geometric", n = {n}, mean_degree = 8, seed = 1, component = "largest"}}
[controller]
task = {{ type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }}
[simulation]
T = 0.05
dt = {DT}
"""
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        return khop.build_system(sc)


def once_per_process() -> tuple[float, float]:
    """Seconds for ``import numba`` and for the first fused step (cached kernel), in a fresh
    process on the paper's scenario."""
    code = (
        "import os, time; os.environ['KHOP_KERNEL'] = 'numba'; import khop; "
        "from khop.stepping.methods import euler_init, euler_step; "
        "s = khop.build_system(khop.builtin_scenario()); lp, st = s.loop, s.initial_state(); "
        "u = lp.input(st.x, st.xhat); t0 = time.perf_counter(); import numba; "
        "t1 = time.perf_counter(); a = euler_init(lp, 1e-3); euler_step(lp, a, st, 1e-3, u); "
        "print(t1 - t0, time.perf_counter() - t1)"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    for _ in range(2):  # the first run may compile and fill the cache
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
        )
    imp, first = (float(v) for v in out.stdout.split())
    return imp, first


def fused_part(sizes: list[int], repeats: int) -> None:
    os.environ["KHOP_KERNEL"] = "numba"  # euler_init below: the fused path at every size
    imp, first = once_per_process()
    print(
        f"\nfused Euler step (numba) against numpy; once per process: import numba "
        f"{imp:.2f} s, first fused step {first:.2f} s (kernel from the cache)"
    )
    header = (
        f"{'n':>7} {'pairs':>9} {'terms':>9} {'numpy ms':>9} {'numba ms':>9} {'ratio':>7}"
        f" {'same':>5} {'bw numpy':>9} {'bw numba':>9}"
    )
    print(header)
    print("-" * len(header))
    for n in sizes:
        print(fused_row(big_system(n), repeats))


def fused_row(system, repeats: int) -> str:
    """One table row of part 2 for a built system."""
    loop, st = system.loop, system.structure
    rng = np.random.default_rng(0)
    s0 = system.initial_state()
    s0 = LoopState(
        s0.x,
        s0.xhat + 0.1 * rng.standard_normal(s0.xhat.shape),
        s0.uhat + 0.1 * rng.standard_normal(s0.uhat.shape),
    )
    u = loop.input(s0.x, s0.xhat)
    aux = euler_init(loop, DT)
    a, b = euler_step(loop, None, s0, DT, u), euler_step(loop, aux, s0, DT, u)
    same = np.array_equal(a.xhat, b.xhat) and np.array_equal(a.uhat, b.uhat)
    terms = len(st.terms.source)
    moved = 8 * 2 * DIM * 2 * st.n_pairs + terms * (8 * 2 * DIM + 8)
    m = max(1, moved // 24)
    tb, tc, ta = rng.random(m), rng.random(m), np.empty(m)

    def triad(_):
        np.multiply(tc, 3.0, out=ta)
        np.add(ta, tb, out=ta)

    paths = {
        "numpy": lambda s: euler_step(loop, None, s, DT, u),
        "numba": lambda s: euler_step(loop, aux, s, DT, u),
        "triad": triad,
    }
    times = interleaved(paths, s0, repeats, min_time=0.02)
    t_np, t_nb, t_tri = times["numpy"], times["numba"], times["triad"]
    return (
        f"{st.network.n:>7} {st.n_pairs:>9} {terms:>9} {1e3 * t_np:>9.3f} {1e3 * t_nb:>9.3f}"
        f" {t_np / t_nb:>6.1f}x {'yes' if same else 'NO':>5} {t_tri / t_np:>9.0%}"
        f" {t_tri / t_nb:>9.0%}"
    )


#: (mass, damping) of the groups of part 3; the homogeneous team is the first group's.
TEAM_GROUPS = ((1.0, 0.5), (2.0, 0.4), (4.0, 0.2))


def _double_integrator(mass: float, damping: float) -> str:
    """The TOML keys of a planar double integrator ``m v' = u - d v``."""
    c, b = damping / mass, 1.0 / mass
    return (
        f'model = "linear"\nA = [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, {-c}, 0], [0, 0, 0, {-c}]]\n'
        f"B = [[0, 0], [0, 0], [{b}, 0], [0, {b}]]\n"
    )


def team_system(n: int, groups: int, agents: int | None = None):
    """Part 3's team of about ``n`` agents: the first ``groups`` of :data:`TEAM_GROUPS`.

    ``agents``: how many the generated graph's largest component has (known
    once the one-group team is built), over which the groups are dealt out.
    """
    head = f"""
name = "team-{n}"
seed = 1
[network]
k = {K}
generator = {{type = "random_geometric", n = {n}, mean_degree = 8, seed = 1, component = "largest"}}
[agents]
dim = 4
x0 = {{ uniform = [-1.0, 1.0] }}
"""
    first = _double_integrator(*TEAM_GROUPS[0])
    tables = "".join(
        f"[[agents.group]]\nagents = {list(range(g, agents or n, groups))}\n"
        f"{_double_integrator(*mg)}"
        for g, mg in enumerate(TEAM_GROUPS[:groups])
    )
    tail = f"""
[controller]
type = "linear"
task = {{ type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }}
feedback = [[1.0, 0.0, 1.5, 0.0], [0.0, 1.0, 0.0, 1.5]]
[simulation]
T = 0.05
dt = {DT}
"""
    text = head + (first if groups == 1 else "") + (tables if groups > 1 else "") + tail
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        return khop.build_system(khop.parse_scenario(text))


def teams_part(n: int, repeats: int) -> None:
    os.environ["KHOP_KERNEL"] = "numba"
    homogeneous = team_system(n, 1)
    systems = {
        "homogeneous": homogeneous,
        "heterogeneous": team_system(n, 3, homogeneous.network.n),
    }
    pairs = {name: s.structure.n_pairs for name, s in systems.items()}
    assert len(set(pairs.values())) == 1, pairs
    steps, states = {}, {}
    for name, system in systems.items():
        loop = system.loop
        rng = np.random.default_rng(0)
        s0 = system.initial_state()
        s0 = LoopState(s0.x, s0.xhat + 0.1 * rng.standard_normal(s0.xhat.shape),
                       s0.uhat + 0.1 * rng.standard_normal(s0.uhat.shape))  # fmt: skip
        u = loop.input(s0.x, s0.xhat)
        aux = euler_init(loop, DT)
        states[name] = s0
        steps[f"{name} numpy"] = (lambda lp, uu: lambda s: euler_step(lp, None, s, DT, uu))(loop, u)
        steps[f"{name} numba"] = (lambda lp, a, uu: lambda s: euler_step(lp, a, s, DT, uu))(
            loop, aux, u
        )
    # One state for all (same shapes): each path is fed its own outputs from there.
    times = interleaved(steps, states["homogeneous"], repeats, min_time=0.02)
    print(
        f"\nteams: N = 4, m = 2, n = {systems['homogeneous'].network.n}, pairs = "
        f"{pairs['homogeneous']}, k = {K}, median of {repeats} repeats (ms per Euler step)"
    )
    for path in ("numpy", "numba"):
        homo, hetero = times[f"homogeneous {path}"], times[f"heterogeneous {path}"]
        print(
            f"{path:>6}: homogeneous {1e3 * homo:8.3f}  heterogeneous (3 groups) "
            f"{1e3 * hetero:8.3f}  ratio {hetero / homo:5.2f}x"
        )


def interleaved(steps: dict, state, repeats: int, min_time: float) -> dict[str, float]:
    """Median seconds per call of each of ``steps``, taking turns within every repeat.

    Each step is fed its own last output (a run's access pattern, the fused
    path's buffers alternating); each repeat runs it ``inner`` times, chosen
    in the warm-up so that a repeat lasts about ``min_time``.
    """
    inner, current = {}, {}
    for name, step in steps.items():
        s = step(state) or state
        t0 = time.perf_counter()
        s = step(s) or s
        elapsed = time.perf_counter() - t0
        inner[name] = max(1, int(min_time / max(elapsed, 1e-9)))
        current[name] = s
    samples = {name: [] for name in steps}
    for _ in range(repeats):
        for name, step in steps.items():
            s, count = current[name], inner[name]
            t0 = time.perf_counter()
            for _ in range(count):
                s = step(s) or s
            samples[name].append((time.perf_counter() - t0) / count)
            current[name] = s
    return {name: statistics.median(v) for name, v in samples.items()}


if __name__ == "__main__":
    raise SystemExit(main())
