"""Every built-in example reaches its objective, and every agent's state estimate
converges within Theorem 1's bound on the run (docs/design-notes.md, the built-in examples)."""

from __future__ import annotations

import numpy as np
import pytest

import khop

NAMES = list(khop.example_names())


@pytest.fixture(scope="module", params=NAMES)
def run(request):
    """One full run of each example, at its own horizon and step."""
    scenario = khop.builtin_scenario(request.param)
    return scenario, khop.simulate(scenario)


def test_the_issue_examples_are_built_in():
    assert {"paper", "formation", "flocking", "nonlinear-consensus"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_example_has_a_name_description_and_seed(name):
    text = khop.scenario.spec.example_text(name)
    for key in ("name = ", "description = ", "seed = "):
        assert key in text, f"example {name!r} has no {key.strip(' =')}"
    assert khop.example_names()[name] and "\n" not in khop.example_names()[name]


def test_example_reaches_its_objective(run):
    scenario, result = run
    summary = result.summary()
    assert summary["objective_error_final"] < 1e-2, scenario.name
    for agent in summary["agents"]:
        assert agent["state_converged_at"] is not None, (scenario.name, agent["label"])
        # Where the premise behind the bound held, the bound holds; the paper's own bounds
        # (d_utilde = 0.5, d_udot = 1) break theirs, and the verdict says so.
        if agent["theorem1_premise"] == "broken" and agent["state_bound"] == "Tx":
            assert agent["state_verdict"] == "open", (scenario.name, agent["label"])
            assert "not a guarantee" in agent["state_verdict_reason"]
        else:
            assert agent["state_verdict"] == "holds", (scenario.name, agent["label"])
    # Converged means below the tolerance at every recorded time after that.
    tol = scenario.simulation.tolerance
    errors = result.state_errors()
    at = np.array([a["state_converged_at"] for a in summary["agents"]])
    after = result.t[:, None] >= at[None, :] - 1e-12
    assert np.all(errors[after] < tol)


def test_every_observer_converges_except_the_papers_euler_inputs(run):
    """Every example but the paper's runs where all its observers converge within their bounds.

    The paper's run is the paper's own (Euler, dt = 1e-3): its input observers
    with the largest pi chatter on Euler's floor, and the verdict says so.
    """
    scenario, result = run
    observed = [a for a in result.summary()["agents"] if a["estimators"]]
    if scenario.name != "paper-consensus":
        # Their bounds are "auto": every premise is met, so every bound is a guarantee.
        for agent in observed:
            assert agent["theorem1_premise"] == agent["theorem2_premise"] == "met"
            assert agent["state_verdict"] == "holds", (scenario.name, agent["label"])
            assert agent["input_verdict"] == "holds", (scenario.name, agent["label"])
        return
    unconverged = [a for a in observed if a["input_converged_at"] is None]
    assert unconverged, "the paper's Euler run has input observers on the floor"
    for agent in unconverged:
        assert agent["input_verdict"] == "open"
        assert agent["input_euler_floor"] >= scenario.simulation.tolerance
        assert agent["input_verdict_reason"].startswith("Euler floor")
    # And no bound reads holds: the paper's d_udot = 1 is broken from the first step.
    assert all(a["theorem2_premise"] == "broken" for a in observed)
    assert all(a["input_verdict"] == "open" for a in observed)


@pytest.mark.parametrize("name", NAMES)
def test_centralised_reference_reaches_the_objective(name):
    """The reference controller (true states everywhere) reaches the same objective."""
    result = khop.simulate(khop.builtin_scenario(name), centralised=True)
    assert result.summary()["objective_error_final"] < 1e-2


@pytest.mark.parametrize("name", NAMES)
def test_implicit_method_reaches_exact_zero_on_every_example(name):
    """With the implicit method every state error is exactly zero by the end."""
    scenario = khop.builtin_scenario(name)
    short = scenario.replace(
        simulation={"method": "implicit", "T": min(4.0, scenario.simulation.T)}
    )
    summary = khop.simulate(short).summary()
    for agent in summary["agents"]:
        assert agent["state_error_final"] == 0.0, (name, agent["label"])
        # Exact zero by the bound, where the bound is a guarantee; open where its premise broke.
        broken = agent["theorem1_premise"] == "broken" and agent["state_bound"] == "Tx"
        expected = "open" if broken else "holds"
        assert agent["state_zero_verdict"] == expected, (name, agent["label"])


def _distance(structure, a, b) -> int:
    net = structure.network
    return structure.distance(net.index(a), net.index(b))


def test_formation_example_uses_three_hop_neighbours():
    sc = khop.builtin_scenario("formation")
    system = khop.build_system(sc)
    st = system.structure
    assert sc.network.n >= 6 and sc.k == 3
    assert system.model.name == "single_integrator" and system.model.dim == 2
    assert sc.controller.type == "formation"
    assert 3 in {_distance(st, a, b) for a, b in sc.controller.task_edges}
    # The offsets are a regular polygon: equal radii about their centre, equal sides.
    c = np.asarray(sc.controller.offsets)
    radii = np.linalg.norm(c - c.mean(axis=0), axis=1)
    sides = np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)
    np.testing.assert_allclose(radii, radii[0], rtol=1e-4)
    np.testing.assert_allclose(sides, sides[0], rtol=1e-4)


def test_flocking_example_is_a_flock_of_double_integrators():
    sc = khop.builtin_scenario("flocking")
    system = khop.build_system(sc)
    st = system.structure
    assert sc.network.n >= 10
    assert system.model.name == "double_integrator" and system.model.dim == 4
    assert sc.controller.type == "flocking"
    assert min(_distance(st, a, b) for a, b in sc.controller.task_edges) >= 2


def test_nonlinear_example_feeds_the_omega_bound():
    system = khop.build_system(khop.builtin_scenario("nonlinear-consensus"))
    assert system.model.name in ("sinusoidal", "saturated") and system.model.lipschitz > 0
    d = system.design
    live = d.block_size > 0
    # l_f > 0 lifts omega's bound above the linear value 1 / lambda_min(M_l).
    assert np.all(d.omega_min[live] > 1.0 / d.eig_min[live])
