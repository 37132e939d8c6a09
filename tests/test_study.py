"""The step-size study: Euler's floor grows with dt, the implicit floor is exactly zero."""

from __future__ import annotations

import json

import numpy as np
import pytest

import khop
from khop.study import study_dt
from khop.summaries import recommended_steps


@pytest.fixture(scope="module")
def study():
    return study_dt(khop.builtin_scenario("paper"), dts=(5e-4, 1e-3, 2e-3, 0.02), T=2.5)


def rows(study, method):
    return [r for r in study.rows if r["method"] == method]


def test_euler_floor_is_proportional_to_dt(study):
    ok = [r for r in rows(study, "euler") if r["status"] == "ok"]
    floors = np.array([r["floor"] for r in ok])
    assert len(ok) == 3 and np.all(floors > 0)
    ratios = floors[1:] / floors[:-1]  # dt doubles each time
    assert np.all((ratios > 1.5) & (ratios < 3.0))
    assert 0.7 < study.slope("euler") < 1.5


def test_implicit_floor_is_exactly_zero(study):
    ok = [r for r in rows(study, "implicit") if r["status"] == "ok"]
    assert len(ok) == 4  # including the step Euler cannot take
    assert all(r["floor"] == 0.0 and r["input_floor"] == 0.0 for r in ok)
    assert study.slope("implicit") is None


def test_unstable_euler_step_is_skipped_with_the_reason(study):
    skipped = [r for r in rows(study, "euler") if r["status"] != "ok"]
    assert [r["dt"] for r in skipped] == [0.02]
    assert "explicit-Euler stability bound" in skipped[0]["status"]


def test_study_files(study, tmp_path):
    written = study.save(tmp_path)
    data = json.loads(written["json"].read_text())
    assert data["T"] == 2.5 and len(data["runs"]) == 8
    assert written["figure"].stat().st_size > 5000


def test_recommended_steps_respect_the_bounds():
    sc = khop.builtin_scenario("paper")
    report = khop.design_report(sc)
    rec = report["recommended_dt"]
    assert rec["euler"] <= 0.5 * report["euler_dt_max"]
    assert rec["euler"] <= sc.simulation.tolerance / (
        2.2 * max(a["theta"] for a in report["agents"])
    )
    assert rec["implicit"] <= 0.1 * report["plant_dt_max"]
    # The plant bound of consensus on the task graph: 2 / lambda_max(L_T).
    lap = np.array([[2, 0, -1, -1], [0, 1, 0, -1], [-1, 0, 1, 0], [-1, -1, 0, 2]])
    assert report["plant_dt_max"] == pytest.approx(2 / np.linalg.eigvalsh(lap)[-1])
    design = khop.build_system(sc).design
    assert recommended_steps(design, np.inf, 1e-2)["implicit"] is None


def test_cli_study_dt(tmp_path, capsys):
    from khop.cli import main

    out = tmp_path / "study"
    rc = main(["study", "dt", "--dt", "1e-3", "2e-3", "--T", "1.0", "--out", str(out), "--json"])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    assert {(r["method"], r["dt"]) for r in data["runs"]} == {
        ("euler", 1e-3),
        ("euler", 2e-3),
        ("implicit", 1e-3),
        ("implicit", 2e-3),
    }
    assert (out / "study_dt.png").is_file()


def test_cli_study_refuses_bad_steps(tmp_path, capsys):
    from khop.cli import main

    rc = main(["study", "dt", "--dt", "-0.001", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "positive" in err[0]
    assert not (tmp_path / "s" / "study_dt.json").exists()


def test_cli_takes_a_builtin_example_by_name(capsys):
    from khop.cli import main

    assert main(["analyze", "formation", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["scenario"] == "formation"
