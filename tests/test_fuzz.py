"""Fuzz: every scenario either runs or is refused with one KhopInputError, nothing else.

Each example edits the paper's scenario (shortened to a few steps) in one to
three places, with values of every kind: right and wrong types, huge, tiny,
negative, NaN and infinity, strings, nested lists and tables, deletions.
"""

from __future__ import annotations

import copy
import math
import tomllib
import warnings

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import khop
from khop.errors import KhopInputError, KhopWarning
from khop.scenario.messages import _struct_fields
from khop.scenario.schema import ScenarioSpec
from khop.scenario.spec import example_text

PAPER = tomllib.loads(example_text("paper"))
PAPER["simulation"]["T"] = 0.02

DELETE = object()
KEYS = (
    [(None, key) for key in _struct_fields(ScenarioSpec)]
    + [
        (table, key)
        for table in ("network", "agents", "controller", "observer", "simulation")
        for key in _struct_fields(_struct_fields(ScenarioSpec)[table])
    ]
    + [(None, "simulaton"), ("observer", "omgea")]
)

NUMBERS = st.sampled_from(
    [0.0, -1.0, 0.5, 1.0, 2.5, 20.0, 1e-300, 1e300, 1e308, -1e308, math.nan, math.inf, -math.inf]
)
# Plausible values, so that many edits get past the parser into the maths.
MILD = st.one_of(
    st.floats(1e-3, 30.0),
    st.integers(1, 5),
    st.sampled_from([1e-3, 2e-3, 5e-4, 0.01, 1.0, 1.05]),
)
VALUES = st.one_of(
    MILD,
    MILD,
    MILD,
    st.just(DELETE),
    st.booleans(),
    st.integers(-3, 12),
    NUMBERS,
    st.text(max_size=6),
    st.sampled_from(["auto", "euler", "implicit", "khop", "predecessor", "linear", "flocking"]),
    st.lists(st.integers(-2, 5), max_size=3),
    st.lists(st.lists(st.one_of(st.integers(0, 5), NUMBERS), max_size=3), max_size=5),
    st.dictionaries(st.sampled_from(["1", "2", "7", "uniform", "position"]), NUMBERS, max_size=2),
)


def _apply(data: dict, table, key, value) -> None:
    target = data if table is None else data.setdefault(table, {})
    if not isinstance(target, dict):
        return
    if value is DELETE:
        target.pop(key, None)
    else:
        target[key] = value


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(edits=st.lists(st.tuples(st.sampled_from(KEYS), VALUES), min_size=1, max_size=3))
def test_every_scenario_runs_or_is_refused(edits, tmp_path_factory):
    data = copy.deepcopy(PAPER)
    for (table, key), value in edits:
        _apply(data, table, key, copy.deepcopy(value))
    out = tmp_path_factory.mktemp("fuzz") / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)
        try:
            scenario = khop.Scenario.from_dict(data)
            result = khop.simulate(scenario)
            written = result.save(out, figures=False)
        except KhopInputError as exc:
            assert str(exc) and "\n" not in str(exc), repr(exc)
            assert not out.exists(), f"a refused scenario wrote {out}"
            return
    assert written["summary"].exists() and written["results"].exists()


# Per key, values of the right kind in and around their valid ranges: these
# scenarios mostly parse, so they exercise the build, the design and the run.
PLAUSIBLE = {
    ("network", "k"): st.integers(1, 5),
    ("agents", "dim"): st.integers(1, 4),
    ("agents", "model"): st.sampled_from(
        ["single_integrator", "double_integrator", "linear", "sinusoidal", "saturated"]
    ),
    ("agents", "amplitude"): st.floats(0.0, 3.0),
    ("agents", "A"): st.sampled_from([[[0.0, 1.0], [0.0, 0.0]], [[1.0, 0.0], [0.0, -1.0]]]),
    ("controller", "type"): st.sampled_from(["consensus", "formation", "flocking"]),
    ("controller", "gain"): st.floats(0.05, 5.0),
    ("observer", "scheme"): st.sampled_from(["khop", "predecessor"]),
    ("observer", "G"): st.one_of(st.just("auto"), st.floats(0.01, 200.0)),
    ("observer", "omega"): st.one_of(st.just("auto"), st.floats(0.0, 50.0)),
    ("observer", "theta"): st.one_of(st.just("auto"), st.floats(0.0, 50.0)),
    ("observer", "pi"): st.one_of(st.just("auto"), st.floats(0.0, 50.0)),
    ("observer", "margin"): st.floats(0.9, 3.0),
    ("observer", "input_bound"): st.floats(0.0, 5.0),
    ("observer", "input_rate_bound"): st.floats(0.0, 5.0),
    ("observer", "xhat0"): st.floats(-10.0, 10.0),
    ("simulation", "dt"): st.sampled_from([5e-4, 1e-3, 2e-3, 5e-3, 0.02]),
    ("simulation", "method"): st.sampled_from(["euler", "implicit"]),
    ("simulation", "record_every"): st.integers(1, 30),
    ("simulation", "tolerance"): st.floats(1e-4, 1.0),
}


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    edits=st.lists(
        st.sampled_from(sorted(PLAUSIBLE, key=str)).flatmap(
            lambda k: st.tuples(st.just(k), PLAUSIBLE[k])
        ),
        min_size=1,
        max_size=4,
    )
)
def test_every_plausible_scenario_runs_or_is_refused(edits, tmp_path_factory):
    data = copy.deepcopy(PAPER)
    data["simulation"]["T"] = 0.04  # a whole number of every step above
    for (table, key), value in edits:
        _apply(data, table, key, value)
    out = tmp_path_factory.mktemp("fuzz") / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)
        try:
            result = khop.simulate(khop.Scenario.from_dict(data))
            written = result.save(out, figures=False)
        except KhopInputError as exc:
            assert str(exc) and "\n" not in str(exc), repr(exc)
            assert not out.exists(), f"a refused scenario wrote {out}"
            return
    assert written["summary"].exists()
