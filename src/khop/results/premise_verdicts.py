"""The premises a run measured, judged: *met*, *broken* or *unknown*, agent by agent.

:func:`judge_premise` judges one supremum against its bound;
:class:`JudgedPremises` holds a run's measures
(:class:`~khop.results.premises.PremiseMeasures`) beside the design's bounds
and says, for each agent, what the summary writes and how a premise broke.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from khop.results.contracts import PremiseBreach, PremiseCounts, PremiseSummary
from khop.results.premises import PREMISE_RTOL, PREMISES, PremiseMeasures

__all__ = ["JudgedPremises", "judge_premise"]


def judge_premise(
    measured: float | None, bound: float, *, allowance: float = 0.0
) -> str | None:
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

    def _raw(self, name: str, i: int) -> float:
        """The measure as measured: NaN when not measured, infinite when it overflowed."""
        return math.nan if self.measures is None else float(getattr(self.measures, name)[i])

    def _value(self, name: str, i: int) -> float | None:
        """The measure as the summary writes it (None for NaN or infinity)."""
        v = self._raw(name, i)
        return v if math.isfinite(v) else None

    def _time(self, name: str, i: int) -> float | None:
        if self.measures is None:
            return None
        step = int(getattr(self.measures, f"{name}_step")[i])
        return None if step < 0 else round(step * self.dt, 12)

    def agent(self, i: int) -> dict:
        """Agent ``i``'s premises (``theorem1``, ``theorem2``, ``box``) and measures."""
        d = self.design
        live = not math.isnan(d.input_bound[i])
        excess = None if self.euler_excess is None else float(self.euler_excess[i])
        rate = self._value("input_rate_sup", i)
        box_excess = self._value("box_excess", i)
        return {
            "theorem1": judge_premise(self._raw("input_error_sup", i), d.input_bound[i])
            if live
            else None,
            # A rate needs a step: a run stopped at its first sample cannot tell.
            "theorem2": judge_premise(
                self._raw("input_rate_sup", i) if self.measures.steps >= 1 else math.nan,
                d.input_rate_bound[i],
                allowance=excess or 0.0,
            )
            if live and self.measures is not None
            else ("unknown" if live else None),
            "box": judge_premise(self._raw("box_excess", i), self.tolerance),
            "state_error_sup": self._value("state_error_sup", i),
            "input_error_sup": self._value("input_error_sup", i),
            "input_error_sup_at": self._time("input_error_sup", i),
            "input_rate_sup": rate,
            "input_rate_sup_at": self._time("input_rate_sup", i),
            "input_rate_euler_excess": excess,
            "input_sup": self._value("input_sup", i),
            "box_excess": box_excess,
            "box_excess_at": self._time("box_excess", i) if box_excess else None,
        }

    def breach_text(self, i: int, which: str) -> str:
        """How agent ``i`` broke a premise: ``"sup||u~_1|| = 11.8 > d_utilde = 0.5 at t = 0"``."""
        who, d = self.labels[i], self.design
        if which == "theorem1":
            value, at = self._raw("input_error_sup", i), self._time("input_error_sup", i)
            return f"sup‖ũ_{who}‖ = {value:.3g} > d_ũ = {d.input_bound[i]:.3g} at t = {at:g}"
        value, at = self._raw("input_rate_sup", i), self._time("input_rate_sup", i)
        excess = ""
        if self.euler_excess is not None:
            excess = f" + Euler's excess {self.euler_excess[i]:.3g}"
        return (
            f"sup‖u̇_{who}‖ = {value:.3g} > d_u̇ = {d.input_rate_bound[i]:.3g}{excess} "
            f"at t = {at:g}"
        )

    def summary(self, rows: list[dict] | None = None):
        """The :class:`~khop.results.contracts.PremiseSummary` over every agent.

        ``rows``: every agent's :meth:`agent`, in order, if the caller has them already.
        """
        if rows is None:
            rows = [self.agent(i) for i in range(len(self.labels))]
        d = self.design

        def counts(key):
            seen = [r[key] for r in rows if r[key] is not None]
            return PremiseCounts(**{name: seen.count(name) for name in PREMISES})

        def worst(key, measure, bounds):
            best, pick = 0.0, None
            for i, r in enumerate(rows):
                if r[key] != "broken":
                    continue
                bound = 0.0 if bounds is None else float(bounds[i])
                value = self._raw(measure, i)
                ratio = value / bound if bound > 0 else math.inf if bounds is not None else value
                if pick is None or ratio > best:
                    best, pick = ratio, i
            if pick is None:
                return None
            r = rows[pick]
            return PremiseBreach(
                label=self.labels[pick],
                measured=r[measure],
                bound=0.0 if bounds is None else float(bounds[pick]),
                at=r[f"{measure}_at"] or 0.0,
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
