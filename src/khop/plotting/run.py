"""Figures of one run, from its ``xarray.Dataset`` (the paper's Fig. 3 and more).

The Dataset may hold every agent's arrays or some agents' only
(:func:`khop.results.recording.dataset_layout`): ``x, u`` then lie along
``recorded_agent`` and ``xhat, uhat`` along ``recorded_pair``, while the
error norms stay over every agent.  Figures read only the columns they draw,
so a Dataset opened lazily from a large file is read in part.  A file of an
interrupted run (``complete = 0``) is drawn as far as it goes, and every
title says so.
"""

from __future__ import annotations

import numpy as np

from khop.plotting.bands import _bands, _draw_bands, _estimator_lines, _worst
from khop.plotting.common import (
    _LEGEND_LIMIT,
    _LEGEND_MARGIN,
    _colors,
    _figure,
    _floored,
    _legend,
    _mark_exact_zero,
    _panel_title,
    _thin_log_ticks,
    decimate,
)
from khop.plotting.reads import RunReads
from khop.plotting.selection import (
    _columns,
    _many_estimators,
    _shown_targets,
    _window,
    incomplete_note,
)
from khop.plotting.transient import finish_transient, transient_end, transient_figure

#: Every figure of a run, in the order :func:`plot_run` draws them and the report shows
#: them: the setting (the graph, the plane), then the signals over time.
RUN_FIGURES = ("graph", "plane", "states", "estimates", "errors", "inputs", "objective")


def _many(ds) -> bool:
    """Whether the run has too many agents for one line each."""
    return ds.sizes["agent"] > _LEGEND_LIMIT


def plot_run_states(ds, *, reads: RunReads | None = None):
    """Agent states over time, one panel per component.

    Up to :data:`_LEGEND_LIMIT` agents, one line each; above, the
    distribution over agents (median, 10-90 % band, range) and the lines of
    the three agents farthest from the median at the end, labelled.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).
    reads : RunReads, optional
        ``ds`` read once for every figure (:func:`plot_run`); else read here.

    Returns
    -------
    Figure
    """
    reads = RunReads(ds) if reads is None else reads
    t = reads.values("time")
    # Only this figure draws every recorded state: read here, not kept for the others.
    x = ds["x"].values
    _, agents, _ = reads.recorded()
    many = len(agents) > _LEGEND_LIMIT
    fig, axes = _figure(x.shape[-1], sharex=True, right=_LEGEND_MARGIN if many else 0.2)
    colors = None if many else _colors(len(agents))
    for c in range(x.shape[-1]):
        ax = axes[c, 0]
        if many:
            states = x[:, :, c]
            bands = _bands(states)
            # Farthest from the median at the end: the agents still off consensus.
            # The median is the bands' own (quantiles of 10^5 agents once, not twice).
            worst = _worst(np.abs(states - bands[2][:, None]))
            labels = [f"agent {agents[j]}" for j in worst]
            _draw_bands(ax, t, bands, states.shape[1], states[:, worst], labels, what="agents")
            _legend(ax, outside=True)
        else:
            for i, label in enumerate(agents):
                ax.plot(*decimate(t, x[:, i, c]), color=colors[i], lw=1.2, label=f"agent {label}")
        ax.set_ylabel(f"$x_{{i,{c + 1}}}$")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    name = ds.attrs.get("scenario_name", "")
    # A partial recording: the states of a sample of the team (the errors figure has all).
    count = f"{len(agents)} of {ds.sizes['agent']}" if len(agents) < ds.sizes["agent"] else ""
    if many:
        at_end = "" if count else " at the end"  # a long title leaves it out
        fig.suptitle(
            f"States of {count or len(agents)} agents ({name}); lines: farthest from the median"
            + at_end
        )
    else:
        _legend(axes[0, 0], ncols=min(4, len(agents)))
        fig.suptitle(f"States of {count} agents ({name})" if count else f"States ({name})")
    return fig


