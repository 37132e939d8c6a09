"""The plotting layer: one DPI, one save helper, one log floor labelled where values are 0."""

from __future__ import annotations

import ast
import io
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import khop
from khop import plotting
from khop.plotting import DPI, EXACT_ZERO, LOG_FLOOR, MAX_POINTS, TARGET_PANELS
from khop.studies.compare import Comparison, compare
from khop.studies.dt import DtStudy

SRC = Path(__file__).resolve().parents[1] / "src" / "khop"


@pytest.fixture(scope="module")
def run_ds():
    return khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 1.0})).to_xarray()


@pytest.fixture(scope="module")
def comparison():
    return compare(khop.builtin_scenario("paper").replace(simulation={"T": 0.5}))


def _study(implicit_floor: float) -> DtStudy:
    """A study built from rows, no runs: Euler's floor proportional to dt."""
    rows = []
    for method in ("euler", "implicit"):
        for dt in (1e-3, 2e-3, 4e-3):
            floor = 0.5 * dt if method == "euler" else implicit_floor
            rows.append(
                {
                    "method": method,
                    "dt": dt,
                    "steps": int(1 / dt),
                    "floor": floor,
                    "floor_relative": floor / 2,
                    "input_floor": floor,
                    "wall_time": 1e-3 / dt,
                    "objective_error_final": 1e-3,
                    "status": "ok",
                }
            )
    return DtStudy(khop.builtin_scenario("paper"), 1.0, tuple(rows))


def _every_figure(run_ds, comparison) -> dict:
    figures = {f"run/{k}": f for k, f in plotting.plot_run(run_ds).items()}
    figures |= {f"compare/{k}": f for k, f in plotting.plot_compare(comparison).items()}
    figures["study/dt"] = plotting.plot_study_dt(_study(0.0))
    return figures


def _png_size(png: bytes) -> tuple[int, int]:
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        return im.size


def _has_exact_zero_label(ax) -> bool:
    return any(t.get_text().strip() == EXACT_ZERO for t in ax.texts)


