"""The step-size study: Euler's floor grows with dt, the implicit floor is exactly zero."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import khop
from khop.control.stability import recommended_steps
from khop.results.metrics import FLOOR_FACTOR
from khop.studies.dt import DtStudy, study_dt


@pytest.fixture(scope="module")
def study():
    return study_dt(khop.builtin_scenario("paper"), dts=(2.5e-4, 5e-4, 1e-3, 2e-3, 0.02), T=2.5)


def rows(study, method):
    return [r for r in study.rows if r["method"] == method]


def test_euler_floor_is_proportional_to_dt(study):
    ok = [r for r in rows(study, "euler") if r["status"] == "ok"]
    floors = np.array([r["floor"] for r in ok])
    assert len(ok) == 4 and np.all(floors > 0)
    ratios = floors[1:] / floors[:-1]  # dt doubles each time
    assert np.all((ratios > 1.5) & (ratios < 3.0))
    assert 0.7 < study.slope("euler") < 1.5


def test_implicit_floor_is_exactly_zero(study):
    ok = [r for r in rows(study, "implicit") if r["status"] == "ok"]
    assert len(ok) == 5  # including the step Euler cannot take
    assert all(r["floor"] == 0.0 and r["input_floor"] == 0.0 for r in ok)
    assert study.slope("implicit") is None


def test_unstable_euler_step_is_skipped_with_the_reason(study):
    skipped = [r for r in rows(study, "euler") if r["status"] != "ok"]
    assert [r["dt"] for r in skipped] == [0.02]
    assert "explicit-Euler stability bound" in skipped[0]["status"]


def test_study_files(study, tmp_path):
    written = study.save(tmp_path)
    data = json.loads(written["json"].read_text())
    assert data["T"] == 2.5 and len(data["runs"]) == 10
    assert written["figure"].stat().st_size > 5000


def _dt_row(method, dt, floor, input_floor=None, status="ok"):
    return {
        "method": method, "dt": dt, "steps": 100, "floor": floor, "floor_relative": floor,
        "input_floor": floor if input_floor is None else input_floor, "wall_time": 0.1,
        "objective_error_final": 0.5, "status": status,
    }  # fmt: skip


def test_no_dt_slope_is_fitted_on_fewer_than_four_runs(capsys):
    """floor = 3 dt: three runs give no slope, four give exactly 1; the table says which."""
    from khop.cli.terminal import print_study_table

    paper = khop.builtin_scenario("paper")  # tolerance 1e-2
    three = tuple(_dt_row("euler", dt, 3 * dt) for dt in (1e-4, 1e-3, 2e-3))
    three += (_dt_row("implicit", 1e-3, 0.0), _dt_row("euler", 0.02, None, status="unstable"))
    study = DtStudy(paper, 1.0, three)
    assert study.slope("euler") is None and len(study.slope_points("euler")) == 3
    four = DtStudy(paper, 1.0, (*three, _dt_row("euler", 1e-2, 3e-2)))
    assert four.slope("euler") == pytest.approx(1.0, abs=1e-12)
    print_study_table(study)
    out = capsys.readouterr().out
    assert "euler: too few runs to fit a slope (3; at least 4)" in out
    assert "implicit: floor exactly 0 at every step" in out and "grows as" not in out
    print_study_table(four)
    assert "euler: floor grows as dt^1.00 (fitted on 4 runs)" in capsys.readouterr().out


def test_each_dt_row_notes_where_its_floors_sit_against_the_tolerance():
    study = DtStudy(khop.builtin_scenario("paper"), 1.0, ())  # tolerance 1e-2
    assert [
        study.note(r)
        for r in (
            _dt_row("implicit", 1e-3, 0.0),
            _dt_row("euler", 1e-4, 3e-4),
            _dt_row("euler", 1e-3, 3e-3, input_floor=0.05),
            _dt_row("euler", 5e-3, 0.01, input_floor=0.2),
            _dt_row("euler", 0.02, None, status="dt = 0.02 is above the bound"),
        )
    ] == [
        "floors exactly 0",
        "floors below the tolerance 0.01",
        "input floor at or above the tolerance 0.01",
        "both floors at or above the tolerance 0.01",
        "dt = 0.02 is above the bound",
    ]


def test_recommended_steps_respect_the_bounds():
    sc = khop.builtin_scenario("paper")
    report = khop.design_report(sc)
    rec = report["recommended_dt"]
    assert rec["euler"] <= 0.5 * report["euler_dt_max"]
    assert rec["implicit"] <= 0.1 * report["plant_dt_max"]
    # The plant bound of consensus on the task graph: 2 / lambda_max(L_T).
    lap = np.array([[2, 0, -1, -1], [0, 1, 0, -1], [-1, 0, 1, 0], [-1, -1, 0, 2]])
    assert report["plant_dt_max"] == pytest.approx(2 / np.linalg.eigvalsh(lap)[-1])
    design = khop.build_system(sc).design
    assert recommended_steps(design, np.inf, 1e-2, FLOOR_FACTOR)["implicit"] is None


def test_cli_study_dt(tmp_path, capsys):
    from khop.cli.main import main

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
    assert data["complete"] is True and (data["points"], data["points_total"]) == (4, 4)
    # A report like the sweeps': the dt table, one row per run, and the figure inside.
    assert data["written"]["report"] == str(out / "report.html")
    page = (out / "report.html").read_text()
    assert "khop study dt: paper-consensus" in page and "Incomplete" not in page
    runs = page.split("<h2>Runs</h2>", 1)[1].split("<h2>Figure</h2>", 1)[0]
    assert "floor / max |x|" in runs and runs.count("<tr>") == 1 + 4
    assert "data:image/png" in page
    # The table as CSV: the JSON's runs, line for line.
    with open(out / "study_dt.csv", newline="") as table:
        lines = list(csv.DictReader(table))
    assert [(r["method"], float(r["dt"])) for r in lines] == [
        (r["method"], r["dt"]) for r in data["runs"]
    ]


def test_cli_study_refuses_bad_steps(tmp_path, capsys):
    from khop.cli.main import main

    rc = main(["study", "dt", "--dt", "-0.001", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "positive" in err[0]
    assert not (tmp_path / "s" / "study_dt.json").exists()


def test_cli_takes_a_builtin_example_by_name(capsys):
    from khop.cli.main import main

    assert main(["analyze", "formation", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["scenario"] == "formation"


def _random_scenarios():
    """Scenarios outside the set FLOOR_FACTOR was fitted on (examples, Watts-Strogatz n=16)."""
    import networkx as nx

    rng = np.random.default_rng(42)
    cases = []
    for name, graph, k, dim, scheme in (
        ("geometric", nx.random_geometric_graph(14, 0.45, seed=5), 3, 2, "khop"),
        ("ring k=4", nx.cycle_graph(10), 4, 1, "khop"),
        ("3-D tree", nx.random_labeled_tree(9, seed=2), 3, 3, "khop"),
        ("predecessor", nx.cycle_graph(8), 3, 2, "predecessor"),
    ):
        assert nx.is_connected(graph), name
        dist = dict(nx.all_pairs_shortest_path_length(graph))
        task = [(i, j) for i in graph for j in graph if i < j and 2 <= dist[i][j] <= k]
        cases.append(
            khop.Scenario.from_graph(
                graph,
                k=k,
                task_edges=task[:12],
                x0=rng.uniform(-3, 3, (graph.number_of_nodes(), dim)),
                observer={"scheme": scheme},
                name=name.replace(" ", "-").replace("=", ""),
            )
        )
    return cases


@pytest.mark.parametrize("scenario", _random_scenarios(), ids=lambda sc: sc.name)
def test_recommended_euler_step_keeps_the_floors_under_the_tolerance(scenario):
    """The state half of recommended_dt['euler']'s promise, on graphs it was not fitted on.

    The floor is measured once the transient is over: after the time the
    implicit method's errors reach exactly zero (plus a margin), so that a
    slow transient is not mistaken for a floor.  The input floor's factor
    does not carry over to these graphs (measured 2 to 5 times the fitted
    one; docs/design-notes.md, "Step sizes"): the test pins that down too,
    so that a better model of it shows up here.
    """
    system = khop.build_system(scenario)
    exact = khop.simulate(system.with_simulation(method="implicit", T=4.0)).summary()
    observed = [a for a in exact["agents"] if a["estimators"]]
    settled = max(a[f"{side}_zero_at"] for a in observed for side in ("state", "input"))
    dt = khop.design_report(system)["recommended_dt"]["euler"]
    T = round((settled + 0.6) / dt) * dt
    result = khop.simulate(system.with_simulation(dt=dt, T=T, record_every=20))
    tol = scenario.simulation.tolerance
    tail = result.t >= settled + 0.3
    live = system.design.block_size > 0
    assert result.state_errors()[tail][:, live].max() < tol / 2
    # Within the measured spread of the input floor model, not under tol / 2.
    assert result.input_errors()[tail][:, live].max() < 5 * tol / 2


def test_a_study_in_which_no_run_succeeds_is_an_error_and_writes_nothing(tmp_path, capsys):
    from khop.cli.main import main

    out = tmp_path / "study"
    # 1 / 3e-4 is not a whole number of steps: every row would be refused.
    assert main(["study", "dt", "--dt", "3e-4", "--T", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "none of the 2 runs could be made" in err and "whole number of steps" in err
    assert not out.exists()


def test_skipped_rows_give_the_reason_without_its_context(study):
    """The reason is the error's own detail, not a message split at ': '."""
    skipped = [r for r in study.rows if r["status"] != "ok"]
    assert skipped and all(r["status"].startswith("[simulation] dt = ") for r in skipped)


