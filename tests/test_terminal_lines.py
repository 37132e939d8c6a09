"""What ``khop run`` and ``khop compare`` print under their tables: each thing once.

The verdict lines group every agent's reasons by their text with the numbers
taken out (:func:`khop.cli.terminal.reason_template`), so that a large run
prints a few lines, not one per rounded value.
"""

from __future__ import annotations

import math
import re

import pytest

import khop
from khop.cli.lines import compare_method, reason_template, verdict_lines
from khop.cli.terminal import print_run_table
from khop.results.metrics import time_verdict

FLOOR = (
    "Euler floor ≈ θ·dt·√(N|K|) = {} above the tolerance 0.01: the error chatters there; "
    "method = 'implicit' or a smaller dt reaches it"
)


def _row(label, state=(None, None), inputs=(None, None), **more):
    return {
        "label": label,
        "state_verdict": state[0],
        "state_verdict_reason": state[1],
        "input_verdict": inputs[0],
        "input_verdict_reason": inputs[1],
        **more,
    }


@pytest.mark.parametrize(
    ("text", "template", "numbers"),
    [
        (
            "converged at 2.31 s, after the bound 1.2 s.",
            "converged at {} s, after the bound {} s.",
            ("2.31", "1.2"),
        ),
        (
            "floor = 8.7e-07 above 1e-3; T = 235.6, shift -3",
            "floor = {} above {}; T = {}, shift {}",
            ("8.7e-07", "1e-3", "235.6", "-3"),
        ),
        # Digits inside words and labels, and a hyphen's, are text, not numbers.
        ("x~_l of agent x2, T_1 and k-2 stay", "x~_l of agent x2, T_1 and k-2 stay", ()),
        ("no finite bound {a rate} 0", "no finite bound {{a rate}} {}", ("0",)),
    ],
)
def test_a_reason_template_takes_out_the_numbers_and_gives_the_text_back(text, template, numbers):
    got = reason_template(text)
    assert got == (template, numbers)
    assert got[0].format(*got[1]) == text


def test_an_agents_own_label_as_a_subscript_reads_as_every_agents():
    text = "sup‖ũ_12‖ = 190 > d_ũ = 0.5 at t = 0; x_1 and ũ_123 are others"
    assert reason_template(text, 12) == (
        "sup‖ũ_l‖ = {} > d_ũ = {} at t = {}; x_1 and ũ_123 are others",
        ("190", "0.5", "0"),
    )
    rows = [
        _row(label, state=("open", f"bound no guarantee: sup‖ũ_{label}‖ = {v} > d_ũ = 0.5"))
        for label, v in (("a", 14.8), ("b7", 190), (3, 50.2))
    ]
    assert verdict_lines(rows) == [
        "Tx open ×3 (agents a, b7, 3): bound no guarantee: sup‖ũ_l‖ = 14.8–190 > d_ũ = 0.5"
    ]


def test_thirty_floor_reasons_of_different_rounded_values_make_one_line_with_their_range():
    values = [f"{0.011 + 0.0037 * i:.2g}" for i in range(30)]  # 0.011 .. 0.12, 2 digits
    assert len(set(values)) > 20
    rows = [_row(i, state=("open", FLOOR.format(v))) for i, v in enumerate(values)]
    assert verdict_lines(rows) == [
        "Tx open ×30 (agents 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, ... (+20)): Euler floor ≈ "
        "θ·dt·√(N|K|) = 0.011–0.12 above the tolerance 0.01: the error chatters there; "
        "method = 'implicit' or a smaller dt reaches it"
    ]


def test_verdict_lines_put_violated_first_then_open_and_say_what_they_leave_out():
    rows = [
        _row(1, state=(None, "no finite bound (a rate is not positive)")),
        _row(2, state=("open", "not converged by T = 15 s, before the bound 166.6 s")),
        _row(3, state=("open", "not converged by T = 15 s, before the bound 170 s")),
        _row(4, inputs=("violated", "converged at 240 s, after the bound 236 s")),
        _row(5, state=("holds", None), inputs=("holds", None)),
    ]
    assert verdict_lines(rows) == [
        "Tu violated ×1 (agent 4): converged at 240 s, after the bound 236 s",
        "Tx open ×2 (agents 2, 3): not converged by T = 15 s, before the bound 166.6–170 s",
        "Tx no verdict ×1 (agent 1): no finite bound (a rate is not positive)",
    ]
    # Twelve kinds (each its own text): ten lines, and one saying two were left out.
    many = [_row(i, state=("open", f"reason {'x' * i} 1")) for i in range(12)]
    lines = verdict_lines(many)
    assert len(lines) == 11
    assert lines[-1] == "… and 2 more kinds of verdict; summary.json lists each agent's"


def test_every_verdict_reason_key_counts_under_its_bound_or_its_prefix():
    rows = [
        _row(
            i,
            theorem1_premise_verdict="broken",
            theorem1_premise_verdict_reason=f"sup ||u~_l|| = {0.5 + i} above d_utilde,l = 0.5",
        )
        for i in range(3)
    ]
    assert verdict_lines(rows) == [
        "theorem1_premise broken ×3 (agents 0, 1, 2): sup ||u~_l|| = 0.5–2.5 above d_utilde,l = 0.5"
    ]


