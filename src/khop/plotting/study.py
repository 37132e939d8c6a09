"""The step-size study's figure."""

from __future__ import annotations

import numpy as np

from khop.plotting.common import (
    _figure,
    _floored,
    _mark_exact_zero,
    _thin_log_ticks,
)


def plot_study_dt(study):
    """Log-log figure of a step-size study: error floor (left) and wall time (right) vs dt.

    Parameters
    ----------
    study : DtStudy

    Returns
    -------
    Figure
        A floor of exactly zero (the implicit method's) sits on the line
        labelled :data:`EXACT_ZERO`.
    """
    fig, axes = _figure(1, 2, width=10.0, height=4.0, top=0.75, wgap=0.9)
    ax_floor, ax_time = axes[0]
    zeros = False
    for method, marker in (("euler", "o"), ("implicit", "s")):
        ok = [r for r in study.rows if r["method"] == method and r["status"] == "ok"]
        if not ok:
            continue
        dts = [r["dt"] for r in ok]
        floors, zero = _floored([r["floor_relative"] for r in ok])
        zeros |= zero
        label = method
        slope = study.slope(method)
        if slope is not None:
            label += f" (slope {slope:.2f})"
        elif all(r["floor"] == 0 for r in ok):
            label += " (exactly 0)"
        ax_floor.loglog(dts, floors, marker=marker, label=label)
        if method == "euler" and len(ok) > 1:
            # A slope-1 guide through the smallest step: floor proportional to dt.
            guide = floors[0] * np.array(dts) / dts[0]
            ax_floor.loglog(dts, guide, color="0.5", ls="--", lw=1, label="proportional to dt")
        ax_time.loglog(dts, [r["wall_time"] for r in ok], marker=marker, label=method)
    if zeros:
        _mark_exact_zero(ax_floor)
    ax_floor.set_xlabel("dt [s]")
    ax_floor.set_ylabel("state-error floor / max |x|")
    ax_floor.set_title("error floor after the transient")
    ax_time.set_xlabel("dt [s]")
    ax_time.set_ylabel("wall time [s]")
    ax_time.set_title("cost of the run")
    for ax in (ax_floor, ax_time):
        ax.grid(alpha=0.3, which="both")
        _thin_log_ticks(ax)
        if ax.get_legend_handles_labels()[0]:  # every run may have been skipped
            ax.legend(fontsize="small")
    fig.suptitle(f"Step-size study: {study.scenario.name}, T = {study.T:g} s")
    return fig
