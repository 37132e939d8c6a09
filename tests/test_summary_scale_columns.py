"""The summary's columnar verdicts equal the per-agent scalar ones, on random inputs.

The run summary judges every agent at once (:func:`khop.results.metrics.time_verdicts`,
:func:`khop.results.premise_verdicts.judge_premises`,
:meth:`~khop.results.premise_verdicts.JudgedPremises.columns`); each must say
exactly what its one-agent reference says, agent by agent.  The inputs are
drawn from small pools of values, so that ties (a time exactly at its bound,
a supremum exactly at its bound plus its slack), NaN and infinity all occur.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from khop.results.contracts import PremiseBreach, PremiseCounts
from khop.results.metrics import (
    time_verdict,
    time_verdict_cases,
    time_verdicts,
    verdicts_of_cases,
)
from khop.results.premise_verdicts import JudgedPremises, judge_premise, judge_premises
from khop.results.premises import PREMISE_RTOL, PREMISES, PremiseMeasures
from khop.results.summaries import labels_of, number, numbers

NAN, INF = math.nan, math.inf
SEEDS = range(12)
M = 400  # agents per draw


def _pick(rng, pool, size=M) -> np.ndarray:
    return np.asarray(pool, dtype=float)[rng.integers(0, len(pool), size)]


def literal_time_verdict(measured, bound, T, *, floor=None, tolerance=None, gain="gain",
                         resolution=0.0, euler_dt=None):  # fmt: skip
    """One bound judged as the paper's reading says, case by case: the oracle written out."""
    if math.isnan(bound) or math.isinf(bound):
        return None, None if math.isnan(bound) else "no finite bound (a rate is not positive)"
    if not math.isnan(measured):
        if measured <= bound + resolution:
            return "holds", None
        return "violated", f"converged at {measured:g} s, after the bound {bound:.4g} s"
    # Euler's floor above the tolerance: the discretisation, not the theorem,
    # keeps the error up, however long the run; the run cannot judge the bound.
    if floor is not None and tolerance is not None and floor >= tolerance:
        head = (
            f"Euler floor ≈ {gain}·dt·√(N|K|) = {floor:.2g} above the tolerance "
            f"{tolerance:g}: the error chatters there; "
        )
        if euler_dt is not None:  # the concrete step, not "a smaller dt"
            return "open", head + f"use dt ≤ {euler_dt:g} or method = 'implicit'"
        return "open", head + "method = 'implicit' or a smaller dt reaches it"
    if T >= bound:
        return "violated", f"not converged by T = {T:g} s, past the bound {bound:.4g} s"
    return "open", f"not converged by T = {T:g} s, before the bound {bound:.4g} s"


@pytest.mark.parametrize("seed", SEEDS)
def test_time_verdicts_equal_time_verdict_agent_by_agent(seed):
    rng = np.random.default_rng(seed)
    measured = _pick(rng, [NAN, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 10.0])
    bound = _pick(rng, [NAN, INF, 0.0, 1.0, 1.5, 2.0, 236.0])
    T = float(rng.choice([1.0, 2.0, 300.0]))
    resolution = float(rng.choice([0.0, 0.5]))
    floor = None if seed % 3 == 0 else _pick(rng, [0.0, 0.005, 0.01, 0.02])
    euler_dt = None if seed % 2 else 7e-8
    kwargs = dict(tolerance=0.01, gain="θ", resolution=resolution, euler_dt=euler_dt)
    verdicts, reasons = time_verdicts(measured, bound, T, floor=floor, **kwargs)
    for i in range(M):
        f = None if floor is None else float(floor[i])
        want = literal_time_verdict(measured[i], bound[i], T, floor=f, **kwargs)
        assert (verdicts[i], reasons[i]) == want, (i, measured[i], bound[i], f)
        assert time_verdict(measured[i], bound[i], T, floor=f, **kwargs) == want
    # The zero verdicts read the cases alone: the same verdicts, without the reasons.
    cases = time_verdict_cases(measured, bound, T, floor=floor, tolerance=0.01,
                               resolution=resolution)  # fmt: skip
    assert verdicts_of_cases(cases) == verdicts


