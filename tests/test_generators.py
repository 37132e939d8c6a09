"""Generated graphs and edge files: the sizes of each family, connectivity, oracles, bad input."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

import khop
from khop.errors import KhopInputError
from khop.network.generators import _random_geometric, generate, generated_network
from khop.scenario.schema import GeneratorSpec


def spec(**kw) -> GeneratorSpec:
    return GeneratorSpec(**kw)


@pytest.mark.parametrize(
    ("kw", "edges"),
    [
        (dict(type="path", n=7), 6),
        (dict(type="ring", n=7), 7),
        (dict(type="star", n=7), 6),
        (dict(type="grid", n=12, rows=3), 2 * 12 - 3 - 4),  # r (c - 1) + c (r - 1)
        (dict(type="grid", n=12), 2 * 12 - 3 - 4),  # near-square: 3 x 4
        (dict(type="small_world", n=20, degree=4, p=0.0), 40),  # the ring lattice
    ],
)
def test_deterministic_families_have_their_edge_counts(kw, edges):
    network = generated_network(spec(**kw))
    assert network.n == kw["n"] and len(network.edges) == edges
    assert nx.is_connected(network.to_networkx())
    assert np.all(network.edges[:, 0] < network.edges[:, 1])


def test_random_geometric_matches_a_brute_force_oracle():
    rng = np.random.default_rng(4)
    edges = _random_geometric(200, 0.1, rng)
    points = np.random.default_rng(4).uniform(size=(200, 2))
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    i, j = np.nonzero(np.triu(d <= 0.1, k=1))
    assert {tuple(e) for e in np.sort(edges, axis=1)} == set(zip(i, j, strict=True))


def test_random_families_are_seeded_and_near_their_mean():
    a = generate(spec(type="erdos_renyi", n=400, p=0.05, seed=2))[1]
    b = generate(spec(type="erdos_renyi", n=400, p=0.05, seed=2))[1]
    np.testing.assert_array_equal(a, b)
    mean = 0.05 * 400 * 399 / 2
    assert abs(len(a) - mean) < 5 * np.sqrt(mean)  # binomial: 5 standard deviations
    rgg = generated_network(spec(type="random_geometric", n=2000, mean_degree=12, seed=1))
    degree = 2 * len(rgg.edges) / rgg.n
    assert 9 < degree < 12  # boundary agents have fewer neighbours than n pi r^2


@pytest.mark.parametrize(
    ("kw", "says"),
    [
        (dict(type="erdos_renyi", n=50, p=0.01), "raise p above about"),
        (dict(type="random_geometric", n=300, radius=0.02), "raise radius to about"),
        (dict(type="path", n=5, p=0.3), "does not take p"),
        (dict(type="erdos_renyi", n=50), "needs p"),
        (dict(type="small_world", n=20, degree=3), "must be even"),
        (dict(type="grid", n=12, rows=5), "not a multiple of rows"),
    ],
)
def test_bad_generators_are_refused_with_what_to_change(kw, says):
    with pytest.raises(KhopInputError, match=says):
        generated_network(spec(**kw))


def _scenario(network: dict, tmp_path=None) -> str:
    text = khop.scenario.spec.example_text("paper")
    body = text[text.index("[agents]") :].replace(
        "task_edges = [[1, 3], [1, 4], [2, 4]]", "task_edges = [[0, 2]]"
    )
    lines = "\n".join(f"{k} = {v}" for k, v in network.items())
    return f'name = "gen"\n[network]\nk = 3\n{lines}\n' + body


def test_a_generated_scenario_runs_from_a_few_lines(tmp_path):
    path = tmp_path / "gen.toml"
    path.write_text(_scenario({"generator": '{ type = "ring", n = 10 }'}))
    sc = khop.load_scenario(path)
    assert sc.network.n == 10 and sc.network.labels == tuple(range(10))
    result = khop.simulate(sc.replace(simulation={"T": 0.1}))
    assert result.system.network.n == 10


@pytest.mark.parametrize(
    "text",
    [
        "0 1\n1 2\n2 3\n",
        "# a comment\n0,1\n\n1, 2  # trailing\n2,3\n",
        "0 1 {'weight': 1.0}\n1 2 {}\n2 3 {'w': 2}\n",  # networkx write_edgelist
    ],
)
def test_edge_files_in_the_common_formats(tmp_path, text):
    (tmp_path / "edges.txt").write_text(text)
    path = tmp_path / "s.toml"
    path.write_text(_scenario({"edges_file": '"edges.txt"'}))  # relative to the scenario
    sc = khop.load_scenario(path)
    assert sc.network.edges == ((0, 1), (1, 2), (2, 3))


def test_networkx_edgelist_round_trip(tmp_path):
    g = nx.random_labeled_tree(12, seed=3)
    nx.write_edgelist(g, tmp_path / "tree.edgelist")
    path = tmp_path / "s.toml"
    path.write_text(_scenario({"edges_file": '"tree.edgelist"'}))
    sc = khop.load_scenario(path)
    assert {frozenset(e) for e in sc.network.edges} == {frozenset(e) for e in g.edges()}


@pytest.mark.parametrize(
    ("content", "network", "says"),
    [
        ("0 1\n1\n", {"edges_file": '"e.txt"'}, "line 2: '1' is not an edge"),
        (None, {"edges_file": '"missing.txt"'}, "file not found"),
        ("", {"edges_file": '"e.txt"'}, "no edges in the file"),
        (None, {"edges": "[[0, 1]]", "generator": '{ type = "ring", n = 5 }'}, "one way"),
        (None, {}, "give the graph one way"),
    ],
)
def test_bad_network_sources_are_refused_in_one_line(tmp_path, content, network, says, capsys):
    from khop.cli.main import main

    if content is not None:
        (tmp_path / "e.txt").write_text(content)
    path = tmp_path / "s.toml"
    path.write_text(_scenario(network))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_largest_component_is_the_giant_component_of_an_oracle():
    """component = 'largest': networkx's largest component, renumbered 0..m-1 in order."""
    spec = GeneratorSpec(
        type="random_geometric", n=3000, mean_degree=6.0, seed=2, component="largest"
    )
    n, edges = generate(spec)
    full = nx.Graph()
    full.add_nodes_from(range(n))
    full.add_edges_from(edges.tolist())
    assert nx.number_connected_components(full) > 1  # the case this option is for
    giant = sorted(max(nx.connected_components(full), key=len))
    with pytest.warns(khop.KhopWarning, match=f"kept the largest component, {len(giant):,}"):
        network = generated_network(spec)
    assert network.labels == tuple(range(len(giant)))
    renumber = {old: new for new, old in enumerate(giant)}
    expected = sorted(
        tuple(sorted((renumber[a], renumber[b]))) for a, b in full.subgraph(giant).edges
    )
    assert sorted(map(tuple, network.edges.tolist())) == expected
    assert (network.adjacency != network.adjacency.T).nnz == 0
    assert network.adjacency.sum() == 2 * len(expected)


def test_largest_component_refuses_per_agent_arrays():
    text = """
name = "lc"
[network]
generator = { type = "random_geometric", n = 50, mean_degree = 3, seed = 1, component = "largest" }
k = 2
[agents]
x0 = [[0.0, 0.0]]
[controller]
task = { type = "hops", hops = [2], per_agent = 1 }
"""
    with pytest.raises(KhopInputError, match="known only once the graph is generated"):
        khop.parse_scenario(text)
