"""Results files, JSON reports, the CLI's happy paths, the README example and layering."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import khop
from khop.cli.main import main
from khop.results.files import atomic_write
from khop.results.metrics import converged_at

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def short_run():
    return khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 2.0}))


def test_dataset_layout(short_run):
    ds = short_run.to_xarray()
    # The graphs' edges have dimensions of their own (no coordinate variables).
    assert set(ds.dims) == {"time", "agent", "component", "pair", "comm_edge", "task_edge"}
    assert ds["x"].dims == ("time", "agent", "component")
    assert ds["xhat"].dims == ("time", "pair", "component")
    assert ds["estimator"].dims == ("pair",) and ds["target"].dims == ("pair",)
    assert list(ds["estimator"].values) == [3, 4, 4, 1, 1, 2]
    assert list(ds["target"].values) == [1, 1, 2, 3, 4, 4]
    assert "paper-consensus" in ds.attrs["scenario"]
    np.testing.assert_allclose(ds["omega"].values, short_run.system.design.omega)


def test_netcdf_round_trip(short_run, tmp_path):
    written = short_run.save(tmp_path, figures=False)
    ds = xr.load_dataset(written["results"])
    ref = short_run.to_xarray()
    for name in ("x", "u", "xhat", "uhat", "state_error"):
        np.testing.assert_array_equal(ds[name].values, ref[name].values)
    assert ds.attrs["scenario"] == ref.attrs["scenario"]
    # The stored scenario text is a scenario again.
    again = khop.parse_scenario(ds.attrs["scenario"])
    np.testing.assert_array_equal(khop.build_system(again).x0, short_run.system.x0)


def test_summary_schema(short_run):
    s = short_run.summary()
    for key in ("scenario", "method", "dt", "T", "tolerance", "objective", "objective_error_final"):
        assert key in s
    for a in s["agents"]:
        for key in (
            "label",
            "state_error_initial",
            "state_error_final",
            "state_converged_at",
            "Tx_bound",
            "input_error_final",
            "input_converged_at",
            "Tu_bound",
        ):
            assert key in a
    # Serialisable and NaN-free (a never-reached time is None): json.dumps writes NaN,
    # which is not JSON, unless told not to.
    json.dumps(s.to_dict(), allow_nan=False)


def test_converged_at_is_first_time_after_which_it_stays_below():
    t = np.arange(6.0)
    err = np.array(
        [
            [5, 5, 5],
            [0.1, 5, 5],
            [0.001, 0.001, 5],
            [0.5, 0.001, 5],
            [0.001, 0.001, 5],
            [0.001, 0.001, 0.001],
        ]
    )
    got = converged_at(t, err, 0.01)
    np.testing.assert_array_equal(got, [4.0, 2.0, 5.0])
    assert np.isnan(converged_at(t, np.full((6, 1), 1.0), 0.01)[0])


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "results.nc"

    def broken(p: Path):
        p.write_text("half")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        atomic_write(target, broken)
    assert list(tmp_path.iterdir()) == []


def test_cli_run_writes_results(tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    text = khop.scenario.spec.example_text("paper").replace("T = 15.0", "T = 1.0")
    scenario.write_text(text)
    out = tmp_path / "out"
    assert main(["run", str(scenario), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Tx bound" in printed and "consensus error" in printed
    assert {p.name for p in out.iterdir()} == {
        "results.nc",
        "summary.json",
        "figures",
        "report.html",
    }
    assert {p.name for p in (out / "figures").iterdir()} == {
        "graph.png",
        "plane.png",
        "states.png",
        "errors.png",
        "inputs.png",
        "estimates.png",
        "objective.png",
    }
    summary = json.loads((out / "summary.json").read_text())
    assert summary["T"] == 1.0
    # khop plot redraws the figures from the file alone.
    figs = tmp_path / "figs"
    assert main(["plot", str(out / "results.nc"), "--out", str(figs)]) == 0
    assert (figs / "errors.png").stat().st_size > 1000


def test_design_json_must_show(capsys):
    assert main(["design", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    agents = {a["label"]: a for a in report["agents"]}
    assert [round(agents[i]["omega_min"], 3) for i in (1, 2, 3, 4)] == [2.618, 1.0, 1.0, 2.618]
    assert [round(agents[i]["pi_min"], 2) for i in (1, 2, 3, 4)] == [9.69, 1.0, 1.0, 9.69]
    for key in ("G", "euler_dt_max"):
        assert key in report
    for a in report["agents"]:
        for key in (
            "label",
            "omega",
            "omega_min",
            "theta",
            "theta_min",
            "pi",
            "pi_min",
            "Tx_bound",
            "Tu_bound",
        ):
            assert key in a
    assert report["euler_dt_max"] == pytest.approx(
        2 / (agents[1]["omega"] * 2.618034 * 20), rel=1e-6
    )


def test_analyze_json_must_show(capsys):
    assert main(["analyze", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert (report["n"], report["k"], report["pairs"]) == (4, 3, 6)
    a1 = report["agents"][0]
    assert a1["label"] == 1 and a1["neighbors"] == [2] and a1["khop"] == [3, 4]
    assert round(a1["M_eigmin"], 3) == 0.382 and round(a1["M_eigmax"], 3) == 2.618


def test_example_list_and_print(capsys):
    assert main(["example", "--list"]) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert names[0] == "paper"
    assert main(["example", "paper"]) == 0
    text = capsys.readouterr().out
    assert khop.parse_scenario(text).name == "paper-consensus"


def test_readme_python_example_runs():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    assert blocks, "README has no Python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    assert namespace["summary"]["objective_error_final"] < 1e-2


def test_import_khop_without_matplotlib():
    code = (
        "import sys; sys.modules['matplotlib'] = None; import khop; "
        "khop.simulate(khop.builtin_scenario().replace(simulation={'T': 0.1})).summary()"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
