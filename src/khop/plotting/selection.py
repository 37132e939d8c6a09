"""Which columns of a run's Dataset a figure draws, read from the file only there.

A run's Dataset holds every agent's ``x, u, xhat, uhat`` or, for a large
run, some agents' only (``recorded_agent``, ``recorded_pair``:
:func:`khop.results.recording.dataset_layout`); the error norms are over every
agent either way.  These helpers hide the difference from the figures of
:mod:`khop.plotting.run`, and index before reading, so that a Dataset
opened lazily from a large ``results.nc`` is read only where drawn.  What
several figures share (the labels, ``target``, the error norms reduced
once) they take from the run's :class:`khop.plotting.reads.RunReads`.

:func:`telling_agents` picks the rows a table of a large run shows (the
terminal's and the report's).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from khop.plotting.common import _LEGEND_LIMIT, TARGET_PANELS

if TYPE_CHECKING:
    from khop.plotting.reads import RunReads

__all__ = ["incomplete_note", "telling_agents"]


def _columns(ds, name: str, rows) -> np.ndarray:
    """``ds[name]`` at the columns ``rows`` of its second dimension, read from the file only there.

    Returns
    -------
    ndarray, shape (n_time, len(rows), ...)
    """
    var = ds[name]
    return var.isel({var.dims[1]: np.asarray(rows, dtype=int)}).values


def incomplete_note(ds) -> str:
    """``""``, or what a title adds for the file of an interrupted run."""
    if int(ds.attrs.get("complete", 1)):
        return ""
    steps, total = ds.attrs.get("steps"), ds.attrs.get("steps_total")
    return f" [incomplete run: {steps} of {total} steps]"


def _shown_targets(reads: RunReads, norm: str, what: str, *, at: int = -1):
    """At most :data:`TARGET_PANELS` targets, the largest ``norm`` first, and what they are.

    Parameters
    ----------
    reads : RunReads
        The run's Dataset, read once for every figure.
    norm : str
        The error norm the targets are ranked by (``"input_error"``,
        ``"state_error"``), as :func:`khop.plotting.bands._worst` ranks
        them, on its sample ``at``.
    what : str
        The ranking in words, for the title ("largest final input error").
    at : int
        The sample ranked: -1 the final errors, 0 the initial ones.

    Returns
    -------
    rows : list of int
        Columns of ``x`` (agent indices when every agent was recorded), in
        agent order when every target is shown, else worst first.
    words : str
        "all 4 targets", or "4 of 10 targets (<what>)".
    """
    targets = reads.estimated()
    index = reads.recorded()[2]
    if len(targets) <= TARGET_PANELS:
        return list(targets), f"all {len(targets)} {_targets_word(reads.ds)}"
    rows = targets[reads.norms(norm).worst(index[targets], TARGET_PANELS, at=at)]
    return list(rows), f"{len(rows)} of {len(targets)} {_targets_word(reads.ds)} ({what})"


def _targets_word(ds) -> str:
    """ "targets", or for a partial recording which targets these are."""
    if ds["x"].dims[1] == "agent":
        return "targets"
    return f"recorded targets of {ds.sizes['agent']} agents"


def _many_estimators(reads: RunReads, rows) -> bool:
    """Whether some target of ``rows`` has too many estimators for one line each."""
    labels = reads.recorded()[1]
    return any(len(reads.pairs_of(labels[i])) > _LEGEND_LIMIT for i in rows)


def _window(reads: RunReads, rows) -> tuple[float, float]:
    """Where :func:`plot_run_estimates` cuts its time axis, and why.

    Returns
    -------
    end : float
        1.5 times ``converged``, at least 5 % of the run, at most all of it.
    converged : float
        The time after which the state errors of ``rows`` all stay below the
        run's tolerance; NaN if one never does or no tolerance is known (then
        ``end`` is the end of the run).
    """
    from khop.results.metrics import converged_at

    ds = reads.ds
    t = reads.values("time")
    tol = ds.attrs.get("tolerance")
    if not tol or len(rows) == 0:
        return float(t[-1]), float("nan")
    conv = converged_at(t, _columns(ds, "state_error", reads.recorded()[2][rows]), tol)
    if np.any(np.isnan(conv)):
        return float(t[-1]), float("nan")
    converged = float(np.max(conv))
    end = max(1.5 * converged, t[0] + 0.05 * (t[-1] - t[0]))
    return float(min(t[-1], end)), converged


#: How a verdict ranks in a table of a large run: violated first, no bound last.
_VERDICT_RANK = {"violated": 0, "open": 1, "holds": 2, None: 3}


def telling_agents(summary, limit: int) -> list[int]:
    """Indices of the ``limit`` most telling agents of a run summary, ascending.

    All of them up to ``limit``; above, the targets (agents that someone
    estimates) with a violated bound first, then an open one, then the
    latest convergence (an unconverged error last of all): what a table
    of a large run should show.

    Parameters
    ----------
    summary : RunSummary
        :meth:`khop.results.result.SimulationResult.summary`.
    limit : int

    Returns
    -------
    list of int, length min(limit, n_agents) or fewer
        Indices into ``summary.agents``; above ``limit`` agents, only
        targets (so fewer than ``limit`` when fewer are estimated).
    """
    import heapq

    agents = summary.agents
    if len(agents) <= limit:
        return list(range(len(agents)))
    rank, inf = _VERDICT_RANK, float("inf")
    # One key tuple per target, in one pass; the smallest ``limit`` of them
    # without sorting all 10^5.
    keys = [
        (
            min(rank[a.state_verdict], rank[a.input_verdict]),
            # The latest convergence first; an unconverged error (None) latest of all.
            -max(
                inf if a.state_converged_at is None else a.state_converged_at,
                inf if a.input_converged_at is None else a.input_converged_at,
            ),
            i,
        )
        for i, a in enumerate(agents)
        if a.estimators
    ]
    return sorted(key[2] for key in heapq.nsmallest(limit, keys))
