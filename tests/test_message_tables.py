"""Every input message names its table as the scenario layer does: ``[observer] G``.

The checks below the scenario layer (the model, the controller, ``G``, the
design's gains and bounds) used to name their key ``observer.G``,
``controller.offsets``, ``agents.B``; they now say ``[observer] G``,
``[controller] offsets``, ``[agents] B``, a sub-key ``[controller] gain.position``,
a group ``[[agents.group]] 'name'``.  Each case triggers one such message,
through a scenario built with :func:`khop.build_system` or the public function
that raises it, and checks its table and that no dotted form is left.
"""

from __future__ import annotations

import copy
import re
import tomllib
from collections.abc import Callable
from importlib import resources

import numpy as np
import pytest
import tomli_w
from test_cli_errors import console_script_error

import khop
from khop.control.controllers import flocking_gains, make_controller
from khop.control.design import design_observer, make_G
from khop.control.dynamics import make_model
from khop.control.premises import checked_bound
from khop.errors import KhopInputError
from khop.network.graph import Network, pair_structure

PAPER = tomllib.loads(
    resources.files("khop.scenario.examples").joinpath("paper.toml").read_text(encoding="utf-8")
)
PATH = Network.from_edges([[1, 2], [2, 3], [3, 4]])
#: ``observer.G``, ``controller.gain.position``, ...; ``[[agents.group]]`` is the bracket form.
DOTTED = re.compile(r"\b(observer|controller|agents)\.(?!group\]\])\w")


def paper() -> dict:
    data = copy.deepcopy(PAPER)
    data["simulation"]["T"] = 0.1  # a case that wrongly succeeds stays cheap
    return data


def edited(edit: Callable[[dict], None]) -> dict:
    data = paper()
    edit(data)
    return data


def _formation(d):
    d["controller"]["type"] = "formation"


def _offsets_for_consensus(d):
    d["controller"]["offsets"] = [[0.0, 0.0]] * 4


def _set(table, key, value):
    def edit(d):
        d[table][key] = value

    return edit


def _odd_double_integrator(d):
    d["agents"].update(model="double_integrator", dim=3)


def _group_rank_one_B(d):
    d["agents"]["group"] = [{"name": "fast", "agents": [1, 2], "B": [[1.0, 1.0], [1.0, 1.0]]}]


def _sinusoidal_amplitudes(d):
    d["agents"].update(model="sinusoidal", amplitude=[1.0, 1.0, 1.0])


# (id, edit of the paper scenario, the table's words, more of the message)
SCENARIO_CASES = [
    ("formation-no-offsets", _formation, "[controller] offsets", "required for a formation"),
    ("offsets-consensus", _offsets_for_consensus, "[controller] offsets", "set for consensus"),
    ("task-edges-empty", _set("controller", "task_edges", []), "[controller] task_edges", "empty"),
    ("G-negative", _set("observer", "G", -1.0), "[observer] G = -1.0", "is not positive"),
    (
        "G-asymmetric",
        _set("observer", "G", [[1.0, 2.0], [0.0, 1.0]]),
        "[observer] G",
        "not symmetric",
    ),
    (
        "omega-unknown-agent",
        _set("observer", "omega", {"9": 1.0}),
        "[observer] omega",
        "names unknown agent '9'",
    ),
    (
        "omega-negative",
        _set("observer", "omega", {"1": -1.0}),
        "[observer] omega for agent 1",
        "is negative",
    ),
    ("theta-list", _set("observer", "theta", [1.0, 2.0]), "[observer] theta", "lists 2 values"),
    (
        "B-rank",
        _set("agents", "B", [[1.0, 1.0], [1.0, 1.0]]),
        "[agents] B",
        "not full column rank",
    ),
    ("dim-odd", _odd_double_integrator, "[agents] dim = 3", "is odd"),
    ("amplitude-single", _set("agents", "amplitude", 1.0), "[agents] amplitude", "is set"),
    ("amplitude-length", _sinusoidal_amplitudes, "[agents] amplitude", "lists 3 values"),
    ("group-B-rank", _group_rank_one_B, "[[agents.group]] 'fast'", "not full column rank"),
]


def check_words(message: str, table: str, words: str) -> None:
    assert table in message, f"{table!r} not in {message!r}"
    assert words in message, f"{words!r} not in {message!r}"
    assert not DOTTED.search(message), f"a dotted table name in {message!r}"
    assert "\n" not in message, message


@pytest.mark.parametrize(
    ("edit", "table", "words"),
    [case[1:] for case in SCENARIO_CASES],
    ids=[case[0] for case in SCENARIO_CASES],
)
def test_scenario_message_names_its_table(edit, table, words):
    scenario = khop.Scenario.from_dict(edited(edit))
    with pytest.raises(KhopInputError) as info:
        khop.build_system(scenario)
    check_words(str(info.value), table, words)


