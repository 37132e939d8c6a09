"""``khop design --from-run``: design, run, measure the premises, raise what broke."""

from __future__ import annotations

import json

import numpy as np
import pytest

import khop
from khop.cli.main import main
from khop.results.contract_base import from_plain
from khop.scenario.spec import builtin_scenario, parse_scenario
from khop.studies.contracts import DesignRound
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


def _round(index, bound, floor):
    counts = {"met": 0, "broken": 1, "unknown": 0}
    return from_plain(
        {"round": index, "input_bound_max": bound, "input_rate_bound_max": 1.0,
         "theta_max": 1.0, "pi_max": 1.0, "input_error_sup_max": 1.0,
         "input_rate_sup_max": 1.0, "theorem1": counts, "theorem2": counts, "box": counts,
         "state_euler_floor_max": floor, "input_euler_floor_max": floor,
         "objective_error_final": 0.0, "wall_time": 0.0},
        DesignRound,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("method", "floor", "expected"),
    [("euler", 2.0, True), ("euler", 0.5, False), ("implicit", 2.0, False)],
)
def test_chattering_is_euler_s_floor_above_the_bound(method, floor, expected):
    scenario = builtin_scenario("paper").replace(simulation={"method": method})
    assert _chattering(_round(1, 1.0, floor), scenario) is expected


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
