"""Convergence studies: how the error floor and the cost depend on the step size.

:func:`study_dt` runs a scenario with each method over a range of steps and
measures, per run, the *error floor* and the wall time.  Forward Euler's
floor grows in proportion to ``dt`` (the sign terms chatter with amplitude
of order ``theta dt``); the implicit method's floor is exactly zero.

Two floors, both over the last :data:`TAIL_FRACTION` of the horizon (after
the transient), each with its own name:

* :func:`floor_max`, this study's: the largest error of any agent at any
  sample of the tail, the chattering's full amplitude;
* :func:`floor_median`, the robustness studies' (:mod:`khop.studies.sweeps`):
  the median over the tail's samples of the worst agent's error, so that a
  rare late spike (a lost message, a noisy relay) does not set it.

On the paper's run (Euler, dt = 1e-3, T = 3) they are 5.1e-3 and 4.5e-3.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khop.engines.run import simulate
from khop.errors import KhopInputError
from khop.scenario.spec import Scenario
from khop.studies.files import save_study
from khop.studies.interrupted import PlannedRuns, keeping_finished
from khop.system import build_system

__all__ = [
    "DEFAULT_DTS",
    "MIN_SLOPE_POINTS",
    "TAIL_FRACTION",
    "DtStudy",
    "check_some_ran",
    "floor_max",
    "floor_median",
    "study_dt",
    "tail_of",
    "timed_run",
]

#: The default grid: 1e-4 .. 1e-2, three points a decade.
DEFAULT_DTS = (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2)
#: Both floors are measured over this last fraction of the horizon.
TAIL_FRACTION = 0.2
#: A study fits a slope on at least this many runs: through two or three points
#: a least-squares line says little more than the points themselves.
MIN_SLOPE_POINTS = 4


def tail_of(t: np.ndarray) -> np.ndarray:
    """The samples of the last :data:`TAIL_FRACTION` of the run, a mask of shape (n_samples,)."""
    return t >= t[-1] * (1 - TAIL_FRACTION)


def floor_max(t: np.ndarray, errors: np.ndarray) -> float:
    """The *max floor*: the largest error over the tail, of any agent (``khop study dt``'s).

    Parameters
    ----------
    t : ndarray, shape (n_samples,)
    errors : ndarray, shape (n_samples, n_agents)
    """
    return float(errors[tail_of(t)].max())


def floor_median(t: np.ndarray, errors: np.ndarray) -> float:
    """The *median floor*: the median over the tail's samples of the worst agent's error
    (the robustness studies'), so that a rare late spike does not set it.

    Parameters
    ----------
    t : ndarray, shape (n_samples,)
    errors : ndarray, shape (n_samples, n_agents), or (n_samples,) for one error
        (the objective's).
    """
    tail = errors[tail_of(t)]
    return float(np.median(tail if tail.ndim == 1 else tail.max(axis=1)))


@dataclass(frozen=True, slots=True, eq=False)
class DtStudy(PlannedRuns):
    """Results of :func:`study_dt`.

    Attributes
    ----------
    scenario : Scenario
    T : float
        The horizon every run used.
    rows : tuple of dict
        One per (method, dt): ``method, dt, steps, floor, floor_relative,
        input_floor, wall_time, objective_error_final, status`` (``status``
        is ``"ok"`` or why the run was skipped).  ``floor`` and
        ``input_floor`` are :func:`floor_max` of the state and input errors,
        ``floor_relative`` the state's over the largest ``|x|``.
    planned : int or None
        How many runs the study was to make; more than ``len(rows)`` when it was
        interrupted (:mod:`khop.studies.interrupted`).  None: all of them were made.
    """

    scenario: Scenario
    T: float
    rows: tuple[dict, ...]
    planned: int | None = None


    def to_dict(self) -> dict:
        """JSON-ready: ``{"complete", "points", "points_total", "scenario", "T",
        "tail_fraction", "floor_statistic", "runs"}``; ``floor_statistic`` is ``"max"``
        (:func:`floor_max`); ``complete`` is false for an interrupted study."""
        return {
            "complete": self.complete,
            "points": len(self.rows),
            "points_total": self.points_total,
            "scenario": self.scenario.name,
            "T": self.T,
            "tail_fraction": TAIL_FRACTION,
            "floor_statistic": "max",
            "runs": [dict(r) for r in self.rows],
        }

    def slope_points(self, method: str) -> list[tuple[float, float]]:
        """``(dt, floor)`` of the runs :meth:`slope` fits: those made, with a positive floor."""
        return [
            (r["dt"], r["floor"])
            for r in self.rows
            if r["method"] == method and r["status"] == "ok" and r["floor"] > 0
        ]

    def slope(self, method: str) -> float | None:
        """Least-squares slope of log(floor) against log(dt) over the positive floors;
        None with fewer than :data:`MIN_SLOPE_POINTS` of them."""
        pts = self.slope_points(method)
        if len(pts) < MIN_SLOPE_POINTS:
            return None
        x, y = np.log10(np.array(pts)).T
        return float(np.polyfit(x, y, 1)[0])

    def slope_text(self, method: str) -> str | None:
        """How ``method``'s floor scales with dt, in words; None if none of its runs was made.

        A slope only from :data:`MIN_SLOPE_POINTS` runs with a positive floor;
        floors of exactly 0 at every step are said as such.
        """
        if not any(r["method"] == method and r["status"] == "ok" for r in self.rows):
            return None
        slope, points = self.slope(method), len(self.slope_points(method))
        if slope is not None:
            return f"floor grows as dt^{slope:.2f} (fitted on {points} runs)"
        if points == 0:
            return "floor exactly 0 at every step"
        return f"too few runs to fit a slope ({points}; at least {MIN_SLOPE_POINTS})"

    def note(self, row: dict) -> str:
        """What a row's table says beside its numbers: why it was skipped, or where its
        floors sit against the scenario's tolerance (exactly 0, below or above it)."""
        if row["status"] != "ok":
            return row["status"]
        if row["floor"] == 0 and row["input_floor"] == 0:
            return "floors exactly 0"
        tol = self.scenario.simulation.tolerance
        above = [e for e, f in (("state", row["floor"]), ("input", row["input_floor"])) if f >= tol]
        if not above:
            return f"floors below the tolerance {tol:g}"
        which = "both floors" if len(above) == 2 else f"{above[0]} floor"
        return f"{which} at or above the tolerance {tol:g}"

    def plot(self):
        """Log-log figure: floor against dt (left) and wall time against dt (right)."""
        from khop.plotting import plot_study_dt

        return plot_study_dt(self)

    def save(self, folder: str | Path) -> dict[str, Path]:
        """Write ``study_dt.json``, ``.csv``, ``.png`` and ``report.html`` into ``folder``,
        swapped in whole (:func:`khop.studies.files.save_study`)."""
        from khop.plotting import figure_png
        from khop.report.sweep import dt_report

        png_bytes = figure_png(self.plot())
        return save_study(folder, "dt", self.to_dict(), png_bytes, dt_report(self, png_bytes))


def study_dt(
    scenario: Scenario,
    dts: Sequence[float] = DEFAULT_DTS,
    methods: Sequence[str] = ("euler", "implicit"),
    *,
    T: float | None = None,
    progress=None,
    on_run=None,
    keep: str | Path | None = None,
) -> DtStudy:
    """Run ``scenario`` for every method and step; measure error floors and wall times.

    Parameters
    ----------
    scenario : Scenario
    dts : sequence of float
        Steps to try.  A step a method cannot take stably is skipped, with the
        reason in its row.
    methods : sequence of str
    T : float, optional
        Horizon (default: the scenario's).  It must leave the transient
        behind in the first ``1 - TAIL_FRACTION`` of the run.
    progress : callable, optional
        ``progress(done, total)`` over the runs.
    on_run : callable, optional
        ``on_run(row, done, total)`` as each run finishes, with its row.
    keep : path, optional
        The study's folder: Ctrl-C or SIGTERM after some runs writes the study
        so far there (:meth:`DtStudy.save`, ``"complete": false``) and continues
        up with a note that says so (:mod:`khop.studies.interrupted`).

    Returns
    -------
    DtStudy
    """
    dts = sorted(float(d) for d in dts)
    if not dts or any(not np.isfinite(d) or d <= 0 for d in dts):
        raise KhopInputError(f"study steps {dts!r} must be positive numbers")
    horizon = scenario.simulation.T if T is None else float(T)
    if not np.isfinite(horizon) or horizon <= 0:
        raise KhopInputError(f"study horizon T = {T!r} is not a positive number")
    system = build_system(scenario)  # nothing built depends on the method or the step
    rows = []
    total = len(dts) * len(methods)
    with keeping_finished(rows, lambda done: DtStudy(scenario, horizon, done, total), keep):
        for method in methods:
            for dt in dts:
                try:
                    result, wall = timed_run(system, method=method, dt=dt, T=horizon)
                except KhopInputError as exc:
                    rows.append(_skipped(method, dt, exc.detail))
                else:
                    rows.append(_measure(result, method, dt, wall))
                if progress is not None:
                    progress(len(rows), total)
                if on_run is not None:
                    on_run(rows[-1], len(rows), total)
    check_some_ran(rows, "dt", scenario.source)
    return DtStudy(scenario, horizon, tuple(rows))


def timed_run(system, **simulation):
    """One run of a study: ``system`` with ``[simulation]`` keys changed, about 1,000
    samples recorded whatever the step; returns ``(result, wall seconds)``.

    Raises
    ------
    KhopInputError
        When the run cannot be made (an unstable step) or diverges: the study's
        row then says why.
    """
    sim = system.scenario.simulation
    T, dt = simulation.get("T", sim.T), simulation.get("dt", sim.dt)
    run = system.with_simulation(record_every=max(1, int(round(T / dt / 1000))), **simulation)
    start = time.perf_counter()
    result = simulate(run)
    return result, time.perf_counter() - start


def check_some_ran(rows: list[dict], study: str, source: str) -> None:
    """Refuse a study none of whose runs could be made, with the first reason."""
    if all(r["status"] != "ok" for r in rows):
        reasons = sorted({r["status"] for r in rows})
        raise KhopInputError(
            f"study {study}: none of the {len(rows)} runs could be made "
            f"({len(reasons)} reason{'s' if len(reasons) > 1 else ''}; first: {reasons[0]})"
        ).within(source)


def _skipped(method: str, dt: float, why: str) -> dict:
    return {
        "method": method,
        "dt": dt,
        "steps": None,
        "floor": None,
        "floor_relative": None,
        "input_floor": None,
        "wall_time": None,
        "objective_error_final": None,
        "status": why,
    }


def _measure(result, method: str, dt: float, wall: float) -> dict:
    t = result.t
    floor = floor_max(t, result.state_errors())
    scale = result.state_scale() or 1.0
    return {
        "method": method,
        "dt": dt,
        "steps": result.trajectory.steps,
        "floor": floor,
        "floor_relative": floor / scale,
        "input_floor": floor_max(t, result.input_errors()),
        "wall_time": wall,
        "objective_error_final": float(result.objective_errors()[-1]),
        "status": "ok",
    }
