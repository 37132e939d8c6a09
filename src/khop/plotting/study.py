"""The studies' figures: the step-size study and the robustness sweeps.

Each draws the study's rows as they are; an interrupted study's figure says,
in its title, that it holds only some of the planned runs.
"""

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
    fig.suptitle(f"Step-size study: {study.scenario.name}, T = {study.T:g} s{_incomplete(study)}")
    return fig


def plot_study_sweep(study):
    """A robustness sweep (:class:`khop.studies.sweeps.RobustnessStudy`): floors and reach times.

    Left, log-log: the state floor (solid) and the input floor (dashed) of
    each method against the swept value; the value 0 (the perfect world)
    cannot sit on a log axis, so its floors are drawn as horizontal dotted
    lines.  Right: when the last agent's state error came below the
    tolerance and stayed, against the value (dotted: at value 0); a run in
    which some agent never does is a cross at the top.
    """
    fig, axes = _figure(1, 2, width=10.0, height=4.0, top=0.75, wgap=0.9)
    ax_floor, ax_time = axes[0]
    zeros = False
    for (method, marker), color in zip(
        (("euler", "o"), ("implicit", "s")), ("C0", "C1"), strict=True
    ):
        ok = [r for r in study.rows if r["method"] == method and r["status"] == "ok"]
        if not ok:
            continue
        swept = [r for r in ok if r["value"] > 0]
        at_zero = [r for r in ok if r["value"] == 0]
        for error, style in (("state", "-"), ("input", "--")):
            label = f"{method}, {error}"
            fit = study.slope(method, error)
            if fit is not None:
                label += f" (slope {fit['slope']:.2f})"
            for r in at_zero:  # a floor of exactly 0 at value 0 is said in the legend
                if r[f"{error}_floor"] > 0:
                    ax_floor.axhline(r[f"{error}_floor"], color=color, ls=":", lw=1)
                else:
                    label += "; exactly 0 at value 0"
            if swept:
                floors, zero = _floored([r[f"{error}_floor"] for r in swept])
                zeros |= zero
                ax_floor.loglog(
                    [r["value"] for r in swept], floors, marker=marker, ls=style, color=color,
                    label=label, mfc="none" if error == "input" else color,
                )  # fmt: skip
        for r in at_zero:  # value 0 cannot sit on the log axis: a dotted line
            if r["state_reach_time"] is not None:
                ax_time.axhline(r["state_reach_time"], color=color, ls=":", lw=1)
        reach = [(r["value"], r["state_reach_time"]) for r in swept]
        hit = [(v, t) for v, t in reach if t is not None]
        if hit:
            ax_time.semilogx(*zip(*hit, strict=True), marker=marker, color=color, label=method)
        missed = [v for v, t in reach if t is None]
        if missed:
            ax_time.semilogx(
                missed, [study.T] * len(missed), ls="none", marker="x", color=color,
                label=f"{method}: some agent never reaches",
            )  # fmt: skip
    if zeros:
        _mark_exact_zero(ax_floor)
    ax_floor.axhline(study.tolerance, color="0.3", ls="--", lw=0.8, label="tolerance")
    ax_floor.set_xlabel(study.label)
    ax_floor.set_ylabel("error floor (worst agent, median of the tail)")
    ax_floor.set_title("floors (dotted: value 0)")
    ax_time.set_xlabel(study.label)
    ax_time.set_ylabel("last agent's state convergence [s]")
    ax_time.set_ylim(0, study.T * 1.05)
    ax_time.set_title(f"reaching the tolerance {study.tolerance:g} (dotted: value 0)")
    for ax in (ax_floor, ax_time):
        ax.grid(alpha=0.3, which="both")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small")
    _thin_log_ticks(ax_floor)
    fig.suptitle(
        f"{study.parameter.capitalize()} study: {study.scenario.name}, T = {study.T:g} s"
        f"{_incomplete(study)}"
    )
    return fig


def _incomplete(study) -> str:
    """``" (interrupted: 3 of 8 runs)"`` for a study interrupted part-way, else nothing."""
    if getattr(study, "complete", True):
        return ""
    return f" (interrupted: {len(study.rows)} of {study.points_total} runs)"
