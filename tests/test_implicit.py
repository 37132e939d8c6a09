"""The implicit (chattering-free) method: the lasso solvers, the batched blocks, the run."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

import khop
from khop.control.controllers import make_controller
from khop.control.design import design_observer
from khop.control.dynamics import make_model
from khop.control.observer import ObserverGains
from khop.engines.local import integrate
from khop.errors import KhopWarning
from khop.network.graph import Network, pair_structure
from khop.stepping.implicit import BlockLassoSet
from khop.stepping.lasso import kkt_residual, lasso_homotopy, lasso_pdas, solve_lasso
from khop.stepping.methods import ClosedLoop, LoopState


def random_problem(rng, m):
    B = rng.normal(size=(m, m))
    Q = B @ B.T + rng.uniform(0.05, 2) * np.eye(m)
    r = rng.normal(size=m) * rng.uniform(0.1, 10)
    lam = float(rng.uniform(0, 1.2) * np.abs(r).max())
    return Q, r, lam


@pytest.mark.parametrize("seed", range(60))
def test_lasso_satisfies_set_valued_optimality(seed):
    rng = np.random.default_rng(seed)
    Q, r, lam = random_problem(rng, int(rng.integers(1, 25)))
    if seed % 3 == 0:
        r = np.round(r)  # ties between entries: degenerate breakpoints
    if seed % 10 == 0:
        lam = 0.0
    w, active, sign = solve_lasso(Q, r, lam)
    scale = np.abs(r).max() + lam
    assert kkt_residual(Q, r, lam, w) <= 1e-12 * scale
    np.testing.assert_array_equal(active, w != 0)
    np.testing.assert_array_equal(sign[active], np.sign(w[active]))
    if lam == 0:
        return
    # The homotopy alone reaches the same (unique) minimiser.
    wh, _, _ = lasso_homotopy(Q, r, lam)
    assert kkt_residual(Q, r, lam, wh) <= 1e-12 * scale
    np.testing.assert_allclose(wh, w, atol=1e-10 * scale)


def test_lasso_on_symmetric_graph_blocks_with_ties():
    """Constant right-hand sides on a ring's M_l: many entries tie at every breakpoint."""
    for n in range(8, 16):
        st = pair_structure(Network.from_networkx(nx.cycle_graph(n)), 3)
        for M in st.blocks:
            Q = np.linalg.inv(M)
            for lam in (0.0, 0.1, 0.5, 1.0, 2.0):
                r = np.full(len(M), -1.3)
                w, _, _ = solve_lasso(Q, r, lam)
                assert kkt_residual(Q, r, lam, w) <= 1e-12 * (1.3 + lam)


@pytest.mark.parametrize("seed", range(10))
def test_pdas_from_a_wrong_guess_or_homotopy_fallback(seed):
    rng = np.random.default_rng(100 + seed)
    Q, r, lam = random_problem(rng, 12)
    wrong = rng.random(12) < 0.5
    sign = np.where(wrong, rng.choice([-1.0, 1.0], 12), 0.0)
    found = lasso_pdas(Q, r, lam, wrong, sign)
    w = found[0] if found is not None else lasso_homotopy(Q, r, lam)[0]
    assert kkt_residual(Q, r, lam, w) <= 1e-12 * (np.abs(r).max() + lam)


@pytest.mark.parametrize("r", [-3.0, -0.5, 0.0, 0.2, 0.7, 4.0])
def test_scalar_case_is_soft_thresholding(r):
    q, lam = 2.5, 0.6
    w, _, _ = solve_lasso(np.array([[q]]), np.array([r]), lam)
    assert w[0] == pytest.approx(np.sign(r) * max(abs(r) - lam, 0.0) / q, abs=1e-15)


def test_diagonal_case_is_componentwise_soft_thresholding():
    rng = np.random.default_rng(5)
    q = rng.uniform(0.5, 3, 9)
    r = rng.normal(size=9) * 3
    lam = 1.0
    w, _, _ = solve_lasso(np.diag(q), r, lam)
    np.testing.assert_allclose(w, np.sign(r) * np.maximum(np.abs(r) - lam, 0) / q, atol=1e-14)


def _active_w(blocks, b, err, warm):
    """Problem ``b``'s ``w = R^{-1} e`` on the solver's active set, exactly 0 elsewhere."""
    flat, _, R, _ = blocks.problem(b)
    active = warm.sign.ravel()[flat] != 0
    return np.where(active, np.linalg.solve(R, err[flat]), 0.0)


