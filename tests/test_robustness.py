"""``khop study delay | loss | noise | disturbance`` (khop.studies.sweeps, khop.cli.study)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import khop
from khop.cli.main import main
from khop.cli.study import parse_values
from khop.errors import KhopInputError
from khop.report.sweep import sweep_findings_text
from khop.studies.sweeps import RobustnessStudy, study_robustness


def _study(rows, parameter="delay"):
    return RobustnessStudy(khop.builtin_scenario("paper"), parameter, "relay", 1.0, 1e-2, rows)


def _row(method, value, floor, reach=0.5):
    return {
        "method": method, "value": value, "status": "ok", "state_floor": floor,
        "input_floor": floor / 2, "state_reach_time": reach, "input_reach_time": reach,
    }  # fmt: skip


def test_the_slope_is_fitted_where_the_value_sets_the_floor():
    """floor = max(base, 3 v^1.5): the fit skips the points at the method's own floor."""
    base = 1e-3
    values = [0.0, 1e-5, 1e-4, 1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0]
    rows = tuple(_row("euler", v, max(base, 3 * v**1.5)) for v in values)
    fit = _study(rows).slope("euler")
    assert fit["slope"] == pytest.approx(1.5, abs=1e-12)
    assert fit["from"] == 1e-2 and fit["points"] == 5  # 3 (1e-3)^1.5 < 2 base
    # Exactly zero at value 0 (implicit): every positive floor counts.
    rows = tuple(_row("implicit", v, 0.0 if v == 0 else 5 * v) for v in values)
    assert _study(rows).slope("implicit")["slope"] == pytest.approx(1.0, abs=1e-12)
    # Past the breaking point (some agent never reaches) the loop fails: not fitted.
    broken = rows + (_row("implicit", 2.0, 1e3, None),)
    fit = _study(broken).slope("implicit")
    assert fit["slope"] == pytest.approx(1.0, abs=1e-12) and fit["to"] == 1.0


def test_no_slope_is_fitted_on_fewer_than_four_runs():
    """Three points where the value sets the floor: no slope, and the findings say why."""
    rows = tuple(_row("implicit", v, 0.0 if v == 0 else 5 * v) for v in (0.0, 0.1, 0.2, 0.4))
    study = _study(rows)
    assert study.slope_points("implicit") == [(0.1, 0.5), (0.2, 1.0), (0.4, 2.0)]
    assert study.slope("implicit") is None and study.findings("implicit")["state_slope"] is None
    text = sweep_findings_text(study, "implicit")
    assert "state floor: too few runs to fit a slope (3; at least 4)" in text
    assert not any("grows as" in sentence for sentence in text)
    four = _study(rows + (_row("implicit", 0.8, 4.0),))
    assert "state floor grows as value^1.00 (fitted on 0.1 to 0.8, 4 runs)" in (
        sweep_findings_text(four, "implicit")
    )


def _reach_rows(reached):
    """Rows of a sweep over 0, 0.1, 0.2 where ``reached[i]`` of 2 agents' inputs reach."""
    rows = []
    for value, n in zip((0.0, 0.1, 0.2), reached, strict=True):
        times = [0.5] * n + [None] * (2 - n)
        rows.append({
            **_row("euler", value, 1e-3), "state_reached": 2, "agents": 2,
            "input_reached": n, "input_reach_time": 0.5 if n == 2 else None,
            "state_converged_at": [0.5, 0.25], "input_converged_at": times,
        })  # fmt: skip
    return tuple(rows)


@pytest.mark.parametrize(
    ("reached", "sentence"),
    [
        ((0, 0, 0), "input errors never reach 0.01 in this study"),
        ((1, 0, 1), "input errors of some agents never reach 0.01 in this study (at most 1 of "
                    "2 agents at any value)"),
        ((2, 2, 1), "input errors stop reaching 0.01 at relay delay [s] = 0.2"),
        ((1, 2, 2), "input errors do not reach 0.01 at relay delay [s] = 0, the smallest value "
                    "swept, but do at 0.1, 0.2"),
        ((2, 2, 2), "every input error reaches 0.01 at every value swept"),
    ],
)  # fmt: skip
def test_a_study_says_never_where_no_run_reaches_and_stop_only_after_one_did(reached, sentence):
    text = sweep_findings_text(_study(_reach_rows(reached)), "euler")
    assert text[0] == "every state error reaches 0.01 at every value swept"
    assert text[2] == sentence


def test_each_row_notes_the_agents_that_do_not_reach_or_the_last_that_does():
    study = RobustnessStudy(
        khop.builtin_scenario("paper"), "delay", "relay", 1.0, 1e-2,
        _reach_rows((2, 1, 0)) + ({"method": "euler", "value": 0.3, "status": "the run diverged"},),
        ("a", "b"),
    )  # fmt: skip
    assert [study.note(r) for r in study.rows] == [
        "last state: agent a",  # 0.5 s, after b's 0.25 s
        "input: agent b never reaches",
        "input: no agent reaches",
        "the run diverged",
    ]
    exact = {**study.rows[0], "state_floor": 0.0, "input_floor": 0.0}
    assert study.note(exact) == "last state: agent a; floors exactly 0"
    # Without labels, the agents' positions.
    assert _study(study.rows).note(study.rows[1]) == "input: agent 1 never reaches"


