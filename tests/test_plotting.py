"""The plotting layer: one DPI, one save helper, one log floor labelled where values are 0."""

from __future__ import annotations

import io
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import khop
from khop import plotting
from khop.comparison import Comparison, compare
from khop.plotting import DPI, EXACT_ZERO, LOG_FLOOR
from khop.study import DtStudy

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


# ----------------------------------------------------------------- one DPI, one helper
def test_every_figure_renders_at_the_one_dpi(run_ds, comparison, tmp_path):
    figures = _every_figure(run_ds, comparison)
    assert len(figures) == 9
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
    for name in ("comparison", "study", "report"):
        src = (SRC / f"{name}.py").read_text()
        assert "matplotlib" not in src, name
        assert "savefig" not in src and "dpi" not in src.lower(), name
    code = (
        "import sys, khop, khop.comparison, khop.study, khop.report, khop.plotting; "
        "assert 'matplotlib' not in sys.modules, sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_plotting_imports_without_matplotlib():
    code = "import sys; sys.modules['matplotlib'] = None; import khop.plotting, khop.report"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_plot_methods_delegate_to_the_plotting_layer(comparison, monkeypatch):
    calls = []
    monkeypatch.setattr(plotting, "plot_compare", lambda c: calls.append(c) or "compare")
    monkeypatch.setattr(plotting, "plot_study_dt", lambda s: calls.append(s) or "study")
    study = _study(0.0)
    assert Comparison.plot(comparison) == "compare"
    assert study.plot() == "study"
    assert calls == [comparison, study]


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
    state_ax, input_ax = fig.axes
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


def test_one_log_floor():
    # The floor is written once, in the plotting layer.
    layer = sorted((SRC / "plotting").glob("*.py"))
    assert sum(path.read_text().count("1e-16") for path in layer) == 1
    for name in ("comparison", "study", "report"):
        assert "1e-16" not in (SRC / f"{name}.py").read_text(), name


def test_log_axes_have_minor_ticks_at_2_and_5_only(run_ds):
    # Fewer tick artists: a quarter of the cost of saving, and a lighter grid.
    fig = plotting.plot_run_errors(run_ds)
    for ax in fig.axes:
        locs = ax.yaxis.get_minorticklocs()
        mantissas = np.round(locs / 10 ** np.floor(np.log10(locs)), 6)
        assert len(locs) > 0 and set(mantissas) <= {2.0, 5.0}
