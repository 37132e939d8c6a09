"""The closed loop: controllers against hand-derived laws, the observers against closed
forms, and the paper's guarantees along the demo run."""

from __future__ import annotations

import re
import warnings

import networkx as nx
import numpy as np
import pytest
import scipy.linalg as sla

import khop
from khop.control.controllers import make_controller
from khop.control.design import design_observer
from khop.control.dynamics import make_model
from khop.control.objectives import objective_error
from khop.control.observer import ObserverGains, innovation, observer_rates, sign
from khop.control.stability import plant_dt_max
from khop.engines.local import integrate
from khop.errors import KhopInputError, KhopWarning
from khop.network.graph import Network, pair_structure
from khop.stepping.methods import ClosedLoop, LoopState

PATH = Network.from_edges([[1, 2], [2, 3], [3, 4]])


@pytest.fixture(scope="module")
def demo():
    """The paper's scenario as `make demo` runs it, recorded at every step."""
    return khop.simulate(khop.builtin_scenario("paper").replace(simulation={"record_every": 1}))


def test_sign_is_plus_one_at_zero():
    np.testing.assert_array_equal(sign(np.array([-2.0, -0.0, 0.0, 3.0])), [-1, 1, 1, 1])


def test_consensus_controller_by_hand():
    """Path 1-2-3-4, task edges 1-3, 1-4, 2-4, 1-2: agent 1 uses x_2 (true) and its
    estimates of 3 and 4; agent 2 uses x_1 and its estimate of 4."""
    st = pair_structure(PATH, 3)
    c = make_controller(st, "consensus", [[1, 3], [1, 4], [2, 4], [1, 2]], dim=1)
    x = np.array([[1.0], [2.0], [4.0], [8.0]])
    xhat = np.zeros((st.n_pairs, 1))
    est = {(1, 3): 5.0, (1, 4): 9.0, (2, 4): 7.0, (3, 1): 0.5, (4, 1): 1.5, (4, 2): 2.5}
    for (i, l), v in est.items():
        xhat[st.pair_index(PATH.index(i), PATH.index(l))] = v
    u = c.input(x, xhat)
    expected = [
        (2 - 1) + (5 - 1) + (9 - 1),  # agent 1: x_2, xhat^1_3, xhat^1_4
        (1 - 2) + (7 - 2),  # agent 2: x_1, xhat^2_4
        (0.5 - 4),  # agent 3: xhat^3_1
        (1.5 - 8) + (2.5 - 8),  # agent 4: xhat^4_1, xhat^4_2
    ]
    np.testing.assert_allclose(u[:, 0], expected)
    # With exact estimates the law is -L_T x, the centralised reference.
    exact = x[st.target]
    lap = nx.laplacian_matrix(nx.Graph([(0, 2), (0, 3), (1, 3), (0, 1)]), nodelist=range(4))
    np.testing.assert_allclose(c.input(x, exact), -lap.toarray() @ x)
    np.testing.assert_allclose(c.centralised_input(x), -lap.toarray() @ x)


def test_formation_controller_by_hand():
    st = pair_structure(PATH, 3)
    offsets = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    c = make_controller(st, "formation", [[1, 3], [2, 4]], dim=2, offsets=offsets)
    x = offsets + np.array([3.0, -2.0])  # already in formation, translated
    np.testing.assert_allclose(c.input(x, x[st.target]), 0.0, atol=1e-14)
    assert objective_error(x, offsets) == pytest.approx(0.0, abs=1e-14)
    x2 = x.copy()
    x2[0] += [1.0, 0.0]
    # u_1 = (xhat^1_3 - c_3) - (x_1 - c_1) = (x_3 - c_3) - (x_1 - c_1) = -[1, 0]
    np.testing.assert_allclose(c.input(x2, x2[st.target])[0], [-1.0, 0.0])


def test_task_edge_beyond_k_refused_naming_distance():
    st = pair_structure(PATH, 2)
    with pytest.raises(
        KhopInputError, match=r"task edge \[1, 4\] joins agents 3 hops apart, beyond k = 2"
    ):
        make_controller(st, "consensus", [[1, 4]], dim=2)
    with pytest.raises(KhopInputError, match="unknown agent 9"):
        make_controller(st, "consensus", [[1, 9]], dim=2)