def test_the_breaking_point_is_the_first_value_some_agent_misses():
    rows = (
        _row("euler", 0.0, 1e-3), _row("euler", 0.1, 1e-3), _row("euler", 0.5, 1.0, None),
        _row("euler", 0.2, 1e-3), _row("euler", 1.0, 1.0, 3.0),
    )  # fmt: skip
    study = _study(rows)
    assert study.breaking_point("euler") == 0.5
    # A run that diverged breaks too, whatever its place.
    diverged = rows + ({"method": "euler", "value": 0.15, "status": "the run diverged"},)
    assert _study(diverged).breaking_point("euler") == 0.15
    assert study.findings("euler")["state_breaks_at"] == 0.5
    assert _study(rows[:2]).breaking_point("euler") is None


@pytest.fixture(scope="module")
def delay_study():
    paper = khop.builtin_scenario("paper")
    return study_robustness(paper, "delay", [0.0, 0.002, 0.01], T=3.0)


def test_a_run_is_measured_by_the_definition_on_errors_chosen_by_hand():
    """Floor: median over t >= 0.8 T of the worst agent's error; times: when it stays below."""
    from types import SimpleNamespace

    from khop.studies.sweeps import _measure

    t = np.arange(15.0)  # T = 14: the tail is t = 12, 13, 14 (t = 11 is just before it)
    state = np.array(
        [[1.0] * 11 + [5.0, 0.08, 0.01, 0.04], [2.0] * 6 + [0.05] * 6 + [0.01, 0.09, 0.02]]
    ).T  # worst agent over the tail: 0.08, 0.09, 0.04 (it changes from sample to sample)
    inputs = np.array([[0.5] * 15, [0.0] * 15]).T  # agent 1 never reaches; agent 2 always
    objective = np.array([10.0] * 12 + [3.0, 2.0, 1.0])
    run = SimpleNamespace(
        t=t,
        scenario=SimpleNamespace(simulation=SimpleNamespace(tolerance=0.1)),
        state_errors=lambda: state,
        input_errors=lambda: inputs,
        objective_errors=lambda: objective,
    )
    # By hand; the mean (0.07), the max (0.09), the last (0.04), the worst of the
    # per-agent medians (0.04) or a tail from t = 11 (0.085) would each differ.
    assert _measure(run, "euler", 0.25, 0.5) == {
        "method": "euler", "value": 0.25,
        "state_floor": 0.08, "state_reached": 2,
        "state_converged_at": [12.0, 6.0], "state_reach_time": 12.0,
        "input_floor": 0.5, "input_reached": 1,
        "input_converged_at": [None, 0.0], "input_reach_time": None,
        "objective_error_final": 1.0, "objective_floor": 2.0,
        "agents": 2, "wall_time": 0.5, "status": "ok",
    }  # fmt: skip


def test_a_delay_study_measures_every_run_by_its_definition(delay_study):
    from khop.studies.sweeps import _measure

    assert [(r["method"], r["value"]) for r in delay_study.rows] == [
        (m, v) for m in ("euler", "implicit") for v in (0.0, 0.002, 0.01)
    ]
    paper = khop.builtin_scenario("paper").replace(simulation={"T": 3.0})
    for row in delay_study.rows:
        assert row["status"] == "ok"
        # The same run by hand (the delay on the relay, the method, 1,000 samples): the
        # row is its measure (the measure itself is checked on errors chosen by hand).
        scenario = paper.replace(
            communication={"relay_delay": row["value"]},
            simulation={"method": row["method"], "record_every": 3},
        )
        result = khop.simulate(scenario)
        assert row == _measure(result, row["method"], row["value"], row["wall_time"])
        assert row["objective_error_final"] == result.objective_errors()[-1]
        assert row["agents"] == 4
    implicit = [r for r in delay_study.rows if r["method"] == "implicit"]
    assert implicit[0]["state_floor"] == 0.0  # the perfect channel reaches exactly zero
    assert 0 < implicit[1]["state_floor"] < implicit[2]["state_floor"]


