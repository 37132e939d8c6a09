"""Fixed-step integration of the closed loop: the run's bookkeeping.

:func:`integrate` advances a :class:`~khop.methods.LoopState` with one of
the :data:`~khop.methods.METHODS` (forward Euler, or backward Euler on the
sign terms) and owns the step count, the recording of every m-th step and
the progress callback, so that a method only writes one step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from khop.errors import KhopInputError
from khop.methods import METHODS, ClosedLoop, LoopState

__all__ = [
    "METHODS",
    "ClosedLoop",
    "LoopState",
    "Trajectory",
    "integrate",
    "recorded_steps",
    "step_times",
]


def step_times(steps: np.ndarray, dt: float) -> np.ndarray:
    """Times ``k dt`` of steps ``k``, rounded to the step's precision.

    ``41 * 0.01`` is ``0.41000000000000003`` in floating point; six digits
    below the step's own keep every time exact as written (``0.41``).
    """
    decimals = max(0, int(np.ceil(-np.log10(dt)))) + 6
    return np.round(np.asarray(steps, dtype=float) * dt, decimals)


def recorded_steps(total: int, record_every: int) -> np.ndarray:
    """Indices of the recorded steps: every ``record_every``-th, plus the last one."""
    at = np.arange(0, total + 1, record_every)
    return at if at[-1] == total else np.append(at, total)


@dataclass(frozen=True, slots=True, eq=False)
class Trajectory:
    """Recorded samples of a run.

    Attributes
    ----------
    t : ndarray, shape (n_samples,)
    x, u : ndarray, shape (n_samples, n, N)
    xhat, uhat : ndarray, shape (n_samples, n_pairs, N)
    steps : int
        Steps taken.
    wall_time : float
        Seconds spent stepping.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    xhat: np.ndarray
    uhat: np.ndarray
    steps: int
    wall_time: float


def integrate(
    loop: ClosedLoop,
    initial: LoopState,
    T: float,
    dt: float,
    *,
    record_every: int = 1,
    method: str = "euler",
    progress: Callable[[int, int], None] | None = None,
) -> Trajectory:
    """Integrate the closed loop from ``t = 0`` to ``T`` with a fixed step.

    Parameters
    ----------
    loop : ClosedLoop
    initial : LoopState
    T, dt : float
        Horizon and step; the run takes ``round(T / dt)`` steps.
    record_every : int
        Record every m-th step (the first and last state are always recorded).
    method : str
        A key of :data:`METHODS`.
    progress : callable, optional
        Called as ``progress(steps_done, steps_total)`` now and then.

    Returns
    -------
    Trajectory
    """
    if method not in METHODS:
        raise KhopInputError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    chosen = METHODS[method]
    aux = chosen.init(loop, dt)
    total = max(1, int(round(T / dt)))
    record_at = recorded_steps(total, record_every)
    n_rec = len(record_at)
    xs = np.empty((n_rec,) + initial.x.shape)
    us = np.empty_like(xs)
    xh = np.empty((n_rec,) + initial.xhat.shape)
    uh = np.empty_like(xh)
    state = initial
    next_rec = 0
    report_every = max(1, total // 200)
    start = time.perf_counter()
    k = 0
    # Every step: the first overflow or invalid operation (inf - inf, 0 * inf)
    # raises where it happens, so a run never carries a non-finite value on.
    # Code that means to meet infinities (the lasso's step lengths) says so
    # with its own np.errstate.
    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            for k in range(total + 1):
                u = loop.input(state.x, state.xhat) if state.u is None else state.u
                if k == record_at[next_rec]:
                    xs[next_rec], us[next_rec] = state.x, u
                    xh[next_rec], uh[next_rec] = state.xhat, state.uhat
                    next_rec += 1
                if k == total:
                    break
                state = chosen.step(loop, aux, state, dt, u)
                if progress is not None and (k + 1) % report_every == 0:
                    progress(k + 1, total)
    except FloatingPointError as exc:
        raise KhopInputError(
            f"the run diverged ({exc} in step {k}, t = {step_times([k], dt)[0]:g}); the closed "
            "loop is unstable for this model, controller, gains or dt, or its values are "
            "too large for floating point"
        ) from None
    wall = time.perf_counter() - start
    if progress is not None:
        progress(total, total)
    return Trajectory(
        t=step_times(record_at, dt),
        x=xs,
        u=us,
        xhat=xh,
        uhat=uh,
        steps=total,
        wall_time=wall,
    )