def test_state_innovation_is_M_times_error():
    """xi_l = (M_l ⊗ I) x~_l (the paper's equation (13))."""
    rng = np.random.default_rng(0)
    g = nx.connected_watts_strogatz_graph(12, 4, 0.4, seed=1)
    st = pair_structure(Network.from_networkx(g), 3)
    x = rng.normal(size=(12, 2))
    xhat = rng.normal(size=(st.n_pairs, 2))
    xi = innovation(st, x, xhat)
    for l in range(12):
        b = st.block(l)
        np.testing.assert_allclose(xi[b], st.blocks[l] @ (x[l] - xhat[b]), atol=1e-12)


def test_linear_observer_part_against_expm():
    """With theta = pi = 0, static agents and u = 0 the state error obeys
    x~' = (I ⊗ A - omega (M ⊗ G)) x~, solved by expm; Euler agrees to O(dt)."""
    rng = np.random.default_rng(4)
    net = Network.from_networkx(nx.cycle_graph(7))
    st = pair_structure(net, 3)
    model = make_model("single_integrator", 2)
    with pytest.warns(KhopWarning, match="at its bound"):  # theta = 0 = its bound: no finite time
        d = design_observer(
            st,
            model,
            np.array([[2.0, 0.3], [0.3, 1.0]]),
            theta=0.0,
            pi=0.0,
            input_bound=0.0,
            input_rate_bound=0.0,
        )
    x = np.ones((7, 2)) * [1.0, -2.0]  # consensus already, and a 1-hop task edge: u = 0
    c = make_controller(st, "consensus", [[0, 1]], dim=2)
    loop = ClosedLoop(st, model, c, ObserverGains.from_design(st, d))
    xhat0 = rng.normal(size=(st.n_pairs, 2))
    T = 0.2
    errors = []
    for dt in (1e-3, 5e-4):
        tr = integrate(loop, LoopState(x, xhat0, np.zeros_like(xhat0)), T, dt, record_every=10**6)
        exact = np.empty_like(xhat0)
        for l, M in enumerate(st.blocks):
            b = st.block(l)
            J = -d.omega[l] * np.kron(M, d.G)
            e0 = (x[l] - xhat0[b]).ravel()
            exact[b] = (sla.expm(J * T) @ e0).reshape(-1, 2)
        got = x[st.target] - tr.xhat[-1]
        errors.append(np.abs(got - exact).max())
    assert errors[0] < 5e-3
    assert errors[0] / errors[1] == pytest.approx(2.0, rel=0.1)  # first order in dt


def test_observer_rates_zero_at_exact_estimates():
    """At exact estimates xi = rho = 0, so xhat' = theta sign(0) + u (sign(0) = +1): the
    drift of a correct estimate is the true input plus theta, which the paper's sign
    convention implies."""
    st = pair_structure(PATH, 3)
    model = make_model("single_integrator", 1)
    d = design_observer(st, model, 1.0)
    gains = ObserverGains.from_design(st, d)
    x = np.arange(4.0)[:, None]
    u = np.array([[1.0], [-1.0], [0.5], [2.0]])
    xdot, udot = observer_rates(st, model, gains, x, u, x[st.target], u[st.target])
    # Exactly, not to round-off: a -1e-16 innovation would give -theta, 2 theta off.
    np.testing.assert_array_equal(xdot, u[st.target] + gains.theta)
    np.testing.assert_array_equal(udot, np.broadcast_to(gains.pi, udot.shape))


def test_demo_meets_the_must_show(demo):
    """The demo converges, and its summary carries each agent's premises, measured: the
    paper's d_utilde = 0.5 and d_udot = 1 break, so no bound reads a plain holds."""
    s = demo.summary()
    for a in s["agents"]:
        assert a["state_converged_at"] is not None, a
        assert a["state_error_final"] < 1e-2
        assert a["input_error_sup"] >= a["input_error_initial"] > a["input_bound"] == 0.5
        assert a["theorem1_premise"] == "broken" and a["theorem2_premise"] == "broken"
        assert a["input_rate_sup"] > a["input_rate_bound"] + a["input_rate_euler_excess"]
        assert a["state_verdict"] == a["input_verdict"] == "open"
        assert "not a guarantee" in a["state_verdict_reason"]
    assert s["premises"]["measured"] == "every step"
    assert s["premises"]["theorem1"]["broken"] == 4
    assert s["objective_error_final"] < 1e-2


