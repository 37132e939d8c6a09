"""The JSON contracts: real outputs validate against the emitted schemas, which can fail.

``summary.json`` of real ``khop run`` processes (the local, agents and MPI
engines) and ``compare.json`` of ``khop compare`` are validated with
``jsonschema`` against :func:`khop.results.contracts.summary_schema` and
:func:`khop.studies.contracts.compare_schema`; documents with a wrong type or
a missing key are refused; a written summary decodes to the in-memory one.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import msgspec
import pytest

jsonschema = pytest.importorskip("jsonschema")

import khop  # noqa: E402
from khop.results.contract_base import Distribution, contract_schema, from_plain, plain  # noqa: E402
from khop.results.contracts import (  # noqa: E402
    VERDICT_NAMES,
    RunSummary,
    summary_schema,
)
from khop.results.engine_contracts import EngineInfo  # noqa: E402
from khop.results.files import write_json  # noqa: E402
from khop.results.report_contracts import AnalysisReport, DesignReport  # noqa: E402
from khop.results.result import SimulationResult  # noqa: E402
from khop.studies.contracts import ComparisonReport, GainMax, compare_schema  # noqa: E402

PYTHON = sys.executable
#: Seconds a real run may take on a loaded machine (MPI starts two processes).
RUN_TIMEOUT = 300


def _khop(*args, cwd) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [PYTHON, "-m", "khop", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT,
    )
    assert done.returncode == 0, done.stderr
    return done


@pytest.fixture(scope="module")
def short_file(tmp_path_factory):
    """``khop example paper`` with ``T`` shortened to 0.5 s."""
    folder = tmp_path_factory.mktemp("contracts")
    text = _khop("example", "paper", cwd=folder).stdout
    assert "T = 15.0" in text
    path = folder / "short.toml"
    path.write_text(text.replace("T = 15.0", "T = 0.5"))
    return path


def _validator(schema: dict):
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def _run(short_file, engine: str) -> dict:
    out = short_file.parent / f"run-{engine}"
    extra = {"local": [], "agents": ["--engine", "agents"], "mpi": ["--ranks", "2"]}[engine]
    _khop("run", short_file, "--out", out, "--no-figures", "--quiet", *extra, cwd=short_file.parent)
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("engine", ["local", "agents", "mpi"])
def test_summary_json_of_every_engine_validates(short_file, engine):
    if engine == "mpi":
        pytest.importorskip("mpi4py")
        pytest.importorskip("pymetis")
    doc = _run(short_file, engine)
    _validator(summary_schema()).validate(doc)
    assert doc["engine"]["name"] == engine and doc["complete"] is True
    assert len(doc["agents"]) == 4 and "T_scenario" not in doc
    # Decoding is lossless: the typed summary writes back the same document, key for key.
    typed = msgspec.json.decode(json.dumps(doc), type=RunSummary)
    assert json.dumps(typed.to_dict()) == json.dumps(doc)


def test_compare_json_validates(short_file):
    out = short_file.parent / "compare"
    _khop("compare", short_file, "--out", out, "--quiet", cwd=short_file.parent)
    doc = json.loads((out / "compare.json").read_text())
    _validator(compare_schema()).validate(doc)
    assert list(doc["schemes"]) == ["khop", "predecessor", "centralised"]
    typed = msgspec.json.decode(json.dumps(doc), type=ComparisonReport)
    assert json.dumps(typed.to_dict()) == json.dumps(doc)


# ------------------------------------------------------------ the check can fail
@pytest.fixture(scope="module")
def paper_run():
    return khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.5}))


@pytest.mark.parametrize(
    ("path", "value"),
    [
        (("steps",), "400"),  # a string, not an integer
        (("agents", 0, "state_verdict"), "maybe"),  # not a verdict
        (("agents", 1, "Tx_bound"), None),  # null is allowed: this one validates
        (("engine", "name"), "cloud"),
        (("modelled",), {"communication": {"seed": 0}, "disturbance": "all"}),
    ],
)
def test_the_summary_schema_refuses_a_wrong_type(paper_run, path, value):
    doc = paper_run.summary().to_dict()
    validator = _validator(summary_schema())
    validator.validate(doc)
    *parents, last = path
    target = doc
    for key in parents:
        target = target[key]
    target[last] = value
    if value is None:
        validator.validate(doc)
    else:
        with pytest.raises(jsonschema.ValidationError):
            validator.validate(doc)


@pytest.mark.parametrize("missing", ["objective_error_final", "engine", "agents"])
def test_the_summary_schema_refuses_a_missing_key(paper_run, missing):
    doc = paper_run.summary().to_dict()
    del doc[missing]
    with pytest.raises(jsonschema.ValidationError, match=missing):
        _validator(summary_schema()).validate(doc)
    row = paper_run.summary().to_dict()
    del row["agents"][2]["input_verdict"]
    with pytest.raises(jsonschema.ValidationError, match="input_verdict"):
        _validator(summary_schema()).validate(row)


def test_the_compare_schema_refuses_a_wrong_type_or_missing_key(short_file):
    comparison = khop.compare(khop.load_scenario(short_file))
    doc = comparison.to_dict().to_dict()
    validator = _validator(compare_schema())
    validator.validate(doc)
    wrong = comparison.to_dict().to_dict()
    wrong["schemes"]["khop"]["estimates_total"] = 6.5
    with pytest.raises(jsonschema.ValidationError):
        validator.validate(wrong)
    del doc["schemes"]["centralised"]["agents"][0]["sends"]
    with pytest.raises(jsonschema.ValidationError, match="sends"):
        validator.validate(doc)


# ------------------------------------------------------------------ round trips
def test_a_written_summary_decodes_to_the_in_memory_one(paper_run, tmp_path):
    written = paper_run.save(tmp_path / "run", figures=False)
    text = written["summary"].read_text()
    decoded = msgspec.json.decode(text, type=RunSummary)
    assert decoded == paper_run.summary()  # every float to the bit
    assert json.loads(text) == paper_run.summary().to_dict()


def test_an_incomplete_run_says_its_planned_T(paper_run):
    tr = paper_run.trajectory
    kept = 20
    per_sample = ("t", "x", "u", "xhat", "uhat", "state_error", "input_error")
    per_sample += ("objective_error", "state_scale", "input_scale")
    cut = {name: getattr(tr, name)[:kept] for name in per_sample if getattr(tr, name) is not None}
    stopped = dataclasses.replace(tr, **cut, complete=False, steps=190, steps_total=tr.steps)
    summary = SimulationResult(paper_run.system, stopped).summary()
    _validator(summary_schema()).validate(summary.to_dict())
    assert summary.T == float(tr.t[kept - 1]) and summary["T_scenario"] == 0.5
    assert summary.keys()[-2:] == ["T_scenario", "engine"]
    assert msgspec.json.decode(msgspec.json.encode(summary), type=RunSummary) == summary


@pytest.mark.parametrize("report", [khop.design_report, khop.analyze_report])
def test_the_design_and_analysis_reports_validate_and_round_trip(report):
    kind = DesignReport if report is khop.design_report else AnalysisReport
    typed = report(khop.builtin_scenario("formation"))
    assert isinstance(typed, kind)
    doc = typed.to_dict()
    _validator(contract_schema(kind, kind.__name__)).validate(doc)
    assert msgspec.json.decode(json.dumps(doc), type=kind) == typed
    broken = typed.to_dict()
    broken["agents"][0]["label"] = [1]  # a label is an integer or a string
    with pytest.raises(jsonschema.ValidationError):
        _validator(contract_schema(kind, kind.__name__)).validate(broken)


# ------------------------------------------------------------------ the objects
def test_dict_and_attribute_reading_agree(paper_run):
    summary = paper_run.summary()
    assert summary is paper_run.summary()  # computed once, frozen
    with pytest.raises(AttributeError):
        summary.T = 1.0
    first = summary["agents"][0]
    assert isinstance(first, dict) and first["label"] == summary.agents[0].label == 1
    assert summary["warnings"] == list(summary.warnings)
    setup = sum(seconds for _, seconds in paper_run.system.setup_seconds)  # build_system's
    assert summary["engine"] == {"name": "local", "setup_s": setup}
    assert summary.engine.name == "local"
    assert summary.keys() == list(json.loads(json.dumps(summary.to_dict())))
    assert dict(summary.items()) == summary.to_dict()
    assert "T_scenario" not in summary and summary.get("T_scenario", "absent") == "absent"
    with pytest.raises(KeyError):
        summary["T_scenario"]
    assert khop.analyze_report(khop.builtin_scenario("paper"))["agents"][0]["khop"] == [3, 4]


def test_reprs_are_short_and_the_html_a_table(paper_run):
    summary = paper_run.summary()
    assert len(repr(summary)) < 200 and "agents=<4 rows>" in repr(summary)
    page = summary._repr_html_()
    assert page.count("<tr>") == 1 + 4 and "paper-consensus" in page


def test_nan_is_null_where_allowed_and_refused_elsewhere(tmp_path):
    spread = Distribution(min=float("nan"), median=None, max=float("inf"))
    assert spread.to_dict() == {"min": None, "median": None, "max": None}
    assert spread["min"] is None and plain(float("nan")) is None
    with pytest.raises(msgspec.ValidationError, match=r"\$\.theta"):
        GainMax(omega=1.0, theta=float("nan"), pi=1.0).to_dict()
    # The writer refuses NaN in any JSON, as before the contracts.
    with pytest.raises(ValueError, match="JSON compliant"):
        write_json(tmp_path / "x.json", {"x": float("nan")})


def test_an_engine_key_the_contract_lacks_is_refused():
    assert from_plain({"name": "mpi", "ranks": 2}, EngineInfo).ranks == 2
    with pytest.raises(msgspec.ValidationError, match="colour"):
        from_plain({"name": "local", "colour": "red"}, EngineInfo)


def test_every_field_is_described_and_the_verdicts_agree():
    from khop.results.metrics import VERDICTS

    assert VERDICT_NAMES == VERDICTS
    for schema in (summary_schema(), compare_schema()):
        assert schema["$schema"].endswith("2020-12/schema") and schema["title"].startswith("khop")
        for name, definition in schema["$defs"].items():
            assert definition.get("description"), name
            for field, spec in definition["properties"].items():
                assert spec.get("description"), f"{name}.{field}"


def test_the_contracts_import_no_numerics():
    code = (
        "import sys; from khop.results.contracts import summary_schema; "
        "from khop.studies.contracts import compare_schema; summary_schema(); compare_schema(); "
        "bad = sorted({'numpy', 'scipy', 'xarray', 'matplotlib'} & set(sys.modules)); "
        "assert not bad, bad"
    )
    subprocess.run([PYTHON, "-c", code], check=True)
