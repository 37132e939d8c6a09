"""Robustness studies: the paper's open questions, swept one parameter at a time.

:func:`study_robustness` runs a scenario with each method for every value of
one perturbation the paper's theorems leave out (its Conclusion asks about
delays on the 2-hop propagation and about disturbances):

* ``delay``: the channel's delays (``[communication]``), by default the
  relay's (the 2-hop propagation), or every hop's (``on = "all"``);
* ``loss``: the probability that a message is lost;
* ``noise``: the standard deviation of the noise on relayed states;
* ``disturbance``: the amplitude of ``[agents] disturbance`` (every table
  of the scenario's own set to it, or a constant on every agent if it has
  none).

Each run's *floor* of an error is its median floor
(:func:`khop.studies.dt.floor_median`): the median, over the last
:data:`~khop.studies.dt.TAIL_FRACTION` of the horizon, of the worst agent's
error, so that a rare late spike (a lost message, a noisy relay) does not
set it.  It is not ``khop study dt``'s floor, the largest error over the
same tail (:func:`~khop.studies.dt.floor_max`), which sits higher.  Each
agent's convergence time is when its error last came below the tolerance
and stayed (:func:`khop.results.metrics.converged_at`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khop.errors import KhopInputError
from khop.results.metrics import converged_at
from khop.results.summaries import label
from khop.scenario.schema import DisturbanceSpec
from khop.scenario.spec import Scenario
from khop.studies.catalogue import DEFAULT_VALUES, DELAY_KEYS, SWEEPS
from khop.studies.dt import (
    MIN_SLOPE_POINTS,
    TAIL_FRACTION,
    check_some_ran,
    floor_median,
    timed_run,
)
from khop.studies.files import save_study
from khop.studies.interrupted import PlannedRuns, keeping_finished
from khop.system import System, build_system

__all__ = [
    "DEFAULT_VALUES",
    "DELAY_KEYS",
    "SWEEPS",
    "RobustnessStudy",
    "study_robustness",
]
# SWEEPS, DEFAULT_VALUES and DELAY_KEYS live in khop.studies.catalogue (no numpy: the
# CLI's parser reads them) and are re-exported here, where the sweeps are run.


@dataclass(frozen=True, slots=True, eq=False)
class RobustnessStudy(PlannedRuns):
    """Results of :func:`study_robustness`.

    Attributes
    ----------
    scenario : Scenario
    parameter : str
        A key of :data:`SWEEPS`.
    on : str or None
        For ``delay``: the key of :data:`DELAY_KEYS`.
    T, tolerance : float
    rows : tuple of dict
        One per (method, value): ``method, value, state_floor, input_floor,
        state_reached, input_reached`` (agents below the tolerance at the end,
        and staying), ``state_converged_at`` (per agent, None where never),
        ``state_reach_time`` (the last agent's, None unless all),
        ``input_reach_time``, ``objective_error_final``, ``objective_floor``,
        ``wall_time``, ``status`` (``"ok"`` or why the run was not made).
        Every ``*_floor`` is a median floor (:func:`~khop.studies.dt.floor_median`).
    labels : tuple
        The agents' labels, in the order of the rows' per-agent lists (empty:
        their positions stand for them).
    planned : int or None
        How many runs the study was to make; more than ``len(rows)`` when it was
        interrupted (:mod:`khop.studies.interrupted`).  None: all of them were made.
    """

    scenario: Scenario
    parameter: str
    on: str | None
    T: float
    tolerance: float
    rows: tuple[dict, ...]
    labels: tuple = ()
    planned: int | None = None

    @property
    def label(self) -> str:
        """What was swept, in words: ``relay delay [s]``, ``loss``, ..."""
        if self.parameter == "delay":
            return f"{self.on} delay [s]" if self.on != "all" else "every hop's delay [s]"
        return SWEEPS[self.parameter]

    def to_dict(self) -> dict:
        """JSON-ready: the sweep, its findings per method, and every run;
        ``floor_statistic`` is ``"median_of_worst"`` (:func:`~khop.studies.dt.floor_median`);
        ``complete`` is false for an interrupted study, whose ``points`` (its runs) are
        fewer than ``points_total``."""
        return {
            "complete": self.complete,
            "points": len(self.rows),
            "points_total": self.points_total,
            "scenario": self.scenario.name,
            "parameter": self.parameter,
            "on": self.on,
            "T": self.T,
            "tolerance": self.tolerance,
            "tail_fraction": TAIL_FRACTION,
            "floor_statistic": "median_of_worst",
            "findings": {m: self.findings(m) for m in self.methods()},
            "runs": [dict(r) for r in self.rows],
        }

    def _ok(self, method: str) -> list[dict]:
        return [r for r in self.rows if r["method"] == method and r["status"] == "ok"]

    def slope_points(self, method: str, error: str = "state") -> list[tuple[float, float]]:
        """``(value, floor)`` of the runs :meth:`slope` fits, where the value sets the floor.

        The positive values whose floor is at least twice the floor at value
        0 (the method's own floor: Euler's chattering) and at which every
        agent's state error still reaches the tolerance (past the breaking
        point the loop itself fails, another regime).
        """
        ok = self._ok(method)
        base = [r[f"{error}_floor"] for r in ok if r["value"] == 0]
        above = 2 * base[0] if base else 0.0
        return [
            (r["value"], r[f"{error}_floor"])
            for r in ok
            if r["value"] > 0
            and r[f"{error}_floor"] > 0
            and r[f"{error}_floor"] >= above
            and r["state_reach_time"] is not None
        ]

    def slope(self, method: str, error: str = "state") -> dict | None:
        """Least-squares slope of log(floor) against log(value), where the value sets the floor.

        Fitted over :meth:`slope_points`, so the slope says how the
        perturbation's own effect scales while the observers work; None with
        fewer than :data:`~khop.studies.dt.MIN_SLOPE_POINTS` such points.

        Returns
        -------
        dict or None
            ``{"slope", "from", "to", "points"}``.
        """
        pts = self.slope_points(method, error)
        if len(pts) < MIN_SLOPE_POINTS:
            return None
        x, y = np.log10(np.array(pts)).T
        return {
            "slope": float(np.polyfit(x, y, 1)[0]),
            "from": pts[0][0],
            "to": pts[-1][0],
            "points": len(pts),
        }

    def breaking_point(self, method: str, error: str = "state") -> float | None:
        """The smallest value at which some agent's error no longer reaches the tolerance
        (and stays below it), or at which the run diverged; None if every run reaches it."""
        rows = [r for r in self.rows if r["method"] == method]
        for r in sorted(rows, key=lambda r: r["value"]):
            if r["status"] != "ok" or r[f"{error}_reach_time"] is None:
                return r["value"]
        return None

    def note(self, row: dict) -> str:
        """What a row's table says beside its numbers.

        Why the run was not made (it diverged, say); else which agents' state
        or input errors never reach the tolerance, or, where every agent
        reaches it, the agent that does last; and floors of exactly 0.
        """
        if row["status"] != "ok":
            return row["status"]
        parts = []
        for error in ("state", "input"):
            times = row.get(f"{error}_converged_at") or []
            missed = [self._label(i) for i, t in enumerate(times) if t is None]
            if missed and len(missed) == len(times):
                parts.append(f"{error}: no agent reaches")
            elif missed:
                parts.append(f"{error}: {_agents(missed)} never reach{'es' * (len(missed) == 1)}")
        times = row.get("state_converged_at") or []
        if times and not parts:
            last = max(range(len(times)), key=times.__getitem__)
            parts.append(f"last state: agent {self._label(last)}")
        if row.get("state_floor") == 0 and row.get("input_floor") == 0:
            parts.append("floors exactly 0")
        return "; ".join(parts)

    def _label(self, i: int):
        return self.labels[i] if i < len(self.labels) else i

    def findings(self, method: str) -> dict:
        """Per method: the slopes of both floors and the breaking points."""
        return {
            "state_slope": self.slope(method, "state"),
            "input_slope": self.slope(method, "input"),
            "state_breaks_at": self.breaking_point(method, "state"),
            "input_breaks_at": self.breaking_point(method, "input"),
        }

    def plot(self):
        """Log-log figure: both floors against the value (left), reach times (right)."""
        from khop.plotting import plot_study_sweep

        return plot_study_sweep(self)

    def save(self, folder: str | Path) -> dict[str, Path]:
        """Write ``study_<parameter>.json``, ``.csv``, ``.png`` and ``report.html`` into
        ``folder``, swapped in whole (:func:`khop.studies.files.save_study`)."""
        from khop.plotting import figure_png
        from khop.report.sweep import sweep_report

        png_bytes = figure_png(self.plot())
        return save_study(folder, self.parameter, self.to_dict(), png_bytes,
                          sweep_report(self, png_bytes))  # fmt: skip


def study_robustness(
    scenario: Scenario,
    parameter: str,
    values: Sequence[float] | None = None,
    methods: Sequence[str] = ("euler", "implicit"),
    *,
    on: str = "relay",
    T: float | None = None,
    progress=None,
    on_run=None,
    keep: str | Path | None = None,
) -> RobustnessStudy:
    """Run ``scenario`` for every method and value of ``parameter``; measure floors and
    convergence.

    Parameters
    ----------
    scenario : Scenario
    parameter : {"delay", "loss", "noise", "disturbance"}
    values : sequence of float, optional
        Default :data:`DEFAULT_VALUES`; each once, in increasing order.  A
        value the scenario refuses (a delay that is not a whole number of
        steps, a loss of 1) is refused before any run, in one line; a run that
        diverges is a row with the reason as its status (and a breaking point).
    methods : sequence of str
    on : str
        For ``delay``, a key of :data:`DELAY_KEYS`: which delays take the value.
    T : float, optional
        Horizon (default: the scenario's).
    progress : callable, optional
        ``progress(done, total)`` over the runs.
    on_run : callable, optional
        ``on_run(row, done, total)`` as each run finishes, with its row.
    keep : path, optional
        The study's folder: Ctrl-C or SIGTERM after some runs writes the study
        so far there (:meth:`RobustnessStudy.save`, ``"complete": false``) and
        continues up with a note that says so (:mod:`khop.studies.interrupted`).

    Returns
    -------
    RobustnessStudy
    """
    if parameter not in SWEEPS:
        raise KhopInputError(f"unknown study {parameter!r}; valid: dt, {', '.join(SWEEPS)}")
    if parameter == "delay" and on not in DELAY_KEYS:
        raise KhopInputError(f"--on {on!r}: valid: {', '.join(DELAY_KEYS)}")
    chosen = sorted({float(v) for v in (DEFAULT_VALUES[parameter] if values is None else values)})
    if not chosen or any(not np.isfinite(v) or v < 0 for v in chosen):
        raise KhopInputError(f"study {parameter} values {chosen!r} must be numbers >= 0")
    horizon = scenario.simulation.T if T is None else float(T)
    if not np.isfinite(horizon) or horizon <= 0:
        raise KhopInputError(f"study horizon T = {T!r} is not a positive number")
    base = build_system(scenario.replace(simulation={"T": horizon}))
    # Every value checked before any run: a delay off the step grid or a loss of 1 is
    # bad input (one line, nothing written), not a row to skip.
    variants = {v: _with_value(base, parameter, v, on) for v in chosen}
    rows, total = [], len(chosen) * len(methods)
    labels = tuple(label(v) for v in base.structure.network.labels)

    def study(done: tuple, planned: int | None = None) -> RobustnessStudy:
        return RobustnessStudy(
            scenario, parameter, on if parameter == "delay" else None, horizon,
            scenario.simulation.tolerance, done, labels, planned,
        )  # fmt: skip

    with keeping_finished(rows, lambda done: study(done, total), keep):
        for method in methods:
            for value in chosen:
                try:
                    result, wall = timed_run(variants[value], method=method)
                except KhopInputError as exc:  # a diverging run: its row says why
                    rows.append({"method": method, "value": value, "status": exc.detail})
                else:
                    rows.append(_measure(result, method, value, wall))
                if progress is not None:
                    progress(len(rows), total)
                if on_run is not None:
                    on_run(rows[-1], len(rows), total)
    check_some_ran(rows, parameter, scenario.source)
    return study(tuple(rows))


def _agents(labels: list, limit: int = 5) -> str:
    """``agent 3``, or ``agents 3, 5, 8, ... (+4)``: the first ``limit`` of them."""
    if len(labels) == 1:
        return f"agent {labels[0]}"
    text = ", ".join(str(v) for v in labels[:limit])
    return "agents " + text + (f", ... (+{len(labels) - limit})" if len(labels) > limit else "")


def _with_value(base: System, parameter: str, value: float, on: str) -> System:
    """``base`` with the swept value set, rebuilt only where it changes (the loop)."""
    try:
        return _rebuilt(base, parameter, value, on)
    except KhopInputError as exc:
        raise KhopInputError(f"study {parameter}, value {value:g}: {exc.detail}") from None


def _rebuilt(base: System, parameter: str, value: float, on: str) -> System:
    if parameter == "delay":
        return base.with_perturbations(communication=dict.fromkeys(DELAY_KEYS[on], value))
    if parameter in ("loss", "noise"):
        return base.with_perturbations(communication={parameter: value})
    return base.with_perturbations(disturbance=_disturbance_tables(base.scenario, value))


def _disturbance_tables(scenario: Scenario, amplitude: float) -> list[dict]:
    """The scenario's disturbance tables, each with its amplitude set to ``amplitude`` (one
    number for every component), or a constant on every agent if it has none."""
    given = scenario.agents.disturbance
    if given is None or (not isinstance(given, DisturbanceSpec) and not given):
        return [{"type": "constant", "amplitude": amplitude}]
    tables = (given,) if isinstance(given, DisturbanceSpec) else given
    out = []
    for table in tables:
        fields = {f: getattr(table, f) for f in table.__struct_fields__}
        fields = {k: v for k, v in fields.items() if v is not None}
        out.append({**fields, "amplitude": amplitude})
    return out


def _measure(result, method: str, value: float, wall: float) -> dict:
    t, tol = result.t, result.scenario.simulation.tolerance
    row = {"method": method, "value": value}
    for name, errors in (("state", result.state_errors()), ("input", result.input_errors())):
        at = converged_at(t, errors, tol)
        row[f"{name}_floor"] = floor_median(t, errors)
        row[f"{name}_reached"] = int(np.isfinite(at).sum())
        row[f"{name}_converged_at"] = [None if np.isnan(v) else float(v) for v in at]
        row[f"{name}_reach_time"] = None if np.isnan(at).any() else float(at.max(initial=0.0))
    objective = result.objective_errors()
    row["objective_error_final"] = float(objective[-1])
    row["objective_floor"] = floor_median(t, objective)
    row["agents"] = len(row["state_converged_at"])
    row["wall_time"] = wall
    row["status"] = "ok"
    return row