def test_corollary_1_along_the_demo(demo):
    """||x~(t)|| <= ||x~(0)|| (+ theta dt for the discrete chattering), per target and per
    estimator, at every step."""
    theta, dt = demo.system.design.theta, demo.scenario.simulation.dt
    ex = demo.state_errors()
    assert np.all(ex <= ex[0] + theta * dt)
    st, tr = demo.system.structure, demo.trajectory
    err2 = ((tr.x[:, st.target] - tr.xhat) ** 2).sum(axis=-1)
    by_estimator = np.zeros_like(ex)
    np.add.at(by_estimator, (slice(None), st.estimator), err2)
    by_estimator = np.sqrt(by_estimator)
    assert np.all(by_estimator <= by_estimator[0] + theta.max() * dt)


def _chattering_band(structure, design, tr, dt, window):
    """Per target: the measured floor ``F_l = max ||x~_l||`` over the last ``window``
    steps, and the band ``[low_l, high_l]`` it must lie in, for single integrators
    with ``G = g I`` under forward Euler.

    One step moves the error by ``x~+ - x~ = dt (u~ - omega g (M ⊗ I) x~ - theta s)``,
    ``s = sign(g xi)`` with every entry +-1, so ``||theta s|| = theta sqrt(|K_l| N)``.

    * ``low``: by the triangle inequality ``2 F >= ||x~+ - x~|| >= dt (theta
      sqrt(|K_l| N) - D - omega g lmax F)``, ``D = max ||u~_l||``: rigorous, at any time.
    * ``high``: the sign term's chattering, one step ``dt theta sqrt(|K_l| N)`` (for
      ``|K_l| = 1`` the interval ``|x~| <= dt (theta + |u~|)`` is invariant), plus
      the linear part's worst steady response to the input error,
      ``sum_j (1 - dt omega g lmin)^j dt D = D / (omega g lmin)``, as if the sign
      term did not compensate it at all.  A superposition, not a proof; measured
      at 0.5-0.9 of it on the paper's scenario and four others.
    """
    N = tr.x.shape[-1]
    err = tr.x[-window:, structure.target] - tr.xhat[-window:]
    uerr = tr.u[-window:, structure.target] - tr.uhat[-window:]
    g = design.G[0, 0]
    np.testing.assert_array_equal(design.G, g * np.eye(N))
    out = []
    for l in range(structure.network.n):
        b = structure.block(l)
        m = b.stop - b.start
        if m == 0:
            continue
        omega, lmin, lmax = design.omega[l], design.eig_min[l], design.eig_max[l]
        # The geometric series needs ||I - dt omega g M_l|| = 1 - dt omega g lmin.
        assert dt * omega * g * (lmin + lmax) <= 2
        floor = np.sqrt((err[:, b] ** 2).sum(axis=(1, 2))).max()
        D = np.sqrt((uerr[:, b] ** 2).sum(axis=(1, 2))).max()
        step = dt * design.theta[l] * np.sqrt(m * N)
        low = (step - dt * D) / (2 + dt * omega * g * lmax)
        high = step + D / (omega * g * lmin)
        out.append((floor, low, high))
    return np.array(out).T


def test_euler_floor_lies_in_its_chattering_band(demo):
    """Forward Euler on the sign terms chatters: each target's error settles between half
    a sign step and one sign step plus the input error's linear response."""
    floor, low, high = _chattering_band(
        demo.system.structure, demo.system.design, demo.trajectory, 1e-3, 1000
    )
    assert demo.scenario.simulation.dt == 1e-3
    assert np.all(low <= floor) and np.all(floor <= high)
    assert np.all(high < 3 * low)  # the band is tight: within a factor 3 (measured 2.2)


@pytest.mark.parametrize(
    ("seed", "g", "dt", "scheme"),
    [
        (2, 8.0, 1e-3, "khop"),
        (2, 8.0, 2e-3, "khop"),
        (5, 20.0, 1e-3, "khop"),
        (3, 5.0, 1e-3, "predecessor"),
    ],
)
def test_euler_floor_band_on_other_graphs(seed, g, dt, scheme):
    """The same band on Watts-Strogatz graphs of 12 agents, other G, dt and the
    predecessor scheme (blocks of 6-12 pairs, condition numbers up to 10)."""
    graph = nx.connected_watts_strogatz_graph(12, 4, 0.3, seed=seed)
    st = pair_structure(Network.from_networkx(graph), 3, scheme)
    task = [
        (i, j)
        for i in range(12)
        for j in range(i + 1, 12)
        if 0 < st.distance(i, j) <= 3 and (i + j) % 3 == 0
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)  # a disconnected task graph is fine here
        c = make_controller(st, "consensus", task, dim=2)
    model = make_model("single_integrator", 2)
    d = design_observer(st, model, g, input_bound=0.5, input_rate_bound=2.0)
    loop = ClosedLoop(st, model, c, ObserverGains.from_design(st, d))
    x0 = np.random.default_rng(seed).uniform(-1, 1, (12, 2))
    zero = np.zeros((st.n_pairs, 2))
    T = 8.0
    tr = integrate(loop, LoopState(x0, zero, zero), T, dt, record_every=1)
    floor, low, high = _chattering_band(st, d, tr, dt, round(0.2 * T / dt))
    assert np.all(low <= floor) and np.all(floor <= high)


