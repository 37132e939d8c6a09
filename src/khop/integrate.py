"""Fixed-step integration of the closed loop: the run's bookkeeping.

:func:`integrate` advances a :class:`~khop.methods.LoopState` with one of
the :data:`~khop.methods.METHODS` (forward Euler, or backward Euler on the
sign terms) and owns the step count, the recording of every m-th step and
the progress callback, so that a method only writes one step.

What happens to a recorded sample is a :class:`Recorder`'s business: by
default an :class:`ArrayRecorder` keeps every array in memory and returns a
:class:`Trajectory`; :class:`khop.recording.SampleRecorder` keeps the error
norms of every agent and the full arrays of some, in memory or streamed to a
NetCDF file.  Any engine that produces samples (the MPI engine's rank 0
included) feeds a recorder the same two calls, ``record`` and ``close``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from khop.errors import KhopInputError
from khop.methods import METHODS, ClosedLoop, LoopState
from khop.perturbed import PERTURBED

__all__ = [
    "FLOAT_BYTES",
    "METHODS",
    "ArrayRecorder",
    "ClosedLoop",
    "LoopState",
    "Recorder",
    "Trajectory",
    "agent_sample_bytes",
    "diverged",
    "integrate",
    "measures_sample_bytes",
    "recorded_steps",
    "step_times",
]

#: Bytes of one recorded value (float64; labels and indices are not per sample).
FLOAT_BYTES = 8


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


def agent_sample_bytes(block_sizes: np.ndarray, dim: int) -> np.ndarray:
    """Bytes one sample of each agent's full arrays takes: ``x_l, u_l`` and its estimates.

    Parameters
    ----------
    block_sizes : ndarray of int, shape (n,)
        ``|K_l|``, the estimators of each agent (:meth:`PairStructure.block_sizes`).
    dim : int

    Returns
    -------
    ndarray of int, shape (n,)
        ``2 N (1 + |K_l|)`` values of :data:`FLOAT_BYTES` each.
    """
    return 2 * dim * (1 + np.asarray(block_sizes, dtype=np.int64)) * FLOAT_BYTES


def measures_sample_bytes(n: int) -> int:
    """Bytes of what every sample records for all ``n`` agents, whatever else it keeps.

    The time, the state and input error norm of each agent, the objective
    error and the largest state and input magnitudes: ``2 n + 4`` values.
    """
    return (2 * n + 4) * FLOAT_BYTES


@dataclass(frozen=True, slots=True, eq=False)
class Trajectory:
    """Recorded samples of a run.

    Attributes
    ----------
    t : ndarray, shape (n_samples,)
    x, u : ndarray, shape (n_samples, m, N)
        The recorded agents' states and inputs: all ``n`` agents, or those of
        ``agents``.
    xhat, uhat : ndarray, shape (n_samples, p, N)
        The recorded estimates: all pairs, or those of ``pairs``.
    steps : int
        Steps taken.
    wall_time : float
        Seconds spent stepping.
    agents : ndarray of int, shape (m,), optional
        Which agents ``x, u`` hold (sorted); None: all of them.
    pairs : ndarray of int, shape (p,), optional
        Which pairs ``xhat, uhat`` hold (sorted; every estimate of each agent
        of ``agents``); None: all of them.
    state_error, input_error : ndarray, shape (n_samples, n), optional
        ``||x~_l||``, ``||u~_l||`` of every agent (:func:`khop.metrics.error_norms`),
        where a recorder measured them; None: to be computed from the full arrays.
    objective_error, state_scale, input_scale : ndarray, shape (n_samples,), optional
        The objective error and ``max |x|``, ``max |u|`` over all agents, likewise.
    complete : bool
        False for a run interrupted before its last step.
    steps_total : int, optional
        Steps the run was to take (``steps`` when complete).
    source : path, optional
        The NetCDF file the samples were streamed to, if any.
    engine : dict, optional
        What the engine that made the samples measured about itself (its
        ``"name"``, and for ``agents`` and ``deploy`` the messages, bytes
        and delays on the wire); None: :func:`integrate` in this process.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    xhat: np.ndarray
    uhat: np.ndarray
    steps: int
    wall_time: float
    agents: np.ndarray | None = None
    pairs: np.ndarray | None = None
    state_error: np.ndarray | None = None
    input_error: np.ndarray | None = None
    objective_error: np.ndarray | None = None
    state_scale: np.ndarray | None = None
    input_scale: np.ndarray | None = None
    complete: bool = True
    steps_total: int | None = None
    source: Any = None
    engine: dict | None = None

    @property
    def full(self) -> bool:
        """Whether every agent's and every pair's arrays were recorded."""
        return self.agents is None and self.pairs is None


