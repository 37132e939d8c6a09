"""The system layer: built once per run (per scheme in a comparison), reused across steps."""

from __future__ import annotations

import numpy as np
import pytest

import khop
import khop.system
from khop.errors import KhopInputError
from khop.network.graph import pair_structure

SHORT = {"T": 0.2}


@pytest.fixture
def count_builds(monkeypatch):
    """Count the calls of pair_structure, the expensive part of a build."""
    calls = []

    def counting(*args, **kwargs):
        calls.append(kwargs.get("scheme", args[2] if len(args) > 2 else "khop"))
        return pair_structure(*args, **kwargs)

    monkeypatch.setattr(khop.system, "pair_structure", counting)
    return calls


def test_simulate_builds_once(count_builds):
    khop.simulate(khop.builtin_scenario("paper").replace(simulation=SHORT))
    assert count_builds == ["khop"]


def test_simulate_reuses_a_built_system(count_builds):
    scenario = khop.builtin_scenario("paper").replace(simulation=SHORT)
    system = khop.build_system(scenario)
    euler = khop.simulate(system)
    implicit = khop.simulate(system.with_simulation(method="implicit"))
    assert count_builds == ["khop"]
    assert implicit.system.structure is euler.system.structure
    assert implicit.scenario.simulation.method == "implicit"
    # Reusing the system changes nothing: each run is, bit for bit, the run of a
    # system built afresh from the scenario with that method.
    for reused in (euler, implicit):
        method = reused.scenario.simulation.method
        fresh = khop.simulate(scenario.replace(simulation={"method": method}))
        for name in ("x", "u", "xhat", "uhat"):
            got, want = getattr(reused.trajectory, name), getattr(fresh.trajectory, name)
            np.testing.assert_array_equal(got, want, err_msg=f"{method} {name}")
    # ... and the method did change: the trajectories part after the first step.
    assert not np.array_equal(implicit.trajectory.xhat[-1], euler.trajectory.xhat[-1])


@pytest.mark.filterwarnings("ignore::khop.errors.KhopWarning")  # same gains: below the bounds
@pytest.mark.parametrize("same_gains", [False, True])
def test_compare_builds_once_per_scheme(count_builds, same_gains):
    khop.compare(khop.builtin_scenario("paper").replace(simulation=SHORT), same_gains=same_gains)
    assert sorted(count_builds) == ["khop", "predecessor"]


def test_study_builds_once(count_builds):
    khop.study_dt(khop.builtin_scenario("paper"), [1e-3, 2e-3], T=0.2)
    assert count_builds == ["khop"]


def test_with_simulation_is_checked_as_a_file():
    system = khop.build_system(khop.builtin_scenario("paper"))
    with pytest.raises(KhopInputError, match=r"\[simulation\] T = 1 is not a whole number"):
        system.with_simulation(T=1.0, dt=0.3)


def test_errors_of_the_build_name_the_source_and_table():
    sc = khop.builtin_scenario("paper").replace(network={"edges": [[1, 2], [3, 4]]})
    with pytest.raises(KhopInputError, match=r"^example 'paper': \[network\] .*disconnected"):
        khop.build_system(sc)


def test_x0_drawn_from_the_seed_in_agent_order():
    sc = khop.builtin_scenario("paper")
    x0 = khop.build_system(sc).x0
    lo, hi = sc.agents.x0.uniform
    expected = np.random.default_rng(sc.seed).uniform(lo, hi, size=(4, 2))
    np.testing.assert_array_equal(x0, expected)


def test_scheme_given_with_a_built_system_must_match():
    system = khop.build_system(khop.builtin_scenario("paper"))
    with pytest.raises(KhopInputError, match="built for 'khop'"):
        khop.simulate(system, scheme="predecessor")
