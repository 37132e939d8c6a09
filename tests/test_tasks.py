"""Generated task graphs and offsets: the hop levels against BFS, the picks, the shapes."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import khop
from khop.errors import KhopInputError
from khop.network.graph import Network
from khop.network.pairs import hop_levels
from khop.network.tasks import offsets_of, task_edges_of
from khop.scenario.schema import OffsetsSpec, TaskSpec


@settings(max_examples=40, deadline=None)
@given(st.integers(4, 30), st.floats(0.1, 0.5), st.integers(0, 10_000), st.integers(1, 4))
def test_hop_levels_equal_networkx_distances(n, p, seed, max_hops):
    g = nx.gnp_random_graph(n, p, seed=seed)
    if not nx.is_connected(g):
        g = nx.compose(g, nx.path_graph(n))
    net = Network.from_networkx(g)
    levels = hop_levels(net.adjacency, max_hops)
    dist = dict(nx.all_pairs_shortest_path_length(g))
    for h, level in enumerate(levels, start=1):
        got = {(int(i), int(j)) for i, j in zip(*level.nonzero(), strict=True)}
        expected = {(i, j) for i in g for j in g if dist[i].get(j) == h}
        assert got == expected, h


def test_task_picks_partners_at_the_given_hops_seeded():
    g = nx.connected_watts_strogatz_graph(40, 4, 0.2, seed=1)
    net = Network.from_networkx(g)
    spec = TaskSpec(type="hops", hops=(2, 3), per_agent=2, seed=5)
    picked = task_edges_of(net, spec)
    assert picked.dtype.kind == "i" and picked.shape[1] == 2
    np.testing.assert_array_equal(picked, task_edges_of(net, spec))
    other = task_edges_of(net, TaskSpec(type="hops", hops=(2, 3), per_agent=2, seed=6))
    assert picked.shape != other.shape or np.any(picked != other)
    edges = [(net.labels[i], net.labels[j]) for i, j in picked]
    dist = dict(nx.all_pairs_shortest_path_length(g))
    assert all(dist[a][b] in (2, 3) for a, b in edges)
    partners = {v: 0 for v in g}
    for a, b in edges:
        partners[a] += 1
        partners[b] += 1
    assert min(partners.values()) >= 2  # each picked two, and may be picked by others
    assert len(set(edges)) == len(edges) and all(a < b for a, b in edges)


def test_an_agent_with_no_partner_is_refused():
    star = Network.from_networkx(nx.star_graph(5))  # the hub has no agent 2 hops away
    with pytest.raises(KhopInputError, match=r"1 agent\(s\) have no partner at hops \[2\]"):
        task_edges_of(star, TaskSpec(type="hops", hops=(2,), per_agent=1))


@pytest.mark.parametrize("width", [1, 2, 3])
def test_lattice_offsets_are_distinct_and_centred(width):
    points = offsets_of(OffsetsSpec(shape="lattice", spacing=1.5), 20, width)
    assert points.shape == (20, width)
    assert len({tuple(p) for p in points}) == 20
    np.testing.assert_allclose(points.mean(axis=0), 0.0, atol=1e-12)


def test_circle_offsets_put_neighbours_spacing_apart():
    points = offsets_of(OffsetsSpec(shape="circle", spacing=2.0), 12, 2)
    gaps = np.linalg.norm(points - np.roll(points, 1, axis=0), axis=1)
    np.testing.assert_allclose(gaps, 2.0, rtol=1e-12)
    with pytest.raises(KhopInputError, match="circle"):
        offsets_of(OffsetsSpec(shape="circle"), 12, 1)


def test_a_ten_line_scenario_with_generated_task_and_offsets_runs():
    text = """
name = "generated"
[network]
generator = { type = "ring", n = 16 }
k = 3
[controller]
type = "formation"
task = { type = "hops", hops = [2, 3], per_agent = 1, seed = 2 }
offsets = { shape = "circle", spacing = 1.0 }
[simulation]
T = 0.2
"""
    sc = khop.parse_scenario(text)
    result = khop.simulate(sc)
    edges = result.system.controller.task_edges
    assert len(edges) >= 8
    assert result.summary()["objective"] == "formation"


@pytest.mark.parametrize(
    ("controller", "says"),
    [
        ("task_edges = [[0, 2]]\ntask = { type = 'hops', hops = [2], per_agent = 1 }", "one way"),
        ("task = { type = 'hops', hops = [4], per_agent = 1 }", "each must be 1..k = 3"),
        ("", "one way"),
    ],
)
def test_bad_task_specs_are_refused_by_the_parser(controller, says):
    text = f'[network]\ngenerator = {{ type = "ring", n = 8 }}\nk = 3\n[controller]\n{controller}\n'
    with pytest.raises(KhopInputError, match=says):
        khop.parse_scenario(text)
