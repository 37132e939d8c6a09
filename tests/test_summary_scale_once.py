"""A run's summary is computed once per save and shared; its rows are written as made.

``save()`` (and ``khop run``, which saves, prints the table and passes the
result on) computes the summary once and the design report once; the rows
it writes are those made with the summary, equal to what ``to_dict()`` gives,
so that no one has to copy 10^5 rows through JSON to write them.
"""

from __future__ import annotations

import dataclasses
import json
import warnings

import pytest

import khop
from khop.cli.main import main
from khop.results import run_summary as run_summary_module
from khop.results import summaries
from khop.results.result import SimulationResult


def _counting(monkeypatch, module, name: str) -> list:
    calls = []
    original = getattr(module, name)

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, counted)
    return calls


@pytest.fixture(scope="module")
def short_run():
    return khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.5}))


def test_save_computes_the_summary_and_the_design_once(monkeypatch, tmp_path):
    summary_calls = _counting(monkeypatch, run_summary_module, "summary_and_rows")
    design_calls = _counting(monkeypatch, summaries, "design_report")
    result = khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.5}))
    result.save(tmp_path / "run", figures=False)
    assert (len(summary_calls), len(design_calls)) == (1, 1)
    result.summary()
    result.save(tmp_path / "again", figures=False)  # the summary is the result's, kept
    assert len(summary_calls) == 1
    # The second save converts the kept summary (its rows were handed over): the same file.
    first, again = (tmp_path / d / "summary.json" for d in ("run", "again"))
    assert first.read_text() == again.read_text()


def test_khop_run_computes_the_summary_once(monkeypatch, tmp_path, capsys):
    calls = _counting(monkeypatch, run_summary_module, "summary_and_rows")
    scenario = tmp_path / "short.toml"
    text = khop.builtin_scenario("paper").replace(simulation={"T": 0.3}).text
    scenario.write_text(text)
    assert main(["run", str(scenario), "--out", str(tmp_path / "out"), "--no-figures"]) == 0
    assert len(calls) == 1  # saved, then printed from the same summary
    assert "paper-consensus" in capsys.readouterr().out


def _variants(short_run):
    """The short run, an incomplete one, one with a modelled channel, one centralised."""
    yield SimulationResult(short_run.system, short_run.trajectory)  # its own, fresh cache
    tr = short_run.trajectory
    kept = len(tr.t) // 2
    per_sample = ("t", "x", "u", "xhat", "uhat", "state_error", "input_error")
    per_sample += ("objective_error", "state_scale", "input_scale")
    cut = {name: getattr(tr, name)[:kept] for name in per_sample if getattr(tr, name) is not None}
    stopped = dataclasses.replace(tr, **cut, complete=False, steps=kept, steps_total=tr.steps)
    yield SimulationResult(short_run.system, stopped)
    paper = khop.builtin_scenario("paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield khop.simulate(paper.replace(simulation={"T": 0.3}, communication={"loss": 0.2}))
        yield khop.simulate(paper.replace(simulation={"T": 0.3, "method": "implicit"}),
                            centralised=True)  # fmt: skip


def test_the_rows_written_are_to_dicts(short_run):
    for result in _variants(short_run):
        summary = result.summary()
        assert result._cache["summary_rows"] is not None  # made with the summary
        document = result._summary_document()
        assert "summary_rows" not in result._cache  # handed over, not kept
        assert result._summary_document() == document == summary.to_dict()
        assert list(document) == list(summary.to_dict())  # the keys in the JSON's order
        assert [list(row) for row in document["agents"]] == [
            list(row) for row in summary.to_dict()["agents"]
        ]
        # Every float to the bit, the text as written.
        assert json.dumps(document) == json.dumps(summary.to_dict())


def test_a_nan_where_null_is_not_allowed_is_refused_at_save(short_run, tmp_path):
    import msgspec

    tr = short_run.trajectory
    errors = tr.state_error.copy()
    errors[-1, 0] = float("nan")  # a bug upstream: the writer must refuse it, as before
    broken = SimulationResult(short_run.system, dataclasses.replace(tr, state_error=errors))
    final = broken.summary().agents[0].state_error_final
    assert final != final  # held as computed, refused only where it is written
    with pytest.raises(msgspec.ValidationError, match=r"\$\.agents\[0\]\.state_error_"):
        broken.save(tmp_path / "run", figures=False)


def test_the_design_rows_equal_each_agent(short_run):
    system = short_run.system
    full = khop.design_report(system)
    for label, row in zip(system.network.labels, full.agents, strict=True):
        (one,) = khop.design_report(system, agents=[label]).agents
        assert one == row
    d = system.design
    for i, row in enumerate(full.agents):
        assert row.label == system.network.labels[i]
        assert row.estimators == int(d.block_size[i])
        assert row.theta == float(d.theta[i]) and row.M_eigmin == summaries.number(d.eig_min[i])
        assert row.input_bound == summaries.number(d.input_bound[i])
