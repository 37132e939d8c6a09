"""Heterogeneous teams: x_i' = f_i(x_i) + A_i x_i + B_i u_i, each observer with its target's model.

Oracles are the paper's formulas written out per pair (item 2 of the
heterogeneous-team design): ``xhat' = f_l(xhat) + A_l xhat + B_l uhat + omega_l
G xi + theta_l sign(G xi)`` and ``uhat' = pi_l sign(rho)`` with ``xi = h x_l -
(M E)`` in the product form, which the vectorised observer evaluates as a sum
of differences (equal to round-off).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

import khop
from khop.control.controllers import make_controller
from khop.control.dynamics import make_model
from khop.control.observer import ObserverGains, observer_rates
from khop.control.team import Team
from khop.network.graph import Network, pair_structure
from khop.stepping.kernels import EulerKernel
from tests.test_cli_errors import run_bad

ROOT = Path(__file__).resolve().parents[1]
MIXED = ROOT / "examples" / "mixed-team.toml"


def _graphs():
    """Four random connected graphs and their k."""
    out = []
    for seed in range(4):
        g = nx.connected_watts_strogatz_graph(14 + 3 * seed, 4, 0.3, seed=seed)
        out.append((f"ws{seed}", Network.from_networkx(g), 2 + seed % 2))
    return out


def _random_B(rng, N, m):
    B = rng.normal(size=(N, m))
    assert np.linalg.matrix_rank(B) == m
    return B


def _team(rng, n, N, m):
    """Three groups: a linear model, a sinusoidal drift (per component), a tanh drift."""
    models = (
        make_model("linear", N, A=0.3 * rng.normal(size=(N, N)), B=_random_B(rng, N, m)),
        make_model("sinusoidal", N, A=0.2 * rng.normal(size=(N, N)),
                   amplitude=rng.uniform(-1, 1, N), B=_random_B(rng, N, m)),  # fmt: skip
        make_model("saturated", N, amplitude=0.7, B=_random_B(rng, N, m)),
    )
    return Team(models, rng.integers(0, 3, n), ("lin", "sin", "tanh"))


def _literal_rates(st, team, G, omega, theta, pi, x, u, xhat, uhat):
    """Both observers' right-hand sides, pair by pair, from the formulas."""
    M = st.M.toarray()
    xi_all = st.pin[:, None] * x[st.target] - M @ xhat
    rho_all = st.pin[:, None] * u[st.target] - M @ uhat
    xd, ud = np.empty_like(xhat), np.empty_like(uhat)
    for p in range(st.n_pairs):
        l = st.target[p]
        model = team.model_of(l)
        f = np.zeros(len(xhat[p]))
        if model.nonlinearity == "sin":
            f = model.amplitude * np.sin(xhat[p])
        elif model.nonlinearity == "tanh":
            f = model.amplitude * np.tanh(xhat[p])
        g = G @ xi_all[p]
        xd[p] = (f + model.A @ xhat[p] + model.input_matrix @ uhat[p] + omega[l] * g
                 + theta[l] * np.where(g >= 0, 1.0, -1.0))  # fmt: skip
        ud[p] = pi[l] * np.where(rho_all[p] >= 0, 1.0, -1.0)
    return xd, ud


