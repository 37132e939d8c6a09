"""Figures of a comparison of khop, its predecessor and the centralised reference."""

from __future__ import annotations

import numpy as np

from khop.plotting.common import (
    _LEGEND_MARGIN,
    _SCHEME_COLORS,
    _figure,
    _floored,
    _mark_exact_zero,
    _thin_log_ticks,
)


def _bars(ax, labels, series: dict, *, log: bool = False, hatch: dict | None = None) -> None:
    """Grouped bars: one group per agent, one bar per series; None draws nothing."""
    x = np.arange(len(labels))
    width = 0.8 / max(1, len(series))
    for k, (name, values) in enumerate(series.items()):
        vals = np.array([np.nan if v is None else v for v in values], dtype=float)
        scheme = name.split()[0]
        ax.bar(
            x + (k - (len(series) - 1) / 2) * width,
            vals,
            width,
            label=name,
            color=_SCHEME_COLORS.get(scheme, f"C{k}"),
            hatch=(hatch or {}).get(name),
            edgecolor="white" if not (hatch or {}).get(name) else "0.2",
            alpha=0.9,
        )
    ax.set_xticks(x, [str(v) for v in labels])
    if log:
        ax.set_yscale("log")
        _thin_log_ticks(ax)
    ax.grid(alpha=0.3, axis="y", which="both")
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)


def plot_compare_objective(comparison):
    """The objective error of the three runs of a comparison over time, on a log axis.

    Parameters
    ----------
    comparison : Comparison

    Returns
    -------
    Figure
        One line per run, in the colours of every comparison figure.
    """
    # Names and tolerance from to_dict(), the comparison's stable face.
    data = comparison.to_dict()
    fig, axes = _figure(1, height=3.2)
    ax = axes[0, 0]
    zeros = False
    for name, result in comparison.results.items():
        values, zero = _floored(result.objective_errors())
        zeros |= zero
        ax.semilogy(result.t, values, lw=1.4, color=_SCHEME_COLORS.get(name), label=name)
    if zeros:
        _mark_exact_zero(ax)
    ax.axhline(data["tolerance"], color="0.4", ls="--", lw=1, label="tolerance")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"{data['objective']} error")
    ax.grid(alpha=0.3, which="both")
    _thin_log_ticks(ax)
    ax.legend(fontsize="small")
    fig.suptitle(f"Objective error ({data['scenario']})")
    return fig


def plot_compare_spectra(data: dict):
    """``lmin`` and ``lmax`` of each target's ``M_l``, k-hop beside predecessor.

    Parameters
    ----------
    data : dict
        :meth:`Comparison.to_dict`.

    Returns
    -------
    Figure
    """
    fig, axes = _figure(2, right=_LEGEND_MARGIN, hgap=0.35)
    schemes = data["schemes"]
    labels = [a["label"] for a in schemes["khop"]["agents"]]
    for ax, key, title in (
        (axes[0, 0], "M_eigmin", "$\\lambda_{\\min}(M_l)$\n(larger is better)"),
        (axes[1, 0], "M_eigmax", "$\\lambda_{\\max}(M_l)$\n(smaller is better)"),
    ):
        _bars(
            ax,
            labels,
            {s: [a[key] for a in schemes[s]["agents"]] for s in ("khop", "predecessor")},
        )
        ax.set_ylabel(title)
    axes[-1, 0].set_xlabel("target agent $l$")
    fig.suptitle("Spectra of the observers' pinned Laplacians")
    return fig


def plot_compare_communication(data: dict):
    """Estimates stored and floats sent per step, per agent and scheme.

    Parameters
    ----------
    data : dict
        :meth:`Comparison.to_dict`.

    Returns
    -------
    Figure
    """
    fig, axes = _figure(2, right=_LEGEND_MARGIN, hgap=0.35)
    schemes = data["schemes"]
    labels = [a["label"] for a in schemes["khop"]["agents"]]
    _bars(
        axes[0, 0],
        labels,
        {
            f"{s} ({schemes[s]['estimates_total']} in all)": [
                a["estimates_stored"] for a in schemes[s]["agents"]
            ]
            for s in ("khop", "predecessor")
        },
    )
    axes[0, 0].set_ylabel("estimates stored")
    _bars(
        axes[1, 0],
        labels,
        {
            f"{s} ({schemes[s]['floats_per_step_total']} in all)": [
                a["floats_per_step"] for a in schemes[s]["agents"]
            ]
            for s in schemes  # report order, the centralised reference included
        },
    )
    axes[1, 0].set_ylabel("floats sent per step")
    axes[1, 0].set_xlabel("agent")
    fig.suptitle("Memory and communication per agent")
    return fig


def plot_compare_convergence(data: dict):
    """Measured state convergence time beside Theorem 1's bound, per target (log axis).

    Parameters
    ----------
    data : dict
        :meth:`Comparison.to_dict`.

    Returns
    -------
    Figure
        A missing bar: not converged, or no bound.
    """
    fig, axes = _figure(1, height=3.2, right=_LEGEND_MARGIN)
    ax = axes[0, 0]
    schemes = data["schemes"]
    labels = [a["label"] for a in schemes["khop"]["agents"]]
    series, hatch = {}, {}
    for s in ("khop", "predecessor"):
        series[f"{s} measured"] = [a["state_converged_at"] for a in schemes[s]["agents"]]
        series[f"{s} bound"] = [a["Tx_bound"] for a in schemes[s]["agents"]]
        hatch[f"{s} bound"] = "//"
    _bars(ax, labels, series, log=True, hatch=hatch)
    ax.set_ylabel("time [s]")
    ax.set_xlabel("target agent $l$ (missing bar: not converged or no bound)")
    fig.suptitle(
        f"State observer: convergence time and bound $T_{{x,l}}$ (tolerance {data['tolerance']:g})"
    )
    return fig


def plot_compare(comparison) -> dict:
    """All figures of a comparison.

    Parameters
    ----------
    comparison : Comparison

    Returns
    -------
    dict
        ``{"objective", "spectra", "communication", "convergence"}`` -> Figure.
    """
    data = comparison.to_dict()
    return {
        "objective": plot_compare_objective(comparison),
        "spectra": plot_compare_spectra(data),
        "communication": plot_compare_communication(data),
        "convergence": plot_compare_convergence(data),
    }
