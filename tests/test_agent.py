"""The per-agent update, from messages alone, equals the vectorised observer bit for bit."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from khop.control.agent import agent_observers, communication_load, messages_from
from khop.control.controllers import make_controller
from khop.control.design import design_observer
from khop.control.dynamics import apply_rows, make_model
from khop.control.observer import (
    ObserverGains,
    observer_rates,
    rates_from_innovations,
)
from khop.control.task_terms import agent_input
from khop.control.team import RowModels, Team
from khop.network.graph import Network, pair_structure


def cases():
    """(case, graph, k, N, scheme, model): both schemes, N = 1..3, three models, and two
    graphs big enough (>= 256 pairs) for the vectorised code's many-rows branch."""
    rng = np.random.default_rng(11)
    models = ("single_integrator", "linear", "sinusoidal")
    for c in range(18):
        n = int(rng.integers(4, 18)) if c < 16 else 60
        g = nx.connected_watts_strogatz_graph(n, 4, 0.4, seed=int(rng.integers(1 << 30)))
        k = int(rng.integers(2, 5))
        yield c, g, k, 1 + c % 3, ("khop", "predecessor")[(c // 3) % 2], models[(c // 6) % 3]


def _inputs(rng, st, dim, agree):
    n = st.network.n
    x, u = rng.normal(size=(n, dim)), rng.normal(size=(n, dim))
    if agree:
        return x, u, x[st.target], u[st.target]
    return x, u, rng.normal(size=(st.n_pairs, dim)), rng.normal(size=(st.n_pairs, dim))


@pytest.mark.parametrize("agree", [False, True], ids=["random", "agreement"])
@pytest.mark.parametrize(("case", "graph", "k", "dim", "scheme", "kind"), list(cases()))
def test_per_agent_rates_equal_vectorised_bit_for_bit(case, graph, k, dim, scheme, kind, agree):
    rng = np.random.default_rng([case, agree])
    st = pair_structure(Network.from_networkx(graph), k, scheme)
    A = None if kind == "single_integrator" else rng.normal(size=(dim, dim)) * 0.3
    model = make_model(kind, dim, A=A, **({"amplitude": 0.7} if kind == "sinusoidal" else {}))
    B = rng.normal(size=(dim, dim))
    # Non-diagonal SPD (for dim > 1), passing (26) for this A.
    G = B @ B.T + (2 + (0 if A is None else np.abs(A).sum())) * np.eye(dim)
    design = design_observer(st, model, G)
    n = st.network.n
    x, u, xhat, uhat = _inputs(rng, st, dim, agree)
    team = Team.homogeneous(model, n)
    want_x, want_u = observer_rates(
        st, team.rows(st.target), ObserverGains.from_design(st, design), x, u, xhat, uhat
    )

    inbox = {i: [] for i in range(n)}
    for sender in range(n):
        for message in messages_from(st, sender, x, u, xhat, uhat):
            inbox[message.receiver].append(message)
    floats = sum(m.floats() for box in inbox.values() for m in box)
    assert floats == communication_load(st, dim).floats_total

    for agent in agent_observers(st, design, team):
        rows = [st.pair_index(agent.index, l) for l in agent.targets]
        box = inbox[agent.index]
        rng.shuffle(box)  # arrival order must not matter
        got_x, got_u = agent.rates(x[agent.index], u[agent.index], xhat[rows], uhat[rows], box)
        np.testing.assert_array_equal(got_x, want_x[rows])
        np.testing.assert_array_equal(got_u, want_u[rows])
        if agree:
            xi, rho = agent.innovations(x[agent.index], u[agent.index], xhat[rows], uhat[rows], box)
            assert np.all(xi == 0) and not np.any(np.signbit(xi))
            assert np.all(rho == 0) and not np.any(np.signbit(rho))


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("kind", ["linear", "sinusoidal", "saturated", "double_integrator"])
def test_a_row_does_not_depend_on_the_rows_computed_with_it(kind, dim):
    """The shared formula, one row at a time, in slices and all at once: the same floats.
    (BLAS's ``v @ G`` fails this: its rounding depends on the number of rows.)"""
    if kind == "double_integrator" and dim % 2:
        dim += 1
    rng = np.random.default_rng([dim, len(kind)])
    A = None if kind == "double_integrator" else rng.normal(size=(dim, dim))
    model = make_model(kind, dim, A=A)
    m = 700  # above and below the vectorised code's many-rows threshold
    xi, rho, xhat, uhat = (rng.normal(size=(m, dim)) for _ in range(4))
    omega, theta, pi = (rng.uniform(0.5, 3, size=(m, 1)) for _ in range(3))
    B = rng.normal(size=(dim, dim))
    G = B @ B.T + np.eye(dim)
    rows_models = RowModels(((model, None),))  # every row with this model
    full = rates_from_innovations(xi, rho, omega, theta, pi, G, rows_models, xhat, uhat)
    for start, stop in [(0, 1), (5, 6), (3, 40), (100, 400), (0, 300), (699, 700)]:
        rows = slice(start, stop)
        part = rates_from_innovations(
            xi[rows],
            rho[rows],
            omega[rows],
            theta[rows],
            pi[rows],
            G,
            rows_models,
            xhat[rows],
            uhat[rows],
        )
        for a, b in zip(part, full, strict=True):
            np.testing.assert_array_equal(a, b[rows])
    # ... and it is the model's drift and G xi, to rounding.
    f = {None: np.zeros_like, "sin": np.sin, "tanh": np.tanh}[model.nonlinearity]
    literal = xhat @ model.A.T + (model.amplitude or 0.0) * f(xhat)
    np.testing.assert_allclose(model.drift(xhat), literal, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(apply_rows(G, xi), xi @ G.T, rtol=1e-14, atol=1e-13)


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


@pytest.mark.parametrize("kind", ["consensus", "formation", "flocking"])
@pytest.mark.parametrize("n", [12, 300])
def test_one_agents_law_equals_its_row_of_the_vectorised_law_bit_for_bit(kind, n):
    """Each agent from its own row's values (1-hop states, then its estimates, as the
    deploy runtime holds them) gives its row of the team's input exactly: flocking's
    matrix gain and damping included, where BLAS would round by batch size."""
    rng = np.random.default_rng([n, len(kind)])
    g = nx.connected_watts_strogatz_graph(n, 4, 0.3, seed=n)
    st = pair_structure(Network.from_networkx(g), 3)
    hops = dict(nx.all_pairs_shortest_path_length(g, cutoff=3))
    edges = [(a, b) for a in g for b in hops[a] if a < b and rng.random() < 0.5]
    dim = 4 if kind == "flocking" else 3
    width = dim // 2 if kind == "flocking" else dim
    offsets = None if kind == "consensus" else rng.normal(size=(n, width))
    gain = {"position": 1.3, "velocity": 0.7, "damping": 0.2} if kind == "flocking" else 1.7
    c = make_controller(st, kind, edges, dim=dim, offsets=offsets, gain=gain)
    x, xhat = rng.normal(size=(n, dim)), rng.normal(size=(st.n_pairs, dim))
    want = c.input(x, xhat)
    true_part, estimate_part = c.true_part, c.estimate_part
    for i in range(n):
        seen = true_part.indices[true_part.indptr[i] : true_part.indptr[i + 1]]
        held = estimate_part.indices[estimate_part.indptr[i] : estimate_part.indptr[i + 1]]
        received = np.concatenate([x[seen], xhat[held]])
        np.testing.assert_array_equal(agent_input(x[i], received, c.bias[i], c.gains), want[i])
