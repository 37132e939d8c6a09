"""The premises a run measured, judged: *met*, *broken* or *unknown*, agent by agent.

:func:`judge_premise` judges one supremum against its bound and
:func:`judge_premises` every agent's at once;
:class:`JudgedPremises` holds a run's measures
(:class:`~khop.results.premises.PremiseMeasures`) beside the design's bounds
and says what the summary writes and how a premise broke, column by column
over every agent (:meth:`~JudgedPremises.columns`,
:meth:`~JudgedPremises.breach_texts`); tests/test_summary_scale_columns.py
holds the per-agent reading, written out, that the columns equal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from khop.results.contracts import PremiseBreach, PremiseCounts, PremiseSummary
from khop.results.premises import PREMISE_RTOL, PREMISES, PremiseMeasures
from khop.results.summaries import numbers

__all__ = ["JudgedPremises", "judge_premise", "judge_premises"]

#: :func:`judge_premises`' codes: 0 no premise, then met, broken, unknown.
_PREMISE_OF_CODE = np.array([None, "met", "broken", "unknown"], dtype=object)


def judge_premise(measured: float | None, bound: float, *, allowance: float = 0.0) -> str | None:
    """``met`` when ``measured <= bound`` (to :data:`PREMISE_RTOL`), else ``broken``.

    Parameters
    ----------
    measured : float or None
        The run's supremum; None or NaN when not measured (``unknown``).
    bound : float
        The design's bound; NaN for an agent nobody estimates (None: no premise).
    allowance : float
        An excess the measurement itself may carry (forward Euler's chattering):
        above the bound but within ``bound + allowance`` is ``unknown``.
    """
    if bound is None or math.isnan(bound):
        return None
    if measured is None or math.isnan(measured):
        return "unknown"
    slack = PREMISE_RTOL * max(abs(bound), 1e-300)
    if measured <= bound + slack:
        return "met"
    if measured <= bound + allowance + slack:
        return "unknown"
    return "broken"


def judge_premises(measured, bound, *, allowance=0.0) -> list[str | None]:
    """:func:`judge_premise` of every agent at once.

    Parameters
    ----------
    measured : array_like, shape (m,)
        The suprema, NaN where not measured.
    bound, allowance : float or array_like, shape (m,)
        As :func:`judge_premise`'s, NaN ``bound`` for no premise.

    Returns
    -------
    list of {"met", "broken", "unknown", None}, length m
    """
    measured = np.asarray(measured, dtype=float)
    bound = np.broadcast_to(np.asarray(bound, dtype=float), measured.shape)
    slack = PREMISE_RTOL * np.maximum(np.abs(bound), 1e-300)
    with np.errstate(invalid="ignore"):  # NaN compares false: caught by the NaN cases first
        within_bound = measured <= bound + slack
        within_allowance = measured <= bound + allowance + slack  # the scalar's order of sums
    code = np.select(
        [np.isnan(bound), np.isnan(measured), within_bound, within_allowance],
        [0, 3, 1, 3],
        default=2,
    )
    return _PREMISE_OF_CODE[code].tolist()


@dataclass(frozen=True, slots=True, eq=False)
class JudgedPremises:
    """A run's measured premises beside the design's bounds, agent by agent.

    Attributes
    ----------
    measures : PremiseMeasures or None
        None: not measured (every premise ``unknown``).
    design : ObserverDesign
        ``input_bound`` (``d_utilde,l``) and ``input_rate_bound`` (``d_udot,l``).
    labels : sequence
        The agents' labels, for the messages.
    box : (ndarray, ndarray)
    input_box : ndarray, shape (n,)
        ``||u_l||`` bounds in the box (:func:`khop.control.premises.input_box_bound`).
    euler_excess : ndarray, shape (n,), or None
        Forward Euler's allowance on the measured rate
        (:func:`khop.control.premises.euler_rate_excess`); None for implicit.
    dt, tolerance : float
        The step (times of ``*_step``) and how far outside the box still counts as in.
    """

    measures: PremiseMeasures | None
    design: object
    labels: tuple
    box: tuple
    input_box: np.ndarray
    euler_excess: np.ndarray | None
    dt: float
    tolerance: float

    def __post_init__(self):
        # Nothing measured (a run stopped before its first step) is not "met".
        if self.measures is not None and self.measures.steps < 0:
            object.__setattr__(self, "measures", None)

    # ------------------------------------------------ every agent at once
    def _raws(self, name: str) -> np.ndarray:
        """Every agent's measure as measured, shape (n,): NaN when not measured,
        infinite when it overflowed."""
        if self.measures is None:
            return np.full(len(self.labels), np.nan)
        return np.asarray(getattr(self.measures, name), dtype=float)

    def _times(self, name: str, rows: np.ndarray | None = None) -> list[float | None]:
        """When the agents ``rows`` (indices; default every agent) reached each supremum
        (its step times ``dt``), None for a supremum never reached."""
        if self.measures is None:
            return [None] * (len(self.labels) if rows is None else len(rows))
        steps = np.asarray(getattr(self.measures, f"{name}_step"))
        steps = (steps if rows is None else steps[rows]).astype(np.int64)
        # A supremum's step is one of the run's few steps: round each distinct one once
        # (Python's round, as the per-agent value: numpy's can differ in the last digit).
        distinct, where = np.unique(steps, return_inverse=True)
        times = [None if k < 0 else round(k * self.dt, 12) for k in distinct.tolist()]
        return [times[j] for j in where.ravel().tolist()]

    def columns(self) -> dict[str, list]:
        """Every agent's premises (``theorem1``, ``theorem2``, ``box``) and measures, one
        list per key (length n), in the order of the summary's agent rows."""
        d = self.design
        live = ~np.isnan(np.asarray(d.input_bound, dtype=float))
        no_premise = np.full(len(self.labels), np.nan)  # an agent nobody estimates has none
        excess = None if self.euler_excess is None else np.asarray(self.euler_excess, float)
        if self.measures is None:
            theorem2 = np.where(live, "unknown", None).tolist()
        else:
            # A rate needs a step: a run stopped at its first sample cannot tell.
            rate = self._raws("input_rate_sup") if self.measures.steps >= 1 else no_premise
            theorem2 = judge_premises(
                rate,
                np.where(live, d.input_rate_bound, np.nan),
                allowance=0.0 if excess is None else excess,
            )
        box_excess = self._raws("box_excess")
        # Never outside the box (or not measured): no time to give.
        outside = np.flatnonzero(np.isfinite(box_excess) & (box_excess != 0.0))
        box_excess_at = [None] * len(self.labels)
        for i, at in zip(outside.tolist(), self._times("box_excess", outside), strict=True):
            box_excess_at[i] = at
        return {
            "theorem1": judge_premises(self._raws("input_error_sup"), d.input_bound),
            "theorem2": theorem2,
            "box": judge_premises(box_excess, self.tolerance),
            "state_error_sup": numbers(self._raws("state_error_sup")),
            "input_error_sup": numbers(self._raws("input_error_sup")),
            "input_error_sup_at": self._times("input_error_sup"),
            "input_rate_sup": numbers(self._raws("input_rate_sup")),
            "input_rate_sup_at": self._times("input_rate_sup"),
            "input_rate_euler_excess": [None] * len(self.labels) if excess is None
            else numbers(excess),
            "input_sup": numbers(self._raws("input_sup")),
            "box_excess": numbers(box_excess),
            "box_excess_at": box_excess_at,
        }  # fmt: skip

    def breach_texts(self, rows, which: str) -> list[str]:
        """How each agent in ``rows`` (indices, shape (m,)) broke a premise, a list of m:
        ``"sup||u~_1|| = 11.8 > d_utilde = 0.5 at t = 0"``."""
        rows = np.asarray(rows, dtype=np.intp)
        who = [self.labels[i] for i in rows.tolist()]
        if which == "theorem1":
            values = self._raws("input_error_sup")[rows].tolist()
            bounds = np.asarray(self.design.input_bound, dtype=float)[rows].tolist()
            times = self._times("input_error_sup", rows)
            return [
                f"sup‖ũ_{w}‖ = {v:.3g} > d_ũ = {b:.3g} at t = {at:g}"
                for w, v, b, at in zip(who, values, bounds, times, strict=True)
            ]
        values = self._raws("input_rate_sup")[rows].tolist()
        bounds = np.asarray(self.design.input_rate_bound, dtype=float)[rows].tolist()
        times = self._times("input_rate_sup", rows)
        if self.euler_excess is None:
            excesses = [""] * len(rows)
        else:
            excesses = [
                f" + Euler's excess {e:.3g}"
                for e in np.asarray(self.euler_excess, dtype=float)[rows].tolist()
            ]
        return [
            f"sup‖u̇_{w}‖ = {v:.3g} > d_u̇ = {b:.3g}{e} at t = {at:g}"
            for w, v, b, e, at in zip(who, values, bounds, excesses, times, strict=True)
        ]

    def summary(self, columns: dict[str, list] | None = None) -> PremiseSummary:
        """The :class:`~khop.results.contracts.PremiseSummary` over every agent.

        ``columns``: :meth:`columns`, if the caller has them already.
        """
        if columns is None:
            columns = self.columns()
        d = self.design

        def counts(key) -> PremiseCounts:
            seen = columns[key]
            return PremiseCounts(**{name: seen.count(name) for name in PREMISES})

        def worst(key, measure, bounds) -> PremiseBreach | None:
            broken = np.flatnonzero(np.asarray(columns[key], dtype=object) == "broken")
            if not len(broken):
                return None
            value = self._raws(measure)[broken]
            if bounds is None:  # the box: the excess itself
                ratio = value
            else:
                bound = np.asarray(bounds, dtype=float)[broken]
                # A huge value over a tiny bound is an infinite ratio, as in Python floats.
                with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                    ratio = np.where(bound > 0, value / np.where(bound > 0, bound, 1.0), np.inf)
            # The first agent of the largest ratio, as a scan keeping the first strictly larger
            # one finds it (a NaN first ratio is never exceeded).
            first = ratio[0]
            pick = 0 if math.isnan(first) else int(np.argmax(np.where(np.isnan(ratio), -np.inf,
                                                                       ratio)))  # fmt: skip
            i = int(broken[pick])
            return PremiseBreach(
                label=self.labels[i],
                measured=columns[measure][i],
                bound=0.0 if bounds is None else float(bounds[i]),
                at=columns[f"{measure}_at"][i] or 0.0,
            )

        lo, hi = self.box
        return PremiseSummary(
            measured="not measured" if self.measures is None else "every step",
            steps=-1 if self.measures is None else int(self.measures.steps),
            box_lo=tuple(float(v) for v in lo),
            box_hi=tuple(float(v) for v in hi),
            theorem1=counts("theorem1"),
            theorem2=counts("theorem2"),
            box=counts("box"),
            theorem1_worst=worst("theorem1", "input_error_sup", d.input_bound),
            theorem2_worst=worst("theorem2", "input_rate_sup", d.input_rate_bound),
            box_worst=worst("box", "box_excess", None),
        )