def plot_run_errors(ds, *, reads: RunReads | None = None):
    """Norms of the state and input estimation errors of each target, on log axes.

    Up to :data:`_LEGEND_LIMIT` agents, one line each; above, the
    distribution over targets and the lines of the three with the largest
    final error, labelled.  Exact zeros sit on the labelled floor either way.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).
    reads : RunReads, optional
        ``ds`` read once for every figure (:func:`plot_run`); else read here.

    Returns
    -------
    Figure
        Two rows (state, input), each a whole-run panel (``axes[0]``,
        ``axes[1]``) right of a panel on the first seconds (``axes[2]``,
        ``axes[3]``: :mod:`khop.plotting.transient`); an agent nobody
        estimates is left out.
    """
    reads = RunReads(ds) if reads is None else reads
    t = reads.values("time")
    agents = reads.values("agent")
    many = _many(ds)
    fig, main, zoom = transient_figure(2, right=_LEGEND_MARGIN if many else 0.2)
    end = transient_end(reads)
    # The transient panels draw the samples inside their window only: decimated on
    # their own, they keep the transient's detail.
    cut = _through(t, end)
    colors = None if many else _colors(len(agents))
    tol = ds.attrs.get("tolerance")
    for row, (name, sym) in enumerate(
        (
            ("state_error", r"$\|\tilde{\mathbf{x}}_l\|$"),
            ("input_error", r"$\|\tilde{\mathbf{u}}_l\|$"),
        )
    ):
        # Reduced once (kept agents, quantiles, the worst) and shared with the figures
        # that rank the targets by the same norm.
        norms = reads.norms(name)
        for ax, upto in ((main[row], len(t)), (zoom[row], cut)):
            if many:
                labels = [f"agent {agents[i]}" for i in norms.line_agents]
                _draw_bands(
                    ax, t[:upto], norms.bands[:, :upto], len(norms.kept), norms.lines[:upto],
                    labels, what="targets", log=True,
                )  # fmt: skip
            else:
                for k, i in enumerate(norms.line_agents):
                    # The implicit method reaches exact zeros, which a log axis cannot show:
                    # the lines are floored, and the floor labelled below.
                    ax.semilogy(
                        *decimate(t[:upto], norms.lines[:upto, k]), color=colors[i], lw=1.2,
                        label=f"agent {agents[i]}",
                    )  # fmt: skip
            if norms.zeros:
                _mark_exact_zero(ax)
            if tol:
                ax.axhline(tol, color="0.4", ls="--", lw=1, label="tolerance")
            ax.grid(alpha=0.3, which="both")
            _thin_log_ticks(ax)
        zoom[row].set_ylabel(sym)
        if many:
            _legend(main[row], outside=True)
    finish_transient(t, main, zoom, end)
    if many:
        fig.suptitle("Estimation errors; lines: the targets with the largest final error")
    else:
        _legend(main[0], ncols=min(4, len(agents) + 1))
        fig.suptitle("Estimation errors")
    return fig


def _through(t, end: float) -> int:
    """The samples a transient panel draws: those up to ``end`` and the first past it
    (clipped by the panel's limit), so that its curves reach the window's edge."""
    return min(int(np.searchsorted(t, end, side="right")) + 1, len(t))


