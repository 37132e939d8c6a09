"""Shared by every figure: the one DPI, the one PNG renderer, the log floor, the axes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["DPI", "EXACT_ZERO", "LOG_FLOOR", "REQUIRED", "figure_png", "save_figures"]

#: Every figure is rendered at this resolution, for files and reports alike.
DPI = 110
#: Errors on log axes are drawn no lower than this (exact zeros included).
LOG_FLOOR = 1e-16
#: The label of the dotted line at :data:`LOG_FLOOR` when some value is exactly 0.
EXACT_ZERO = "exact 0"

#: What the run figures read from a run's Dataset (variables and coordinates).
REQUIRED = (
    "x",
    "u",
    "xhat",
    "uhat",
    "state_error",
    "input_error",
    "objective_error",
    "omega",
    "time",
    "agent",
    "target",
    "estimator",
)

#: Above this many agents, per-agent legends are dropped and lines thinned.
_LEGEND_LIMIT = 12
#: Input-estimate panels show at most this many targets.
_INPUT_TARGETS = 4
#: One colour per run of a comparison, the same in every comparison figure.
_SCHEME_COLORS = {"khop": "tab:blue", "predecessor": "tab:orange", "centralised": "tab:green"}


def figure_png(fig) -> bytes:
    """A figure as PNG bytes at :data:`DPI`: the one place figures are rendered.

    Parameters
    ----------
    fig : matplotlib.figure.Figure

    Returns
    -------
    bytes
        A PNG of ``fig.get_size_inches() * DPI`` pixels.
    """
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def save_figures(figures: dict, folder: str | Path) -> dict[str, Path]:
    """Write each figure as ``folder/<name>.png`` (via :func:`figure_png`), atomically.

    Parameters
    ----------
    figures : dict of str to Figure
    folder : str or Path
        Created if missing.

    Returns
    -------
    dict
        ``"figures/<name>"`` -> the path written.
    """
    from khop.fileio import atomic_write

    folder = Path(folder)
    written = {}
    for name, fig in figures.items():
        png = figure_png(fig)
        path = folder / f"{name}.png"
        atomic_write(path, lambda p, png=png: p.write_bytes(png))
        written[f"figures/{name}"] = path
    return written


def _figure(
    nrows: int,
    ncols: int = 1,
    *,
    height: float = 2.6,
    width: float = 7.5,
    sharex: bool = False,
    left: float = 0.85,
    right: float = 0.2,
    top: float = 0.5,
    bottom: float = 0.5,
    hgap: float = 0.2,
    wgap: float = 0.3,
):
    """A figure with an ``nrows x ncols`` grid of axes placed by fixed margins.

    Parameters
    ----------
    nrows, ncols : int
    height : float
        Inches per row; the figure is ``width x height * nrows`` inches.
    width : float
    sharex : bool
        Share the x axis (and show its tick labels on the bottom row only).
    left, right, top, bottom, hgap, wgap : float
        Margins and the gaps between rows and between columns, in inches.

    Returns
    -------
    fig : Figure
        With an Agg canvas attached, so saving needs no backend switch.
    axes : ndarray of Axes, shape (nrows, ncols)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h = height * nrows
    # "none", not None: a matplotlibrc asking for a layout engine must not
    # bring back the cost this fixed layout avoids.
    fig = Figure(figsize=(width, h), layout="none")
    FigureCanvasAgg(fig)
    ax_h = (h - top - bottom - hgap * (nrows - 1)) / nrows
    ax_w = (width - left - right - wgap * (ncols - 1)) / ncols
    fig.subplots_adjust(
        left=left / width,
        right=1 - right / width,
        bottom=bottom / h,
        top=1 - top / h,
        hspace=hgap / ax_h,
        wspace=wgap / ax_w,
    )
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=sharex)
    return fig, axes


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "viridis"]
    return [cmap(i if n <= 10 else i / max(1, n - 1)) for i in range(n)]


def _thin_log_ticks(ax) -> None:
    """Minor ticks at 2 and 5 of each decade on ``ax``'s log axes, not at all eight.

    Each tick is an artist to build and draw: with eight a decade and their
    grid lines, ticks were a quarter of the cost of saving a figure.  Call it
    after the last ``semilogy``/``loglog``, which reset the locators.
    """
    from matplotlib.ticker import LogLocator

    for axis in (ax.xaxis, ax.yaxis):
        if axis.get_scale() == "log":
            axis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))


def _floored(values) -> tuple[np.ndarray, bool]:
    """Values for a log axis, clipped at :data:`LOG_FLOOR`, and whether any is exactly 0."""
    v = np.asarray(values, dtype=float)
    return np.maximum(v, LOG_FLOOR), bool(np.any(v == 0))


def _mark_exact_zero(ax) -> None:
    """Say on ``ax`` what its bottom means: a dotted line at the floor, labelled."""
    ax.axhline(LOG_FLOOR, color="0.45", ls=":", lw=1)
    # x in axes units, y in data units: the label stays on the line at any zoom;
    # lifted a few points so that markers sitting on the line do not cover it.
    ax.annotate(
        EXACT_ZERO,
        xy=(0.0, LOG_FLOOR),
        xycoords=ax.get_yaxis_transform(),
        xytext=(4, 4),
        textcoords="offset points",
        ha="left",
        va="bottom",
        fontsize="small",
        color="0.35",
    )