@pytest.mark.parametrize("N, m", [(4, 2), (3, 2), (3, 1)])
@pytest.mark.parametrize("case", _graphs(), ids=lambda c: c[0])
def test_vectorised_and_fused_observers_equal_the_literal_formulas(case, N, m):
    name, network, k = case
    rng = np.random.default_rng(abs(hash((name, N, m))) % 2**32)
    st = pair_structure(network, k, "khop")
    n = network.n
    team = _team(rng, n, N, m)
    G = np.diag(rng.uniform(1, 3, N))
    omega, theta, pi = (rng.uniform(0.5, 2, n) for _ in range(3))
    x, u = rng.normal(size=(n, N)), rng.normal(size=(n, m))
    xhat, uhat = rng.normal(size=(st.n_pairs, N)), rng.normal(size=(st.n_pairs, m))
    gains = ObserverGains(G, omega[st.target][:, None], theta[st.target][:, None],
                          pi[st.target][:, None])  # fmt: skip
    want = _literal_rates(st, team, G, omega, theta, pi, x, u, xhat, uhat)
    got = observer_rates(st, team.rows(st.target), gains, x, u, xhat, uhat)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    # The fused kernel (as plain Python: the same code numba compiles), one Euler step.
    dt = 1e-3
    A = None
    B = np.stack([mod.input_matrix for mod in team.models])
    kernel = EulerKernel.build(st, G, A, omega, theta, pi, B=B, block_model=team.group,
                               compiled=False)  # fmt: skip
    fused = kernel.advance(x, u, xhat, uhat, dt, team.rows(st.target).drift(xhat))
    np.testing.assert_allclose(fused[0], xhat + dt * want[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fused[1], uhat + dt * want[1], rtol=1e-12, atol=1e-12)


def test_groups_of_one_model_give_the_homogeneous_floats():
    """Splitting a team into groups that share one model object changes no float."""
    rng = np.random.default_rng(0)
    network = Network.from_networkx(nx.connected_watts_strogatz_graph(16, 4, 0.3, seed=2))
    st = pair_structure(network, 3, "khop")
    model = make_model("saturated", 4, amplitude=[0.0, 0.0, -0.4, 0.2],
                       B=_random_B(rng, 4, 2))  # fmt: skip
    one = Team.homogeneous(model, network.n)
    split = Team((model, model, model), rng.integers(0, 3, network.n), ("a", "b", "c"))
    x, u = rng.normal(size=(network.n, 4)), rng.normal(size=(network.n, 2))
    xhat, uhat = rng.normal(size=(st.n_pairs, 4)), rng.normal(size=(st.n_pairs, 2))
    gains = ObserverGains(np.eye(4) * 2, *(np.full((st.n_pairs, 1), 1.5) for _ in range(3)))
    a = observer_rates(st, one.rows(st.target), gains, x, u, xhat, uhat)
    b = observer_rates(st, split.rows(st.target), gains, x, u, xhat, uhat)
    for p, q in zip(a, b, strict=True):
        assert np.array_equal(p, q)
    assert np.array_equal(one.agents.rate(x, u), split.agents.rate(x, u))


def test_law_through_each_agents_B_and_the_linear_controller():
    """``B_i K_i = K``: the second-order law reaches every agent's velocity as written."""
    network = Network.from_networkx(nx.cycle_graph(8))
    st = pair_structure(network, 3, "khop")
    masses = [1.0, 2.0, 4.0]
    models = tuple(
        make_model("double_integrator", 4, B=[[0, 0], [0, 0], [1 / mass, 0], [0, 1 / mass]])
        for mass in masses
    )
    team = Team(models, np.arange(8) % 3, ("m1", "m2", "m4"))
    edges = [(i, (i + 2) % 8) for i in range(8)]
    gain = {"position": 1.0, "velocity": 2.0, "damping": 0.5}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        ctrl = make_controller(st, "formation", edges, 4, offsets=np.zeros((8, 2)), gain=gain,
                               team=team)  # fmt: skip
        plain = make_controller(st, "formation", edges, 4, offsets=np.zeros((8, 2)), gain=gain)
    rng = np.random.default_rng(1)
    x, xhat = rng.normal(size=(8, 4)), rng.normal(size=(st.n_pairs, 4))
    u = ctrl.input(x, xhat)
    assert u.shape == (8, 2)
    pushed = team.agents.input(u, 4)
    np.testing.assert_allclose(pushed, plain.input(x, xhat), rtol=1e-12, atol=1e-12)
    for i in range(8):
        np.testing.assert_allclose(ctrl.gains.of(i).feedback, masses[i % 3] * np.array(
            [[1.0, 0, 2.0, 0], [0, 1.0, 0, 2.0]]), rtol=1e-15)  # fmt: skip
    # The law gain * I cannot move positions through B = [0; I/m]: refused, naming the group.
    with pytest.raises(khop.KhopInputError, match="'m1'.*does not reach"):
        make_controller(st, "consensus", edges, 4, team=team)
    # type = "linear": K_i and D_i as given, per group.
    K = {name: rng.normal(size=(2, 4)) for name in team.names}
    linear = make_controller(st, "linear", edges, 4, team=team, feedback=K)
    for i in range(8):
        assert np.array_equal(linear.gains.of(i).feedback, K[team.names[i % 3]])


def _run(scenario):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        return khop.simulate(scenario)


def test_mixed_team_reaches_exact_zero_and_its_formation():
    """The example: every estimate exactly zero (implicit), the formation within tolerance."""
    result = _run(khop.load_scenario(MIXED))
    tr = result.trajectory
    assert np.all(tr.state_error[-1] == 0.0) and np.all(tr.input_error[-1] == 0.0)
    summary = result.summary()
    assert summary["objective_error_final"] < summary["tolerance"]
    assert result.system.team.input_dim == 2 and len(result.system.team.models) == 3
    for agent in summary["agents"]:
        assert agent["theorem1_premise"] in ("met", "broken", "unknown")
        assert agent["state_verdict"] in ("holds", "open", "violated")


def test_state_space_team_equals_the_toml_team():
    """A team of control.StateSpace models is the TOML team, float for float."""
    control = pytest.importorskip("control")
    scenario = khop.load_scenario(MIXED).replace(simulation={"T": 0.5, "method": "euler"})
    toml = _run(scenario)
    graph = nx.cycle_graph(range(1, 13))
    team = toml.system.team
    systems = {
        name: control.ss(m.A, m.input_matrix, np.eye(4), np.zeros((4, 2)))
        for name, m in zip(team.names, team.models, strict=True) if m.nonlinearity is None
    }  # fmt: skip
    heavy = team.models[team.names.index("heavy")]  # a drift: a khop model, not a StateSpace
    models = {}
    for lab in graph.nodes():
        name = team.names[int(team.group[lab - 1])]
        models[lab] = systems.get(name, heavy)
    sc = scenario.controller
    built = khop.Scenario.from_graph(
        graph, k=3, task_edges=[tuple(e) for e in sc.task_edges], x0=toml.system.x0,
        controller="formation", models=models, offsets=np.asarray(toml.system.controller.offsets)
        [:, :2], gain={"position": 1.0, "velocity": 1.5, "damping": 0.5},
        observer={"G": 20.0, "input_bound": "auto", "input_rate_bound": "auto"},
        simulation={"T": 0.5, "dt": 1e-3, "method": "euler", "record_every": 20},
    )  # fmt: skip
    python = _run(built)
    for name in ("x", "u", "xhat", "uhat"):
        assert np.array_equal(getattr(python.trajectory, name), getattr(toml.trajectory, name))


def test_discrete_state_space_is_refused():
    control = pytest.importorskip("control")
    discrete = control.ss([[1.0, 0.1], [0, 1]], [[0], [0.1]], [[1, 0]], [[0]], dt=0.1)
    with pytest.raises(khop.KhopInputError, match="discrete-time") as info:
        khop.Scenario.from_graph(nx.path_graph(4), k=2, task_edges=[(0, 2)],
                                 x0={"uniform": [-1, 1]}, dim=2,
                                 models={0: discrete})  # fmt: skip
    assert "\n" not in str(info.value)
    unspecified = control.ss([[0.0, 1], [0, 0]], [[0], [1]], [[1, 0]], [[0]])
    unspecified.dt = None
    with pytest.warns(khop.KhopWarning, match="continuous"):
        sc = khop.Scenario.from_graph(nx.path_graph(4), k=2, task_edges=[(0, 2)],
                                      controller="linear", feedback=[[1.0, 1.5]],
                                      x0={"uniform": [-1, 1]}, dim=2, models=[unspecified] * 4)
    with warnings.catch_warnings():  # a double integrator's defective zero mode, marginal
        warnings.simplefilter("ignore", khop.KhopWarning)
        system = khop.build_system(sc)
    assert system.team.input_dim == 1 and system.controller.gains.of(0).feedback.shape == (1, 2)


def _mixed_text() -> str:
    return MIXED.read_text()


BAD = {
    "rank": (
        lambda t: t.replace("B = [[0, 0], [0, 0], [1, 0], [0, 1]]",
                            "B = [[0, 0], [0, 0], [1, 2], [2, 4]]"),  # fmt: skip
        "not full column rank",
    ),
    "input widths": (
        lambda t: t.replace("B = [[0, 0], [0, 0], [1, 0], [0, 1]]", "B = [[0], [0], [1], [1]]"),
        "same m",
    ),
    "state dimension": (
        lambda t: t.replace(
            "A = [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, -0.5, 0], [0, 0, 0, -0.5]]",
            "A = [[0, 1], [0, -0.5]]",
        ),
        r"A has shape \(2, 2\), expected \(4, 4\)",
    ),
    "two groups": (lambda t: t.replace("agents = [2, 5, 8, 11]", "agents = [2, 5, 8, 1]"),
                   "in two groups"),  # fmt: skip
    "no group": (lambda t: t.replace("agents = [2, 5, 8, 11]", "agents = [2, 5, 8]"),
                 "in no"),  # fmt: skip
}


BAD.update(
    {
        # 1 and "1" are one agent once written: in two groups, not silently in the second.
        "two groups by text": (
            lambda t: t.replace("agents = [2, 5, 8, 11]", 'agents = [2, 5, 8, 11, "1"]'),
            "in two groups",
        ),
        # The second-order law needs x = [p, v] with p' = v in every group.
        "second order on a first-order group": (
            lambda t: t.replace(
                "A = [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, -0.2, 0], [0, 0, 0, -0.2]]",
                "A = [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, -0.2, 0], [0, 0, 0, -0.2]]",
            ),
            "group 'medium''s model linear .* is not one",
        ),
        "rest named by hand": (
            lambda t: t.replace('name = "heavy"', 'name = "rest"').replace(
                "[agents]\ndim = 4", '[agents]\ndim = 4\nmodel = "double_integrator"'
            ),
            "'rest' is the group of the agents in no group",
        ),
    }
)


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_teams_get_one_line_and_exit_2(case, tmp_path, capsys):
    edit, message = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(edit(_mixed_text()))
    line = run_bad(path, tmp_path / "out", capsys)  # one line, exit 2, nothing written
    assert re.search(message, line), line


def test_team_of_different_state_dimensions_is_refused():
    with pytest.raises(khop.KhopInputError, match="same N"):
        Team((make_model("single_integrator", 2), make_model("single_integrator", 3)),
             np.array([0, 1]), ("a", "b"))  # fmt: skip


def _first_order_formation(gain):
    network = Network.from_networkx(nx.cycle_graph(6))
    st = pair_structure(network, 3, "khop")
    team = Team.homogeneous(make_model("single_integrator", 4), 6)
    edges = [(i, (i + 2) % 6) for i in range(6)]
    return make_controller(st, "formation", edges, 4, offsets=np.zeros((6, 2)), gain=gain,
                           team=team)  # fmt: skip


def test_second_order_law_needs_second_order_agents():
    """A gain table asks for flocking's law on x = [p, v]; single integrators are refused."""
    with pytest.raises(khop.KhopInputError, match="the agents' model single_integrator"):
        _first_order_formation({"position": 1.0, "velocity": 1.0})


def test_linear_feedback_for_the_agents_in_no_group(tmp_path):
    """A top-level model gathers the agents in no group as 'rest', which a table may name."""
    text = _mixed_text().replace("agents = [3, 6, 9, 12]", "agents = [3, 6, 9]").replace(
        "[agents]\ndim = 4", '[agents]\ndim = 4\nmodel = "double_integrator"\n'
        "B = [[0, 0], [0, 0], [1, 0], [0, 1]]",
    )  # fmt: skip
    K = [[1.0, 0.0, 1.5, 0.0], [0.0, 1.0, 0.0, 1.5]]
    table = ", ".join(f'"{g}" = {K}' for g in ("light", "medium", "heavy", "rest"))
    text = text.replace('type = "formation"', 'type = "linear"').replace(
        "gain = { position = 1.0, velocity = 1.5, damping = 0.5 }", f"feedback = {{ {table} }}"
    )
    text = text.replace('offsets = { shape = "circle", spacing = 1.5 }', "")
    sc = khop.parse_scenario(text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        system = khop.build_system(sc)
    assert system.team.names == ("light", "medium", "heavy", "rest")
    assert system.team.names[system.team.group[11]] == "rest"
    missing = text.replace(f', "rest" = {K}', "")
    with pytest.raises(khop.KhopInputError, match="no matrix for group 'rest'"):
        khop.build_system(khop.parse_scenario(missing))


def test_from_graph_reads_N_off_the_models():
    control = pytest.importorskip("control")
    sys4 = control.ss(np.zeros((4, 4)), np.eye(4), np.eye(4), np.zeros((4, 4)))
    sc = khop.Scenario.from_graph(nx.path_graph(4), k=2, task_edges=[(0, 2)],
                                  x0={"uniform": [-1, 1]}, models=[sys4] * 4)  # fmt: skip
    assert sc.agents.dim == 4
