"""khop's vectorised observers against a literal transcription of the paper's P-hat formulas.

The oracle, :mod:`tests.reference.phat`, is written from the paper alone
(state observer, eq. (12) of the source, ``Eq: State observer dynamic``; input
observer, eq. (44), ``Eq: Input observer dynamic``).  Here both are evaluated
on the same random graphs, states, inputs, estimates and gains, and the
literal per-agent vectors are mapped onto khop's (estimator, target) pairs.
"""

from __future__ import annotations

import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from khop.control.dynamics import make_model
from khop.control.observer import ObserverGains, innovation, observer_rates, signed
from khop.control.observer import sign as khop_sign
from khop.network.graph import Network, pair_structure

_ROOT = str(Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from tests.reference.phat import LiteralObserver, sign  # noqa: E402

TOL = 1e-12
SEED = 20250307


# --------------------------------------------------------------------------- cases
def _random_connected_graph(rng: np.random.Generator, n: int, kind: str) -> nx.Graph:
    seed = int(rng.integers(2**31))
    if kind == "tree+":
        g = nx.random_labeled_tree(n, seed=seed)
        extra = int(rng.integers(0, max(1, n // 3) + 1))
        nodes = np.arange(n)
        while extra > 0:
            a, b = rng.choice(nodes, size=2, replace=False)
            if not g.has_edge(a, b):
                g.add_edge(int(a), int(b))
                extra -= 1
        return g
    if kind == "ws":
        kk = int(rng.integers(2, min(4, n - 1) + 1))
        return nx.connected_watts_strogatz_graph(n, kk, 0.3, tries=1000, seed=seed)
    if kind == "gnp":
        p = min(1.0, 1.6 * np.log(n) / n)
        for t in range(10_000):
            g = nx.gnp_random_graph(n, p, seed=seed + t)
            if nx.is_connected(g):
                return g
        raise RuntimeError("no connected gnp graph found")
    raise ValueError(kind)


def _cases() -> list[tuple[str, nx.Graph, int, int, str]]:
    """(id, graph, k, N, model kind): the paper's path, then 24 random connected graphs."""
    rng = np.random.default_rng(SEED)
    cases = [("paper-path-k3-N2", nx.path_graph(4), 3, 2, "single_integrator")]
    cases.append(("paper-path-k3-N1-linear", nx.path_graph(4), 3, 1, "linear"))
    kinds = ("tree+", "ws", "gnp")
    models = ("single_integrator", "linear", "sinusoidal")
    for c in range(24):
        n = int(rng.integers(4, 31))
        kind = kinds[c % 3]
        g = _random_connected_graph(rng, n, kind)
        k = int(rng.integers(2, 5))
        N = int(rng.integers(1, 4))
        model = models[(c // 3) % 3]
        cases.append((f"{kind}-n{n}-k{k}-N{N}-{model}", g, k, N, model))
    return cases


CASES = _cases()


def _setup(graph: nx.Graph, k: int, N: int):
    n = graph.number_of_nodes()
    assert nx.is_connected(graph)
    assert sorted(graph.nodes()) == list(range(n))
    adjacency = nx.to_numpy_array(graph, nodelist=range(n), dtype=int)
    net = Network.from_edges([tuple(e) for e in graph.edges()], nodes=list(range(n)))
    st = pair_structure(net, k)
    lit = LiteralObserver(adjacency, k, N)
    return net, st, lit


def _pair_map(st, lit) -> list[np.ndarray]:
    """``pairs[i][p]`` = khop's pair index of (estimator i, target n_p^i)."""
    out = []
    for i in range(lit.n):
        idx = np.array([st.pair_index(i, int(l)) for l in lit.khop[i]], dtype=int)
        assert np.all(idx >= 0), f"agent {i} estimates {lit.khop[i]} but khop lacks a pair"
        out.append(idx)
    covered = np.concatenate(out) if out else np.zeros(0, dtype=int)
    # Every khop pair is some agent's literal block entry, exactly once.
    assert np.array_equal(np.sort(covered), np.arange(st.n_pairs))
    return out


def _to_literal(pairs: list[np.ndarray], values: np.ndarray) -> list[np.ndarray]:
    """khop pair array (P, N) -> per-agent stacked vectors (eta_i N,)."""
    return [values[idx].reshape(-1) for idx in pairs]


def _to_pairs(pairs: list[np.ndarray], blocks: list[np.ndarray], n_pairs: int, N: int):
    """Per-agent stacked vectors -> khop pair array (P, N)."""
    out = np.full((n_pairs, N), np.nan)
    for idx, v in zip(pairs, blocks, strict=True):
        out[idx] = v.reshape(len(idx), N)
    assert not np.any(np.isnan(out))
    return out


def _random_spd(rng: np.random.Generator, N: int) -> np.ndarray:
    B = rng.normal(size=(N, N))
    return B @ B.T + N * np.eye(N)


# --------------------------------------------------------------------------- tests
def test_case_mix():
    """At least 20 random graphs, n in 4..30, k in 2..4, N in 1..3, and the paper's path."""
    rand = CASES[2:]
    assert len(rand) >= 20
    ns = [g.number_of_nodes() for _, g, _, _, _ in rand]
    assert min(ns) >= 4 and max(ns) <= 30
    assert {k for *_, k, _, _ in rand} == {2, 3, 4}
    assert {N for *_, N, _ in rand} == {1, 2, 3}
    assert any(
        sorted(map(sorted, g.edges())) == [[0, 1], [1, 2], [2, 3]] and k == 3
        for _, g, k, _, _ in CASES
    )


@pytest.mark.parametrize(("name", "graph", "k", "N", "model"), CASES, ids=[c[0] for c in CASES])
def test_khop_sets_match(name, graph, k, N, model):
    """khop's K_i (distance 2..k) equals the literal BFS one, and distances agree with networkx."""
    net, st, lit = _setup(graph, k, N)
    ref = dict(nx.all_pairs_shortest_path_length(graph))
    for i in range(lit.n):
        assert np.array_equal(st.targets_of(i), lit.khop[i])
        assert list(lit.khop[i]) == sorted(j for j, d in ref[i].items() if 2 <= d <= k)
        assert list(lit.neighbours[i]) == sorted(graph.neighbors(i))
    assert st.n_pairs == int(lit.eta.sum())


@pytest.mark.parametrize(("name", "graph", "k", "N", "model"), CASES, ids=[c[0] for c in CASES])
def test_innovations_match(name, graph, k, N, model):
    """khop's xi and rho (pair (i, l) = estimator side) equal the literal xi^i and rho^i."""
    rng = np.random.default_rng([SEED, len(name), graph.number_of_nodes(), k, N])
    net, st, lit = _setup(graph, k, N)
    pairs = _pair_map(st, lit)
    n = net.n
    x = rng.normal(size=(n, N))
    u = rng.normal(size=(n, N))
    xhat = rng.normal(size=(st.n_pairs, N))
    uhat = rng.normal(size=(st.n_pairs, N))

    xi_lit = lit.xi(x.reshape(-1), _to_literal(pairs, xhat))
    rho_lit = lit.xi(u.reshape(-1), _to_literal(pairs, uhat))
    xi_khop = innovation(st, x, xhat)
    rho_khop = innovation(st, u, uhat)
    assert np.max(np.abs(xi_khop - _to_pairs(pairs, xi_lit, st.n_pairs, N)), initial=0) < TOL
    assert np.max(np.abs(rho_khop - _to_pairs(pairs, rho_lit, st.n_pairs, N)), initial=0) < TOL

    # Exact estimates: both innovations are exactly +0.0 (sign(0) = +1 needs the sign bit).
    exact = x[st.target]
    zero = lit.xi(x.reshape(-1), _to_literal(pairs, exact))
    assert all(np.all(z == 0.0) for z in zero)
    khop_zero = innovation(st, x, exact)
    assert np.all(khop_zero == 0.0) and not np.any(np.signbit(khop_zero))


@pytest.mark.parametrize("agreement", ["none", "some", "all"])
@pytest.mark.parametrize(("name", "graph", "k", "N", "model"), CASES, ids=[c[0] for c in CASES])
def test_observer_rates_match(name, graph, k, N, model, agreement):
    """Full right-hand sides of both observers, with per-agent gains indexed by the target.

    With ``agreement`` "some" or "all", the estimates of a random half (or all) of
    the targets equal the truth: there every sign argument is exactly zero and
    both the oracle and khop must give ``+theta`` and ``+pi`` (sign(0) = +1).
    """
    rng = np.random.default_rng([SEED, 7, len(name), graph.number_of_nodes(), k, N])
    net, st, lit = _setup(graph, k, N)
    pairs = _pair_map(st, lit)
    n = net.n
    omega = rng.uniform(0.5, 5.0, size=n)
    theta = rng.uniform(0.1, 3.0, size=n)
    pi = rng.uniform(0.5, 10.0, size=n)
    G = _random_spd(rng, N)
    A = f = None
    if model == "single_integrator":
        mdl = make_model("single_integrator", N)
    elif model == "linear":
        A = rng.normal(size=(N, N))
        mdl = make_model("linear", N, A=A)
    else:
        A = rng.normal(size=(N, N))
        amp = float(rng.uniform(0.2, 2.0))
        mdl = make_model("sinusoidal", N, A=A, amplitude=amp)

        def f(v, amp=amp):
            return amp * np.sin(v)

    x = rng.normal(size=(n, N))
    u = rng.normal(size=(n, N))
    xhat = rng.normal(size=(st.n_pairs, N))
    uhat = rng.normal(size=(st.n_pairs, N))
    agree = {"none": np.zeros(n, bool), "some": rng.random(n) < 0.5, "all": np.ones(n, bool)}
    exact = agree[agreement][st.target]
    xhat[exact], uhat[exact] = x[st.target[exact]], u[st.target[exact]]
    gains = ObserverGains(
        G=G,
        omega=omega[st.target][:, None],
        theta=theta[st.target][:, None],
        pi=pi[st.target][:, None],
    )
    xd_khop, ud_khop = observer_rates(st, mdl, gains, x, u, xhat, uhat)

    xhat_l, uhat_l = _to_literal(pairs, xhat), _to_literal(pairs, uhat)
    xd_lit, ud_lit = lit.rates(
        x.reshape(-1), u.reshape(-1), xhat_l, uhat_l, omega, theta, pi, G, A=A, f=f
    )
    # Sign arguments are exactly +0.0 where the estimates agree; elsewhere the two
    # codes round differently, so random data must keep them off zero (it does).
    g_xi = innovation(st, x, xhat) @ G
    rho = innovation(st, u, uhat)
    assert np.all(g_xi[exact] == 0) and np.all(rho[exact] == 0)
    assert np.all(np.abs(g_xi[~exact]) > 1e-9) and np.all(np.abs(rho[~exact]) > 1e-9)
    xd_ref = _to_pairs(pairs, xd_lit, st.n_pairs, N)
    ud_ref = _to_pairs(pairs, ud_lit, st.n_pairs, N)
    # At agreement the sign terms are +theta and +pi in both (not -theta: a 2 theta gap).
    base = uhat[exact] + (0.0 if A is None else xhat[exact] @ A.T)
    if f is not None:
        base = base + f(xhat[exact])
    np.testing.assert_allclose(xd_ref[exact], base + gains.theta[exact], rtol=0, atol=TOL)
    np.testing.assert_array_equal(
        ud_ref[exact], np.broadcast_to(gains.pi[exact], ud_ref[exact].shape)
    )
    np.testing.assert_array_equal(ud_khop[exact], ud_ref[exact])
    assert np.max(np.abs(xd_khop - _to_pairs(pairs, xd_lit, st.n_pairs, N)), initial=0) < TOL
    assert np.max(np.abs(ud_khop - _to_pairs(pairs, ud_lit, st.n_pairs, N)), initial=0) < TOL

    # One Euler step of both observers.
    dt = 1e-3
    xn_lit, un_lit = lit.euler_step(
        x.reshape(-1), u.reshape(-1), xhat_l, uhat_l, dt, omega, theta, pi, G, A=A, f=f
    )
    xn_khop, un_khop = xhat + dt * xd_khop, uhat + dt * ud_khop
    assert np.max(np.abs(xn_khop - _to_pairs(pairs, xn_lit, st.n_pairs, N)), initial=0) < TOL
    assert np.max(np.abs(un_khop - _to_pairs(pairs, un_lit, st.n_pairs, N)), initial=0) < TOL


# ------------------------------------------------------------------ Example 1
def test_paper_example_1():
    """Example 1: path 1-2-3-4, k = 3, N = 1 (0-based: agents 0..3)."""
    lit = LiteralObserver(nx.to_numpy_array(nx.path_graph(4), dtype=int), k=3, dim=1)
    # N_1^{3-hop} = {n_1^1, n_2^1} = {3, 4}
    assert list(lit.khop[0]) == [2, 3]
    assert [list(s) for s in lit.khop] == [[2, 3], [3], [0], [0, 1]]
    np.testing.assert_array_equal(lit.Phat[0], [[0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_array_equal(lit.P[0], [[0, 1, 0, 0]])
    np.testing.assert_array_equal(lit.Phat_small[0], lit.Phat[0])  # N = 1: Phat = Phat_small
    # x^1 = Phat_1 x selects [x_3, x_4]
    x = np.array([10.0, 20.0, 30.0, 40.0])
    np.testing.assert_array_equal(lit.Phat[0] @ x, [30.0, 40.0])

    # The same with khop: agent 1 estimates 3 and 4, pairs grouped by target.
    net = Network.from_edges([(0, 1), (1, 2), (2, 3)], nodes=[0, 1, 2, 3])
    st = pair_structure(net, 3)
    assert list(st.targets_of(0)) == [2, 3]
    assert st.pair_index(0, 2) >= 0 and st.pair_index(0, 3) >= 0 and st.pair_index(0, 1) == -1


def test_paper_path_M_kc():
    """The literal xi is linear in the errors: xi_l = (M_l^kc ⊗ I) x~_l, eqs. (19)-(21).

    Probing the literal transcription with unit errors recovers M_l; on the
    paper's path M_1 = [[2, -1], [-1, 1]] (eigenvalues 0.382, 2.618) and
    M_2^kc = 1, as the paper's Remark says; khop's blocks agree.
    """
    graph = nx.path_graph(4)
    lit = LiteralObserver(nx.to_numpy_array(graph, dtype=int), k=3, dim=1)
    net = Network.from_edges(list(graph.edges()), nodes=list(range(4)))
    st = pair_structure(net, 3)
    x = np.zeros(4)
    for l in range(4):
        estimators = [i for i in range(4) if l in lit.khop[i]]
        M = np.zeros((len(estimators), len(estimators)))
        for b, i_b in enumerate(estimators):
            # x~ = x - xhat: a unit error in estimator i_b's estimate of l.
            xhat = [np.zeros(lit.eta[i]) for i in range(4)]
            xhat[i_b][list(lit.khop[i_b]).index(l)] = -1.0
            xi = lit.xi(x, xhat)
            for a, i_a in enumerate(estimators):
                M[a, b] = xi[i_a][list(lit.khop[i_a]).index(l)]
        np.testing.assert_array_equal(M, st.blocks[l])
        if l == 0:
            np.testing.assert_array_equal(M, [[2.0, -1.0], [-1.0, 1.0]])
            np.testing.assert_allclose(np.linalg.eigvalsh(M), [0.381966, 2.618034], atol=1e-6)
        if l == 1:
            np.testing.assert_array_equal(M, [[1.0]])


def test_khop_sign_follows_the_papers_convention():
    """khop's sign and signed against the paper's Notation (sign(v) = +1 iff v >= 0),
    including -0.0 (which compares >= 0), the smallest subnormals and infinities."""
    v = np.array([-np.inf, -3.0, -1e-300, -5e-324, -0.0, 0.0, 5e-324, 1e-300, 2.0, np.inf])
    paper = np.array([-1.0, -1, -1, -1, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(sign(v), paper)  # the oracle's transcription
    np.testing.assert_array_equal(khop_sign(v), paper)
    gain = np.linspace(0.5, 5.0, len(v))[:, None]
    got = signed(gain, v[:, None])
    np.testing.assert_array_equal(got, gain * paper[:, None])
    assert not np.any(np.signbit(got[4:])), "signed(gain, -0.0) must be +gain"
    # Broadcasting as the observers use it: (m, 1) gains over (m, N) arguments.
    arg = np.array([[-0.0, 1.0], [0.0, -2.0]])
    np.testing.assert_array_equal(signed(np.array([[2.0], [3.0]]), arg), [[2.0, 2.0], [3.0, -3.0]])
