"""Shared by every figure: the one DPI, the one PNG renderer, the log floor, the axes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "DPI",
    "EXACT_ZERO",
    "LOG_FLOOR",
    "MAX_POINTS",
    "REQUIRED",
    "TARGET_PANELS",
    "decimate",
    "figure_png",
    "save_figures",
]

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

#: A line is drawn through at most this many samples: about 2.5 per pixel of
#: the ~800 px wide axes, more than the eye or the antialiasing can tell apart.
MAX_POINTS = 2000

#: Above this many agents (or estimators of one target), one line each is
#: unreadable: the figure draws their distribution and names the worst few.
_LEGEND_LIMIT = 12
#: Run figures with one panel per target (inputs, estimates) show at most this many.
TARGET_PANELS = 4
#: Inches right of the axes for a legend that must hide nothing (bars, bands).
_LEGEND_MARGIN = 2.0
#: zlib level of the PNGs: 3 compresses these flat-coloured figures within
#: 5 % of the default 6, in two thirds of the time.
_PNG_LEVEL = 3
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
        A PNG of ``fig.get_size_inches() * DPI`` pixels: RGB where the
        figure is opaque (all of khop's), RGBA otherwise.
    """
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    buf = io.BytesIO()
    if not isinstance(fig.canvas, FigureCanvasAgg):
        # Not one of ours (pyplot's, a GUI's): let savefig swap canvases.
        fig.savefig(buf, format="png", dpi=DPI, pil_kwargs={"compress_level": _PNG_LEVEL})
        return buf.getvalue()
    dpi = fig.dpi
    try:
        fig.dpi = DPI  # a no-op for the figures of _figure, made at DPI
        fig.canvas.draw()
        image = Image.frombuffer("RGBA", fig.canvas.get_width_height(), fig.canvas.buffer_rgba())
    finally:
        fig.dpi = dpi
    # A white figure needs no alpha channel: a quarter fewer bytes to compress.
    if fig.patch.get_facecolor()[3] == 1.0:
        image = image.convert("RGB")
    image.save(buf, format="png", compress_level=_PNG_LEVEL)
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
    from khop.results.files import atomic_write

    folder = Path(folder)
    written = {}
    for name, fig in figures.items():
        png = figure_png(fig)
        path = folder / f"{name}.png"
        atomic_write(path, lambda p, png=png: p.write_bytes(png))
        written[f"figures/{name}"] = path
    return written


