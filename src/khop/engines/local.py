"""The local engine: the closed loop integrated in this process, vectorised over all pairs.

:func:`integrate` advances a :class:`~khop.stepping.methods.LoopState` with the
loop's :class:`~khop.stepping.methods.Method` (:func:`khop.stepping.methods.method_for`)
and owns the length of the run, the recording of every m-th step and the
progress callback, so that a method only writes one step (the step index
is the state's).  What happens to a recorded sample is a
:class:`~khop.results.trajectory.Recorder`'s business: it is handed the
state's arrays and keeps copies, since the fused Euler step overwrites a
state's estimates two steps later (:class:`~khop.stepping.methods.Method`,
"Buffer lifetimes").
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from khop.errors import KhopInputError
from khop.results.premises import PremiseMonitor, monitor_for
from khop.results.trajectory import ArrayRecorder, Recorder, check_run, run_length, step_times
from khop.stepping.methods import ClosedLoop, LoopState, method_for

__all__ = ["LocalEngine", "diverged", "integrate"]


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
    monitor: PremiseMonitor | None = None,
) -> Any:
    """Integrate the closed loop from ``t = 0`` to ``T`` with a fixed step.

    Parameters
    ----------
    loop : ClosedLoop
    initial : LoopState
        The state at ``t = 0``, so at step ``k = 0`` (a perturbed run reads
        its disturbance and channel steps from the states' ``k``).
    T, dt : float
        Horizon and step; the run takes ``round(T / dt)`` steps.
    record_every : int
        Record every m-th step (the first and last state are always recorded).
    method : str
        A key of :data:`khop.stepping.methods.METHODS`; a loop that models a
        channel or disturbances steps it wrapped (:func:`~khop.stepping.methods.method_for`).
    progress : callable, optional
        Called as ``progress(steps_done, steps_total)`` now and then.
    recorder : Recorder, optional
        Where the recorded samples go (:class:`Recorder`); by default an
        :class:`ArrayRecorder`.  If the run stops early (Ctrl-C, an error),
        the recorder is closed with ``complete=False`` before the exception
        goes on, so that it can keep the samples it has.
    monitor : PremiseMonitor, optional
        Handed every step's arrays (:mod:`khop.results.premises`); what it
        measured is the recorder's ``premises`` when it closes.

    Returns
    -------
    Trajectory
        Or whatever the given recorder's ``close`` returns.
    """
    chosen = method_for(loop, method)
    total, record_at = run_length(T, dt, record_every)
    times = step_times(record_at, dt)
    if recorder is None:
        recorder = ArrayRecorder(
            times, initial.x.shape[0], initial.xhat.shape[0], initial.x.shape[1], total,
            input_dim=initial.uhat.shape[1],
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
                if monitor is not None:
                    monitor.update(k, state.x, u, state.xhat, state.uhat)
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
            if monitor is not None:
                recorder.premises = monitor.finish()
            recorder.close(done, time.perf_counter() - start, False)
        except Exception:
            pass  # the run's own exception says more than a recorder failing after it
        if isinstance(exc, FloatingPointError):
            raise diverged(exc, done, dt) from None
        raise
    wall = time.perf_counter() - start
    if progress is not None:
        progress(total, total)
    if monitor is not None:
        recorder.premises = monitor.finish()
    return recorder.close(total, wall, True)


@dataclass(frozen=True, slots=True)
class LocalEngine:
    """The vectorised loop in this process.

    Parameters
    ----------
    centralised : bool
        Feed the controller true states everywhere (the reference run); the
        observers still run alongside.
    """

    centralised: bool = False
    name: str = "local"

    def check(self, system) -> None:
        check_run(system)

    def run(self, system, recorder, progress=None):
        sim = system.scenario.simulation
        loop = system.loop
        if self.centralised:
            loop = dataclasses.replace(loop, centralised=True)
        _, record_at = run_length(sim.T, sim.dt, sim.record_every)
        return integrate(
            loop,
            system.initial_state(),
            sim.T,
            sim.dt,
            record_every=sim.record_every,
            method=sim.method,
            progress=progress,
            recorder=recorder,
            monitor=monitor_for(system, record_at),
        )