def test_consensus_point_moves_by_the_integrated_estimation_error(demo):
    """Sum_i u_i = -sum over estimated task pairs of x~^i_j (the true-state part is
    -1^T L_T x = 0), so under Euler the mean moves by exactly
    -(dt / n) sum_k sum_pairs x~(t_k).  In the paper's scenario every pair is a task
    pair.  The shift is then bounded by the measured error integral."""
    st, tr = demo.system.structure, demo.trajectory
    dt, n = demo.scenario.simulation.dt, st.network.n
    task = {tuple(sorted(map(st.network.index, e))) for e in [[1, 3], [1, 4], [2, 4]]}
    pairs = {tuple(sorted(p)) for p in zip(st.estimator, st.target, strict=True)}
    assert pairs == task  # every estimate is used by the controller, each once
    err = tr.x[:-1, st.target] - tr.xhat[:-1]  # x~ at t_0 .. t_{K-1}
    shift = tr.x[-1].mean(axis=0) - tr.x[0].mean(axis=0)
    np.testing.assert_allclose(shift, -dt / n * err.sum(axis=(0, 1)), rtol=0, atol=1e-10)
    bound = dt / n * np.linalg.norm(err, axis=-1).sum()
    assert np.linalg.norm(shift) <= bound
    assert np.linalg.norm(shift) > 1e-3  # not vacuous: the shift is visible


@pytest.mark.parametrize("gain", [1e-12, 1.0, 1e6])
def test_plant_bound_is_relative_to_the_loops_scale(gain):
    """Consensus x' = -k (L_T ⊗ I) x: the bound is 2 / (k lmax(L_T)) at every scale k,
    the zero (consensus) modes set none.  An absolute tolerance would call every mode
    marginal at k = 1e-12."""
    graph = nx.connected_watts_strogatz_graph(9, 4, 0.3, seed=1)
    st = pair_structure(Network.from_networkx(graph), 3)
    task = [(i, j) for i in range(9) for j in range(i + 1, 9) if st.distance(i, j) <= 2]
    c = make_controller(st, "consensus", task, dim=2, gain=gain)
    model = make_model("single_integrator", 2)
    loop = ClosedLoop(st, model, c, ObserverGains.from_design(st, design_observer(st, model)))
    lmax = nx.laplacian_spectrum(nx.Graph(task)).max()
    assert plant_dt_max(loop) == pytest.approx(2 / (gain * lmax), rel=1e-9)


def test_disconnected_task_graph_warns_naming_components():
    st = pair_structure(PATH, 3)
    with pytest.warns(
        KhopWarning, match=r"task graph is disconnected \(2 components: \{1, 3\}; \{2, 4\}\)"
    ):
        make_controller(st, "consensus", [[1, 3], [2, 4]], dim=2)


def test_run_that_diverges_is_refused_with_the_time():
    """The first overflow is caught in the step where it happens, not at a recorded sample."""
    sc = khop.builtin_scenario("paper").replace(
        agents={"model": "linear", "A": [[12.0, 0.0], [0.0, 12.0]]},
        observer={"G": 30.0},
        simulation={"T": 80.0, "record_every": 500},
    )
    with pytest.warns(KhopWarning, match="nominal closed loop .* is unstable"):
        system = khop.build_system(sc)
    with pytest.raises(KhopInputError, match=r"diverged \(overflow .* in step (\d+), t = ") as err:
        khop.simulate(system)
    step = int(re.search(r"in step (\d+)", str(err.value)).group(1))
    assert step % 500 != 0  # between two recorded samples


def test_T_must_be_a_whole_number_of_steps():
    with pytest.raises(KhopInputError, match=r"not a whole number of steps.*use T = 0.8 or 1.2"):
        khop.builtin_scenario("paper").replace(simulation={"T": 1.0, "dt": 0.4})
