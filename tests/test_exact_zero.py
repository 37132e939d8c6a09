"""At exact agreement the innovation is exactly +0.0 and the sign terms exactly +theta, +pi.

The paper's ``sign(0) = +1``.  When every estimate equals the truth, each
difference an agent receives is ``fl(a - a) = +0.0``; a sum of ``+0.0`` is
``+0.0``, so ``sign(G xi) = +1`` everywhere and ``xhat' = theta + uhat``,
``uhat' = pi``, with no round-off.  The product form ``h x - M E`` that khop
used before leaves ``+-1e-16`` there (``(deg + h) x`` rounds), which ``sign``
turns into ``-theta`` for about a third of the pairs; the last test shows the
data here does exercise that.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from khop.control.design import design_observer
from khop.control.dynamics import make_model
from khop.control.observer import ObserverGains, innovation, observer_rates
from khop.network.graph import Network, pair_structure


def _random_connected(rng: np.random.Generator, c: int) -> nx.Graph:
    """A connected graph with some pair 2 hops apart (else the khop scheme has no pairs)."""
    while True:
        g = _draw(rng, c)
        if nx.diameter(g) >= 2:
            return g


def _draw(rng: np.random.Generator, c: int) -> nx.Graph:
    n = int(rng.integers(5, 26))
    seed = int(rng.integers(2**31))
    kind = c % 3
    if kind == 0:
        g = nx.random_labeled_tree(n, seed=seed)
        for a, b in rng.integers(0, n, size=(n // 2, 2)):
            if a != b:
                g.add_edge(int(a), int(b))
        return g
    if kind == 1:
        return nx.connected_watts_strogatz_graph(n, 4, 0.3, tries=1000, seed=seed)
    p = min(1.0, 1.8 * np.log(n) / n)
    for t in range(10_000):
        g = nx.gnp_random_graph(n, p, seed=seed + t)
        if nx.is_connected(g):
            return g
    raise RuntimeError("no connected graph drawn")  # pragma: no cover


def _graphs():
    """(id, graph, k): Petersen, a Watts-Strogatz graph of 30, and 30 seeded random ones."""
    out = [
        ("petersen", nx.petersen_graph(), 2),
        ("ws30", nx.connected_watts_strogatz_graph(30, 4, 0.3, seed=5), 3),
    ]
    rng = np.random.default_rng(20250701)
    for c in range(30):
        out.append((f"random{c}", _random_connected(rng, c), int(rng.integers(2, 5))))
    return out


GRAPHS = _graphs()
CASES = [(*g, scheme) for g in GRAPHS for scheme in ("khop", "predecessor")]


def _spd(rng: np.random.Generator, dim: int) -> np.ndarray:
    """A non-diagonal SPD ``G`` (for dim > 1) that passes (26) with ``A = 0``."""
    B = rng.normal(size=(dim, dim))
    return B @ B.T + dim * np.eye(dim)


@pytest.mark.parametrize(
    ("name", "graph", "k", "scheme"), CASES, ids=[f"{c[0]}-{c[3]}" for c in CASES]
)
def test_innovation_and_rates_exact_at_agreement(name, graph, k, scheme):
    rng = np.random.default_rng([len(name), graph.number_of_nodes(), k, len(scheme)])
    st = pair_structure(Network.from_networkx(graph), k, scheme)
    assert st.n_pairs > 0
    for dim in (1, 2, 3):
        model = make_model("single_integrator", dim)
        design = design_observer(st, model, _spd(rng, dim))
        gains = ObserverGains.from_design(st, design)
        x = rng.normal(size=(st.network.n, dim)) * 10.0 ** rng.integers(-3, 4)
        u = rng.normal(size=(st.network.n, dim))
        xhat, uhat = x[st.target], u[st.target]
        for xi in (innovation(st, x, xhat), innovation(st, u, uhat)):
            assert np.all(xi == 0.0)
            assert not np.any(np.signbit(xi)), "an innovation is -0.0"
        xdot, udot = observer_rates(st, model, gains, x, u, xhat, uhat)
        # sign(0) = +1: exactly +theta + uhat and +pi, for every pair and component.
        np.testing.assert_array_equal(xdot, gains.theta + uhat)
        np.testing.assert_array_equal(udot, np.broadcast_to(gains.pi, udot.shape))
        assert np.all(udot > 0)


@pytest.mark.parametrize(("name", "graph", "k"), GRAPHS, ids=[g[0] for g in GRAPHS])
def test_partial_agreement_is_exact_row_by_row(name, graph, k):
    """A row is exactly +0.0 whenever all of its sources equal its estimate, whatever
    the other rows hold: agreement in a target's block does not depend on the rest."""
    rng = np.random.default_rng([7, len(name), k])
    st = pair_structure(Network.from_networkx(graph), k)
    x = rng.normal(size=(st.network.n, 2))
    xhat = rng.normal(size=(st.n_pairs, 2))
    agree = rng.random(st.network.n) < 0.5
    rows = agree[st.target]
    xhat[rows] = x[st.target[rows]]
    xi = innovation(st, x, xhat)
    assert np.all(xi[rows] == 0.0) and not np.any(np.signbit(xi[rows]))
    assert np.all(xi[~rows] != 0.0)  # random data: the others are generic


def test_the_product_form_is_not_exact_on_these_graphs():
    """The old ``h x[target] - M E`` gives signed round-off at agreement on Petersen and
    the Watts-Strogatz graph: without the difference form the tests above would fail."""
    for _, graph, k in GRAPHS[:2]:
        st = pair_structure(Network.from_networkx(graph), k)
        rng = np.random.default_rng(3)
        x = rng.normal(size=(st.network.n, 2))
        product = st.pin[:, None] * x[st.target] - st.M @ x[st.target]
        assert np.any(product < 0) and np.max(np.abs(product)) < 1e-13
        np.testing.assert_array_equal(innovation(st, x, x[st.target]), 0.0)
