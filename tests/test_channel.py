"""The communication model (khop.stepping.channel and .perturbed) against literal recursions.

Oracles: the paper's observer and the consensus law written out by hand,
agent by agent, with the received values taken from a list of past steps;
the channel's "newest message that has arrived" rule checked against brute
force over the messages' own delays; and the zero channel against the
unperturbed code path, bit for bit.
"""

from __future__ import annotations

import dataclasses
import warnings

import networkx as nx
import numpy as np
import pytest

import khop
from khop.engines.local import integrate
from khop.errors import KhopInputError
from khop.scenario.schema import CommunicationSpec
from khop.stepping.channel import Delay, Link, Ring

DT = 0.01
GAINS = {"G": 2.0, "omega": 1.5, "theta": 0.7, "pi": 0.9}


def _sign(v: float) -> float:
    return 1.0 if v >= 0 else -1.0


def _path_scenario(n: int, k: int, task_edges, x0, communication, method="euler", T=0.6):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fixed gains below their bounds are the point
        return khop.Scenario.from_graph(
            nx.path_graph(n),
            k=k,
            task_edges=task_edges,
            x0=np.asarray(x0, dtype=float).reshape(n, 1),
            observer=GAINS,
            simulation={"T": T, "dt": DT, "record_every": 1, "method": method},
            communication=communication,
        )


def _run(scenario):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        system = khop.build_system(scenario)
        sim = scenario.simulation
        return system, integrate(system.loop, system.initial_state(), sim.T, sim.dt)


def _estimate_update(E, U, xi, rho):
    """The paper's (12) and (44) for one pair, G = g I, dim 1, in khop's order of operations."""
    g_xi = GAINS["G"] * xi
    rate = GAINS["omega"] * g_xi + GAINS["theta"] * _sign(g_xi) + U
    return E + DT * rate, U + DT * GAINS["pi"] * _sign(rho)


@pytest.mark.parametrize("d", [0, 1, 3, 7])
def test_relay_delay_on_a_three_agent_path_is_the_delayed_recursion(d):
    """Path 0 - 1 - 2, k = 2: agent 0 estimates 2 from x_2 relayed by 1, d steps old."""
    x0 = [3.0, -1.0, 2.0]
    scenario = _path_scenario(3, 2, [(0, 1), (1, 2), (0, 2)], x0, {"relay_delay": d * DT})
    system, traj = _run(scenario)
    pairs = list(
        zip(system.structure.estimator.tolist(), system.structure.target.tolist(), strict=True)
    )
    assert pairs == [(2, 0), (0, 2)]  # grouped by target

    x = np.array(x0)
    E = {(0, 2): 0.0, (2, 0): 0.0}
    U = {(0, 2): 0.0, (2, 0): 0.0}
    xs, us = [], []
    for step in range(len(traj.t)):
        # u_i = sum over task neighbours (y_ij - x_i), one difference each from +0.0,
        # 1-hop partners first, then estimates.
        u = np.array(
            [
                0.0 + (x[1] - x[0]) + (E[(0, 2)] - x[0]),
                0.0 + (x[0] - x[1]) + (x[2] - x[1]),
                0.0 + (x[1] - x[2]) + (E[(2, 0)] - x[2]),
            ]
        )
        xs.append(x.copy())
        us.append(u.copy())
        assert np.array_equal(traj.x[step, :, 0], x), step
        assert np.array_equal(traj.u[step, :, 0], u), step
        assert np.array_equal(traj.xhat[step, :, 0], [E[(2, 0)], E[(0, 2)]]), step
        assert np.array_equal(traj.uhat[step, :, 0], [U[(2, 0)], U[(0, 2)]]), step
        old = max(step - d, 0)  # the history before t = 0 is x(0)
        for i, l in ((0, 2), (2, 0)):
            xi = 0.0 + (xs[old][l] - E[(i, l)])
            rho = 0.0 + (us[old][l] - U[(i, l)])
            E[(i, l)], U[(i, l)] = _estimate_update(E[(i, l)], U[(i, l)], xi, rho)
        x = x + DT * u


