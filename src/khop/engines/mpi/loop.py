"""One rank's step loop: the collectives in a fixed order, and the way out of it together.

:class:`StepLoop` steps a rank's share as :func:`khop.engines.local.integrate`
steps one process (the input, the premises, the recorded sample, the step),
with the collectives of :mod:`khop.engines.mpi.engine`'s failure protocol:
a rank whose own work fails runs the collectives the others run next, up to
an exchange with its failure flag set.  :class:`StopRequest` is how rank 0's
CLI asks every rank to stop at one step.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from khop.engines.local import diverged
from khop.engines.mpi.messages import Exchange, Gather
from khop.engines.mpi.transport import PeerFailure, StopAsked, Transport, describe
from khop.results.premises import PremiseMonitor
from khop.results.trajectory import step_times
from khop.stepping.methods import METHODS

__all__ = ["STEP_EXCHANGES", "StepLoop", "StopRequest"]

#: Per method: (halo exchanges inside one step, whether the step returns ``u`` of its new
#: state).  The engine checks both on every step it takes.
STEP_EXCHANGES = {"euler": (0, False), "implicit": (1, True)}


@dataclasses.dataclass(eq=False)
class StopRequest:
    """A stop asked of a running distributed run, honoured by every rank at one step.

    Rank 0's CLI sets ``signum`` from a signal handler while ``armed`` (the
    step loop is running): the loop then stops at its next step, every rank
    hears of it in the same exchange (the failure flag), and the ranks leave
    together, rank 0 closing its recorder with the steps so far.  Nothing is
    interrupted inside a collective, so no rank is left waiting in one.

    Attributes
    ----------
    signum : int, optional
        The signal that asked (``signal.SIGINT``, ``signal.SIGTERM``); None: none yet.
    armed : bool
        True while the step loop runs (set by the engine).
    """

    signum: int | None = None
    armed: bool = False


@dataclasses.dataclass(eq=False)
class StepLoop:
    """The step loop and its failure protocol (:mod:`khop.engines.mpi.engine`'s docstring)."""

    transport: Transport
    loop: object
    aux: object
    method: str
    exchange: Exchange
    gather: Gather
    record_at: np.ndarray
    dt: float
    total: int
    stop: StopRequest | None = None  # rank 0's
    monitor: PremiseMonitor | None = None  # this rank's agents' premises, every step
    done: int = 0  # steps taken

    def steps(self, state, samples, progress):
        """Step to the end; ``None``, or this rank's failure ``(kind, message, rank)``.

        The caller arms ``stop`` around this and the collectives after it
        (:func:`khop.engines.mpi.engine.run_rank`): a signal there is held,
        not raised on rank 0 alone while the others wait in a collective.
        """
        return self._steps(state, samples, progress)

    def _steps(self, state, samples, progress):
        in_step, sets_u = STEP_EXCHANGES[self.method]
        step = METHODS[self.method].step
        report_every = max(1, self.total // 200)
        next_rec, k, phase, mark = 0, 0, "input", self.exchange.count
        stop = self.stop
        try:
            with np.errstate(over="raise", invalid="raise", divide="raise"):
                for k in range(self.total + 1):
                    phase, mark = "input", self.exchange.count
                    if stop is not None and stop.signum is not None and k < self.total:
                        raise StopAsked(stop.signum)  # heard by all in this step's exchange
                    if (state.u is None) != (not sets_u or k == 0):
                        raise RuntimeError(f"the {self.method} step's input is not as declared")
                    u = self.loop.input(state.x, state.xhat) if state.u is None else state.u
                    phase = "record"
                    if self.monitor is not None:  # the own rows, where one process measures
                        self.monitor.update(k, state.x, u, state.xhat, state.uhat)
                    if k == self.record_at[next_rec]:
                        sample = self.gather(state.x, u, state.xhat, state.uhat)
                        phase, next_rec = "recorded", next_rec + 1
                        if samples is not None:
                            t = float(step_times([k], self.dt)[0])
                            samples.record(next_rec - 1, t, *sample)
                    if k == self.total:
                        break
                    phase, mark = "step", self.exchange.count
                    state = step(self.loop, self.aux, state, self.dt, u)
                    self.done = k + 1
                    if self.exchange.count - mark != in_step:
                        raise RuntimeError(f"the {self.method} step exchanged an unexpected count")
                    if progress is not None and (k + 1) % report_every == 0:
                        progress(k + 1, self.total)
        except PeerFailure:
            return None
        except FloatingPointError as exc:
            return self._catch_up(diverged(exc, k, self.dt), k, phase, mark, next_rec)
        except Exception as exc:
            return self._catch_up(exc, k, phase, mark, next_rec)
        self.exchange.signal(False)  # the closing exchange: a flag here was heard by all
        return None

    def _catch_up(self, exc, k, phase, mark, next_rec):
        """After a failure here: the others' next collectives, up to an exchange with the flag."""
        failure = describe(exc, self.transport.rank)
        in_step, sets_u = STEP_EXCHANGES[self.method]
        while True:
            if phase == "input":
                if (not sets_u or k == 0) and self.exchange.count == mark:
                    break  # the input's exchange is the next collective
                phase = "record"
            if phase == "record":
                if k == self.record_at[next_rec]:
                    self.gather.dummy()
                    next_rec += 1
                phase = "recorded"
            if phase == "recorded":
                if k == self.total:
                    break  # the closing exchange
                phase, mark = "step", self.exchange.count
            if in_step and self.exchange.count == mark:
                break  # the step's exchange
            k, phase, mark = k + 1, "input", self.exchange.count
        self.exchange.signal(True)
        return failure
