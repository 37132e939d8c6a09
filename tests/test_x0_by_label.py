"""``x0`` and ``offsets`` given by label: the same scenario as rows in agent order.

The oracle is the row form itself: a table by label, in any key order, must
give the rows of ``nodes`` order exactly, and so the same run float for float.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import khop
from khop.errors import KhopInputError
from khop.scenario.spec import parse_scenario

BASE = """
name = "by-label"
[network]
nodes = ["b", "a", "c", "d"]
edges = [["a", "b"], ["b", "c"], ["c", "d"]]
k = 3
[agents]
{agents}
[controller]
task_edges = [["a", "d"], ["b", "d"]]
{controller}
[simulation]
T = 0.2
dt = 1e-3
"""
ROWS = {"b": [1.0, 2.0], "a": [3.0, -4.0], "c": [5.5, 6.0], "d": [-7.0, 8.0]}
NODES = ["b", "a", "c", "d"]


def _toml_table(rows: dict) -> str:
    return "{ " + ", ".join(f'"{k}" = {json.dumps(v)}' for k, v in rows.items()) + " }"


def _scenario(agents: str = "", controller: str = ""):
    return parse_scenario(BASE.format(agents=agents, controller=controller))


def test_x0_by_label_is_x0_by_rows_in_nodes_order():
    keys = list(ROWS)
    random.Random(1).shuffle(keys)
    by_label = _scenario(f"x0 = {_toml_table({k: ROWS[k] for k in keys})}")
    by_rows = _scenario(f"x0 = {json.dumps([ROWS[k] for k in NODES])}")
    assert by_label.agents.x0 == by_rows.agents.x0
    a, b = khop.simulate(by_label), khop.simulate(by_rows)
    assert np.array_equal(a.trajectory.x, b.trajectory.x)
    assert np.array_equal(a.trajectory.xhat, b.trajectory.xhat)


@settings(max_examples=25, deadline=None)
@given(st.permutations(NODES), st.lists(st.floats(-50, 50), min_size=8, max_size=8))
def test_any_key_order_gives_the_rows_of_the_agents(order, numbers):
    rows = {lab: numbers[2 * i : 2 * i + 2] for i, lab in enumerate(NODES)}
    sc = _scenario(f"x0 = {_toml_table({k: rows[k] for k in order})}")
    assert sc.agents.x0 == tuple(tuple(rows[lab]) for lab in NODES)


def test_integer_labels_are_text_keys():
    text = """
name = "ints"
[network]
generator = { type = "ring", n = 5 }
k = 2
[agents]
x0 = { 3 = [3, 0], "0" = [0, 0], 4 = [4, 0], 1 = [1, 0], 2 = [2, 0] }
[controller]
task_edges = [[0, 2]]
[simulation]
T = 0.1
dt = 1e-3
"""
    sc = parse_scenario(text)
    assert sc.agents.x0 == tuple((float(i), 0.0) for i in range(5))


def test_from_dict_takes_integer_keys():
    rows = {2: [2.0, 1.0], 0: [0.0, 1.0], 1: [1.0, 1.0], 3: [3.0, 1.0]}
    sc = khop.Scenario.from_dict(
        {
            "name": "ints",
            "network": {"generator": {"type": "path", "n": 4}, "k": 2},
            "agents": {"x0": rows},
            "controller": {"task_edges": [[0, 2]]},
            "simulation": {"T": 0.1, "dt": 1e-3},
        }
    )
    assert sc.agents.x0 == tuple(tuple(rows[i]) for i in range(4))


def test_offsets_by_label_are_offsets_by_rows():
    formation = 'type = "formation"'
    by_label = _scenario(controller=f"{formation}\noffsets = {_toml_table(ROWS)}")
    by_rows = _scenario(controller=f"{formation}\noffsets = {json.dumps([ROWS[k] for k in NODES])}")
    assert by_label.controller.offsets == by_rows.controller.offsets


def test_uniform_stays_the_keyword():
    sc = _scenario("x0 = { uniform = [-1.0, 1.0] }")
    assert sc.agents.x0.uniform == (-1.0, 1.0)


@pytest.mark.parametrize(
    ("x0", "words"),
    [
        ({"b": [1, 2], "a": [3, 4], "c": [5, 6]}, ["[agents] x0", "no row", "'d'"]),
        ({**ROWS, "e": [1, 1]}, ["[agents] x0", "'e'", "not an agent"]),
        ({"unifrm": [1, 2]}, ["'unifrm'", "did you mean 'uniform'"]),
        ({**ROWS, "uniform": [1, 2]}, ["[agents] x0", "mixes 'uniform'"]),
        ({**ROWS, "b": "near"}, ["[agents] x0.b", "not a list of numbers"]),
        ({**ROWS, "b": [1.0]}, ["[agents] x0", "one row of 2 numbers"]),
    ],
)
def test_a_bad_table_by_label_gets_one_line_naming_it(x0, words):
    with pytest.raises(KhopInputError) as info:
        _scenario(f"x0 = {_toml_table(x0) if isinstance(x0, dict) else x0}")
    message = str(info.value)
    assert "\n" not in message
    for word in words:
        assert word in message, message


def test_by_label_with_a_largest_component_is_refused():
    text = """
name = "largest"
[network]
generator = { type = "random_geometric", n = 3, mean_degree = 2, component = "largest" }
k = 2
[agents]
x0 = { 0 = [0, 0], 1 = [1, 0], 2 = [2, 0] }
[controller]
task = { type = "hops", hops = [2], per_agent = 1 }
"""
    with pytest.raises(KhopInputError, match="by label.*renumbered"):
        parse_scenario(text)


def test_the_json_schema_admits_a_table_by_label():
    jsonschema = pytest.importorskip("jsonschema")
    import tomllib

    data = tomllib.loads(BASE.format(agents=f"x0 = {_toml_table(ROWS)}", controller=""))
    jsonschema.validate(data, khop.json_schema())


def test_the_cli_says_an_unknown_label_in_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    bad = _toml_table({**ROWS, "zz": [0, 0]})
    path.write_text(BASE.format(agents=f"x0 = {bad}", controller=""))
    proc = subprocess.run(
        [sys.executable, "-m", "khop", "run", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "'zz'" in lines[0] and "[agents] x0" in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()