@pytest.mark.parametrize("relay, estimate, state", [(2, 0, 0), (0, 3, 0), (0, 0, 2), (1, 2, 3)])
def test_every_delay_on_a_four_agent_path_is_the_delayed_recursion(relay, estimate, state):
    """Path 0 - 1 - 2 - 3, k = 3: relays (state + relay old), estimates, 1-hop states."""
    x0 = [3.0, -1.0, 2.0, 0.5]
    tasks = [(0, 1), (1, 2), (2, 3), (0, 3)]
    comm = {"relay_delay": relay * DT, "estimate_delay": estimate * DT, "state_delay": state * DT}
    system, traj = _run(_path_scenario(4, 3, tasks, x0, comm))
    st = system.structure
    order = list(zip(st.estimator.tolist(), st.target.tolist(), strict=True))
    # Each pair's terms, neighbour by neighbour ascending: ("x", l) relayed, ("E", (j, l)).
    terms = {
        (0, 2): [("x", 2)],
        (0, 3): [("E", (1, 3))],
        (1, 3): [("E", (0, 3)), ("x", 3)],
        (2, 0): [("x", 0), ("E", (3, 0))],
        (3, 0): [("E", (2, 0))],
        (3, 1): [("x", 1)],
    }
    assert sorted(order) == sorted(terms)
    x = np.array(x0)
    E = dict.fromkeys(terms, 0.0)
    U = dict.fromkeys(terms, 0.0)
    hist = []  # (x, u, E, U) of every step so far
    for step in range(len(traj.t)):
        hist.append((x.copy(), None, dict(E), dict(U)))
        seen = hist[max(step - state, 0)][0]  # 1-hop states, state steps old
        u = np.array(
            [
                0.0 + (seen[1] - x[0]) + (E[(0, 3)] - x[0]),
                0.0 + (seen[0] - x[1]) + (seen[2] - x[1]),
                0.0 + (seen[1] - x[2]) + (seen[3] - x[2]),
                0.0 + (seen[2] - x[3]) + (E[(3, 0)] - x[3]),
            ]
        )
        hist[-1] = (x.copy(), u.copy(), dict(E), dict(U))
        assert np.array_equal(traj.x[step, :, 0], x), step
        assert np.array_equal(traj.u[step, :, 0], u), step
        assert np.array_equal(traj.xhat[step, :, 0], [E[p] for p in order]), step
        assert np.array_equal(traj.uhat[step, :, 0], [U[p] for p in order]), step
        relayed = hist[max(step - state - relay, 0)]
        estimated = hist[max(step - estimate, 0)]
        new = {}
        for pair, parts in terms.items():
            xi = rho = 0.0
            for kind, what in parts:
                if kind == "x":
                    xi += relayed[0][what] - E[pair]
                    rho += relayed[1][what] - U[pair]
                else:
                    xi += estimated[2][what] - E[pair]
                    rho += estimated[3][what] - U[pair]
            new[pair] = _estimate_update(E[pair], U[pair], xi, rho)
        E = {p: v[0] for p, v in new.items()}
        U = {p: v[1] for p, v in new.items()}
        x = x + DT * u


@pytest.mark.parametrize("name", khop.example_names())
@pytest.mark.parametrize("scheme", ["khop", "predecessor"])
@pytest.mark.parametrize("method", ["euler", "implicit"])
def test_a_zero_channel_through_the_channel_path_is_the_perfect_run_bit_for_bit(
    name, scheme, method
):
    """The ring buffers and gathers with every delay zero give the unperturbed floats."""
    scenario = khop.builtin_scenario(name).replace(simulation={"T": 0.3, "method": method})
    system = khop.build_system(scenario, scheme=scheme) if scheme != "khop" else None
    system = system or khop.build_system(scenario)
    sim = system.scenario.simulation
    assert not system.loop.perturbed
    plain = integrate(system.loop, system.initial_state(), sim.T, sim.dt, method=method)
    forced = dataclasses.replace(system.loop, communication=CommunicationSpec())
    assert forced.perturbed
    through = integrate(forced, system.initial_state(), sim.T, sim.dt, method=method)
    for field in ("x", "u", "xhat", "uhat"):
        assert np.array_equal(getattr(plain, field), getattr(through, field)), field


