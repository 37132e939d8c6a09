"""The analyze and design reports: per-agent rows against literal oracles, and the
distributions over agents that large networks print instead of one row per agent."""

from __future__ import annotations

import json

import networkx as nx
import numpy as np
import pytest

import khop
from khop.cli.main import TABLE_AGENTS, main
from khop.errors import KhopInputError
from khop.results.summaries import analyze_report, design_report, distribution

GENERATOR = (
    f'type = "random_geometric", n = {3 * TABLE_AGENTS}, mean_degree = 9, seed = 4, '
    'component = "largest"'
)
LARGE = f"""
name = "large"
[network]
generator = {{ {GENERATOR} }}
k = 3
[controller]
task = {{ type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }}
[simulation]
method = "implicit"
"""


@pytest.fixture(scope="module")
def large_system():
    with pytest.warns(khop.KhopWarning):
        return khop.build_system(khop.parse_scenario(LARGE))


@pytest.mark.parametrize("name", ["paper", "formation"])
def test_analyze_rows_follow_the_definitions(name):
    """K_i: agents 2..k hops away; estimated_by: the agents 2..k hops from l; by BFS."""
    system = khop.build_system(khop.builtin_scenario(name))
    net, k = system.structure.network, system.structure.k
    graph = net.to_networkx()
    report = analyze_report(system)
    assert [row["label"] for row in report["agents"]] == list(net.labels)
    for row in report["agents"]:
        dist = nx.single_source_shortest_path_length(graph, row["label"])
        within = sorted((v for v, d in dist.items() if 2 <= d <= k), key=net.index)
        assert row["khop"] == within  # symmetric graph: K_i and the estimators of i agree
        assert row["estimated_by"] == within
        assert row["neighbors"] == sorted(graph.neighbors(row["label"]), key=net.index)


def test_large_rows_equal_the_per_agent_lookups(large_system):
    st = large_system.structure
    report = analyze_report(large_system)
    assert len(report["agents"]) == st.network.n
    for i in range(0, st.network.n, 7):
        row = report["agents"][i]
        assert row["khop"] == [int(j) for j in st.targets_of(i)]
        assert row["estimated_by"] == [int(j) for j in st.estimator[st.block(i)]]


def test_aggregates_are_the_distributions_over_agents(large_system):
    st, d = large_system.structure, large_system.design
    ana = analyze_report(large_system, agents=[])
    assert ana["agents"] == []
    sizes = np.diff(st.target_ptr)
    assert ana["aggregates"]["estimators_per_target"] == {
        "min": float(sizes.min()),
        "median": float(np.median(sizes)),
        "max": float(sizes.max()),
    }
    per_estimator = np.bincount(st.estimator, minlength=st.network.n)
    assert ana["aggregates"]["targets_per_agent"]["max"] == float(per_estimator.max())
    assert ana["aggregates"]["M_eigmin"]["min"] == float(np.nanmin(st.eig_min))
    des = design_report(large_system, agents=["0", 5])
    assert [row["label"] for row in des["agents"]] == [0, 5]
    assert des["aggregates"]["omega"]["max"] == float(d.omega.max())
    assert des["aggregates"]["Tx_bound"]["median"] is not None


def test_distribution_ignores_missing_values():
    spread = distribution([np.nan, 1.0, np.inf, 3.0])
    assert spread.to_dict() == {"min": 1.0, "median": 2.0, "max": 3.0}
    assert (spread.min, spread["median"], spread.get("max")) == (1.0, 2.0, 3.0)
    assert distribution([]).to_dict() == {"min": None, "median": None, "max": None}


def test_an_unknown_agent_is_refused(large_system):
    with pytest.raises(KhopInputError, match="no agent is labelled 'nobody'"):
        analyze_report(large_system, agents=["nobody"])


def test_the_cli_prints_distributions_for_a_large_network(tmp_path, capsys):
    path = tmp_path / "large.toml"
    path.write_text(LARGE)
    assert main(["analyze", str(path)]) == 0
    out = capsys.readouterr().out
    assert "distributions over agents" in out and "neighbours" in out
    assert "lmin(M)" not in out  # the per-agent table's column: no rows unless asked for
    assert main(["design", str(path), "--agents", "3,4"]) == 0
    out = capsys.readouterr().out
    assert "Observer design (large, scheme khop)" in out
    assert main(["analyze", str(path), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["agents"]) > TABLE_AGENTS
    assert main(["analyze", str(path), "--agents", "nobody"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert errors == [
        "khop: error: --agents: no agent is labelled 'nobody' (labels such as 0, 1, 2, 3, 4)"
    ]
