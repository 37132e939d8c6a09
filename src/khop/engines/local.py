"""The local engine: the closed loop integrated in this process, vectorised over all pairs.

:func:`integrate` advances a :class:`~khop.stepping.methods.LoopState` with a
:class:`~khop.stepping.methods.Method` and owns the step count, the
recording of every m-th step and the progress callback, so that a method
only writes one step.  What happens to a recorded sample is a
:class:`~khop.results.trajectory.Recorder`'s business.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from khop.errors import KhopInputError
from khop.results.trajectory import ArrayRecorder, Recorder, run_length, step_times
from khop.stepping.methods import METHODS, ClosedLoop, LoopState
from khop.stepping.perturbed import PERTURBED

__all__ = ["diverged", "integrate"]


def diverged(exc: FloatingPointError, step: int, dt: float) -> KhopInputError:
    """The error every engine raises when a step leaves floating point (``exc``) at ``step``."""
    return KhopInputError(
        f"the run diverged ({exc} in step {step}, t = {step_times([step], dt)[0]:g}); "
        "the closed loop is unstable for this model, controller, gains or dt, or its "
        "values are too large for floating point"
    )


def integrate(
    loop: ClosedLoop,
    initial: LoopState,
    T: float,
    dt: float,
    *,
    record_every: int = 1,
    method: str = "euler",
    progress: Callable[[int, int], None] | None = None,
    recorder: Recorder | None = None,
) -> Any:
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
    recorder : Recorder, optional
        Where the recorded samples go (:class:`Recorder`); by default an
        :class:`ArrayRecorder`.  If the run stops early (Ctrl-C, an error),
        the recorder is closed with ``complete=False`` before the exception
        goes on, so that it can keep the samples it has.

    Returns
    -------
    Trajectory
        Or whatever the given recorder's ``close`` returns.
    """
    if method not in METHODS:
        raise KhopInputError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    # A loop with a modelled channel or disturbances steps through khop.stepping.perturbed.
    chosen = (PERTURBED if loop.perturbed else METHODS)[method]
    total, record_at = run_length(T, dt, record_every)
    times = step_times(record_at, dt)
    if recorder is None:
        recorder = ArrayRecorder(
            times, initial.x.shape[0], initial.xhat.shape[0], initial.x.shape[1], total
        )
    state = initial
    next_rec = 0
    done = 0  # steps taken, for a recorder closed early
    report_every = max(1, total // 200)
    start = time.perf_counter()
    # Every step: the first overflow or invalid operation (inf - inf, 0 * inf)
    # raises where it happens, so a run never carries a non-finite value on.
    # Code that means to meet infinities (the lasso's step lengths) says so
    # with its own np.errstate.
    try:
        aux = chosen.init(loop, dt)
        start = time.perf_counter()
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            for k in range(total + 1):
                u = chosen.control(loop, aux, state)
                if k == record_at[next_rec]:
                    recorder.record(next_rec, times[next_rec], state.x, u, state.xhat, state.uhat)
                    next_rec += 1
                if k == total:
                    break
                state = chosen.step(loop, aux, state, dt, u)
                done = k + 1
                if progress is not None and done % report_every == 0:
                    progress(done, total)
    except BaseException as exc:
        # Stopped early: the recorder keeps what it has, then the exception goes on.
        try:
            recorder.close(done, time.perf_counter() - start, False)
        except Exception:
            pass  # the run's own exception says more than a recorder failing after it
        if isinstance(exc, FloatingPointError):
            raise diverged(exc, done, dt) from None
        raise
    wall = time.perf_counter() - start
    if progress is not None:
        progress(total, total)
    return recorder.close(total, wall, True)