@pytest.mark.parametrize("name", khop.example_names())
@pytest.mark.parametrize("method", ["euler", "implicit"])
def test_zero_communication_keys_and_no_disturbance_are_todays_run(name, method):
    """Every key written out at zero (and an empty disturbance list): the perfect path."""
    base = khop.builtin_scenario(name).replace(simulation={"T": 0.3, "method": method})
    zeros = {"relay_delay": 0.0, "estimate_delay": 0, "state_delay": 0.0, "loss": 0.0}
    written = base.replace(communication={**zeros, "noise": 0.0, "seed": 7})
    written = written.replace(agents={"disturbance": []})
    system = khop.build_system(written)
    assert not system.loop.perturbed
    a, b = khop.simulate(base).trajectory, khop.simulate(system).trajectory
    for field in ("x", "u", "xhat", "uhat"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field


def _brute_newest(delays: np.ndarray, k: int, held: int) -> int:
    """The newest step s <= k whose message (delay delays[s]) has arrived by k, else held."""
    arrived = [s for s in range(k + 1) if s + delays[s] <= k]
    return max([held] + arrived)


@pytest.mark.parametrize("lo, hi, loss", [(0, 4, 0.0), (2, 2, 0.4), (1, 6, 0.3), (0, 0, 0.7)])
def test_a_link_delivers_the_newest_message_that_has_arrived(lo, hi, loss):
    """Ring values are step numbers, so what a receiver holds says when it was sent."""
    m, steps, seed = 64, 40, 3
    ring = Ring(hi + 1)
    link = Link(ring, np.arange(m) % 5, (Delay(lo, hi),), loss, 0.0, np.random.default_rng(seed))
    # The same stream, drawn the way the link draws: one delay per message, then the losses.
    rng = np.random.default_rng(seed)
    drawn = np.zeros((steps, m))
    for k in range(steps):
        if lo == hi:
            delay = np.full(m, float(lo))
        else:
            delay = rng.integers(lo, hi + 1, m, dtype=np.int32).astype(float)
        if loss > 0:
            delay[rng.random(m) < loss] = np.inf
        drawn[k] = delay
    held = np.zeros(m, dtype=int)
    for k in range(steps):
        ring.push(k, np.full((5, 1), float(k)) + np.arange(5)[:, None] * 1000)
        link.send(k)
        got = link.deliver(k)[:, 0]
        for r in range(m):
            held[r] = _brute_newest(drawn[:, r], k, held[r])
        assert np.array_equal(got, held + (np.arange(m) % 5) * 1000), k


def test_noise_on_relayed_states_has_the_given_deviation():
    ring = Ring(1)
    rows, streams = np.zeros(20_000, dtype=int), np.random.default_rng(1)
    link = Link(ring, rows, (Delay(0, 0),), 0.0, 0.05, np.random.default_rng(2), streams)
    ring.push(0, np.full((1, 2), 4.0))
    link.send(0)
    errors = link.deliver(0) - 4.0
    assert abs(errors.mean()) < 0.05 * 5 / np.sqrt(errors.size)
    assert errors.std() == pytest.approx(0.05, rel=0.03)


def test_loss_one_half_with_a_seed_is_reproducible_bit_for_bit():
    base = khop.builtin_scenario("paper").replace(simulation={"T": 1.0})
    lossy = base.replace(communication={"loss": 0.5, "seed": 11})
    a, b = khop.simulate(lossy).trajectory, khop.simulate(lossy).trajectory
    other = khop.simulate(base.replace(communication={"loss": 0.5, "seed": 12})).trajectory
    for field in ("x", "u", "xhat", "uhat"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert not np.array_equal(a.xhat, other.xhat)  # the seed is what decides


@pytest.mark.parametrize(
    "table, words",
    [
        ({"loss": 0.99999999999999999}, "[communication] loss"),  # parses to 1.0
        ({"loss": 1.0}, "[communication] loss"),
        ({"loss": -0.1}, "[communication] loss"),
        ({"noise": -1e-3}, "[communication] noise"),
        ({"relay_delay": -0.001}, "[communication] relay_delay"),
        ({"estimate_delay": 0.0015}, "not a whole number of steps"),
        ({"state_delay": {"uniform": [0.002, 0.001]}}, "lo < hi"),
        ({"state_delay": {"uniform": [-0.001, 0.001]}}, "negative"),
        ({"delay": 0.001}, "unknown key [communication] 'delay'"),
    ],
)
def test_bad_communication_is_refused_in_one_line(table, words):
    with pytest.raises(KhopInputError) as caught:
        khop.builtin_scenario("paper").replace(communication=table)
    message = str(caught.value)
    assert words in message and "\n" not in message


def test_every_delay_must_be_a_whole_number_of_the_runs_step():
    ok = khop.builtin_scenario("paper").replace(communication={"relay_delay": 0.004})
    with pytest.raises(KhopInputError, match="whole number of steps"):
        ok.replace(simulation={"dt": 3e-3, "T": 15.0})


def test_noise_draws_from_its_own_stream_so_the_losses_stay_the_same():
    """Noise too small to change a float leaves the run of a lossy channel as it was."""
    base = khop.builtin_scenario("paper").replace(simulation={"T": 0.5})
    lossy = {"loss": 0.3, "seed": 4, "relay_delay": {"uniform": [0.0, 0.003]}}
    a = khop.simulate(base.replace(communication=lossy)).trajectory
    b = khop.simulate(base.replace(communication={**lossy, "noise": 1e-300})).trajectory
    for field in ("x", "u", "xhat", "uhat"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field


@pytest.mark.parametrize(
    "table, words",
    [
        ({"relay_delay": 1e300}, "longer than the run"),
        ({"state_delay": {"uniform": [0.0, 100.0]}}, "longer than the run"),
        ({"estimate_delay": 1e-12}, "not a whole number of steps"),
    ],
)
def test_delays_beyond_the_run_or_below_a_step_are_refused(table, words):
    with pytest.raises(KhopInputError, match=words):
        khop.builtin_scenario("paper").replace(communication=table)


def test_a_run_beyond_the_theorems_says_so_and_judges_no_bound():
    """A channel leaves the theorems' assumptions: every verdict is open, with the reason."""
    base = khop.builtin_scenario("paper").replace(
        simulation={"T": 2.0, "method": "implicit"},
        observer={"input_bound": "auto", "input_rate_bound": "auto"},
    )
    perfect = khop.simulate(base).summary()
    assert perfect["modelled"] is None
    assert {a["state_verdict"] for a in perfect["agents"]} == {"holds"}
    delayed = khop.simulate(base.replace(communication={"relay_delay": 0.002})).summary()
    assert delayed["modelled"] == {"communication": {"relay_delay": 0.002, "seed": 0},
                                   "disturbance": None}  # fmt: skip
    for agent in delayed["agents"]:
        assert agent["state_verdict"] == agent["input_verdict"] == "open"
        assert "outside the theorems' assumptions" in agent["state_verdict_reason"]
        assert agent["state_zero_verdict"] is None
