"""What a run records: the samples (:class:`Trajectory`), the recorder protocol, its length.

Every engine hands its recorded samples to a :class:`Recorder` with the same
two calls, ``record`` and ``close``: by default an :class:`ArrayRecorder`
keeps every array in memory and returns a :class:`Trajectory`;
:class:`khop.results.recording.SampleRecorder` keeps the error norms of every
agent and the full arrays of some, in memory or streamed to a NetCDF file.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

__all__ = [
    "FLOAT_BYTES",
    "ArrayRecorder",
    "Recorder",
    "Trajectory",
    "agent_sample_bytes",
    "measures_sample_bytes",
    "recorded_steps",
    "run_length",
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
        ``||x~_l||``, ``||u~_l||`` of every agent (:func:`khop.results.metrics.error_norms`),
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
        and delays on the wire); None: :func:`khop.engines.local.integrate` in this process.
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


def run_length(T: float, dt: float, record_every: int) -> tuple[int, np.ndarray]:
    """The steps a run takes, ``round(T / dt)`` (at least 1), and the recorded ones."""
    total = max(1, int(round(T / dt)))
    return total, recorded_steps(total, record_every)
