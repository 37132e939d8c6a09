"""Time one observer step: khop's vectorised code against the literal P-hat transcription.

One step = the right-hand sides of both observers (the state observer, eq. (12)
of the paper's source, and the input observer, eq. (44)) plus the forward-Euler
update of all estimates.  The literal side is ``tests/reference/phat.py``:
dense selection matrices built once, every product evaluated right to left as
matrix-vector products.  Both are timed in this one run, on this machine,
as the median over ``--repeats`` repeats (each repeat runs enough steps to
last a few milliseconds), after a warm-up.

Cases: the paper's path 1-2-3-4 (k = 3, N = 2) and a connected random
geometric graph of 200 agents with about 5,000 (estimator, target) pairs at
k = 3, N = 2.

Usage::

    python benchmarks/observer_step.py [--repeats 15] [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import networkx as nx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from khop.dynamics import make_model  # noqa: E402
from khop.graph import Network, pair_structure  # noqa: E402
from khop.observer import ObserverGains, observer_rates  # noqa: E402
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
    args = parser.parse_args(argv)
    repeats = 3 if args.quick else max(1, args.repeats)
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
