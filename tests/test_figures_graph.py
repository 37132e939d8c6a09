"""The graph figure highlights the k-hop set the system built, and draws the task edges it needs."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

import khop
from khop import plotting
from khop.errors import KhopInputError
from khop.plotting.graph import GRAPH_NODES, hop_colors
from khop.plotting.structure import run_structure, telling_agent


@pytest.fixture(scope="module")
def paper():
    result = khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.2}))
    return result, result.to_xarray()


def _graph(network) -> nx.Graph:
    g = nx.Graph()
    g.add_nodes_from(range(network.n))
    g.add_edges_from(network.edges.tolist())
    return g


def _hops(g: nx.Graph, agent: int, k: int) -> dict:
    return nx.single_source_shortest_path_length(g, agent, cutoff=k)


def _nodes(ax):
    return next(c for c in ax.collections if c.get_label() == "agent")


def _faces_by_hop(ax, k: int) -> dict:
    """Hop distance -> the node positions (in draw order) whose face is that hop's colour."""
    faces = _nodes(ax).get_facecolors()
    out = {}
    for h in range(0, k + 2):
        colour = hop_colors(np.array([h]), k)[0]
        out[h] = np.flatnonzero(np.all(np.isclose(faces, colour), axis=1))
    return out


def test_the_highlighted_nodes_are_the_k_hop_set_the_system_built(paper):
    result, ds = paper
    st = result.system.structure
    k = st.k
    fig = plotting.plot_run_graph(ds)
    ax = fig.axes[0]
    # Agent 1 (index 0) has the most task edges that need estimates (two, as agent 4; the
    # degree ties too, so the first in agent order).
    agent = 0
    hops = _hops(_graph(result.system.network), agent, k)
    drawn = _faces_by_hop(ax, k)
    for h in range(k + 1):
        assert set(drawn[h].tolist()) == {i for i, d in hops.items() if d == h}, h
    k_hop_set = {i for i, d in hops.items() if 2 <= d <= k}
    assert set(np.concatenate([drawn[h] for h in range(2, k + 1)]).tolist()) == k_hop_set
    # The set the observers estimate: the targets of agent 1's pairs.
    assert k_hop_set == set(st.targets_of(agent).tolist())
    assert "agent 1" in fig.get_suptitle()


def test_the_task_edges_drawn_are_those_that_need_estimates(paper):
    result, ds = paper
    ax = plotting.plot_run_graph(ds).axes[0]
    pos = _nodes(ax).get_offsets()
    g = _graph(result.system.network)
    want = {
        tuple(sorted(e))
        for e in result.system.controller.task_edges.tolist()
        if nx.shortest_path_length(g, *e) >= 2
    }
    curves = next(c for c in ax.collections if c.get_label() == "task edge needing estimates")
    drawn = set()
    for seg in curves.get_segments():
        i = int(np.argmin(np.linalg.norm(pos - seg[0], axis=1)))
        j = int(np.argmin(np.linalg.norm(pos - seg[-1], axis=1)))
        np.testing.assert_allclose(seg[0], pos[i])
        np.testing.assert_allclose(seg[-1], pos[j])
        drawn.add(tuple(sorted((i, j))))
    assert drawn == want and len(curves.get_segments()) == len(want)
    # The communication edges, networkx's own drawing, join the nodes of the edges.
    comm = [c for c in ax.collections if c is not curves and c.get_label() != "agent"]
    segs = {
        tuple(sorted(int(np.argmin(np.linalg.norm(pos - p, axis=1))) for p in s))
        for s in comm[0].get_segments()
    }
    assert segs == {tuple(sorted(e)) for e in result.system.network.edges.tolist()}


def test_a_chosen_agent_and_an_unknown_one(paper):
    result, ds = paper
    k = result.system.structure.k
    fig = plotting.plot_run(ds, kinds=["graph"], agent="3")["graph"]  # as the CLI gives it
    drawn = _faces_by_hop(fig.axes[0], k)
    assert drawn[0].tolist() == [2]  # label 3 is index 2
    assert "agent 3 (chosen)" in fig.get_suptitle()
    with pytest.raises(KhopInputError, match="agent '9' is not in this run"):
        plotting.plot_run_graph(ds, agent="9")


