"""Time-stepping methods for the closed loop: what one step of a run does.

A method is an ``init``/``step`` pair over a frozen :class:`LoopState`
(after jax-md's integrators): ``init`` builds what a run needs once (for the
implicit method, the per-target problems for this step size), ``step``
advances one step.  :func:`khop.integrate.integrate` owns the bookkeeping
(step count, recording, progress), so a method only writes one step.

Two methods:

* ``"euler"``: forward Euler on everything, the paper's method.  Sign terms
  chatter: the error settles on a floor of order ``theta dt``.
* ``"implicit"``: backward Euler on the observers' ``omega``, ``theta`` and
  ``pi`` terms with the set-valued sign, the rest explicit
  (:mod:`khop.implicit`).  Errors reach exactly zero in finite time and stay
  there, as in continuous time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from khop.controllers import TaskController
from khop.dynamics import AgentModel
from khop.graph import PairStructure
from khop.implicit import ActiveSets, BlockLassoSet
from khop.observer import ObserverGains, observer_rates

__all__ = [
    "METHODS",
    "ClosedLoop",
    "ImplicitBlocks",
    "LoopState",
    "Method",
    "euler_step",
    "implicit_init",
    "implicit_step",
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
    warm : tuple of ActiveSets, optional
        The implicit method's warm start (state observer, input observer):
        solver bookkeeping, not part of the dynamics.
    resolved : int
        Blocks the implicit step had to re-solve (0 once every error slides).
    u : ndarray, shape (n, N), optional
        The control input at this state, when the step that made it had to
        compute it anyway (the implicit input observer needs ``u(t+h)``).
    """

    x: np.ndarray
    xhat: np.ndarray
    uhat: np.ndarray
    warm: tuple[tuple[ActiveSets, ...], tuple[ActiveSets, ...]] | None = None
    resolved: int = 0
    u: np.ndarray | None = None


def euler_step(
    loop: ClosedLoop, aux: None, state: LoopState, dt: float, u: np.ndarray
) -> LoopState:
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


@dataclass(frozen=True, slots=True, eq=False)
class ImplicitBlocks:
    """The implicit method's per-run constants: one :class:`BlockLassoSet` per observer."""

    state: BlockLassoSet
    input: BlockLassoSet


def implicit_init(loop: ClosedLoop, dt: float) -> ImplicitBlocks:
    """Build the per-target problems of both observers for step ``dt``."""
    st, g = loop.structure, loop.gains
    n = st.network.n
    omega = np.zeros(n)
    theta = np.zeros(n)
    pi = np.zeros(n)
    # Gains are stored per pair; every pair of a target carries the target's gain.
    has = st.block_sizes() > 0
    first = st.target_ptr[:-1][has]
    omega[has], theta[has], pi[has] = g.omega[first, 0], g.theta[first, 0], g.pi[first, 0]
    dim = loop.model.dim
    return ImplicitBlocks(
        state=BlockLassoSet.build(st, dim, g.G, dt * omega, dt * theta),
        input=BlockLassoSet.build(st, dim, None, np.zeros(n), dt * pi),
    )


def implicit_step(
    loop: ClosedLoop, blocks: ImplicitBlocks, state: LoopState, dt: float, u: np.ndarray
) -> LoopState:
    """One semi-implicit step: explicit plant, implicit sign terms in both observers.

    1. ``x+ = x + h (f(x) + A x + u)``.
    2. State observer: with ``r = x_l+ - xhat - h (f(xhat) + A xhat + uhat)``
       per pair, solve each target's lasso for ``w = (M ⊗ G) x~+`` and set
       ``xhat+ = x_l+ - x~+``.
    3. ``u+ = q(x+, xhat+)``, the input the agents apply next.
    4. Input observer: with ``r = u_l+ - uhat``, solve for ``(M ⊗ I) u~+``
       and set ``uhat+ = u_l+ - u~+``.
    """
    st, model = loop.structure, loop.model
    drift = None if model.is_zero else model.drift
    x_next = state.x + dt * (u if drift is None else drift(state.x) + u)
    explicit = state.uhat if drift is None else drift(state.xhat) + state.uhat
    true_next = np.take(x_next, st.target, axis=0)
    r = (true_next - state.xhat - dt * explicit).ravel()
    if state.warm is None:
        warm_x = blocks.state.cold_start(r)
    else:
        warm_x = state.warm[0]
    err_x, warm_x, bad_x = blocks.state.solve(r, warm_x)
    xhat_next = true_next - err_x.reshape(true_next.shape)

    u_next = loop.input(x_next, xhat_next)
    u_true = np.take(u_next, st.target, axis=0)
    r_u = (u_true - state.uhat).ravel()
    warm_u = blocks.input.cold_start(r_u) if state.warm is None else state.warm[1]
    err_u, warm_u, bad_u = blocks.input.solve(r_u, warm_u)
    uhat_next = u_true - err_u.reshape(u_true.shape)
    return LoopState(x_next, xhat_next, uhat_next, (warm_x, warm_u), bad_x + bad_u, u_next)


@dataclass(frozen=True, slots=True)
class Method:
    """A time-stepping method: ``init(loop, dt) -> aux`` once, ``step(loop, aux, state, dt, u)``."""

    name: str
    init: Callable[[ClosedLoop, float], object]
    step: Callable[[ClosedLoop, object, LoopState, float, np.ndarray], LoopState]
    description: str


#: Methods by name.
METHODS: dict[str, Method] = {
    "euler": Method(
        "euler",
        lambda loop, dt: None,
        euler_step,
        "forward Euler, the paper's method (error floor of order theta dt)",
    ),
    "implicit": Method(
        "implicit",
        implicit_init,
        implicit_step,
        "backward Euler on the sign terms: exact finite-time convergence",
    ),
}
