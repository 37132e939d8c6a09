"""``khop design --from-run``: design, run, measure the premises, raise what broke."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

import khop
from khop.cli.main import main
from khop.scenario.spec import builtin_scenario, parse_scenario
from khop.studies.verified import MARGIN, _chattering, verified_design


@pytest.fixture(scope="module")
def implicit_paper():
    return builtin_scenario("paper").replace(simulation={"method": "implicit", "T": 6.0})


@pytest.fixture(scope="module")
def verified(implicit_paper):
    return verified_design(implicit_paper)


def test_the_implicit_paper_ends_with_every_premise_met(verified):
    assert verified.outcome == "met" and verified.reason is None
    assert len(verified.rounds) >= 2  # the paper's own bounds break first
    first, last = verified.rounds[0], verified.rounds[-1]
    assert first.theorem1.broken == 4 and first.theorem2.broken == 4
    assert last.theorem1.met == last.theorem2.met == 4


def test_each_round_raises_what_broke_to_the_margin_over_its_measure(verified):
    rounds = verified.rounds
    for before, after in zip(rounds, rounds[1:], strict=False):
        # Bounds only grow; a broken Theorem 1 bound is raised to (1 + margin) sup ||u~||.
        assert after.input_bound_max >= before.input_bound_max
        assert after.input_rate_bound_max >= before.input_rate_bound_max
        if before.theorem1.broken:
            assert after.input_bound_max >= (1 + MARGIN) * before.input_error_sup_max * (1 - 1e-12)


def test_the_printed_observer_lines_give_a_run_whose_premises_hold(verified, implicit_paper):
    """Pasting observer_toml into the scenario reproduces the verified design."""
    text = implicit_paper.to_toml().replace(
        "input_bound = 0.5\ninput_rate_bound = 1.0\n", verified.observer_toml
    )
    assert verified.observer_toml in text
    summary = khop.simulate(parse_scenario(text)).summary()
    assert summary.premises.theorem1.broken == summary.premises.theorem2.broken == 0
    for a in summary.agents:
        assert a.input_bound >= verified.input_bound[str(a.label)]
        assert a.state_verdict == "holds" and a.input_verdict == "holds"


def test_under_euler_a_rate_within_the_chattering_excess_is_unknown_not_raised():
    result = verified_design(builtin_scenario("paper").replace(simulation={"T": 4.0}))
    assert result.outcome == "unknown"
    assert "Euler's chattering excess" in result.reason
    last = result.rounds[-1]
    assert last.theorem1.broken == last.theorem2.broken == 0 and last.theorem2.unknown == 4


@pytest.mark.parametrize(
    ("method", "floor", "premise", "expected"),
    [
        ("euler", 0.25, "broken", True),  # 4 x 0.25 = 1 >= 1 / 1.1: the floor reaches d_ũ
        ("euler", 0.2, "broken", False),  # 0.8 < 0.909
        ("euler", 0.25, "met", False),  # nothing to raise
        ("implicit", 0.25, "broken", False),  # no floor
    ],
)
def test_chattering_is_euler_s_measured_floor_reaching_the_bound(method, floor, premise, expected):
    """FLOOR_FACTOR["input"] (4) x the floor estimate against d_ũ,l / (1 + margin)."""
    scenario = builtin_scenario("paper").replace(simulation={"method": method})
    row = SimpleNamespace(theorem1_premise=premise, input_euler_floor=floor, input_bound=1.0)
    assert _chattering(SimpleNamespace(agents=[row]), scenario, 0.1) is expected


def test_the_cli_prints_each_round_and_the_lines_to_paste(capsys):
    assert main(["design", "--from-run", "paper", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert out.count("round 1:") == 1 and "round 2:" not in out
    assert "premises not met: after 1 rounds" in out


def test_the_cli_json_is_the_contract(capsys):
    assert main(["design", "--from-run", "paper", "--rounds", "1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["outcome"] == "not met" and len(data["rounds"]) == 1
    assert set(data["input_bound"]) == {"1", "2", "3", "4"}
    np.testing.assert_allclose(data["rounds"][0]["input_bound_max"], 0.5)


def test_no_rounds_is_refused_in_one_line(capsys):
    assert main(["design", "--from-run", "paper", "--rounds", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rounds 0" in err[0]


WS40 = """
name = "ws40-formation"
seed = 4
[network]
generator = { type = "small_world", n = 40, degree = 4, p = 0.3, seed = 5 }
k = 3
[agents]
dim = 2
model = "single_integrator"
x0 = { uniform = [-5.0, 5.0] }
[controller]
type = "formation"
task = { type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }
offsets = { shape = "circle", spacing = 1.0 }
[simulation]
T = 3.0
dt = 1e-3
method = "METHOD"
"""


def test_the_flocking_example_meets_every_premise():
    result = verified_design(builtin_scenario("flocking").replace(simulation={"T": 4.0}))
    assert result.outcome == "met", result.reason
    assert result.rounds[-1].theorem1.met == result.rounds[-1].theorem2.met == 12


@pytest.mark.filterwarnings("ignore::khop.errors.KhopWarning")  # a disconnected task graph
def test_a_watts_strogatz_formation_is_met_under_implicit_and_refused_with_a_reason_under_euler():
    implicit = verified_design(parse_scenario(WS40.replace("METHOD", "implicit")))
    assert implicit.outcome == "met", implicit.reason
    assert implicit.rounds[-1].theorem1.met == implicit.rounds[-1].theorem2.met == 40
    euler = verified_design(parse_scenario(WS40.replace("METHOD", "euler")))
    assert euler.outcome == "not met"
    assert "under forward Euler at dt = 0.001" in euler.reason and "implicit" in euler.reason
    assert len(euler.rounds) < 6  # stopped on the floor, not on running out of rounds


def test_the_json_validates_against_its_schema(verified):
    jsonschema = pytest.importorskip("jsonschema")
    from khop.studies.contracts import verified_schema

    jsonschema.validate(json.loads(json.dumps(verified.to_dict())), verified_schema())
