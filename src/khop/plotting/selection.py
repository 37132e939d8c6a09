"""Which columns of a run's Dataset a figure draws, read from the file only there.

A run's Dataset holds every agent's ``x, u, xhat, uhat`` or, for a large
run, some agents' only (``recorded_agent``, ``recorded_pair``:
:func:`khop.results.recording.dataset_layout`); the error norms are over every
agent either way.  These helpers hide the difference from the figures of
:mod:`khop.plotting.run`, and index before reading, so that a Dataset
opened lazily from a large ``results.nc`` is read only where drawn.

:func:`telling_agents` picks the rows a table of a large run shows (the
terminal's and the report's).
"""

from __future__ import annotations

import numpy as np

from khop.plotting.common import _LEGEND_LIMIT, TARGET_PANELS, _worst

__all__ = ["incomplete_note", "telling_agents"]


def _recorded(ds) -> tuple[str, np.ndarray, np.ndarray]:
    """The dimension of ``x``'s agents, their labels, and each one's index along ``agent``.

    Every agent (``agent``) or those a partial recording kept (``recorded_agent``).
    """
    along = ds["x"].dims[1]
    labels = ds[along].values
    if along == "agent":
        return along, labels, np.arange(len(labels))
    where = {a: i for i, a in enumerate(ds["agent"].values.tolist())}
    return along, labels, np.array([where[a] for a in labels.tolist()], dtype=int)


def _estimated(ds) -> np.ndarray:
    """Columns of ``x`` whose agent some recorded pair estimates (the targets), shape (m,)."""
    targets = set(ds["target"].values.tolist())
    labels = _recorded(ds)[1]
    return np.array([i for i, a in enumerate(labels.tolist()) if a in targets], dtype=int)


def _columns(ds, name: str, rows) -> np.ndarray:
    """``ds[name]`` at the columns ``rows`` of its second dimension, read from the file only there.

    Returns
    -------
    ndarray, shape (n_time, len(rows), ...)
    """
    var = ds[name]
    return var.isel({var.dims[1]: np.asarray(rows, dtype=int)}).values


def _pairs_of(ds, label) -> np.ndarray:
    """Positions along ``xhat``'s pair dimension of the estimates of ``label``."""
    return np.flatnonzero(ds["target"].values == label)


def incomplete_note(ds) -> str:
    """``""``, or what a title adds for the file of an interrupted run."""
    if int(ds.attrs.get("complete", 1)):
        return ""
    steps, total = ds.attrs.get("steps"), ds.attrs.get("steps_total")
    return f" [incomplete run: {steps} of {total} steps]"


def _shown_targets(ds, score, what: str, *, at: int = -1) -> tuple[list[int], str]:
    """At most :data:`TARGET_PANELS` targets, the largest ``score`` first, and what they are.

    Parameters
    ----------
    ds : xarray.Dataset
    score : ndarray, shape (n_time, n_agents)
        Ranked by :func:`_worst`, on its row ``at``.
    what : str
        The ranking in words, for the title ("largest final input error").
    at : int
        The row ranked: -1 the final errors, 0 the initial ones.

    Returns
    -------
    rows : list of int
        Columns of ``x`` (agent indices when every agent was recorded), in
        agent order when every target is shown, else worst first.
    words : str
        "all 4 targets", or "4 of 10 targets (<what>)".
    """
    targets = _estimated(ds)
    index = _recorded(ds)[2]
    if len(targets) <= TARGET_PANELS:
        return list(targets), f"all {len(targets)} {_targets_word(ds)}"
    rows = targets[_worst(score[:, index[targets]], TARGET_PANELS, at=at)]
    return list(rows), f"{len(rows)} of {len(targets)} {_targets_word(ds)} ({what})"


def _targets_word(ds) -> str:
    """ "targets", or for a partial recording which targets these are."""
    if ds["x"].dims[1] == "agent":
        return "targets"
    return f"recorded targets of {ds.sizes['agent']} agents"


def _many_estimators(ds, rows) -> bool:
    """Whether some target of ``rows`` has too many estimators for one line each."""
    target = ds["target"].values
    labels = _recorded(ds)[1]
    return any(np.count_nonzero(target == labels[i]) > _LEGEND_LIMIT for i in rows)


def _window(ds, rows) -> tuple[float, float]:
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

    t = ds["time"].values
    tol = ds.attrs.get("tolerance")
    if not tol or len(rows) == 0:
        return float(t[-1]), float("nan")
    conv = converged_at(t, _columns(ds, "state_error", _recorded(ds)[2][rows]), tol)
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
    """
    agents = summary.agents
    if len(agents) <= limit:
        return list(range(len(agents)))

    def key(i: int):
        a = agents[i]
        verdict = min(_VERDICT_RANK[a.state_verdict], _VERDICT_RANK[a.input_verdict])
        times = [a.state_converged_at, a.input_converged_at]
        latest = max((t if t is not None else float("inf")) for t in times)
        return (verdict, -latest, i)

    live = [i for i, a in enumerate(agents) if a.estimators]
    return sorted(sorted(live, key=key)[:limit])