def _synthetic(n_agents: int, *, n_time: int = 400, crowd: int = 0, seed: int = 0):
    """A run's Dataset made up, not simulated: the variables the run figures read.

    Agent ``l`` is estimated by one random agent, agent 5 also by ``crowd``
    more.  Agent 7 (of 7 or more) is planted as the worst: the largest final
    state and input errors, the state farthest from the others at the end,
    with a one-sample spike in its state error; agent 5 has the largest
    initial state error.  Some errors reach exactly 0, as the implicit
    method's do.
    """
    import xarray as xr

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 15.0, n_time)
    agents = np.arange(1, n_agents + 1)
    decay = np.exp(-t[:, None] * rng.uniform(0.5, 3.0, n_agents))
    x = 1.0 + rng.normal(0.0, 3.0, (n_agents, 2))[None] * decay[..., None]
    x[:, 6, 0] += 6.0 * np.exp(-0.1 * t)
    u = np.gradient(x, t, axis=0)
    target = np.r_[agents, np.full(crowd, 5)]
    estimator = rng.integers(1, n_agents + 1, target.size)
    offset = rng.normal(0.0, 1.0, (target.size, 2))[None]
    xhat = x[:, target - 1] + offset * np.exp(-4.0 * t)[:, None, None]
    uhat = u[:, target - 1] + offset * np.exp(-3.0 * t)[:, None, None]
    err = rng.uniform(1.0, 10.0, n_agents) * np.exp(-t[:, None] * rng.uniform(2.0, 8.0, n_agents))
    err[err < 1e-14] = 0.0
    err[:, 4] = 50.0 * np.exp(-3.0 * t)
    err[:, 6] = 5.0 * np.exp(-0.5 * t)
    err[n_time // 2, 6] = 500.0  # a one-sample spike
    return xr.Dataset(
        {
            "x": (("time", "agent", "component"), x),
            "u": (("time", "agent", "component"), u),
            "xhat": (("time", "pair", "component"), xhat),
            "uhat": (("time", "pair", "component"), uhat),
            "state_error": (("time", "agent"), err),
            "input_error": (("time", "agent"), 2.0 * err),
            "objective_error": (("time",), np.exp(-t)),
            "omega": (("agent",), np.ones(n_agents)),
        },
        coords={
            "time": t,
            "agent": agents,
            "component": [0, 1],
            "pair": np.arange(target.size),
            "estimator": ("pair", estimator),
            "target": ("pair", target),
        },
        attrs={"scenario_name": "synthetic", "tolerance": 0.01},
    )


@pytest.fixture(scope="module")
def thousand():
    return _synthetic(1000, crowd=20)


def _legend_texts(ax) -> list[str]:
    legend = ax.get_legend()
    return [] if legend is None else [t.get_text() for t in legend.get_texts()]


def _inside(fig) -> bool:
    w, h = fig.get_size_inches()
    box = fig.get_tightbbox(fig.canvas.get_renderer())  # inches
    return box.x0 >= -1e-6 and box.y0 >= -1e-6 and box.x1 <= w + 1e-6 and box.y1 <= h + 1e-6


# ----------------------------------------------------------------- one DPI, one helper
def test_every_figure_renders_at_the_one_dpi(run_ds, comparison, tmp_path):
    figures = _every_figure(run_ds, comparison)
    assert len(figures) == len(plotting.RUN_FIGURES) + 5
    for name, fig in figures.items():
        w, h = fig.get_size_inches()
        png = plotting.figure_png(fig)
        assert png.startswith(b"\x89PNG\r\n\x1a\n")
        assert _png_size(png) == (round(w * DPI), round(h * DPI)), name
    # save_figures writes exactly what figure_png renders.
    run = {k.split("/")[1]: f for k, f in figures.items() if k.startswith("run/")}
    written = plotting.save_figures(run, tmp_path / "figs")
    assert set(written) == {f"figures/{k}" for k in run}
    for key, path in written.items():
        assert path.read_bytes() == plotting.figure_png(run[key.split("/")[1]])
    assert not list((tmp_path / "figs").glob(".*"))


def test_figures_use_a_fixed_layout_that_keeps_every_label_inside(run_ds, comparison):
    for name, fig in _every_figure(run_ds, comparison).items():
        # A layout engine would run again on every save.
        assert fig.get_layout_engine() is None, name
        w, h = fig.get_size_inches()
        box = fig.get_tightbbox(fig.canvas.get_renderer())  # inches
        assert box.x0 >= -1e-6 and box.y0 >= -1e-6, name
        assert box.x1 <= w + 1e-6 and box.y1 <= h + 1e-6, name


def test_figure_names_say_what_they_draw():
    figures = [n for n in plotting.__all__ if n.startswith("plot_")]
    assert len(set(figures)) == len(figures)
    assert all(re.fullmatch(r"plot_(run|compare|study)(_\w+)?", n) for n in figures), figures
    assert not hasattr(plotting, "plot_objective")  # once two functions of two signatures


# ----------------------------------------------------------------- one layer
def test_compare_study_and_report_draw_nothing_themselves():
    # Every figure is the plotting layer's: the studies and the reports import
    # no matplotlib, and importing them loads none.
    from test_layers import PACKAGE

    for layer in ("studies", "report"):
        for path in sorted((PACKAGE / layer).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                names = (
                    [a.name for a in node.names] if isinstance(node, ast.Import)
                    else [node.module or ""] if isinstance(node, ast.ImportFrom) else []
                )
                assert not any(n.split(".")[0] == "matplotlib" for n in names), path
    code = (
        "import sys, khop, khop.studies.compare, khop.studies.dt, khop.report.run, khop.plotting; "
        "assert 'matplotlib' not in sys.modules, sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_plotting_imports_without_matplotlib():
    code = "import sys; sys.modules['matplotlib'] = None; import khop.plotting, khop.report.run"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_plot_methods_delegate_to_the_plotting_layer(comparison):
    # Each object's plot() returns the plotting layer's figures of that object's own data.
    from matplotlib.figure import Figure

    assert isinstance(comparison, Comparison)
    figs = comparison.plot()
    assert set(figs) == {"objective", "spectra", "communication", "convergence"}
    assert all(isinstance(f, Figure) for f in figs.values())
    assert figs["objective"].get_suptitle() == f"Objective error ({comparison.scenario.name})"
    lines = {line.get_label(): line for line in figs["objective"].axes[0].get_lines()}
    for name, result in comparison.results.items():
        np.testing.assert_array_equal(lines[name].get_xdata(), result.t)
        want = np.maximum(result.objective_errors(), LOG_FLOOR)
        np.testing.assert_array_equal(lines[name].get_ydata(), want, err_msg=name)

    # The study's rows, by hand: Euler's floor_relative = 0.5 dt / 2, wall time 1e-3 / dt;
    # the implicit floor is exactly 0, drawn on the log floor.
    fig = _study(0.0).plot()
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    assert fig.get_suptitle() == "Step-size study: paper-consensus, T = 1 s"
    floor_ax, time_ax = fig.axes
    drawn = {line.get_label(): line for line in floor_ax.get_lines()}
    np.testing.assert_array_equal(drawn["euler"].get_xdata(), [1e-3, 2e-3, 4e-3])
    np.testing.assert_allclose(drawn["euler"].get_ydata(), [2.5e-4, 5e-4, 1e-3])
    np.testing.assert_array_equal(drawn["implicit (exactly 0)"].get_ydata(), [LOG_FLOOR] * 3)
    timed = {line.get_label(): line for line in time_ax.get_lines()}
    np.testing.assert_allclose(timed["euler"].get_ydata(), [1.0, 0.5, 0.25])

    # A run: one states panel per component, one line per agent holding its x.
    run = comparison.results["khop"]
    figs = run.plot()
    assert tuple(figs) == plotting.RUN_FIGURES
    assert all(isinstance(f, Figure) for f in figs.values())
    n_samples, n_agents, dim = run.trajectory.x.shape
    assert n_samples <= MAX_POINTS  # drawn undecimated: every sample is on the line
    assert len(figs["states"].axes) == dim
    for component, ax in enumerate(figs["states"].axes):
        drawn = {line.get_label(): line.get_ydata() for line in ax.get_lines()}
        assert len(drawn) == n_agents
        for agent, label in enumerate(run.system.network.labels):
            want = run.trajectory.x[:, agent, component]
            np.testing.assert_array_equal(drawn[f"agent {label}"], want)


def test_comparison_figures(comparison):
    figs = comparison.plot()
    assert set(figs) == {"objective", "spectra", "communication", "convergence"}
    ax = figs["objective"].axes[0]
    assert ax.get_yscale() == "log"
    colors = {line.get_label(): line.get_color() for line in ax.get_lines()}
    # The same colour per run in every comparison figure.
    assert colors["khop"] == "tab:blue" and colors["predecessor"] == "tab:orange"
    bars = figs["communication"].axes[1].get_legend_handles_labels()[1]
    assert [b.split()[0] for b in bars] == ["khop", "predecessor", "centralised"]


# ----------------------------------------------------------------- the log floor
def _lowest(ax) -> float:
    return min(float(np.nanmin(line.get_ydata())) for line in ax.get_lines())


def test_run_errors_label_the_floor_only_where_an_error_is_exactly_zero(run_ds):
    # Forward Euler chatters: no error of this run is exactly 0.
    assert np.all(run_ds["state_error"].values > 0) and np.all(run_ds["input_error"].values > 0)
    fig = plotting.plot_run_errors(run_ds)
    assert not any(_has_exact_zero_label(ax) for ax in fig.axes)

    zeroed = run_ds.copy(deep=True)
    zeroed["state_error"].values[-50:, 1] = 0.0  # as the implicit method gives
    fig = plotting.plot_run_errors(zeroed)
    state_ax, input_ax = fig.axes[:2]  # the whole run's panels; then the transient's
    assert _has_exact_zero_label(state_ax) and not _has_exact_zero_label(input_ax)
    assert _lowest(state_ax) == LOG_FLOOR
    floor_lines = [
        line for line in state_ax.get_lines() if list(line.get_ydata()) == [LOG_FLOOR] * 2
    ]
    assert len(floor_lines) == 1 and floor_lines[0].get_linestyle() == ":"


def test_values_below_the_floor_are_clipped_but_not_called_zero(run_ds):
    tiny = run_ds.copy(deep=True)
    tiny["objective_error"].values[-50:] = 1e-20
    fig = plotting.plot_run_objective(tiny)
    assert _lowest(fig.axes[0]) == LOG_FLOOR
    assert not _has_exact_zero_label(fig.axes[0])
    tiny["objective_error"].values[-50:] = 0.0
    assert _has_exact_zero_label(plotting.plot_run_objective(tiny).axes[0])


def test_study_labels_the_implicit_methods_exact_zero():
    fig = plotting.plot_study_dt(_study(0.0))
    floor_ax, time_ax = fig.axes
    assert _has_exact_zero_label(floor_ax) and not _has_exact_zero_label(time_ax)
    assert _lowest(floor_ax) == LOG_FLOOR
    assert any("exactly 0" in t for t in floor_ax.get_legend_handles_labels()[1])
    fig = plotting.plot_study_dt(_study(1e-9))
    assert not _has_exact_zero_label(fig.axes[0])
    assert _lowest(fig.axes[0]) > LOG_FLOOR


def test_one_log_floor(run_ds):
    # Exact zeros are drawn at the plotting layer's one floor, with its dotted line.
    from khop.plotting.common import LOG_FLOOR

    zeroed = run_ds.copy()
    zeroed["state_error"] = zeroed["state_error"] * 0.0
    fig = plotting.plot_run_errors(zeroed)
    drawn = [line.get_ydata() for ax in fig.axes for line in ax.get_lines()]
    assert any(np.all(np.asarray(y) == LOG_FLOOR) for y in drawn if len(y) > 2)


def test_log_axes_have_minor_ticks_at_2_and_5_only(run_ds):
    # Fewer tick artists: a quarter of the cost of saving, and a lighter grid.
    fig = plotting.plot_run_errors(run_ds)
    for ax in fig.axes:
        locs = ax.yaxis.get_minorticklocs()
        mantissas = np.round(locs / 10 ** np.floor(np.log10(locs)), 6)
        assert len(locs) > 0 and set(mantissas) <= {2.0, 5.0}


# ----------------------------------------------------------------- decimation
def test_decimate_keeps_the_ends_and_every_spike():
    rng = np.random.default_rng(1)
    n = 50_001
    t = np.linspace(0.0, 15.0, n)
    y = np.exp(-t) * rng.uniform(0.5, 1.5, n)
    # One-sample spikes and dips, further apart than the ~100 samples that
    # one drawn sample stands for (closer ones would share one pixel column).
    spikes = np.linspace(500, n - 1500, 30).astype(int)
    y[spikes] = 10.0 + np.arange(30)
    dips = spikes + 700
    y[dips] = -1.0
    band_hi = y + 1.0
    td, yd, hd = plotting.decimate(t, y, band_hi)
    assert len(td) <= MAX_POINTS and len(td) == len(yd) == len(hd)
    assert np.all(np.diff(td) > 0)
    assert td[0] == t[0] and td[-1] == t[-1] and yd[0] == y[0] and yd[-1] == y[-1]
    # No spike or dip is lost; the band's edges stay paired at the same times.
    assert set(y[spikes]) <= set(yd) and np.count_nonzero(yd == -1.0) == 30
    np.testing.assert_array_equal(hd, yd + 1.0)
    # Short curves are drawn whole.
    short = plotting.decimate(t[:100], y[:100])
    np.testing.assert_array_equal(short[1], y[:100])


def test_long_runs_are_drawn_through_at_most_max_points_without_hiding_a_spike():
    ds = _synthetic(8, n_time=3 * MAX_POINTS)
    err = ds["state_error"].values
    ax = plotting.plot_run_errors(ds).axes[0]
    lines = [line for line in ax.get_lines() if line.get_label().startswith("agent")]
    assert len(lines) == 8
    for line, i in zip(lines, range(8), strict=True):
        y = line.get_ydata()
        assert len(y) <= MAX_POINTS
        assert y.max() == max(err[:, i].max(), LOG_FLOOR)  # the spike of agent 7 included
        assert line.get_xdata()[-1] == ds["time"].values[-1]
    for fig in plotting.plot_run(ds).values():
        for a in fig.axes:
            assert all(len(line.get_xdata()) <= MAX_POINTS for line in a.get_lines())


# ----------------------------------------------------------------- many agents
def test_above_the_legend_limit_the_figures_draw_the_distribution(thousand):
    ds = thousand
    states = plotting.plot_run_states(ds)
    errors = plotting.plot_run_errors(ds)
    for fig in (states, errors):
        for ax in fig.axes:
            # median, three worst agents, tolerance and floor: no line per agent
            assert len(ax.get_lines()) <= 6
            assert len(ax.collections) == 2  # the range and the 10-90 % band
        assert _inside(fig)
    # The worst agent is named, in both panels of the errors and in x_1.
    assert "agent 7" in _legend_texts(states.axes[0])
    assert all("agent 7" in _legend_texts(ax) for ax in errors.axes[:2])
    assert "median" in _legend_texts(errors.axes[0])
    # The bands span all agents: the range reaches the spike of the worst.
    top = errors.axes[0].collections[0].get_paths()[0].vertices[:, 1].max()
    assert top == ds["state_error"].values.max()
    # The legends right of the axes stay inside the figure.
    for name, fig in plotting.plot_run(ds).items():
        assert fig.get_layout_engine() is None and _inside(fig), name


def test_the_distribution_keeps_exact_zeros_on_the_labelled_floor(thousand):
    assert np.any(thousand["state_error"].values == 0)
    ax = plotting.plot_run_errors(thousand).axes[0]
    assert _has_exact_zero_label(ax)
    median = next(line for line in ax.get_lines() if line.get_label() == "median")
    assert median.get_ydata().min() == LOG_FLOOR


def test_the_legend_limit_is_where_lines_give_way_to_the_distribution():
    at_limit = plotting.plot_run_states(_synthetic(12)).axes[0]
    assert len(at_limit.get_lines()) == 12 and not at_limit.collections
    above = plotting.plot_run_states(_synthetic(13)).axes[0]
    assert len(above.get_lines()) <= 4 and len(above.collections) == 2


def test_a_target_with_many_estimators_draws_their_distribution(thousand):
    fig = plotting.plot_run_estimates(thousand)
    panel = next(ax for ax in fig.axes if ax.get_title().startswith("target l = 5:"))
    assert "21 estimates" in panel.get_title()
    assert len(panel.get_lines()) <= 5  # truth, median, three worst estimates
    assert _inside(fig)


# ----------------------------------------------------------------- target subsets
def test_inputs_of_a_subset_say_how_many_of_how_many_and_which():
    ds = _synthetic(10)
    fig = plotting.plot_run_inputs(ds)
    assert len(fig.axes) == 2 * TARGET_PANELS  # each beside its transient panel
    title = fig.get_suptitle()
    assert f"{TARGET_PANELS} of 10 targets" in title and "largest final input error" in title
    # Largest final error first; ties (exact zeros) to the slower mean log-error.
    err = np.maximum(ds["input_error"].values, LOG_FLOOR)
    rank = np.lexsort((-np.log10(err).mean(axis=0), -err[-1]))
    slowest = ds["agent"].values[rank[:TARGET_PANELS]]
    panels = fig.axes[:TARGET_PANELS]
    shown = [ax.get_title().split(";")[0].removeprefix("input of l = ") for ax in panels]
    assert shown == [str(a) for a in slowest]
    assert shown[0] == "7"


def test_inputs_of_every_target_say_so(run_ds):
    fig = plotting.plot_run_inputs(run_ds)
    assert "all 4 targets" in fig.get_suptitle()
    assert len(fig.axes) == 2 * 4


def test_report_captions_name_the_subset():
    from khop.report.run import _run_captions

    few, many = _run_captions(3), _run_captions(10)
    assert "all 3 targets" in few["inputs"] and "all 3 targets" in few["estimates"]
    assert f"{TARGET_PANELS} of 10 targets" in many["inputs"]
    assert "largest final input error" in many["inputs"]
    assert "largest initial state error" in many["estimates"]


# ----------------------------------------------------------------- the estimates figure
def test_estimates_show_each_target_beside_each_of_its_estimates(run_ds):
    fig = plotting.plot_run(run_ds)["estimates"]
    target = run_ds["target"].values
    estimator = run_ds["estimator"].values
    assert len(fig.axes) == 4 and "all 4 targets" in fig.get_suptitle()
    t = run_ds["time"].values
    for ax in fig.axes:
        label = int(ax.get_title().split(":")[0].removeprefix("target l = "))
        lines = ax.get_lines()
        thick = [line for line in lines if line.get_linewidth() >= 2]
        thin = [line for line in lines if line.get_linewidth() < 2]
        assert len(thick) == 1 and thick[0].get_label() == "true"
        np.testing.assert_array_equal(
            thick[0].get_ydata(), run_ds["x"].values[: len(thick[0].get_ydata()), label - 1, 0]
        )
        assert sorted(line.get_label() for line in thin) == sorted(
            f"by {e}" for e in estimator[target == label]
        )
        # Estimates start at 0 and end on the truth.
        for line in thin:
            assert line.get_ydata()[0] == 0.0
            assert abs(line.get_ydata()[-1] - thick[0].get_ydata()[-1]) < 0.05
    assert fig.axes[-1].get_xlim()[1] <= t[-1]


def test_estimates_cut_the_time_axis_where_they_converge_and_say_so():
    import khop

    ds = khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 5.0})).to_xarray()
    fig = plotting.plot_run_estimates(ds)
    end = fig.axes[-1].get_xlim()[1]
    assert 0.1 < end < 2.5  # the transient, not the 5 s
    assert f"the first {end:.3g} s of 5 s" in fig.get_suptitle()
    assert "within tolerance 0.01" in fig.get_suptitle()
    # The shown estimates are within tolerance of the truth by then.
    assert np.all(ds["state_error"].values[ds["time"].values >= end] < 0.01)


def test_estimates_of_a_subset_pick_the_largest_initial_errors(thousand):
    fig = plotting.plot_run_estimates(thousand)
    assert f"{TARGET_PANELS} of 1000 targets" in fig.get_suptitle()
    initial = thousand["state_error"].values[0]
    worst = thousand["agent"].values[np.argsort(-initial)[:TARGET_PANELS]]
    shown = [int(ax.get_title().split(":")[0].removeprefix("target l = ")) for ax in fig.axes]
    assert shown == list(worst)