@pytest.mark.parametrize("seed", SEEDS)
def test_judge_premises_equal_judge_premise(seed):
    rng = np.random.default_rng(seed)
    bound = _pick(rng, [NAN, 0.0, 1.0, -1.0, 0.5, INF])
    # Values at, just inside and just outside each bound's slack.
    edge = bound + PREMISE_RTOL * np.maximum(np.abs(bound), 1e-300)
    measured = np.where(rng.random(M) < 0.3, edge, _pick(rng, [NAN, INF, 0.0, 0.5, 1.0, 1.5, 2.0]))
    measured = np.where(rng.random(M) < 0.1, np.nextafter(measured, INF), measured)
    allowance = _pick(rng, [0.0, 0.5, 1.0, NAN, INF]) if seed % 2 else 0.0
    got = judge_premises(measured, bound, allowance=allowance)
    for i in range(M):
        a = allowance if np.isscalar(allowance) else float(allowance[i])
        assert got[i] == judge_premise(float(measured[i]), float(bound[i]), allowance=a), i


def _judged(seed: int, *, measured: bool = True, steps: int = 20, euler: bool = True):
    """A run's premises of random measures, bounds and labels (some agents nobody estimates)."""
    rng = np.random.default_rng(seed)
    values = {}
    for name in ("state_error_sup", "input_error_sup", "input_rate_sup", "input_sup", "box_excess"):
        pool = [NAN, 0.0, 0.0, 1e-3, 0.02, 1.0] if name == "box_excess" else [
            NAN, INF, 0.0, 0.25, 0.5, 1.0, 3.0, 40.5, 7005.3]  # fmt: skip
        values[name] = _pick(rng, pool)
        # A supremum's step: -1 where none was measured, as the monitor leaves it.
        values[f"{name}_step"] = np.where(np.isnan(values[name]), -1, rng.integers(0, steps + 1, M))
    measures = PremiseMeasures(steps=steps, disturbance_interval=np.zeros(3), **values)
    design = SimpleNamespace(
        input_bound=_pick(rng, [NAN, 0.5, 1.0, 3.0, 0.0]),
        input_rate_bound=_pick(rng, [NAN, 1.0, 40.0, 0.0]),
    )
    labels = tuple(f"a{i}" for i in range(M)) if seed % 4 == 1 else tuple(range(M))
    return JudgedPremises(
        measures=measures if measured else None,
        design=design,
        labels=labels,
        box=(np.array([-1.0, -2.0]), np.array([1.0, 2.0])),
        input_box=rng.random(M),
        euler_excess=_pick(rng, [0.0, 1.05, 146.0, NAN, INF]) if euler else None,
        dt=float(rng.choice([1e-4, 1e-3, 0.086 / 86])),
        tolerance=0.01,
    )


# The per-agent reading of the premises, written out: what the columns must equal.
def _raw(p: JudgedPremises, name: str, i: int) -> float:
    """The measure as measured: NaN when not measured, infinite when it overflowed."""
    return math.nan if p.measures is None else float(getattr(p.measures, name)[i])

def _value(p: JudgedPremises, name: str, i: int) -> float | None:
    """The measure as the summary writes it (None for NaN or infinity)."""
    v = _raw(p, name, i)
    return v if math.isfinite(v) else None

def _time(p: JudgedPremises, name: str, i: int) -> float | None:
    if p.measures is None:
        return None
    step = int(getattr(p.measures, f"{name}_step")[i])
    return None if step < 0 else round(step * p.dt, 12)

def literal_agent(p: JudgedPremises, i: int) -> dict:
    """Agent ``i``'s premises (``theorem1``, ``theorem2``, ``box``) and measures."""
    d = p.design
    live = not math.isnan(d.input_bound[i])
    excess = None if p.euler_excess is None else float(p.euler_excess[i])
    shown_excess = None if excess is None or not math.isfinite(excess) else excess
    rate = _value(p, "input_rate_sup", i)
    box_excess = _value(p, "box_excess", i)
    return {
        "theorem1": judge_premise(_raw(p, "input_error_sup", i), d.input_bound[i])
        if live
        else None,
        # A rate needs a step: a run stopped at its first sample cannot tell.
        "theorem2": judge_premise(
            _raw(p, "input_rate_sup", i) if p.measures.steps >= 1 else math.nan,
            d.input_rate_bound[i],
            allowance=excess or 0.0,
        )
        if live and p.measures is not None
        else ("unknown" if live else None),
        "box": judge_premise(_raw(p, "box_excess", i), p.tolerance),
        "state_error_sup": _value(p, "state_error_sup", i),
        "input_error_sup": _value(p, "input_error_sup", i),
        "input_error_sup_at": _time(p, "input_error_sup", i),
        "input_rate_sup": rate,
        "input_rate_sup_at": _time(p, "input_rate_sup", i),
        "input_rate_euler_excess": shown_excess,
        "input_sup": _value(p, "input_sup", i),
        "box_excess": box_excess,
        "box_excess_at": _time(p, "box_excess", i) if box_excess else None,
    }

