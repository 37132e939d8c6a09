"""Figures from a run's Dataset, in the manner of the paper's Fig. 3.

Every function takes the ``xarray.Dataset`` of
:meth:`khop.results.SimulationResult.to_xarray` (or one read back from
``results.nc``) and returns a ``matplotlib.figure.Figure``; nothing here
calls ``show()`` or touches pyplot's global state, and matplotlib is imported
only inside these functions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "plot_errors",
    "plot_inputs",
    "plot_objective",
    "plot_run",
    "plot_states",
    "save_figures",
    "REQUIRED",
]

#: What the figures read from a run's Dataset (variables and coordinates).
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


def _figure(nrows: int, ncols: int = 1, height: float = 2.6):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, height * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True)
    return fig, axes


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "viridis"]
    return [cmap(i if n <= 10 else i / max(1, n - 1)) for i in range(n)]


def plot_states(ds):
    """Agent states over time, one panel per component."""
    t = ds["time"].values
    x = ds["x"].values
    agents = ds["agent"].values
    fig, axes = _figure(x.shape[-1])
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


def plot_errors(ds):
    """Norms of the state and input estimation errors of each agent, on a log axis."""
    t = ds["time"].values
    agents = ds["agent"].values
    fig, axes = _figure(2)
    colors = _colors(len(agents))
    tol = ds.attrs.get("tolerance")
    for ax, name, sym in (
        (axes[0, 0], "state_error", r"$\|\tilde{\mathbf{x}}_l\|$"),
        (axes[1, 0], "input_error", r"$\|\tilde{\mathbf{u}}_l\|$"),
    ):
        err = ds[name].values
        for i, label in enumerate(agents):
            if np.all(err[:, i] == 0) and ds["omega"].values[i] == 0:
                continue  # nobody estimates this agent
            # Exact zeros (implicit method) cannot show on a log axis: floor them.
            ax.semilogy(
                t, np.maximum(err[:, i], 1e-16), color=colors[i], lw=1.2, label=f"agent {label}"
            )
        if tol:
            ax.axhline(tol, color="0.4", ls=":", lw=1, label="tolerance")
        ax.set_ylabel(sym)
        ax.grid(alpha=0.3, which="both")
    axes[-1, 0].set_xlabel("time [s]")
    if len(agents) <= _LEGEND_LIMIT:
        axes[0, 0].legend(ncols=min(4, len(agents) + 1), fontsize="small", loc="upper right")
    fig.suptitle("Estimation errors")
    return fig


def plot_inputs(ds):
    """True inputs (solid) beside their estimates (dashed), for a few targets."""
    t = ds["time"].values
    u, uhat = ds["u"].values, ds["uhat"].values
    agents = list(ds["agent"].values)
    target = ds["target"].values
    estimator = ds["estimator"].values
    shown = [a for a in agents if np.any(target == a)][:_INPUT_TARGETS]
    fig, axes = _figure(max(1, len(shown)))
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


def plot_objective(ds):
    """The objective error over time, on a log axis."""
    fig, axes = _figure(1)
    ax = axes[0, 0]
    ax.semilogy(ds["time"].values, np.maximum(ds["objective_error"].values, 1e-16), lw=1.4)
    if ds.attrs.get("tolerance"):
        ax.axhline(ds.attrs["tolerance"], color="0.4", ls=":", lw=1, label="tolerance")
        ax.legend(fontsize="small")
    ax.set_ylabel(f"{ds.attrs.get('objective', 'objective')} error")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3, which="both")
    return fig


def plot_run(ds) -> dict:
    """All figures of a run: ``{"states", "errors", "inputs", "objective"}`` -> Figure."""
    return {
        "states": plot_states(ds),
        "errors": plot_errors(ds),
        "inputs": plot_inputs(ds),
        "objective": plot_objective(ds),
    }


def save_figures(figures: dict, folder: str | Path, dpi: int = 120) -> dict[str, Path]:
    """Write each figure as ``folder/<name>.png``, atomically; returns name -> path."""
    from khop.fileio import atomic_write

    folder = Path(folder)
    written = {}
    for name, fig in figures.items():
        path = folder / f"{name}.png"
        atomic_write(path, lambda p, fig=fig: fig.savefig(p, format="png", dpi=dpi))
        written[f"figures/{name}"] = path
    return written