def test_a_study_is_json_a_figure_and_a_report(delay_study, tmp_path):
    written = delay_study.save(tmp_path / "out")
    data = json.loads(written["json"].read_text())
    assert data["parameter"] == "delay" and data["on"] == "relay" and len(data["runs"]) == 6
    assert set(data["findings"]) == {"euler", "implicit"}
    assert written["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = written["report"].read_text()
    assert "khop study delay" in page and "Findings" in page and "data:image/png" in page
    # Every row's note is in the table: the implicit run at value 0 reaches exactly zero.
    assert delay_study.labels == (1, 2, 3, 4)
    notes = [delay_study.note(r) for r in delay_study.rows]
    assert all(notes) and notes[3].endswith("floors exactly 0")
    assert all(f"<td>{note}</td>" in page for note in notes)
    assert "://" not in page.replace("&#58;//", "")


def test_the_disturbance_sweep_sets_the_amplitude_of_the_scenarios_own_tables():
    paper = khop.builtin_scenario("paper")
    sine = {"type": "sinusoid", "amplitude": 1.0, "frequency": 0.5, "agents": [2]}
    study = study_robustness(
        paper.replace(agents={"disturbance": sine}), "disturbance", [0.0, 0.2], ["euler"], T=0.2
    )
    assert [r["status"] for r in study.rows] == ["ok", "ok"]
    # Without one, a constant on every agent.
    from khop.studies.sweeps import _disturbance_tables

    assert _disturbance_tables(paper, 0.3) == [{"type": "constant", "amplitude": 0.3}]
    tables = _disturbance_tables(paper.replace(agents={"disturbance": sine}), 0.3)
    assert tables == [{**sine, "amplitude": 0.3, "at": 0.0, "seed": 0, "agents": (2,)}]


@pytest.mark.parametrize(
    "words, units, expected",
    [
        (["0", "1e-3", "2e-3"], False, [0.0, 1e-3, 2e-3]),
        (["0,0.1", "0.2"], False, [0.0, 0.1, 0.2]),
        (["0", "5ms", "0.1s", "250us"], True, [0.0, 5e-3, 0.1, 2.5e-4]),
    ],
)
def test_values_parse_as_numbers_and_delays_with_units(words, units, expected):
    assert parse_values(words, units) == pytest.approx(expected, rel=1e-15)


@pytest.mark.parametrize("words", [["abc"], ["1", "x2"], ["-1"], ["nan"], ["inf"], [","]])
def test_values_that_do_not_parse_are_refused(words):
    with pytest.raises(KhopInputError, match="--values"):
        parse_values(words, units=True)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["study", "loss", "--values", "0", "abc"], "'abc' is not a number"),
        (["study", "delay", "--values", "0", "1.5ms"], "not a whole number of steps"),
        (["study", "loss", "--values", "0", "1"], "loss = 1.0 must be < 1.0"),
        (["study", "delay", "--values=-1ms"], "not a finite number >= 0"),
    ],
)
def test_bad_study_input_is_one_line_exit_2_and_nothing_written(argv, words, tmp_path, capsys):
    out = tmp_path / "never"
    assert main([*argv, "--T", "0.1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1
    assert not out.exists()


def test_khop_study_delay_writes_its_folder_and_a_run_keeps_it(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = main(["study", "delay", "--values", "0", "2ms", "--T", "0.2", "--method", "euler",
                 "--json"])  # fmt: skip
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    folder = tmp_path / "results" / "paper-consensus" / "study-delay"
    assert sorted(p.name for p in folder.iterdir()) == [
        "report.html", "study_delay.csv", "study_delay.json", "study_delay.png",
    ]  # fmt: skip
    assert [r["value"] for r in data["runs"]] == [0.0, 0.002]
    assert math.isfinite(data["runs"][1]["state_floor"])
    assert main(["run", "--no-figures", "-q"]) == 0
    assert (folder / "study_delay.json").exists()  # a run replaces its folder, not the studies


@pytest.mark.parametrize("method", ["euler", "implicit"])
def test_a_swept_system_is_the_base_with_only_its_perturbations_rebuilt(method):
    """System.with_perturbations, the sweeps' one way to a variant: the parts that do not depend
    on the channel or d are the base's own objects, the cached plant bound is carried, and
    its run is the run of the same scenario built from scratch, bit for bit."""
    from khop.studies.sweeps import _with_value

    base = khop.build_system(
        khop.builtin_scenario("paper").replace(simulation={"T": 0.2, "method": method})
    )
    table = {"type": "sinusoid", "amplitude": 0.2, "frequency": 1.0}
    varied = base.with_perturbations(communication={"relay_delay": 0.002}, disturbance=[table])
    fresh = khop.build_system(varied.scenario)
    assert varied.scenario.communication.relay_delay == 0.002
    for part in ("structure", "model", "controller", "design", "x0"):
        assert getattr(varied, part) is getattr(base, part)
    assert varied.loop.perturbed and varied.loop.communication == fresh.loop.communication
    assert varied._cache["spectrum"] is base._cache["spectrum"]
    assert varied.plant_dt_max() == fresh.plant_dt_max()
    a, b = khop.simulate(varied).trajectory, khop.simulate(fresh).trajectory
    for name in ("x", "u", "xhat", "uhat"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    # The sweeps derive theirs the same way, and the value 0 is the paper's world again.
    swept = _with_value(base, "delay", 0.002, "all")
    assert (swept.loop.communication.estimate_delay, swept.structure) == (0.002, base.structure)
    assert not _with_value(base, "loss", 0.0, "relay").loop.perturbed
