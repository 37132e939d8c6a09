"""Disturbances on the plants (khop.stepping.disturbance): literal shapes and linear analysis.

With the observers' errors exactly zero (the implicit method, after they
reach) the consensus loop is ``x' = -L_T x + d``: the mean moves at
``mean(d)`` and the disagreement settles at ``L_T^+ (d - mean(d))``; the
Euler map has the same fixed point and the same mean, whatever ``dt``.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

import khop
from khop.errors import KhopInputError
from khop.scenario.schema import DisturbanceSpec
from khop.stepping.disturbance import disturbances_of

AMPLITUDE = [0.05, -0.02]


def _laplacian(system) -> np.ndarray:
    A = system.controller.adjacency.toarray()
    return np.diag(A.sum(1)) - A


def _predicted(system, d: np.ndarray, x_from: np.ndarray, seconds: float) -> np.ndarray:
    """Linear analysis: ``1 (mean(x_from) + seconds mean(d)) + L^+ (d - mean(d))``."""
    mean = x_from.mean(0) + seconds * d.mean(0)
    return mean + np.linalg.pinv(_laplacian(system)) @ (d - d.mean(0))


def test_a_constant_disturbance_moves_the_paper_consensus_as_linear_analysis_predicts():
    paper = khop.builtin_scenario("paper")
    on_first = {"type": "constant", "amplitude": AMPLITUDE, "agents": [paper.network.labels[0]]}
    scenario = paper.replace(
        agents={"disturbance": on_first},
        simulation={"method": "implicit", "T": 40.0, "record_every": 100},
    )
    system = khop.build_system(scenario)
    result = khop.simulate(system)
    traj = result.trajectory
    worst = np.maximum(result.state_errors().max(1), result.input_errors().max(1))
    # From the first sample after which every error is exactly zero, the loop is linear.
    zero_after = np.flatnonzero(worst > 0)
    start = int(zero_after[-1]) + 1 if zero_after.size else 0
    assert start < len(traj.t) // 2, "the observers never reached exactly zero"
    d = np.zeros_like(traj.x[0])
    d[0] = AMPLITUDE
    predicted = _predicted(system, d, traj.x[start], traj.t[-1] - traj.t[start])
    assert np.abs(traj.x[-1] - predicted).max() < 1e-6
    # The agreement point itself moved: without d the final states differ by more.
    undisturbed = khop.simulate(system.scenario.replace(agents={"disturbance": []}))
    assert np.abs(undisturbed.trajectory.x[-1] - traj.x[-1]).max() > 0.1


def test_with_one_hop_task_edges_the_euler_run_is_the_linear_map_from_the_start():
    """Task graph = communication graph: the controller reads no estimate at all."""
    graph = nx.path_graph(5)
    x0 = np.arange(10.0).reshape(5, 2)
    d_table = {"type": "constant", "amplitude": 0.3, "agents": [1, 4]}
    scenario = khop.Scenario.from_graph(
        graph, k=2, task_edges=list(graph.edges()), x0=x0,
        simulation={"T": 60.0, "dt": 0.01}, disturbance=d_table,
    )  # fmt: skip
    system = khop.build_system(scenario)
    traj = khop.simulate(system).trajectory
    d = np.zeros((5, 2))
    d[[1, 4]] = 0.3
    assert traj.x[-1].mean(0) == pytest.approx(x0.mean(0) + 60.0 * d.mean(0), abs=1e-9)
    assert np.abs(traj.x[-1] - _predicted(system, d, x0, 60.0)).max() < 1e-6


def _evaluated(table: dict, steps: int, dt: float, dim: int = 2, labels=(0, 1, 2)):
    at = disturbances_of(DisturbanceSpec(**table), labels, dim).runtime()
    return np.array([at(k, k * dt) for k in range(steps)])


def test_each_shape_is_its_formula():
    dt, t = 0.01, np.arange(50) * 0.01
    sine = _evaluated({"type": "sinusoid", "amplitude": (1.0, 2.0), "frequency": 3.0}, 50, dt)
    expected = np.array([1.0, 2.0]) * np.sin(2 * np.pi * 3.0 * t)[:, None]
    assert np.allclose(sine, expected[:, None, :], rtol=0, atol=1e-15)
    step = _evaluated({"type": "step", "amplitude": 0.5, "at": 0.2, "agents": (2,)}, 50, dt)
    assert np.all(step[t < 0.2] == 0)
    assert np.all(step[t >= 0.2][:, 2] == 0.5) and np.all(step[:, :2] == 0)
    const = _evaluated({"type": "constant", "amplitude": -1.5, "agents": (0,)}, 5, dt)
    assert np.all(const[:, 0] == -1.5) and np.all(const[:, 1:] == 0)


def test_noise_is_seeded_and_has_its_deviation():
    table = {"type": "noise", "amplitude": 0.2, "seed": 5}
    a, b = _evaluated(table, 4000, 1e-3), _evaluated(table, 4000, 1e-3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, _evaluated({**table, "seed": 6}, 4000, 1e-3))
    assert a.std() == pytest.approx(0.2, rel=0.03)


def test_several_disturbances_add_up():
    one = {"type": "constant", "amplitude": 1.0, "agents": (0, 1)}
    two = {"type": "constant", "amplitude": 0.25, "agents": (1,)}
    specs = (DisturbanceSpec(**one), DisturbanceSpec(**two))
    d = disturbances_of(specs, (0, 1, 2), 1).runtime()(0, 0.0)
    assert d[:, 0].tolist() == [1.0, 1.25, 0.0]


def test_the_disturbance_enters_the_plant_only():
    """One Euler step: x1 = x0 + dt (u0 + d), and the estimates' first step is unchanged."""
    paper = khop.builtin_scenario("paper").replace(simulation={"T": 0.01, "record_every": 1})
    pushed = paper.replace(agents={"disturbance": {"type": "constant", "amplitude": 0.7}})
    a, b = khop.simulate(paper).trajectory, khop.simulate(pushed).trajectory
    dt = paper.simulation.dt
    assert np.array_equal(b.x[1], a.x[0] + dt * (a.u[0] + 0.7))
    assert np.array_equal(a.xhat[1], b.xhat[1]) and np.array_equal(a.uhat[1], b.uhat[1])


@pytest.mark.parametrize(
    "table, words",
    [
        ({"type": "constant", "amplitude": 1.0, "agents": [9]}, "9 is not an agent"),
        ({"type": "constant", "amplitude": [1.0, 2.0, 3.0]}, "expected one or dim = 2"),
        ({"type": "ramp", "amplitude": 1.0}, "[agents] disturbance"),
        ({"type": "sinusoid", "amplitude": 1.0, "frequency": -1.0}, "frequency"),
        ({"type": "constant"}, "amplitude"),
        ({"type": "constant", "amplitude": 1.0, "agents": []}, "names no agent"),
        ({"type": "noise", "amplitude": -0.1}, "std: it must be >= 0"),
        ({"type": "constant", "amplitude": 1.0, "frequency": 2.0}, "frequency is for type"),
        ({"type": "sinusoid", "amplitude": 1.0, "at": 2.0}, "at is for type = 'step'"),
    ],
)
def test_bad_disturbances_are_refused_in_one_line(table, words):
    with pytest.raises(KhopInputError) as caught:
        khop.builtin_scenario("paper").replace(agents={"disturbance": table})
    assert words in str(caught.value) and "\n" not in str(caught.value)
