"""A summary too large for its rows writes them to agents.csv beside it and stays small."""

from __future__ import annotations

import csv
import json

import pytest

import khop
from khop.results import files

jsonschema = pytest.importorskip("jsonschema")


@pytest.fixture(scope="module")
def short_run():
    return khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.5}))


def test_small_summary_keeps_its_rows(short_run, tmp_path):
    written = short_run.save(tmp_path / "run", figures=False)
    data = json.loads(written["summary"].read_text())
    assert len(data["agents"]) == 4 and "agents_file" not in data
    assert not (tmp_path / "run" / "agents.csv").exists()


def test_rows_beyond_the_budget_go_to_agents_csv(short_run, tmp_path, monkeypatch):
    rows = short_run.summary().to_dict()["agents"]
    # A budget below the four rows' size: they move out, as a large run's would.
    monkeypatch.setattr(files, "SUMMARY_MAX_BYTES", len(json.dumps(rows)) // 2)
    written = short_run.save(tmp_path / "run", figures=False)
    data = json.loads(written["summary"].read_text())
    assert data["agents"] == [] and data["agents_file"] == "agents.csv"
    jsonschema.validate(data, khop.results.contracts.summary_schema())
    with open(written["agents"], newline="") as f:
        table = list(csv.DictReader(f))
    assert [row["label"] for row in table] == [str(r["label"]) for r in rows]
    for row, want in zip(table, rows, strict=True):
        for key, value in want.items():
            cell = row[key]
            if value is None:
                assert cell == ""
            elif isinstance(value, (bool, dict, list)):
                assert json.loads(cell) == value
            elif isinstance(value, float):
                assert float(cell) == value  # every float back exactly
            else:
                assert cell == str(value)