def test_the_floor_reason_names_the_recommended_step_when_given():
    kwargs = {"floor": 0.02, "tolerance": 1e-2, "gain": "π"}
    _, told = time_verdict(math.nan, 166.6, 15.0, euler_dt=8.6e-5, **kwargs)
    assert told == (
        "Euler floor ≈ π·dt·√(N|K|) = 0.02 above the tolerance 0.01: the error chatters "
        "there; use dt ≤ 8.6e-05 or method = 'implicit'"
    )
    _, untold = time_verdict(math.nan, 166.6, 15.0, **kwargs)
    assert untold.endswith(
        "the error chatters there; method = 'implicit' or a smaller dt reaches it"
    )


GEOMETRIC_FORMATION = """
name = "geometric-formation"
seed = 3

[network]
generator = { type = "random_geometric", n = 30, radius = 0.4, seed = 2 }
k = 3

[agents]
dim = 2
model = "single_integrator"
x0 = { uniform = [-5.0, 5.0] }

[controller]
type = "formation"
task = { type = "hops", hops = [2, 3], per_agent = 2, seed = 1 }
offsets = { shape = "circle", spacing = 1.0 }

[observer]
G = 20.0
input_bound = 0.5
input_rate_bound = 1.0

[simulation]
T = 1.0
dt = 1e-3
method = "euler"
record_every = 10
tolerance = 1e-2
"""


def test_a_thirty_agent_euler_formation_prints_each_kind_of_verdict_once(capsys):
    """Every agent's floor is above the tolerance: one line per bound, not one per value."""
    summary = khop.simulate(khop.parse_scenario(GEOMETRIC_FORMATION)).summary()
    assert len(summary.agents) == 30
    print_run_table(summary)
    out = capsys.readouterr().out.splitlines()
    lines = [line for line in out if line.startswith(("Tx ", "Tu "))]
    assert lines == verdict_lines(summary.agents)
    assert 1 <= len(lines) <= 10
    reasons = {
        (bound, a[f"{side}_verdict"], reason_template(a[f"{side}_verdict_reason"], a["label"])[0])
        for a in summary.agents
        for side, bound in (("state", "Tx"), ("input", "Tu"))
        if a[f"{side}_verdict_reason"]
    }
    assert len(lines) == len(reasons)  # one line per kind, over every agent
    counted = sum(int(line.split("×")[1].split(" ")[0]) for line in lines)
    assert counted == sum(
        bool(a[f"{side}_verdict_reason"]) for a in summary.agents for side in ("state", "input")
    )
    # The floor's line names the concrete step from the design, and its varying floors as a
    # range; the same step khop design recommends.
    recommended = khop.design_report(khop.parse_scenario(GEOMETRIC_FORMATION)).recommended_dt
    floors = [line for line in lines if "Euler floor" in line]
    assert floors and all(f"use dt ≤ {recommended.euler:g}" in line for line in floors)
    assert any(re.search(r"= [0-9.e-]+–[0-9.e-]+ above the tolerance", line) for line in floors)


@pytest.mark.parametrize(
    ("method", "scenario_method", "line"),
    [
        (
            "implicit",
            "euler",
            "method: implicit (the scenario says euler; compare runs implicit so that exact "
            "convergence times are comparable)",
        ),
        ("implicit", "implicit", "method: implicit (as the scenario)"),
        (
            "euler",
            "implicit",
            "method: euler (the scenario says implicit; compare was asked for euler)",
        ),
        ("implicit", None, "method: implicit"),  # a report that does not say the scenario's
    ],
)
def test_compare_says_which_method_it_ran_and_why(method, scenario_method, line):
    report = {"method": method}
    if scenario_method is not None:
        report["scenario_method"] = scenario_method
    assert compare_method(report) == line


def test_a_comparison_keeps_the_scenarios_own_method_and_prints_the_one_it_ran(capsys):
    from khop.cli.terminal import print_compare_tables
    from khop.studies.compare import compare

    paper = khop.builtin_scenario("paper").replace(simulation={"T": 0.2, "method": "euler"})
    switched = compare(paper)  # implicit by default
    assert (switched.scenario_method, switched.scenario.simulation.method) == ("euler", "implicit")
    assert compare(paper, method=None).scenario_method == "euler"
    report = switched.to_dict()
    print_compare_tables(report)
    assert capsys.readouterr().out.splitlines()[0] == compare_method(report)


@pytest.mark.parametrize(
    ("text", "label"),
    [
        ("sup‖ũ_3‖ = 11.8 > d = 0.5", "3"),
        ("ũ_3 and ũ_31 and x_3_b and _3", "3"),
        ("T_1: ũ_1‖ at_1", "1"),
        ("no subscript here", "7"),
        ("ũ_a.b(c) then ũ_a.b", "a.b(c)"),
        ("__3_3 _33 _3", "3"),
        ("ũ_é then ũ_éa", "é"),
        ("_a_a_a", "a_a"),  # a match may start inside a refused one
        ("x_a_a_ab _a_a", "a_a"),
    ],
)
def test_an_agents_own_subscript_reads_l_as_the_pattern_says(text, label):
    from khop.cli.lines import _subscript_as_l

    assert _subscript_as_l(text, label) == re.sub(rf"_{re.escape(label)}(?!\w)", "_l", text)
