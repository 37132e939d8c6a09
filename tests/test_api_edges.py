"""The API's and the CLI's edges: labels, graphs, names and files a user gets wrong."""

from __future__ import annotations

import json

import networkx as nx
import numpy as np
import pytest
import xarray as xr

import khop
from khop.cli.main import main
from khop.errors import KhopInputError


def test_tuple_labels_from_networkx_run_and_are_stored_as_text(tmp_path):
    grid = nx.grid_2d_graph(3, 3)
    sc = khop.Scenario.from_graph(
        grid,
        k=3,
        task_edges=[((0, 0), (0, 2)), ((0, 0), (2, 0)), ((0, 2), (2, 2)), ((2, 0), (2, 2))],
        x0=np.random.default_rng(0).uniform(-1, 1, (9, 2)),
        observer={"theta": {(0, 0): 5.0}},  # a gain table keyed by the original labels
        simulation={"T": 0.2},
    )
    assert sc.network.labels[:2] == ("(0, 0)", "(0, 1)")
    result = khop.simulate(sc)
    assert result.system.design.theta[0] == 5.0
    written = result.save(tmp_path / "grid", figures=False)
    ds = xr.load_dataset(written["results"])
    assert list(ds["agent"].values[:2]) == ["(0, 0)", "(0, 1)"]
    summary = json.loads(written["summary"].read_text())
    assert summary["agents"][0]["label"] == "(0, 0)"


@pytest.mark.parametrize("pair", [(1, "1"), ((0, 1), "(0, 1)")])
def test_labels_that_collide_as_text_are_refused(pair):
    """1 and "1" (or a tuple and its text) are distinct in Python, not in the results' text."""
    a, b = pair
    g = nx.Graph([(a, b), (b, 2)])
    with pytest.raises(KhopInputError, match="same once written as text"):
        khop.Scenario.from_graph(g, k=2, task_edges=[], x0=np.zeros((3, 2)))


def test_a_directed_graph_is_refused_with_what_to_do():
    with pytest.raises(KhopInputError, match=r"directed.*graph\.to_undirected\(\)"):
        khop.Scenario.from_graph(
            nx.DiGraph([(0, 1), (1, 2)]), k=2, task_edges=[(0, 2)], x0=np.zeros((3, 2))
        )


def test_an_example_name_typo_suggests_the_name(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "paperr", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "no scenario file or built-in example" in err and "did you mean 'paper'" in err
    assert list(tmp_path.iterdir()) == []
    # A path that does not exist is still "not found".
    assert main(["run", "missing.toml", "--quiet"]) == 2
    assert "scenario file not found" in capsys.readouterr().err


def test_plot_on_a_scenario_file_says_what_it_is(tmp_path, capsys):
    path = tmp_path / "paper.toml"
    path.write_text(khop.scenario.spec.example_text("paper"))
    assert main(["plot", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "is a scenario file (TOML), not results" in err and f"khop run {path}" in err
    assert err.count("\n") == 0
    assert not (tmp_path / "figures").exists()


def test_times_in_json_are_rounded_to_the_step(tmp_path, capsys):
    sc = tmp_path / "short.toml"
    sc.write_text(khop.scenario.spec.example_text("paper").replace("T = 15.0", "T = 1.0"))
    assert main(["run", str(sc), "--out", str(tmp_path / "o"), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    times = [a["state_converged_at"] for a in data["agents"]]
    assert all(t is not None and t == round(t, 6) for t in times), times
    assert set(data["written"]) >= {"results", "summary", "report"}
    assert all((tmp_path / "o").joinpath(p).exists() for p in data["written"].values())
