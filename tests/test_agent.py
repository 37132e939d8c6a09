"""The per-agent update, from messages alone, equals the vectorised observer."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from khop.agent import agent_observers, messages_from
from khop.agent import communication_load
from khop.design import design_observer
from khop.dynamics import make_model
from khop.graph import Network, pair_structure
from khop.observer import ObserverGains, observer_rates


def cases():
    rng = np.random.default_rng(11)
    for c in range(12):
        n = int(rng.integers(4, 18))
        g = nx.connected_watts_strogatz_graph(n, 4, 0.4, seed=int(rng.integers(1 << 30)))
        yield c, g, int(rng.integers(2, 5)), int(rng.integers(1, 4)), ("khop", "predecessor")[c % 2]


@pytest.mark.parametrize(("case", "graph", "k", "dim", "scheme"), list(cases()))
def test_per_agent_rates_equal_vectorised(case, graph, k, dim, scheme):
    rng = np.random.default_rng(case)
    st = pair_structure(Network.from_networkx(graph), k, scheme)
    A = rng.normal(size=(dim, dim)) * 0.3
    model = make_model("sinusoidal", dim, A=A, amplitude=0.7)
    B = rng.normal(size=(dim, dim))
    G = B @ B.T + (2 + np.abs(A).sum()) * np.eye(dim)
    design = design_observer(st, model, G)
    n = st.network.n
    x, u = rng.normal(size=(n, dim)), rng.normal(size=(n, dim))
    xhat, uhat = rng.normal(size=(st.n_pairs, dim)), rng.normal(size=(st.n_pairs, dim))
    want_x, want_u = observer_rates(
        st, model, ObserverGains.from_design(st, design), x, u, xhat, uhat
    )

    inbox = {i: [] for i in range(n)}
    for sender in range(n):
        for message in messages_from(st, sender, x, u, xhat, uhat):
            inbox[message.receiver].append(message)
    floats = sum(m.floats() for box in inbox.values() for m in box)
    assert floats == communication_load(st, dim).floats_total

    for agent in agent_observers(st, design, model):
        rows = [st.pair_index(agent.index, l) for l in agent.targets]
        got_x, got_u = agent.rates(
            x[agent.index], u[agent.index], xhat[rows], uhat[rows], inbox[agent.index]
        )
        np.testing.assert_allclose(got_x, want_x[rows], rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(got_u, want_u[rows], rtol=1e-13, atol=1e-12)


def test_paper_path_messages_by_hand():
    """Path 1-2-3-4, k = 3: agent 2 relays x_3 to agent 1 (1 estimates 3) and sends its
    estimate of 4 (both estimate 4); agent 3 sends agent 4 the relay of x_2 and its
    estimate of 1."""
    st = pair_structure(Network.from_edges([[1, 2], [2, 3], [3, 4]]), 3)
    x = np.arange(4.0)[:, None]
    est = np.full((st.n_pairs, 1), -1.0)
    to_1 = [m for m in messages_from(st, 1, x, x, est, est) if m.receiver == 0][0]
    assert set(to_1.relayed) == {2} and set(to_1.estimates) == {3}
    to_4 = [m for m in messages_from(st, 2, x, x, est, est) if m.receiver == 3][0]
    assert set(to_4.relayed) == {1} and set(to_4.estimates) == {0}
