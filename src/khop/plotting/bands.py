"""Many curves drawn as their distribution, and the worst of them picked out.

Above :data:`khop.plotting.common._LEGEND_LIMIT` agents a run figure draws
the distribution over agents (median, the :data:`_BAND` band, the range)
and the lines of the :data:`_WORST` worst, ranked by :func:`_worst`.  The
quantiles (:func:`_bands`) and the ranking keys (:func:`_rank_keys`) are
computed apart from the drawing (:func:`_draw_bands`, :func:`_ranked`), so
that what several figures share is computed once
(:class:`khop.plotting.reads.Norms`).
"""

from __future__ import annotations

import numpy as np

from khop.plotting.common import _LEGEND_LIMIT, LOG_FLOOR, _floored, decimate

__all__: list[str] = []

#: How many of the worst agents a distribution names, and their colours.
_WORST = 3
_WORST_COLORS = ("tab:red", "tab:orange", "tab:purple")
#: The inner band of a distribution: these quantiles over agents.
_BAND = (0.1, 0.9)


def _worst(scores, k: int = _WORST, *, at: int = -1) -> np.ndarray:
    """The ``k`` columns of ``scores`` highest at row ``at``: at the end, the slowest.

    Parameters
    ----------
    scores : ndarray, shape (n_time, m)
        Nonnegative (errors, distances).
    k : int
    at : int
        The row ranked: -1 (the final values) or 0 (the initial ones).

    Returns
    -------
    ndarray of int, shape (min(k, m),)
        Worst first: largest value at row ``at``; ties (exact zeros all)
        broken by the larger mean of ``log10`` over the run, the slower
        convergence (:func:`_rank_keys`, :func:`_ranked`).
    """
    row, mean_log = _rank_keys(scores, at)
    return _ranked(row, mean_log, k)