def decimate(t, *ys, max_points: int = MAX_POINTS) -> tuple[np.ndarray, ...]:
    """Curves thinned to at most ``max_points`` samples that keep every bucket's min and max.

    The samples are cut into equal buckets of consecutive times; in each, the
    sample where each curve is largest and the one where it is smallest are
    kept.  So a spike of one sample survives (an error plot must not hide
    one), as do the first and last samples.

    Parameters
    ----------
    t : ndarray, shape (n,)
    *ys : ndarray, shape (n,)
        One or more curves sampled at ``t``, all thinned at the same indices
        (the two edges of a band stay paired).
    max_points : int
        At least 4.

    Returns
    -------
    tuple of ndarray, each shape (m,)
        ``(t[idx], ys[0][idx], ...)`` with ``idx`` increasing, ``m <= max_points``
        and ``m == n`` when ``n <= max_points``.
    """
    t = np.asarray(t)
    ys = tuple(np.asarray(y) for y in ys)
    n = t.shape[0]
    if n <= max_points:
        return (t, *ys)
    # Two samples per curve and bucket, two more for the ends.
    buckets = max(1, (max_points - 2) // (2 * max(1, len(ys))))
    size = -(-n // buckets)
    count = -(-n // size)
    pad = count * size - n
    start = np.arange(count) * size
    picks = [np.array([0, n - 1])]
    for y in ys:
        v = y.astype(float)
        high = np.pad(v, (0, pad), constant_values=-np.inf).reshape(count, size)
        low = np.pad(v, (0, pad), constant_values=np.inf).reshape(count, size)
        picks += [start + np.argmax(high, axis=1), start + np.argmin(low, axis=1)]
    idx = np.unique(np.concatenate(picks))
    return (t[idx], *(y[idx] for y in ys))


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
    fig, spacing = _fixed_figure(nrows, ncols, height, width, left, right, top, bottom, hgap, wgap)
    fig.subplots_adjust(**spacing)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=sharex)
    return fig, axes


def _fixed_figure(nrows, ncols, height, width, left, right, top, bottom, hgap, wgap):
    """A figure of ``width x height * nrows`` inches and the grid spacing of its fixed margins.

    Returns
    -------
    fig : Figure
        With an Agg canvas attached, so saving needs no backend switch.
    spacing : dict
        ``left, right, bottom, top, hspace, wspace`` as ``subplots_adjust`` and
        ``add_gridspec`` take them, from the margins and gaps in inches.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h = height * nrows
    # "none", not None: a matplotlibrc asking for a layout engine must not
    # bring back the cost this fixed layout avoids.
    # Made at DPI, so that rendering needs no change of resolution, which
    # would invalidate every cached text extent.
    fig = Figure(figsize=(width, h), dpi=DPI, layout="none")
    FigureCanvasAgg(fig)
    ax_h = (h - top - bottom - hgap * (nrows - 1)) / nrows
    ax_w = (width - left - right - wgap * (ncols - 1)) / ncols
    spacing = dict(
        left=left / width, right=1 - right / width, bottom=bottom / h, top=1 - top / h,
        hspace=hgap / ax_h, wspace=wgap / ax_w,
    )  # fmt: skip
    return fig, spacing


def _legend(ax, *, outside: bool = False, ncols: int = 1) -> None:
    """A small legend: inside the upper right corner, or right of the axes.

    Outside (in the :data:`_LEGEND_MARGIN` a figure keeps for it) when the
    axes are full, as bands over many agents are, so that no spike is hidden.
    """
    if outside:
        ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    else:
        ax.legend(fontsize="small", loc="upper right", ncols=ncols)


def _panel_title(ax, text: str) -> None:
    """A small title over ``ax`` at a fixed height.

    A fixed ``y`` turns off matplotlib's search for tick labels above the
    axes (there are none here), which measured every tick label of the
    figure again on each draw: a third of the cost of a four-panel figure.
    """
    ax.set_title(text, fontsize="small", y=1.0)


def _colors(n: int) -> list[tuple]:
    """``n`` line colours: tab10's up to ten, else evenly spaced along viridis.

    Returns
    -------
    list of tuple, length n
        RGBA, from one call of the colormap on every index at once (a call
        per line cost seconds for the 10^5 agents of a large run).
    """
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "viridis"]
    # The same floats as cmap(i) and cmap(i / (n - 1)) one at a time.
    where = np.arange(n) if n <= 10 else np.arange(n) / max(1, n - 1)
    return [tuple(c) for c in cmap(where).tolist()]


#: Exponents written as superscript characters: "10" + "\u207b\u2074" is 10^-4.
_SUPERSCRIPT = str.maketrans(
    "-0123456789", "\u207b\u2070\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079"
)


def _decade_label(value: float, pos=None) -> str:
    """A major log tick's label, ``10`` and its exponent in superscript characters.

    Plain text, not mathtext: each renderer parses every mathtext label
    afresh, and the decade labels of the log axes were the most of them.
    """
    if not value > 0:
        return ""
    exponent = np.log10(value)
    if abs(exponent - round(exponent)) > 1e-9:
        return f"{value:g}"
    return "10" + str(int(round(exponent))).translate(_SUPERSCRIPT)


def _thin_log_ticks(ax) -> None:
    """Minor ticks at 2 and 5 of each decade on ``ax``'s log axes, not at all eight.

    Each tick is an artist to build and draw: with eight a decade and their
    grid lines, ticks were a quarter of the cost of saving a figure.  The
    decades are labelled by :func:`_decade_label`.  Call it after the last
    ``semilogy``/``loglog``, which reset the locators.
    """
    from matplotlib.ticker import FuncFormatter, LogLocator

    for axis in (ax.xaxis, ax.yaxis):
        if axis.get_scale() == "log":
            axis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
            axis.set_major_formatter(FuncFormatter(_decade_label))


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