@pytest.mark.parametrize("G", [np.eye(2) * 3.0, np.array([[2.0, 0.4], [0.4, 1.0]])])
def test_block_batch_equals_block_by_block(G):
    """The batched solve, with any warm start, returns every block's exact solution:
    the one the per-block solver finds, and optimal by the set-valued condition."""
    rng = np.random.default_rng(7)
    st = pair_structure(
        Network.from_networkx(nx.connected_watts_strogatz_graph(14, 4, 0.3, seed=2)), 3
    )
    n, dim = st.network.n, 2
    blocks = BlockLassoSet.build(st, dim, G, rng.uniform(0, 0.05, n), rng.uniform(0, 0.5, n))
    warm = blocks.cold_start(rng.normal(size=st.n_pairs * dim))  # a guess from other data
    for _ in range(3):
        r = rng.normal(size=st.n_pairs * dim)
        err, warm, _ = blocks.solve(r, warm)
        for b in range(blocks.n_blocks):
            flat, Q, R, lam = blocks.problem(b)
            w, _, _ = solve_lasso(Q, r[flat], lam)
            np.testing.assert_allclose(err[flat], R @ w, atol=1e-12)
            w_new = _active_w(blocks, b, err, warm)
            assert kkt_residual(Q, r[flat], lam, w_new) <= 1e-12 * (np.abs(r[flat]).max() + lam)
    # Re-solving the same data from its own warm start needs no re-solve at all.
    _, _, resolved = blocks.solve(r, warm)
    assert resolved == 0


def test_implicit_agrees_with_explicit_to_first_order_without_sign_terms():
    """theta = pi = 0: the methods differ only by forward versus backward Euler on the
    omega term, so their difference is O(dt)."""
    st = pair_structure(Network.from_networkx(nx.cycle_graph(7)), 3)
    model = make_model("single_integrator", 2)
    with pytest.warns(KhopWarning):
        d = design_observer(st, model, 5.0, theta=0.0, pi=0.0)
    c = make_controller(st, "consensus", [[0, 3], [1, 4], [2, 5]], dim=2)
    loop = ClosedLoop(st, model, c, ObserverGains.from_design(st, d))
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-2, 2, (7, 2))
    init = LoopState(x0, np.zeros((st.n_pairs, 2)), np.zeros((st.n_pairs, 2)))
    gaps = []
    for dt in (2e-3, 1e-3):
        a = integrate(loop, init, 0.5, dt, record_every=10**6, method="euler")
        b = integrate(loop, init, 0.5, dt, record_every=10**6, method="implicit")
        gaps.append(np.abs(a.xhat[-1] - b.xhat[-1]).max() + np.abs(a.x[-1] - b.x[-1]).max())
    assert gaps[0] < 0.05
    assert gaps[0] / gaps[1] == pytest.approx(2.0, rel=0.15)


@pytest.fixture(scope="module")
def paper_implicit():
    # Bounds whose premises hold ("auto"): the time bounds are then guarantees to judge by.
    sc = khop.builtin_scenario("paper").replace(
        simulation={"method": "implicit", "dt": 1e-3, "record_every": 1},
        observer={"input_bound": "auto", "input_rate_bound": "auto"},
    )
    return khop.simulate(sc)


def test_paper_implicit_reaches_exact_zero_within_the_bounds(paper_implicit):
    """Issue 4's must-show: errors below 1e-12 (relative to the largest state) from the
    measured convergence time to the end, and that time within T_x,l; inputs likewise."""
    r = paper_implicit
    s = r.summary()
    scale = np.abs(r.trajectory.x).max()
    ex, eu = r.state_errors(), r.input_errors()
    uscale = np.abs(r.trajectory.u).max()
    for i, a in enumerate(s["agents"]):
        tx, tu = a["state_zero_at"], a["input_zero_at"]
        assert tx is not None and tx <= a["Tx_bound"] and a["state_zero_verdict"] == "holds"
        assert tu is not None and tu <= a["Tu_bound"] and a["input_zero_verdict"] == "holds"
        assert np.all(ex[r.t >= tx, i] <= 1e-12 * scale)
        assert np.all(eu[r.t >= tu, i] <= 1e-12 * uscale)
        assert ex[-1, i] == 0.0 and eu[-1, i] == 0.0  # exactly zero, not just small
        assert isinstance(a["input_rose_again"], bool)
    assert s["objective_error_final"] < 1e-2


