"""Fixed-step integration of the closed loop: agents, controllers and both observers.

A method is an ``init``/``step`` pair over a frozen :class:`LoopState`
(after jax-md's integrators): :func:`euler_step` is the paper's forward
Euler.  :func:`integrate` owns the bookkeeping (step count, recording every
m-th step, progress) so that a method only writes one step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from khop.controllers import TaskController
from khop.dynamics import AgentModel
from khop.errors import KhopInputError
from khop.graph import PairStructure
from khop.observer import ObserverGains, observer_rates

__all__ = [
    "METHODS",
    "ClosedLoop",
    "LoopState",
    "Trajectory",
    "euler_step",
    "integrate",
    "recorded_steps",
]


@dataclass(frozen=True, slots=True, eq=False)
class ClosedLoop:
    """Everything a step needs: the pair structure, the model, the controller, the gains.

    With ``centralised=True`` the controller is fed true states everywhere (the
    reference that the observers are compared against); the observers still
    run, so their errors can be read off the same way.
    """

    structure: PairStructure
    model: AgentModel
    controller: TaskController
    gains: ObserverGains
    centralised: bool = False

    def input(self, x: np.ndarray, xhat: np.ndarray) -> np.ndarray:
        """Control inputs from true neighbour states and estimates, shape (n, N)."""
        if self.centralised:
            return self.controller.centralised_input(x)
        return self.controller.input(x, xhat)


@dataclass(frozen=True, slots=True, eq=False)
class LoopState:
    """The closed loop's state at one time.

    Attributes
    ----------
    x : ndarray, shape (n, N)
    xhat, uhat : ndarray, shape (n_pairs, N)
    """

    x: np.ndarray
    xhat: np.ndarray
    uhat: np.ndarray


def euler_step(loop: ClosedLoop, state: LoopState, dt: float, u: np.ndarray) -> LoopState:
    """One forward-Euler step of agents and observers, with ``u`` the input at ``state``."""
    xhat_dot, uhat_dot = observer_rates(
        loop.structure, loop.model, loop.gains, state.x, u, state.xhat, state.uhat
    )
    x_dot = u if loop.model.is_zero else loop.model.drift(state.x) + u
    return LoopState(
        x=state.x + dt * x_dot,
        xhat=state.xhat + dt * xhat_dot,
        uhat=state.uhat + dt * uhat_dot,
    )


StepFn = Callable[[ClosedLoop, LoopState, float, np.ndarray], LoopState]

#: Step functions by method name.
METHODS: dict[str, StepFn] = {"euler": euler_step}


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
    step = METHODS[method]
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
    for k in range(total + 1):
        u = loop.input(state.x, state.xhat)
        if k == record_at[next_rec]:
            xs[next_rec], us[next_rec] = state.x, u
            xh[next_rec], uh[next_rec] = state.xhat, state.uhat
            next_rec += 1
        if k == total:
            break
        state = step(loop, state, dt, u)
        if progress is not None and (k + 1) % report_every == 0:
            progress(k + 1, total)
    wall = time.perf_counter() - start
    if progress is not None:
        progress(total, total)
    return Trajectory(
        t=np.asarray(record_at, dtype=float) * dt,
        x=xs,
        u=us,
        xhat=xh,
        uhat=uh,
        steps=total,
        wall_time=wall,
    )