def plot_run_inputs(ds, *, reads: RunReads | None = None):
    """True inputs (solid) beside their estimates (dashed), for at most four targets.

    With more than four targets, those shown are the four with the largest
    final input error, and the title says so ("4 of 10 targets, ...").

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).
    reads : RunReads, optional
        ``ds`` read once for every figure (:func:`plot_run`); else read here.

    Returns
    -------
    Figure
        One row per target shown: its whole-run panel (``axes[:rows]``) right
        of a panel on the first seconds (``axes[rows:]``:
        :mod:`khop.plotting.transient`).
    """
    reads = RunReads(ds) if reads is None else reads
    t = reads.values("time")
    _, agents, _ = reads.recorded()
    estimator = reads.values("estimator")
    rows, which = _shown_targets(reads, "input_error", "largest final input error")
    wide = _many_estimators(reads, rows)
    # Room above each panel for its title.
    fig, main, zoom = transient_figure(
        max(1, len(rows)), top=0.75, hgap=0.4, right=_LEGEND_MARGIN if wide else 0.2
    )
    end = transient_end(reads)
    cut = _through(t, end)
    # Inputs of another width than the states (B_i of shape N x m) lie along input_component.
    dim = ds.sizes.get("input_component", ds.sizes["component"])
    colors = _colors(dim)
    for row, i in enumerate(rows):
        label = agents[i]
        pairs = reads.pairs_of(label)
        u = _columns(ds, "u", [i])[:, 0]
        uhat = _columns(ds, "uhat", pairs)
        # Both panels highlight the same estimates: the farthest at the run's end.
        worst = _worst(np.abs(uhat[:, :, 0] - u[:, None, 0])) if uhat.shape[1] else None
        for ax, upto in ((main[row], len(t)), (zoom[row], cut)):
            tt = t[:upto]
            for c in range(dim):
                ax.plot(*decimate(tt, u[:upto, c]), color=colors[c], lw=1.4,
                        label=f"$u_{{l,{c + 1}}}$")  # fmt: skip
            if len(pairs) <= _LEGEND_LIMIT:
                for c in range(dim):
                    for k in range(len(pairs)):
                        ax.plot(*decimate(tt, uhat[:upto, k, c]), color=colors[c], lw=0.9,
                                ls="--", alpha=0.8)  # fmt: skip
                how = "dashed: estimates by " + ", ".join(str(e) for e in estimator[pairs])
            else:
                # Many estimators: the first component's estimates as a distribution.
                how = _estimator_lines(
                    ax, tt, u[:upto, 0], uhat[:upto, :, 0], estimator[pairs], ls="--", lw=0.9,
                    worst=worst,
                )  # fmt: skip
                how += " (component 1)"
            ax.grid(alpha=0.3)
        zoom[row].set_ylabel(f"agent {label}")
        # The legend says $u_{l,c}$ in every panel, the title which l.
        _panel_title(main[row], f"input of l = {label}; {how}")
        _legend(main[row], outside=wide, ncols=2)
    finish_transient(t, main, zoom, end)
    fig.suptitle(f"Input estimates of {which}")
    return fig


def plot_run_estimates(ds, *, reads: RunReads | None = None):
    """The first state component of a few targets beside every estimate of it.

    What the observers do: for each target ``l`` shown, the true
    ``x_{l,1}(t)`` (thick, black) and each estimator's ``xhat^i_{l,1}(t)``
    (thin, labelled by the estimator ``i``) from where the estimates start
    until they have converged onto the truth.  The targets shown are the
    four (at most) with the largest initial state error; the time axis is
    linear, cut at 1.5 times the time the shown errors stay below tolerance.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).
    reads : RunReads, optional
        ``ds`` read once for every figure (:func:`plot_run`); else read here.

    Returns
    -------
    Figure
        One panel per target shown; the title says which and the time shown.
    """
    reads = RunReads(ds) if reads is None else reads
    t = reads.values("time")
    _, agents, _ = reads.recorded()
    estimator = reads.values("estimator")
    rows, which = _shown_targets(reads, "state_error", "largest initial state error", at=0)
    end, converged = _window(reads, rows)
    # Cut before drawing: samples past the axis would be clipped anyway.
    cut = int(np.searchsorted(t, end, side="right"))
    t = t[:cut]
    wide = _many_estimators(reads, rows)
    # Room for a two-line title, and above each panel for its own.
    fig, axes = _figure(
        max(1, len(rows)), sharex=True, top=1.0, hgap=0.4, right=_LEGEND_MARGIN if wide else 0.2
    )
    for row, i in enumerate(rows):
        ax = axes[row, 0]
        label = agents[i]
        pairs = reads.pairs_of(label)
        truth = _columns(ds, "x", [i])[:cut, 0, 0]
        ax.plot(*decimate(t, truth), color="k", lw=2.6, label="true", zorder=3)
        estimates = _columns(ds, "xhat", pairs)[:cut, :, 0]
        how = _estimator_lines(ax, t, truth, estimates, estimator[pairs], ls="-", lw=1.1)
        # One mathtext string for every panel (the title names l): each new
        # string costs a parse on every render.
        ax.set_ylabel("$x_{l,1}$")
        ax.grid(alpha=0.3)
        _panel_title(ax, f"target l = {label}: truth (thick) and {how}")
        _legend(ax, outside=wide, ncols=min(4, len(pairs) + 1))
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 0].set_xlim(float(t[0]), end)
    total = float(reads.values("time")[-1])
    span = f"the first {end:.3g} s of {total:.3g} s" if end < total else f"all {total:.3g} s"
    if np.isfinite(converged):
        span += f"; all shown within tolerance {ds.attrs['tolerance']:g} from {converged:.3g} s"
    fig.suptitle(f"State estimates of {which}\n{span}")
    return fig