def _rank_keys(scores, at: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """What :func:`_worst` ranks the columns of ``scores`` by: their row ``at``, their mean log.

    Parameters
    ----------
    scores : ndarray, shape (n_time, m)
    at : int

    Returns
    -------
    row : ndarray, shape (m,)
        ``scores[at]`` floored at :data:`LOG_FLOOR`.
    mean_log : ndarray, shape (m,)
        Each column's mean of ``log10`` of its floored values.

    Notes
    -----
    Each column's mean is taken over its own contiguous copy (one row of
    the transpose), so it is the same float whichever other columns come
    with it: keys of every agent, made once, rank any subset of them as
    the subset's own keys would (:class:`khop.plotting.reads.Norms`).
    """
    v = np.maximum(np.asarray(scores, dtype=float), LOG_FLOOR)
    mean_log = np.log10(np.ascontiguousarray(v.T)).mean(axis=1)
    return v[at], mean_log


def _ranked(row, mean_log, k: int) -> np.ndarray:
    """The ``k`` positions with the largest ``row``, ties to the larger ``mean_log``, worst first.

    Parameters
    ----------
    row, mean_log : ndarray, shape (m,)
        :func:`_rank_keys` of some columns.
    k : int

    Returns
    -------
    ndarray of int, shape (min(k, m),)
    """
    order = np.lexsort((-np.asarray(mean_log), -np.asarray(row)))
    return order[:k]


def _distribution(
    ax, t, values, labels, worst, *, what: str = "agents", log: bool = False, color="tab:blue"
) -> bool:
    """Draw many curves as their distribution: median, bands, and a few named curves.

    Parameters
    ----------
    ax : Axes
    t : ndarray, shape (n_time,)
    values : ndarray, shape (n_time, m)
        One column per agent (or estimator).
    labels : sequence, length m
        Legend labels of the columns.
    worst : sequence of int
        Columns drawn as lines of their own, labelled, in :data:`_WORST_COLORS`.
    what : str
        What a column is, for the legend ("agents", "estimates").
    log : bool
        Floor the values at :data:`LOG_FLOOR` and use a log y axis.
    color : color
        Of the median and the bands.

    Returns
    -------
    bool
        Whether some value is exactly 0 (always False unless ``log``).
    """
    v = np.asarray(values, dtype=float)
    zeros = False
    if log:
        v, zeros = _floored(v)
    worst = list(worst)
    lines = v[:, worst]
    _draw_bands(
        ax, t, _bands(v), v.shape[1], lines, [labels[j] for j in worst], what=what, log=log,
        color=color,
    )  # fmt: skip
    return zeros


def _bands(values) -> np.ndarray:
    """What :func:`_draw_bands` draws of many curves: their range, inner band and median.

    Parameters
    ----------
    values : ndarray, shape (n_time, m)

    Returns
    -------
    ndarray, shape (5, n_time)
        Per sample, the quantiles 0, :data:`_BAND` [0], 0.5, :data:`_BAND` [1]
        and 1 over the ``m`` columns.
    """
    return np.quantile(values, (0.0, _BAND[0], 0.5, _BAND[1], 1.0), axis=1)


def _draw_bands(
    ax, t, bands, m: int, lines, labels, *, what: str, log: bool = False, color="tab:blue"
) -> None:
    """Draw the distribution of ``m`` curves from its :func:`_bands`, and a few of the curves.

    Parameters
    ----------
    ax : Axes
    t : ndarray, shape (n_time,)
    bands : ndarray, shape (5, n_time)
        :func:`_bands` of the curves (floored already on a log axis).
    m : int
        How many curves they are, for the legend.
    lines : ndarray, shape (n_time, w)
        The curves drawn on their own, labelled, in :data:`_WORST_COLORS`.
    labels : sequence, length w
    what : str
        What a curve is ("agents", "targets", "estimates").
    log : bool
        A log y axis.
    color : color
        Of the median and the bands.
    """
    lo, q_lo, med, q_hi, hi = bands
    # A polygon each, not m lines: the cost and the ink no longer grow with m.
    ax.fill_between(*decimate(t, lo, hi), color=color, alpha=0.13, lw=0, label=f"all {m} {what}")
    band = f"{100 * _BAND[0]:.0f}\u2013{100 * _BAND[1]:.0f} % of {what}"
    ax.fill_between(*decimate(t, q_lo, q_hi), color=color, alpha=0.3, lw=0, label=band)
    ax.plot(*decimate(t, med), color=color, lw=1.6, label="median")
    for k, label in enumerate(labels):
        ax.plot(*decimate(t, lines[:, k]), color=_WORST_COLORS[k], lw=1.0, label=str(label))
    if log:
        ax.set_yscale("log")


def _estimator_lines(ax, t, truth, estimates, names, *, ls, lw, worst=None) -> str:
    """Each estimate of one target as a line or, when there are many, as their distribution.

    Parameters
    ----------
    ax : Axes
    t : ndarray, shape (n_time,)
    truth : ndarray, shape (n_time,)
    estimates : ndarray, shape (n_time, m)
        One column per estimator.
    names : sequence, length m
        The estimators' labels.
    ls, lw : str, float
        Line style and width of an estimate.
    worst : ndarray of int, optional
        The columns drawn as lines among many (default: the farthest from the
        truth at the end of ``t``); a panel on part of a run passes the whole run's.

    Returns
    -------
    str
        How the estimates are drawn, for the panel's title.
    """
    m = estimates.shape[1]
    if m <= _LEGEND_LIMIT:
        for k in range(m):
            ax.plot(
                *decimate(t, estimates[:, k]),
                color=f"C{k + 1}",
                ls=ls,
                lw=lw,
                label=f"by {names[k]}",
            )
        return "estimates by " + ", ".join(str(n) for n in names)
    if worst is None:
        worst = _worst(np.abs(estimates - truth[:, None]))
    labels = [f"by {n}" for n in names]
    _distribution(ax, t, estimates, labels, worst, what="estimates", color="0.45")
    return f"{m} estimates; lines: the {len(worst)} farthest from the truth at the end"