def _design(**kwargs):
    design_observer(pair_structure(PATH, 3), make_model("single_integrator", 2), **kwargs)


def _controller(**kwargs):
    make_controller(pair_structure(PATH, 3), "consensus", [[1, 3]], 2, **kwargs)


API_CASES = [
    ("margin-below-1", lambda: _design(margin=0.5), "[observer] margin = 0.5", "below 1"),
    ("margin-negative", lambda: _design(margin=-1.0), "[observer] margin = -1.0", "negative"),
    ("margin-nan", lambda: _design(margin=float("nan")), "[observer] margin", "NaN"),
    ("pi-word", lambda: _design(pi="big"), "[observer] pi = 'big'", "give 'auto'"),
    ("theta-not-number", lambda: _design(theta=[1, "x", 1, 1]), "[observer] theta", "not a number"),
    ("G-word", lambda: make_G("big", np.zeros((2, 2))), "[observer] G = 'big'", "give a number"),
    ("G-shape", lambda: make_G(np.eye(3), np.zeros((2, 2))), "[observer] G has shape", "(2, 2)"),
    (
        "G-condition",
        lambda: make_G(0.1, np.eye(2)),
        "[observer] G fails the condition",
        "G = g I passes",
    ),
    (
        "input-bound-negative",
        lambda: checked_bound("input_bound", -1.0, np.zeros(4, dtype=bool)),
        "[observer] input_bound = -1.0",
        "negative",
    ),
    (
        "input-rate-bound-length",
        lambda: checked_bound("input_rate_bound", [1.0, 2.0], np.zeros(4, dtype=bool)),
        "[observer] input_rate_bound",
        "lists 2 values for 4 agents",
    ),
    ("gain-negative", lambda: _controller(gain=-1.0), "[controller] gain = -1.0", "positive"),
    ("gain-table", lambda: _controller(gain={"position": 1.0}), "[controller] gain", "a table"),
    (
        "gain-position",
        lambda: flocking_gains({"position": 0}),
        "[controller] gain.position = 0",
        "not a positive number",
    ),
    (
        "gain-damping",
        lambda: flocking_gains({"damping": -1}),
        "[controller] gain.damping = -1",
        "not a non-negative number",
    ),
    (
        "gain-unknown-key",
        lambda: flocking_gains({"velocty": 1}),
        "unknown key [controller] gain.velocty",
        "did you mean 'velocity'",
    ),
    (
        "formation-offsets-shape",
        lambda: make_controller(
            pair_structure(PATH, 3), "formation", [[1, 3]], 2, offsets=np.zeros((1, 2))
        ),
        "[controller] offsets has shape (1, 2)",
        "expected (4, 2)",
    ),
    (
        "B-shape",
        lambda: make_model("single_integrator", 2, B=[[1.0], [0.0], [0.0]]),
        "[agents] B has shape (3, 1)",
        "for dim = 2",
    ),
    (
        "B-words",
        lambda: make_model("single_integrator", 2, B="x"),
        "[agents] B",
        "not a numeric matrix",
    ),
    ("dim-odd", lambda: make_model("double_integrator", 3), "[agents] dim = 3", "is odd"),
    ("dim-zero", lambda: make_model("linear", 0), "[agents] dim = 0", "not a positive integer"),
    ("A-missing", lambda: make_model("linear", 2), "[agents] A", "required for model"),
    (
        "A-shape",
        lambda: make_model("linear", 2, A=np.eye(3)),
        "[agents] A has shape (3, 3)",
        "expected (2, 2)",
    ),
    (
        "A-double",
        lambda: make_model("double_integrator", 2, A=np.eye(2)),
        "[agents] A",
        "whose A is fixed",
    ),
]


@pytest.mark.parametrize(
    ("call", "table", "words"), [case[1:] for case in API_CASES], ids=[c[0] for c in API_CASES]
)
def test_function_message_names_its_table(call, table, words):
    with pytest.raises(KhopInputError) as info:
        call()
    check_words(str(info.value), table, words)


@pytest.mark.parametrize(
    ("edit", "table", "words"),
    [
        (_formation, "[controller] offsets", "required for a formation"),
        (_set("observer", "G", -1.0), "[observer] G = -1.0", "is not positive"),
    ],
    ids=["formation-no-offsets", "G-negative"],
)
def test_cli_prints_the_table_on_one_line(tmp_path, edit, table, words):
    scenario = tmp_path / "bad.toml"
    scenario.write_text(tomli_w.dumps(edited(edit)), encoding="utf-8")
    out = tmp_path / "out"
    line = console_script_error(scenario, out)
    assert "bad.toml" in line, line
    check_words(line, table, words)
    assert not (out / "results.nc").exists()
