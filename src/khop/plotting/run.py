"""Figures of one run, from its ``xarray.Dataset`` (the paper's Fig. 3 and more)."""

from __future__ import annotations

import numpy as np

from khop.plotting.common import (
    _INPUT_TARGETS,
    _LEGEND_LIMIT,
    _colors,
    _figure,
    _floored,
    _mark_exact_zero,
    _thin_log_ticks,
)


def plot_run_states(ds):
    """Agent states over time, one panel per component.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).

    Returns
    -------
    Figure
    """
    t = ds["time"].values
    x = ds["x"].values
    agents = ds["agent"].values
    fig, axes = _figure(x.shape[-1], sharex=True)
    colors = _colors(len(agents))
    for c in range(x.shape[-1]):
        ax = axes[c, 0]
        for i, label in enumerate(agents):
            ax.plot(t, x[:, i, c], color=colors[i], lw=1.2, label=f"agent {label}")
        ax.set_ylabel(f"$x_{{i,{c + 1}}}$")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    if len(agents) <= _LEGEND_LIMIT:
        axes[0, 0].legend(ncols=min(4, len(agents)), fontsize="small", loc="upper right")
    fig.suptitle(f"States ({ds.attrs.get('scenario_name', '')})")
    return fig


def plot_run_errors(ds):
    """Norms of the state and input estimation errors of each agent, on log axes.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).

    Returns
    -------
    Figure
        Two panels; an agent nobody estimates is left out.
    """
    t = ds["time"].values
    agents = ds["agent"].values
    fig, axes = _figure(2, sharex=True)
    colors = _colors(len(agents))
    tol = ds.attrs.get("tolerance")
    for ax, name, sym in (
        (axes[0, 0], "state_error", r"$\|\tilde{\mathbf{x}}_l\|$"),
        (axes[1, 0], "input_error", r"$\|\tilde{\mathbf{u}}_l\|$"),
    ):
        err = ds[name].values
        zeros = False
        for i, label in enumerate(agents):
            if np.all(err[:, i] == 0) and ds["omega"].values[i] == 0:
                continue  # nobody estimates this agent
            # The implicit method reaches exact zeros, which a log axis cannot show.
            values, zero = _floored(err[:, i])
            zeros |= zero
            ax.semilogy(t, values, color=colors[i], lw=1.2, label=f"agent {label}")
        if zeros:
            _mark_exact_zero(ax)
        if tol:
            ax.axhline(tol, color="0.4", ls="--", lw=1, label="tolerance")
        ax.set_ylabel(sym)
        ax.grid(alpha=0.3, which="both")
        _thin_log_ticks(ax)
    axes[-1, 0].set_xlabel("time [s]")
    if len(agents) <= _LEGEND_LIMIT:
        axes[0, 0].legend(ncols=min(4, len(agents) + 1), fontsize="small", loc="upper right")
    fig.suptitle("Estimation errors")
    return fig


def plot_run_inputs(ds):
    """True inputs (solid) beside their estimates (dashed), for a few targets.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).

    Returns
    -------
    Figure
        One panel per target, at most four.
    """
    t = ds["time"].values
    u, uhat = ds["u"].values, ds["uhat"].values
    agents = list(ds["agent"].values)
    target = ds["target"].values
    estimator = ds["estimator"].values
    shown = [a for a in agents if np.any(target == a)][:_INPUT_TARGETS]
    # Room above each panel for its title.
    fig, axes = _figure(max(1, len(shown)), sharex=True, top=0.75, hgap=0.4)
    colors = _colors(u.shape[-1])
    for row, label in enumerate(shown):
        ax = axes[row, 0]
        i = agents.index(label)
        for c in range(u.shape[-1]):
            ax.plot(t, u[:, i, c], color=colors[c], lw=1.4, label=f"$u_{{{label},{c + 1}}}$")
            for p in np.flatnonzero(target == label):
                ax.plot(t, uhat[:, p, c], color=colors[c], lw=0.9, ls="--", alpha=0.8)
        ax.set_ylabel(f"agent {label}")
        ax.grid(alpha=0.3)
        ests = ", ".join(str(e) for e in estimator[target == label])
        ax.set_title(f"input of {label}; dashed: estimates by {ests}", fontsize="small")
        ax.legend(fontsize="small", loc="upper right")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle("Input estimates")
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
    ax.semilogy(ds["time"].values, values, lw=1.4)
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


def plot_run(ds) -> dict:
    """All figures of a run.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`REQUIRED`).

    Returns
    -------
    dict
        ``{"states", "errors", "inputs", "objective"}`` -> Figure.
    """
    return {
        "states": plot_run_states(ds),
        "errors": plot_run_errors(ds),
        "inputs": plot_run_inputs(ds),
        "objective": plot_run_objective(ds),
    }