class Recorder(Protocol):
    """What :func:`integrate` (or any engine) hands its recorded samples to.

    ``record(index, t, x, u, xhat, uhat)`` is called once per recorded
    sample, ``index = 0, 1, ...`` in order, with the full arrays of that
    instant (``x, u`` shape (n, N), ``xhat, uhat`` shape (n_pairs, N)); a
    recorder copies what it keeps, since the caller may reuse the arrays.
    An engine other than :func:`integrate` may set ``engine_info`` (a
    JSON-able dict with ``"name"``) before closing; the record keeps it.
    ``close(steps, wall_time, complete)`` is called exactly once at the end,
    also when the run stops early (an interrupt, an error: then ``complete``
    is False and ``steps`` counts the steps taken), and returns the run's
    record (for :class:`ArrayRecorder`, a :class:`Trajectory`).
    """

    def record(
        self,
        index: int,
        t: float,
        x: np.ndarray,
        u: np.ndarray,
        xhat: np.ndarray,
        uhat: np.ndarray,
    ) -> None: ...

    def close(self, steps: int, wall_time: float, complete: bool) -> Any: ...


class ArrayRecorder:
    """The default recorder: every array of every sample, in memory.

    Parameters
    ----------
    t : ndarray, shape (n_samples,)
        The times that will be recorded.
    n, n_pairs, dim : int
    steps_total : int
    """

    def __init__(self, t: np.ndarray, n: int, n_pairs: int, dim: int, steps_total: int):
        self.t = t
        self.steps_total = steps_total
        self.x = np.empty((len(t), n, dim))
        self.u = np.empty_like(self.x)
        self.xhat = np.empty((len(t), n_pairs, dim))
        self.uhat = np.empty_like(self.xhat)
        self.count = 0
        self.engine_info: dict | None = None  # set by an engine before close

    def record(self, index, t, x, u, xhat, uhat) -> None:
        self.x[index], self.u[index] = x, u
        self.xhat[index], self.uhat[index] = xhat, uhat
        self.count = index + 1

    def close(self, steps: int, wall_time: float, complete: bool) -> Trajectory:
        k = self.count
        return Trajectory(
            t=self.t[:k],
            x=self.x[:k],
            u=self.u[:k],
            xhat=self.xhat[:k],
            uhat=self.uhat[:k],
            steps=steps,
            wall_time=wall_time,
            complete=complete,
            steps_total=self.steps_total,
            engine=self.engine_info,
        )


def diverged(exc: FloatingPointError, step: int, dt: float) -> KhopInputError:
    """The error every engine raises when a step leaves floating point (``exc``) at ``step``."""
    return KhopInputError(
        f"the run diverged ({exc} in step {step}, t = {step_times([step], dt)[0]:g}); "
        "the closed loop is unstable for this model, controller, gains or dt, or its "
        "values are too large for floating point"
    )


def run_length(T: float, dt: float, record_every: int) -> tuple[int, np.ndarray]:
    """The steps a run takes, ``round(T / dt)`` (at least 1), and the recorded ones."""
    total = max(1, int(round(T / dt)))
    return total, recorded_steps(total, record_every)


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
    # A loop with a modelled channel or disturbances steps through khop.perturbed.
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
