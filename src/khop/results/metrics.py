"""Error measures of a run: estimation-error norms and the times they settle.

Pure functions of recorded arrays, shared by the run summary, the
comparison and the studies, so that "converged" means one thing everywhere.
:func:`time_verdict` judges one time bound; :func:`time_verdicts` every
agent's at once (numpy for the cases, Python only to word each reason), equal
to it agent by agent (tests/test_summary_scale_columns.py).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "EXACT_RTOL",
    "FLOOR_FACTOR",
    "VERDICTS",
    "converged_at",
    "euler_floor",
    "reached_at",
    "time_verdict",
    "time_verdict_cases",
    "time_verdicts",
    "verdicts_of_cases",
]

#: What a run says of a convergence-time bound (Theorems 1 and 2):
#: ``holds``, converged before the bound; ``violated``, converged after it, or
#: not converged although the run lasted past it; ``open``, not converged,
#: but the run ended before the bound, so it cannot say.
VERDICTS = ("holds", "violated", "open")

#: "Exactly zero", relative to the largest magnitude of the estimated quantity:
#: what the implicit method reaches and forward Euler never does.
EXACT_RTOL = 1e-12


def reached_at(t: np.ndarray, error: np.ndarray, tolerance: float) -> np.ndarray:
    """First recorded time each error is below ``tolerance``, shape (m,); NaN if never."""
    below = error < tolerance
    out = np.full(error.shape[1], np.nan)
    hit = below.any(axis=0)
    out[hit] = t[np.argmax(below[:, hit], axis=0)]
    return out


def converged_at(t: np.ndarray, error: np.ndarray, tolerance: float) -> np.ndarray:
    """First recorded time after which each error stays below ``tolerance``.

    Parameters
    ----------
    t : ndarray, shape (n_samples,)
    error : ndarray, shape (n_samples, m)

    Returns
    -------
    ndarray, shape (m,)
        NaN where the error is not below tolerance at the end.
    """
    above = error >= tolerance
    last_above = np.where(
        above.any(axis=0), above.shape[0] - 1 - np.argmax(above[::-1], axis=0), -1
    )
    out = np.full(error.shape[1], np.nan)
    ok = last_above < len(t) - 1
    out[ok] = t[last_above[ok] + 1]
    return out


#: Measured tail floors (largest error over the last 20% of a run) relative to
#: :func:`euler_floor`, the largest ratio seen on the four built-in examples and
#: four connected Watts-Strogatz graphs (n = 16, k = 3, dt 1e-4 to 1e-3): state
#: 0.4 to 1.3, input 0.7 to 3.9.  The input's is larger because the input
#: being estimated chatters too (it is fed by chattering state estimates).
#: ``tests/test_study.py`` checks the step they recommend on other graphs.
FLOOR_FACTOR = {"state": 1.5, "input": 4.0}


def euler_floor(gain: float, dt: float, estimators: int, dim: int) -> float:
    """The chattering floor forward Euler leaves on one target's estimation error.

    Once an error slides, each step's sign term moves each of its
    ``estimators * dim`` components by ``gain * dt`` (``theta`` for the
    state, ``pi`` for the input), so the error's norm settles at about one
    such step, ``gain * dt * sqrt(estimators * dim)``: an order of magnitude,
    not a bound (:data:`FLOOR_FACTOR` gives the measured spread).
    """
    return float(gain * dt * math.sqrt(estimators * dim))


def time_verdict(
    measured: float,
    bound: float,
    T: float,
    *,
    floor: float | None = None,
    tolerance: float | None = None,
    gain: str = "gain",
    resolution: float = 0.0,
    euler_dt: float | None = None,
) -> tuple[str | None, str | None]:
    """What a run says of one convergence-time bound, and why.

    Parameters
    ----------
    measured : float
        When the error came below the tolerance for good; NaN if it did not.
    bound : float
        The theorem's time bound; NaN for an agent nobody estimates, infinity
        where the theorem gives none (a gain at or below its bound).
    T : float
        The run's horizon.
    floor, tolerance : float, optional
        Forward Euler's floor estimate (:func:`euler_floor`) and the
        tolerance: an open verdict whose floor reaches the tolerance says so.
    gain : str
        The gain's name in that reason (``"theta"`` or ``"pi"``).
    resolution : float
        The interval between recorded samples: ``measured`` is known only to
        within it, so a time up to one interval past the bound still holds.
    euler_dt : float, optional
        The design's recommended forward-Euler step
        (``recommended_dt["euler"]``): an open verdict on Euler's floor then
        names it ("use dt <= ..."), instead of asking for "a smaller dt".

    Returns
    -------
    verdict : {"holds", "violated", "open"} or None
        None where there is no finite bound to judge.
    reason : str or None
        Why, for ``violated`` and ``open``.
    """
    # One agent of time_verdicts: the cases and their wording live there, once.
    verdicts, reasons = time_verdicts(
        [measured], [bound], T,
        floor=None if floor is None else [floor],
        tolerance=tolerance, gain=gain, resolution=resolution, euler_dt=euler_dt,
    )  # fmt: skip
    return verdicts[0], reasons[0]


# The cases of :func:`time_verdict`, in its order, as :func:`time_verdict_cases` numbers them.
_NO_BOUND, _NO_FINITE_BOUND, _HOLDS, _LATE, _ON_FLOOR, _PAST, _BEFORE = range(7)
#: Each case's verdict.
_VERDICT_OF_CASE = np.array([None, None, "holds", "violated", "open", "violated", "open"],
                            dtype=object)  # fmt: skip


def time_verdict_cases(
    measured, bound, T: float, *, floor=None, tolerance: float | None = None,
    resolution: float = 0.0,
) -> np.ndarray:  # fmt: skip
    """Which of :func:`time_verdict`'s cases each agent is in, shape (m,).

    Parameters
    ----------
    measured, bound : array_like, shape (m,)
    T, tolerance, resolution : float
        As :func:`time_verdict`'s.
    floor : array_like, shape (m,), optional
        Each agent's Euler floor (None: no floors).

    Returns
    -------
    ndarray of int, shape (m,)
        Codes for: no bound (NaN), no finite bound, holds, converged after the
        bound, on Euler's floor, not converged past the bound, not converged
        before it; :func:`verdicts_of_cases` names their verdicts.
    """
    measured = np.asarray(measured, dtype=float)
    bound = np.asarray(bound, dtype=float)
    judged = np.isfinite(bound)
    converged = judged & ~np.isnan(measured)
    waiting = judged & np.isnan(measured)
    with np.errstate(invalid="ignore"):  # NaN compares false; the masks above sort NaNs out
        in_time = measured <= bound + resolution
        if floor is not None and tolerance is not None:
            on_floor = waiting & (np.asarray(floor, dtype=float) >= tolerance)
        else:
            on_floor = np.zeros_like(waiting)
        past = T >= bound
    return np.select(
        [np.isnan(bound), ~judged, converged & in_time, converged, on_floor, waiting & past],
        [_NO_BOUND, _NO_FINITE_BOUND, _HOLDS, _LATE, _ON_FLOOR, _PAST],
        default=_BEFORE,
    )


def verdicts_of_cases(cases: np.ndarray) -> list[str | None]:
    """The verdict of each :func:`time_verdict_cases` code, a list of length m."""
    return _VERDICT_OF_CASE[cases].tolist()


def time_verdicts(
    measured,
    bound,
    T: float,
    *,
    floor=None,
    tolerance: float | None = None,
    gain: str = "gain",
    resolution: float = 0.0,
    euler_dt: float | None = None,
) -> tuple[list[str | None], list[str | None]]:
    """:func:`time_verdict` of every agent at once.

    Parameters
    ----------
    measured, bound : array_like, shape (m,)
    floor : array_like, shape (m,), optional
        Each agent's Euler floor (:func:`euler_floor`); None: no floors.
    T, tolerance, gain, resolution, euler_dt
        As :func:`time_verdict`'s.

    Returns
    -------
    verdicts, reasons : list, length m each
        What :func:`time_verdict` returns for each agent.
    """
    cases = time_verdict_cases(
        measured, bound, T, floor=floor, tolerance=tolerance, resolution=resolution
    )
    measured = np.asarray(measured, dtype=float)
    bound = np.asarray(bound, dtype=float)
    reasons = [None] * len(cases)

    def word(case: int, text) -> None:
        """Each agent of ``case`` its reason, ``text(measured, bound, floor)``."""
        rows = np.flatnonzero(cases == case)
        floors = np.asarray(floor, dtype=float)[rows].tolist() if floor is not None else None
        for j, (i, m, b) in enumerate(
            zip(rows.tolist(), measured[rows].tolist(), bound[rows].tolist(), strict=True)
        ):
            reasons[i] = text(m, b, None if floors is None else floors[j])

    no_bound = "no finite bound (a rate is not positive)"
    word(_NO_FINITE_BOUND, lambda m, b, f: no_bound)
    word(_LATE, lambda m, b, f: f"converged at {m:g} s, after the bound {b:.4g} s")
    tail = (
        "method = 'implicit' or a smaller dt reaches it"
        if euler_dt is None
        else f"use dt ≤ {euler_dt:g} or method = 'implicit'"  # the concrete step
    )
    word(
        _ON_FLOOR,
        lambda m, b, f: (
            f"Euler floor ≈ {gain}·dt·√(N|K|) = {f:.2g} above the tolerance "
            f"{tolerance:g}: the error chatters there; " + tail
        ),
    )
    word(_PAST, lambda m, b, f: f"not converged by T = {T:g} s, past the bound {b:.4g} s")
    word(_BEFORE, lambda m, b, f: f"not converged by T = {T:g} s, before the bound {b:.4g} s")
    return verdicts_of_cases(cases), reasons
