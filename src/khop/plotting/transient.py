"""The transient panels of the errors and inputs figures: the first seconds beside the whole run.

The observers converge in the first second or two of a run of 15 s: on the
whole run's axis their transient is a few pixels wide.  So each row of the
errors and inputs figures is two panels sharing one y axis: on the left,
linear in time, the first seconds (the *transient window*, the same for
both figures: :func:`transient_end`), drawn from the samples inside it
only, so no decimation over the whole run thins it; on the right, the
whole run, with the window shaded.
"""

from __future__ import annotations

import numpy as np

from khop.plotting.common import LOG_FLOOR, _fixed_figure

__all__ = ["transient_end", "transient_figure"]

#: A curve has settled once it stays within this fraction of its total
#: log-drop above its final level.
_SETTLED = 0.1
#: The window is 1.5 times the settling time, clamped to these fractions of the run.
_LEAST, _MOST = 0.02, 0.5


def settling_time(t, y) -> float:
    """When the positive curve ``y`` settles onto its final level, on a log scale.

    Its final level is the median of ``log10 y`` over the last tenth of the
    run (robust to the chatter of Euler's floor); it has settled once it stays
    below ``final + _SETTLED (max - final)`` for good.

    Parameters
    ----------
    t, y : ndarray, shape (n,)

    Returns
    -------
    float
        ``t[0]`` for a curve that never rose above its final level.
    """
    v = np.log10(np.maximum(np.asarray(y, dtype=float), LOG_FLOOR))
    final = float(np.median(v[-max(1, len(v) // 10) :]))
    top = float(v.max())
    if not top - final > 1e-9:
        return float(t[0])
    above = np.flatnonzero(v > final + _SETTLED * (top - final))
    return float(t[min(above[-1] + 1, len(t) - 1)])


def transient_end(reads) -> float:
    """The end of the transient window, the same for the errors and inputs figures.

    1.5 times the later settling time (:func:`settling_time`) of the largest
    state error and the largest input error over the agents, at least 2 %
    and at most half of the run.

    Parameters
    ----------
    reads : RunReads

    Returns
    -------
    float
        In seconds from the run's start.
    """

    def make():
        t = reads.values("time")
        span = float(t[-1] - t[0])
        settle = float(t[0])
        for name in ("state_error", "input_error"):
            norms = reads.norms(name)
            # The largest over the agents: the bands' top, or the few lines' own maximum.
            upper = (
                norms.bands[-1]
                if norms.bands is not None
                else (norms.lines.max(axis=1) if norms.lines.shape[1] else None)
            )
            if upper is not None:
                settle = max(settle, settling_time(t, upper))
        end = t[0] + 1.5 * (settle - t[0])
        return float(min(max(end, t[0] + _LEAST * span), t[0] + _MOST * span))

    return reads._once("transient", make)


def transient_figure(
    nrows: int,
    *,
    height: float = 2.6,
    width: float = 9.0,
    left: float = 0.85,
    right: float = 0.2,
    top: float = 0.5,
    bottom: float = 0.5,
    hgap: float = 0.2,
    wgap: float = 0.25,
):
    """A figure of ``nrows`` rows, each a transient panel left of a whole-run panel.

    Parameters
    ----------
    nrows : int
    height, width, left, right, top, bottom, hgap, wgap : float
        Inches, as :func:`khop.plotting.common._figure` takes them.

    Returns
    -------
    fig : Figure
        With an Agg canvas and no layout engine.  Its ``axes`` list holds the
        whole-run panels first (row order), then the transient panels.
    main : list of Axes, length nrows
        The whole run; x shared down the column, y with the row's transient panel.
    zoom : list of Axes, length nrows
        The transient window; x shared down the column.
    """
    fig, spacing = _fixed_figure(nrows, 2, height, width, left, right, top, bottom, hgap, wgap)
    grid = fig.add_gridspec(nrows, 2, width_ratios=(1.0, 2.2), **spacing)
    main, zoom = [], []
    for r in range(nrows):
        main.append(fig.add_subplot(grid[r, 1], sharex=main[0] if main else None))
    for r in range(nrows):
        zoom.append(fig.add_subplot(grid[r, 0], sharex=zoom[0] if zoom else None, sharey=main[r]))
    for r in range(nrows):
        main[r].tick_params(labelleft=False)
        if r < nrows - 1:
            main[r].tick_params(labelbottom=False)
            zoom[r].tick_params(labelbottom=False)
    return fig, main, zoom


def finish_transient(t, main, zoom, end: float) -> None:
    """Set the panels' time axes: the window on the transient panels, shaded on the others."""
    from matplotlib.ticker import MaxNLocator

    t0, t1 = float(t[0]), float(t[-1])
    # A narrow panel: four ticks are enough, and each tick is an artist to draw.
    zoom[0].xaxis.set_major_locator(MaxNLocator(nbins=4))
    zoom[0].set_xlim(t0, end)
    main[0].set_xlim(t0, t1)
    for ax in main:
        ax.axvspan(t0, end, color="0.92", lw=0, zorder=0)
    zoom[0].set_title(f"first {end:.3g} s", fontsize="small", y=1.0)
    main[-1].set_xlabel("time [s]")
    zoom[-1].set_xlabel("time [s]")