def literal_breach_text(p: JudgedPremises, i: int, which: str) -> str:
    """How agent ``i`` broke a premise: ``"sup||u~_1|| = 11.8 > d_utilde = 0.5 at t = 0"``."""
    who, d = p.labels[i], p.design
    if which == "theorem1":
        value, at = _raw(p, "input_error_sup", i), _time(p, "input_error_sup", i)
        return f"sup‖ũ_{who}‖ = {value:.3g} > d_ũ = {d.input_bound[i]:.3g} at t = {at:g}"
    value, at = _raw(p, "input_rate_sup", i), _time(p, "input_rate_sup", i)
    excess = ""
    if p.euler_excess is not None:
        excess = f" + Euler's excess {p.euler_excess[i]:.3g}"
    return (
        f"sup‖u̇_{who}‖ = {value:.3g} > d_u̇ = {d.input_rate_bound[i]:.3g}{excess} at t = {at:g}"
    )


def _reference_summary(p: JudgedPremises):
    """The premise summary's counts and worst breaches, scanned agent by agent."""
    rows = [literal_agent(p, i) for i in range(len(p.labels))]

    def counts(key):
        seen = [r[key] for r in rows if r[key] is not None]
        return PremiseCounts(**{name: seen.count(name) for name in PREMISES})

    def worst(key, measure, bounds):
        best, pick = 0.0, None
        for i, r in enumerate(rows):
            if r[key] != "broken":
                continue
            bound = 0.0 if bounds is None else float(bounds[i])
            value = _raw(p, measure, i)
            ratio = value / bound if bound > 0 else math.inf if bounds is not None else value
            if pick is None or ratio > best:
                best, pick = ratio, i
        if pick is None:
            return None
        return PremiseBreach(
            label=p.labels[pick],
            measured=rows[pick][measure],
            bound=0.0 if bounds is None else float(bounds[pick]),
            at=rows[pick][f"{measure}_at"] or 0.0,
        )

    d = p.design
    return (
        counts("theorem1"), counts("theorem2"), counts("box"),
        worst("theorem1", "input_error_sup", d.input_bound),
        worst("theorem2", "input_rate_sup", d.input_rate_bound),
        worst("box", "box_excess", None),
    )  # fmt: skip


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize(
    "case",
    [{}, {"measured": False}, {"steps": 0}, {"euler": False}],
    ids=["measured", "not-measured", "no-step", "implicit"],
)
def test_judged_premise_columns_equal_each_agent(seed, case):
    p = _judged(seed, **case)
    columns = p.columns()
    for i in range(M):
        assert {key: values[i] for key, values in columns.items()} == literal_agent(p, i), i
    for which in ("theorem1", "theorem2"):
        broken = np.flatnonzero(np.asarray(columns[which], dtype=object) == "broken")
        assert p.breach_texts(broken, which) == [literal_breach_text(p, i, which) for i in broken]
    s = p.summary(columns)
    assert (s.theorem1, s.theorem2, s.box, s.theorem1_worst, s.theorem2_worst,
            s.box_worst) == _reference_summary(p)  # fmt: skip
    assert p.summary() == s


@pytest.mark.parametrize("seed", SEEDS)
def test_numbers_and_labels_equal_number_and_label(seed):
    rng = np.random.default_rng(seed)
    values = _pick(rng, [NAN, INF, -INF, 0.0, -0.0, 1e-300, 2.5, 1e308])
    assert numbers(values) == [number(v) for v in values]
    ints = rng.integers(-5, 10**6, 50)
    assert labels_of(ints) == labels_of(tuple(ints)) == [int(v) for v in ints]
    assert all(type(v) is int for v in labels_of(tuple(ints)))
    assert labels_of(("a", 3, np.int32(4))) == ["a", 3, 4]