def test_the_most_telling_agent_has_the_most_task_edges_needing_estimates():
    import xarray as xr

    # A path 0-1-2-3-4; task edges (0, 2), (1, 3), (1, 4), (3, 4): agent 1 needs two estimates.
    comm = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    task = np.array([[0, 2], [1, 3], [1, 4], [3, 4]])
    ds = xr.Dataset(
        {
            "comm_edge_source": ("comm_edge", comm[:, 0]),
            "comm_edge_target": ("comm_edge", comm[:, 1]),
            "task_edge_source": ("task_edge", task[:, 0]),
            "task_edge_target": ("task_edge", task[:, 1]),
        },
        coords={"agent": np.arange(5)},
        attrs={"k": 3},
    )
    st = run_structure(ds)
    assert st.needs_estimates.tolist() == [True, True, True, False]
    assert telling_agent(st) == 1


def _ring_of_cliques(n: int, seed: int = 0):
    """A connected random graph of ``n`` agents: a ring plus random chords, as a Dataset."""
    import xarray as xr

    rng = np.random.default_rng(seed)
    ring = np.column_stack([np.arange(n), (np.arange(n) + 1) % n])
    chords = rng.integers(0, n, (n, 2))
    chords = chords[chords[:, 0] != chords[:, 1]]
    edges = np.unique(np.sort(np.concatenate([ring, chords]), axis=1), axis=0)
    g = nx.Graph(edges.tolist())
    hops2 = [(i, j) for i in range(0, n, 7) for j, d in _hops(g, i, 2).items() if d == 2 and i < j][
        : n // 2
    ]
    task = np.array(hops2)
    ds = xr.Dataset(
        {
            "comm_edge_source": ("comm_edge", edges[:, 0]),
            "comm_edge_target": ("comm_edge", edges[:, 1]),
            "task_edge_source": ("task_edge", task[:, 0]),
            "task_edge_target": ("task_edge", task[:, 1]),
        },
        coords={"agent": np.arange(n)},
        attrs={"k": 2, "scenario_name": "ring"},
    )
    return ds, g


def test_a_large_graph_is_drawn_as_histograms_and_one_neighbourhood():
    n = 3000
    ds, g = _ring_of_cliques(n)
    assert n > GRAPH_NODES
    fig = plotting.plot_run_graph(ds, agent=17)
    axes = {ax.get_gid(): ax for ax in fig.axes}
    assert {"degree", "hops", "neighbourhood"} <= set(axes)
    degree = np.array([d for _, d in sorted(g.degree())])
    values = axes["degree"].patches[0].get_data().values
    np.testing.assert_array_equal(values, np.bincount(degree))
    full = nx.single_source_shortest_path_length(g, 17)
    per_hop = axes["hops"].patches[0].get_data().values
    np.testing.assert_array_equal(per_hop, np.bincount(list(full.values())))
    # The neighbourhood: the agents within k hops, ascending, coloured by their hop.
    near = _hops(g, 17, 2)
    ball = sorted(near)
    nodes = _nodes(axes["neighbourhood"])
    assert len(nodes.get_offsets()) == len(ball)
    want = hop_colors(np.array([near[i] for i in ball]), 2)
    np.testing.assert_allclose(nodes.get_facecolors(), want)


def test_khop_plot_and_the_report_carry_the_plane_and_the_graph(paper, tmp_path):
    from khop.cli.plot import plot_command

    result, _ = paper
    out = tmp_path / "run"
    written = result.save(out)
    assert {"figures/plane", "figures/graph"} <= set(written)
    report = (out / "report.html").read_text()
    assert 'alt="graph"' in report and 'alt="plane"' in report
    assert "coloured by hop distance" in report and "path in the plane" in report
    # Redrawn from the file alone, another agent highlighted.
    again = plot_command(out / "results.nc", tmp_path / "again", agent="2")
    assert {p.name for p in again.values()} >= {"plane.png", "graph.png"}
    assert (tmp_path / "again" / "graph.png").read_bytes() != (
        out / "figures" / "graph.png"
    ).read_bytes()
