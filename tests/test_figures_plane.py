"""The plane figure draws the run's own data: paths from x, ends at x_final, the run's edges."""

from __future__ import annotations

import numpy as np
import pytest

import khop
from khop import plotting
from khop.errors import KhopInputError
from khop.plotting.plane import PLANE_PATHS, PLANE_SAMPLE


@pytest.fixture(scope="module")
def paper():
    result = khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 1.0}))
    return result, result.to_xarray()


def _by_label(ax, label):
    found = [c for c in ax.collections if c.get_label() == label]
    assert len(found) <= 1, label
    return found[0] if found else None


def _segment_set(collection) -> set:
    """Each segment as a sorted pair of its end points, rounded: the undirected edges drawn."""
    out = set()
    for seg in collection.get_segments():
        ends = sorted([tuple(np.round(seg[0], 12)), tuple(np.round(seg[-1], 12))])
        out.add(tuple(ends))
    return out


def _edge_set(points, edges) -> set:
    return {
        tuple(sorted([tuple(np.round(points[i], 12)), tuple(np.round(points[j], 12))]))
        for i, j in edges
    }


def test_paths_run_from_the_first_sample_to_the_final_state(paper):
    result, ds = paper
    ax = plotting.plot_run_plane(ds).axes[0]
    x = result.trajectory.x
    final = ds["x_final"].values
    paths = _by_label(ax, "path").get_segments()
    assert len(paths) == ds.sizes["agent"]
    for i, path in enumerate(paths):
        np.testing.assert_array_equal(path[0], x[0, i, :2])
        np.testing.assert_array_equal(path[-1], final[i, :2])
    np.testing.assert_array_equal(_by_label(ax, "start").get_offsets(), x[0, :, :2])
    np.testing.assert_array_equal(_by_label(ax, "end").get_offsets(), final[:, :2])
    # x_final is the last sample of x: the same floats.
    np.testing.assert_array_equal(final, x[-1])


def test_the_edges_are_the_systems_at_the_final_positions(paper):
    result, ds = paper
    ax = plotting.plot_run_plane(ds).axes[0]
    final = ds["x_final"].values[:, :2]
    network = result.system.network
    task = result.system.controller.task_edges
    assert _segment_set(_by_label(ax, "communication edge")) == _edge_set(final, network.edges)
    tasks = _by_label(ax, "task edge")
    assert _segment_set(tasks) == _edge_set(final, task)
    assert tasks.get_linestyle()[0][1] is not None  # dashed: a second style


def test_a_file_without_the_new_variables_draws_the_recorded_paths_and_no_edges(paper):
    _, ds = paper
    old = ds.drop_vars(
        ["x_final", "comm_edge_source", "comm_edge_target", "task_edge_source",
         "task_edge_target"]
    )  # fmt: skip
    figures = plotting.plot_run(old)
    assert "graph" not in figures and "plane" in figures
    ax = figures["plane"].axes[0]
    np.testing.assert_array_equal(_by_label(ax, "end").get_offsets(), old["x"].values[-1, :, :2])
    assert _by_label(ax, "communication edge") is None and _by_label(ax, "task edge") is None
    with pytest.raises(KhopInputError, match="communication edges"):
        plotting.plot_run(old, kinds=["graph"])


def test_a_formation_overlays_its_target_shape_about_the_final_centroid():
    sc = khop.builtin_scenario("formation").replace(simulation={"T": 0.5})
    ds = khop.simulate(sc).to_xarray()
    ax = plotting.plot_run_plane(ds).axes[0]
    target = _by_label(ax, "target shape").get_offsets()
    offsets = np.asarray(sc.controller.offsets)
    final = ds["x_final"].values
    np.testing.assert_allclose(
        target - target.mean(axis=0), offsets - offsets.mean(axis=0), atol=1e-12
    )
    np.testing.assert_allclose(target.mean(axis=0), final.mean(axis=0))


def test_a_consensus_has_no_target_shape(paper):
    _, ds = paper
    assert _by_label(plotting.plot_run_plane(ds).axes[0], "target shape") is None


def test_states_of_one_component_have_no_plane(paper):
    _, ds = paper
    one = ds.isel(component=[0])
    drawn = plotting.plot_run(one)
    assert "plane" not in drawn and {"states", "errors", "graph"} <= set(drawn)
    with pytest.raises(KhopInputError, match="one"):
        plotting.plot_run_plane(one)