def test_once_zero_the_state_error_stays_zero(paper_implicit):
    """The discrete Theorem 1: zero error stays zero while |u~|_inf <= theta."""
    r = paper_implicit
    st, tr = r.system.structure, r.trajectory
    theta = r.system.design.theta[st.target][:, None]
    err = tr.x[:, st.target] - tr.xhat
    uerr = tr.u[:, st.target] - tr.uhat
    for k in range(len(r.t) - 1):
        zero = np.all(err[k] == 0, axis=1) & np.all(np.abs(uerr[k]) <= theta, axis=1)
        assert np.all(err[k + 1][zero] == 0)


def test_implicit_works_for_matrix_G_linear_A_and_nonlinear_drift():
    sc = khop.builtin_scenario("paper").replace(
        agents={"model": "sinusoidal", "amplitude": 0.5, "A": [[0.0, 0.3], [-0.3, 0.0]]},
        observer={"G": [[4.0, 0.5], [0.5, 3.0]]},
        simulation={"method": "implicit", "T": 4.0, "dt": 2e-3},
    )
    r = khop.simulate(sc)
    ex = r.state_errors()
    assert np.all(ex[-1] == 0.0)


def test_implicit_is_stable_far_above_the_euler_bound():
    sc = khop.builtin_scenario("paper")
    bound = khop.design_report(sc)["euler_dt_max"]
    fast = sc.replace(simulation={"method": "implicit", "dt": 3 * bound, "T": 150 * 3 * bound})
    s = khop.simulate(fast).summary()
    assert all(a["state_error_final"] == 0.0 for a in s["agents"])


@pytest.mark.parametrize("G", [2.0 * np.eye(2), np.array([[2.0, 0.4], [0.4, 1.0]])])
def test_stacking_changes_the_work_not_the_answer(G):
    """Stacks kept or gathered per step, one piece or many per stack: the same answer."""
    # A star's leaves (1x1 problems) beside a clique (large ones).
    g = nx.union(nx.star_graph(30), nx.complete_graph(range(31, 40)))
    g.add_edge(0, 31)
    st = pair_structure(Network.from_networkx(g), 3)
    rng = np.random.default_rng(9)
    n, dim = st.network.n, 2
    gain, lam = rng.uniform(0, 0.05, n), rng.uniform(0, 0.5, n)
    kept = BlockLassoSet.build(st, dim, G, gain, lam)
    gathered = BlockLassoSet.build(st, dim, G, gain, lam, cache_floats=0)
    one_by_one = BlockLassoSet.build(st, dim, G, gain, lam, stack_floats=1, cache_floats=0)
    assert len(np.unique(kept.pieces.sizes)) > 2
    sets = (kept, gathered, one_by_one)
    warm = [b.cold_start(np.zeros(st.n_pairs * dim)) for b in sets]
    for _ in range(4):
        r = rng.normal(size=st.n_pairs * dim)
        out = [b.solve(r, w) for b, w in zip(sets, warm, strict=True)]
        warm = [o[1] for o in out]
        for o in out[1:]:
            np.testing.assert_allclose(o[0], out[0][0], rtol=0, atol=1e-13)
            np.testing.assert_array_equal(o[1].sign, out[0][1].sign)
            np.testing.assert_array_equal(o[1].busy, out[0][1].busy)
            assert o[2] == out[0][2]


@pytest.mark.parametrize("seed", range(20))
def test_step_problem_from_random_spd_M_and_G(seed):
    """The implicit step's own problem, Q = (M ⊗ G)^{-1} + h omega I (state) and
    Q = (M ⊗ I)^{-1} (input), from random SPD M and G: optimal to 1e-12."""
    rng = np.random.default_rng(500 + seed)
    m, dim = int(rng.integers(1, 8)), int(rng.integers(1, 4))
    B = rng.normal(size=(m, m))
    M = B @ B.T + 0.1 * np.eye(m)
    C = rng.normal(size=(dim, dim))
    G = C @ C.T + 0.1 * np.eye(dim)
    h, omega, theta, pi = 1e-3, rng.uniform(0.5, 5), rng.uniform(0.1, 5), rng.uniform(0.1, 10)
    r = rng.normal(size=m * dim) * h * rng.uniform(1, 100)
    for Q, lam in (
        (np.linalg.inv(np.kron(M, G)) + h * omega * np.eye(m * dim), h * theta),
        (np.linalg.inv(np.kron(M, np.eye(dim))), h * pi),
    ):
        w, _, _ = solve_lasso(Q, r, lam)
        assert kkt_residual(Q, r, lam, w) <= 1e-12 * (np.abs(r).max() + lam)