def plot_run_objective(ds):
    """The objective error of one run over time, on a log axis.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).

    Returns
    -------
    Figure
    """
    fig, axes = _figure(1, height=3.0)
    ax = axes[0, 0]
    values, zeros = _floored(ds["objective_error"].values)
    ax.semilogy(*decimate(ds["time"].values, values), lw=1.4)
    if zeros:
        _mark_exact_zero(ax)
    if ds.attrs.get("tolerance"):
        ax.axhline(ds.attrs["tolerance"], color="0.4", ls="--", lw=1, label="tolerance")
        ax.legend(fontsize="small")
    ax.set_ylabel(f"{ds.attrs.get('objective', 'objective')} error")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3, which="both")
    _thin_log_ticks(ax)
    fig.suptitle(f"Objective error ({ds.attrs.get('scenario_name', '')})")
    return fig


def plot_run(ds, kinds=None, *, agent=None) -> dict:
    """The figures of a run: all of them, or those named.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).
    kinds : iterable of str, optional
        Names of :data:`RUN_FIGURES` to draw; by default every one this
        Dataset can give: ``"plane"`` needs two state components, ``"graph"``
        the run's communication edges (a file of an older khop lacks them).
    agent : label, optional
        The agent the graph figure highlights (:func:`khop.plotting.graph.plot_run_graph`).

    Returns
    -------
    dict
        Name -> Figure, in :data:`RUN_FIGURES` order.

    Raises
    ------
    KhopInputError
        For a name not in :data:`RUN_FIGURES`, or a figure named that this
        Dataset cannot give (the message says why).

    Notes
    -----
    The figures share one :class:`~khop.plotting.reads.RunReads`: each
    per-agent array they have in common is read once and reduced once (the
    error norms' quantiles over agents and their ranking of the targets).
    """
    from khop.errors import KhopInputError
    from khop.plotting.graph import plot_run_graph
    from khop.plotting.plane import plot_run_plane

    reads = RunReads(ds)
    if kinds is None:
        wanted = [k for k in RUN_FIGURES if _drawable(k, ds, reads)]
    else:
        wanted = [kinds] if isinstance(kinds, str) else list(kinds)
        unknown = [k for k in wanted if k not in RUN_FIGURES]
        if unknown:
            raise KhopInputError(
                f"unknown run figure {unknown[0]!r}; valid: {', '.join(RUN_FIGURES)}"
            )
    draw = {
        "graph": lambda: plot_run_graph(ds, reads=reads, agent=agent),
        "plane": lambda: plot_run_plane(ds, reads=reads),
        "states": lambda: plot_run_states(ds, reads=reads),
        "estimates": lambda: plot_run_estimates(ds, reads=reads),
        "errors": lambda: plot_run_errors(ds, reads=reads),
        "inputs": lambda: plot_run_inputs(ds, reads=reads),
        "objective": lambda: plot_run_objective(ds),
    }
    figures = {name: draw[name]() for name in RUN_FIGURES if name in wanted}
    note = incomplete_note(ds)
    if note:
        import warnings

        from khop.errors import KhopWarning

        for fig in figures.values():
            fig.suptitle(fig.get_suptitle() + note)
        warnings.warn(
            f"the results are of an interrupted run ({note.strip(' []')}); the figures end "
            "where it stopped",
            KhopWarning,
            stacklevel=2,
        )
    return figures


def _drawable(kind: str, ds, reads: RunReads) -> bool:
    """Whether :func:`plot_run` draws ``kind`` unasked: the plane needs two state
    components, the graph the run's communication edges."""
    if kind == "plane":
        return ds.sizes["component"] >= 2
    if kind == "graph":
        return reads.structure().comm is not None
    return True
