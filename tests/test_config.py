"""The config layer: frozen specs from TOML, one check per value, no numerics imported."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import tomllib

import pytest

import khop
from khop.errors import KhopInputError
from khop.scenario.schema import (
    CONTROLLER_NAMES,
    METHOD_NAMES,
    MODEL_NAMES,
    SCHEME_NAMES,
    json_schema,
)
from khop.scenario.spec import Scenario, builtin_scenario, example_names

PAPER = tomllib.loads(builtin_scenario("paper").text)


def edited(table: str | None, key: str, value) -> dict:
    data = copy.deepcopy(PAPER)
    (data if table is None else data.setdefault(table, {}))[key] = value
    return data


def test_config_layer_imports_no_numerics():
    """Loading every example and the schema pulls in neither numpy, scipy nor networkx."""
    code = (
        "import sys, khop.scenario.spec as c, khop.scenario.schema as s\n"
        "for name in c.example_names(): c.builtin_scenario(name)\n"
        "s.json_schema()\n"
        "print(sorted(m for m in ('numpy', 'scipy', 'networkx', 'matplotlib', 'xarray')"
        " if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_names_match_the_numeric_registries():
    from khop.control.controllers import CONTROLLERS
    from khop.control.dynamics import MODELS
    from khop.network.graph import SCHEMES
    from khop.stepping.methods import METHODS

    assert set(MODEL_NAMES) == set(MODELS)
    assert set(CONTROLLER_NAMES) == set(CONTROLLERS)
    assert set(SCHEME_NAMES) == set(SCHEMES)
    assert set(METHOD_NAMES) == set(METHODS)


def test_specs_are_frozen():
    sc = builtin_scenario("paper")
    with pytest.raises(AttributeError):
        sc.network.k = 5
    with pytest.raises(AttributeError):
        sc.simulation.dt = 1.0
    assert isinstance(sc.network.edges, tuple) and isinstance(sc.network.edges[0], tuple)


@pytest.mark.parametrize(
    ("table", "key", "value", "starts"),
    [
        ("network", "k", 2.5, "[network] k = 2.5 is not an integer"),
        ("network", "k", 1, "[network] k = 1 must be >= 2"),
        ("observer", "margin", 0.5, "[observer] margin = 0.5 must be >= 1"),
        ("observer", "input_bound", -1.0, "[observer] input_bound = -1.0 must be >= 0"),
        ("simulation", "dt", "fast", "[simulation] dt = 'fast' is not a number"),
        ("agents", "dim", 0, "[agents] dim = 0 must be >= 1"),
        ("agents", "x0", [[0.0, 0.0]] * 3, "[agents] x0 has shape (3, 2), expected (4, 2)"),
        ("observer", "G", [[1.0, 0.0]], "[observer] G has shape (1, 2), expected (2, 2)"),
        ("simulation", "method", "eulr", "[simulation] method = 'eulr' (did you mean 'euler'?)"),
        ("observer", "theta", {"2": "big"}, "[observer] theta has an entry that is not a number"),
        (None, "seed", -1, "seed = -1 must be >= 0"),
    ],
)
def test_each_value_is_refused_once_with_its_table_and_key(table, key, value, starts):
    with pytest.raises(KhopInputError) as err:
        Scenario.from_dict(edited(table, key, value))
    assert str(err.value).startswith(starts), str(err.value)


def test_margin_below_one_is_refused_by_the_parser_not_the_design():
    """The parser and the design used to disagree: margin = 0.5 passed one, failed the other."""
    with pytest.raises(KhopInputError, match=r"^\[observer\] margin"):
        Scenario.from_dict(edited("observer", "margin", 0.5))
    assert Scenario.from_dict(edited("observer", "margin", 1.0)).observer.margin == 1.0


def test_missing_required_key_names_it():
    data = copy.deepcopy(PAPER)
    del data["network"]["k"]
    with pytest.raises(KhopInputError, match=r"^\[network\] k is missing"):
        Scenario.from_dict(data)
    data = copy.deepcopy(PAPER)
    del data["controller"]["task_edges"]
    with pytest.raises(KhopInputError, match=r"^\[controller\] give the task graph one way"):
        Scenario.from_dict(data)


def test_network_labels_in_order_of_first_appearance():
    data = edited("network", "edges", [[3, 1], [1, 2], [2, 4]])
    assert Scenario.from_dict(data).network.labels == (3, 1, 2, 4)


def test_replace_goes_through_the_same_checks():
    sc = builtin_scenario("paper")
    assert sc.replace(simulation={"dt": 5e-4}).simulation.dt == 5e-4
    with pytest.raises(KhopInputError, match=r"\[simulation\] dt = -1"):
        sc.replace(simulation={"dt": -1})


def test_json_schema_describes_every_key_of_the_examples():
    schema = json_schema()
    defs = schema["$defs"]
    top = defs["ScenarioSpec"]["properties"]
    assert set(defs["SimulationSpec"]["properties"]["method"]["enum"]) == set(METHOD_NAMES)
    assert defs["NetworkSpec"]["properties"]["k"]["minimum"] == 2
    for name in example_names():
        data = tomllib.loads(builtin_scenario(name).text)
        assert set(data) <= set(top)
        for table, values in data.items():
            if isinstance(values, dict):
                ref = top[table]["$ref"].rsplit("/", 1)[-1]
                assert set(values) <= set(defs[ref]["properties"]), (name, table)
    for spec in defs.values():  # every field says what it is
        for key, prop in spec.get("properties", {}).items():
            assert "description" in prop or "$ref" in prop, (spec["title"], key)


def test_cli_schema_prints_the_json_schema(capsys):
    from khop.cli.main import main

    assert main(["schema"]) == 0
    assert json.loads(capsys.readouterr().out) == json_schema()


def test_lazy_package_exports_resolve():
    for name in khop.__all__:
        assert getattr(khop, name) is not None
    with pytest.raises(AttributeError):
        khop.no_such_name  # noqa: B018


def _refused(call) -> bool:
    try:
        call()
    except KhopInputError:
        return True
    return False


def test_the_config_and_the_numeric_layer_apply_one_rule():
    """Where a numeric function also guards a value for direct API use, its rule is the
    config's: both refuse and both accept on each side of the boundary."""
    from khop.control.design import design_observer
    from khop.control.dynamics import make_model
    from khop.network.graph import Network, pair_structure

    path = Network.from_edges([[1, 2], [2, 3], [3, 4]])
    model = make_model("single_integrator", 2)
    structure = pair_structure(path, 3)
    cases = [
        ("network", "k", 1, lambda: pair_structure(path, 1)),
        ("network", "k", 2, lambda: pair_structure(path, 2)),
        (
            "observer",
            "margin",
            0.999,
            lambda: design_observer(structure, model, 20.0, margin=0.999),
        ),  # noqa: E501
        ("observer", "margin", 1.0, lambda: design_observer(structure, model, 20.0, margin=1.0)),
        ("agents", "dim", 0, lambda: make_model("single_integrator", 0)),
        ("agents", "dim", 1, lambda: make_model("single_integrator", 1)),
    ]
    for table, key, value, numeric in cases:
        data = edited(table, key, value)
        if key == "dim":
            data["agents"]["x0"] = {"uniform": [-1.0, 1.0]}

        def config(data=data):
            return Scenario.from_dict(data)

        assert _refused(config) == _refused(numeric), (table, key, value)