def _large(n: int, recorded: int, n_time: int = 30, seed: int = 0):
    """A made-up Dataset of ``n`` agents, ``recorded`` of them with ``x``, every one in x_final."""
    import xarray as xr

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n_time)
    start = rng.uniform(-5, 5, (n, 2))
    x_all = start[None] * np.exp(-t)[:, None, None]
    rec = np.sort(rng.choice(n, recorded, replace=False))
    ring = np.column_stack([np.arange(n), (np.arange(n) + 1) % n])
    comm = np.sort(ring, axis=1)
    task = np.sort(np.column_stack([np.arange(n), (np.arange(n) + 2) % n]), axis=1)
    err = np.exp(-5 * t)[:, None] * np.ones(n)
    agents = np.arange(n)
    return xr.Dataset(
        {
            "x": (("time", "recorded_agent", "component"), x_all[:, rec]),
            "u": (("time", "recorded_agent", "component"), -x_all[:, rec]),
            "x_final": (("agent", "component"), x_all[-1]),
            "state_error": (("time", "agent"), err),
            "input_error": (("time", "agent"), err),
            "objective_error": (("time",), np.exp(-t)),
            "omega": (("agent",), np.ones(n)),
            "comm_edge_source": (("comm_edge",), comm[:, 0]),
            "comm_edge_target": (("comm_edge",), comm[:, 1]),
            "task_edge_source": (("task_edge",), task[:, 0]),
            "task_edge_target": (("task_edge",), task[:, 1]),
        },
        coords={"time": t, "agent": agents, "recorded_agent": agents[rec], "component": [0, 1]},
        attrs={"scenario_name": "large", "k": 2, "objective": "consensus", "tolerance": 0.01},
    )


def test_a_large_team_draws_a_sample_of_paths_over_the_density_of_every_final_state():
    n = 3000
    ds = _large(n, recorded=700)
    assert n > PLANE_PATHS
    ax = plotting.plot_run_plane(ds).axes[0]
    image = ax.get_images()[0]
    assert image.get_label() == "final positions"
    # The density counts every agent, recorded or not.
    assert int(np.ma.sum(image.get_array())) == n
    paths = _by_label(ax, "path").get_segments()
    assert len(paths) == PLANE_SAMPLE
    rec = ds["recorded_agent"].values
    final = ds["x_final"].values
    ends = _by_label(ax, "end").get_offsets()
    x = ds["x"].values
    for path, end in zip(paths, ends, strict=True):
        j = int(np.flatnonzero(np.all(x[0] == path[0], axis=1))[0])  # the recorded column
        np.testing.assert_array_equal(path[-1], final[rec[j]])
        np.testing.assert_array_equal(end, final[rec[j]])
    # No hairball: a large team's edges are the graph figure's.
    assert _by_label(ax, "communication edge") is None
    assert "40 of 3000 agents" in plotting.plot_run_plane(ds).get_suptitle()


def test_a_small_partial_recording_ends_every_agent_at_its_final_state():
    ds = _large(50, recorded=10)
    ax = plotting.plot_run_plane(ds).axes[0]
    assert len(_by_label(ax, "path").get_segments()) == 10
    np.testing.assert_array_equal(_by_label(ax, "end").get_offsets(), ds["x_final"].values)
    assert len(_by_label(ax, "communication edge").get_segments()) == 50


def test_every_figure_by_name_and_an_unknown_name(paper):
    _, ds = paper
    assert tuple(plotting.plot_run(ds)) == plotting.RUN_FIGURES
    for kind in plotting.RUN_FIGURES:
        assert list(plotting.plot_run(ds, kinds=(kind,))) == [kind]
    with pytest.raises(KhopInputError) as err:
        plotting.plot_run(ds, kinds=("planes",))
    message = str(err.value)
    assert "\n" not in message and all(k in message for k in plotting.RUN_FIGURES)


def test_the_transient_panels_cover_the_first_seconds(paper):
    from khop.plotting.transient import transient_end

    result, ds = paper
    t = ds["time"].values
    for name, rows in (("errors", 2), ("inputs", 4)):
        fig = plotting.plot_run(ds, kinds=(name,))[name]
        main, zoom = fig.axes[:rows], fig.axes[rows:]
        assert len(zoom) == rows
        end = zoom[0].get_xlim()[1]
        assert zoom[0].get_xlim()[0] == t[0] and t[0] < end < t[-1]
        assert main[0].get_xlim() == (t[0], t[-1])
        for ax in zoom:
            for line in ax.get_lines():
                xs = line.get_xdata()
                if len(xs) > 2:  # a curve, not the tolerance or the floor
                    # The window's own samples, every one, and the first past its edge.
                    inside = t[t <= end]
                    np.testing.assert_array_equal(xs, t[: len(inside) + 1])
    reads = plotting.run.RunReads(ds)
    assert transient_end(reads) == plotting.plot_run_errors(ds).axes[2].get_xlim()[1]


def test_the_shared_reads_draw_what_the_plane_and_graph_draw_alone(paper):
    _, ds = paper
    together = plotting.plot_run(ds, kinds=("plane", "graph"))
    alone = {"plane": plotting.plot_run_plane(ds), "graph": plotting.plot_run_graph(ds)}
    for name, fig in alone.items():
        assert plotting.figure_png(fig) == plotting.figure_png(together[name]), name