def test_the_two_floors_on_one_run_are_their_literal_definitions():
    """khop study dt's *max floor* and the robustness studies' *median floor*, on the paper's
    run (Euler, dt = 1e-3, T = 3): each study's number is its own definition, written out
    here, and the two differ (the numbers docs/robustness.md quotes)."""
    import statistics

    from khop.studies.sweeps import study_robustness

    scenario = khop.builtin_scenario("paper")
    dt_row = study_dt(scenario, dts=(1e-3,), methods=("euler",), T=3.0).rows[0]
    sweep = study_robustness(scenario, "noise", values=(0.0,), methods=("euler",), T=3.0)
    sweep_row = sweep.rows[0]
    # The same run as both studies make: every 3rd of 3,000 steps recorded (about 1,000).
    run = khop.simulate(khop.build_system(scenario).with_simulation(T=3.0, dt=1e-3, record_every=3))
    t, tail = run.t.tolist(), []
    for errors in (run.state_errors(), run.input_errors()):
        tail.append([max(errors[i].tolist()) for i, ti in enumerate(t) if ti >= 0.8 * t[-1]])
    assert dt_row["floor"] == max(tail[0]) and dt_row["input_floor"] == max(tail[1])
    assert sweep_row["state_floor"] == statistics.median(tail[0])
    assert sweep_row["input_floor"] == statistics.median(tail[1])
    assert dt_row["floor"] == pytest.approx(5.10e-3, rel=0.02)
    assert sweep_row["state_floor"] == pytest.approx(4.46e-3, rel=0.02)
    # The files say which floor they hold.
    assert sweep.to_dict()["floor_statistic"] == "median_of_worst"
    dt_json = DtStudy(scenario, 3.0, (dt_row,)).to_dict()
    assert dt_json["floor_statistic"] == "max"
