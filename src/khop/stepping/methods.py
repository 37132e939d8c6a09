"""Time-stepping methods for the closed loop: what one step of a run does.

A method is an ``init``/``step`` pair over a frozen :class:`LoopState`
(after jax-md's integrators): ``init`` builds what a run needs once (for the
implicit method, the per-target problems for this step size), ``step``
advances one step.  :func:`khop.engines.local.integrate` owns the bookkeeping
(step count, recording, progress), so a method only writes one step.

Two methods:

* ``"euler"``: forward Euler on everything, the paper's method.  Sign terms
  chatter: the error settles on a floor of order ``theta dt``.
* ``"implicit"``: backward Euler on the observers' ``omega``, ``theta`` and
  ``pi`` terms with the set-valued sign, the rest explicit
  (:mod:`khop.stepping.implicit`).  Errors reach exactly zero in finite time and stay
  there, as in continuous time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from khop.control.controllers import TaskController
from khop.control.dynamics import AgentModel
from khop.control.observer import ObserverGains, observer_rates
from khop.network.graph import PairStructure
from khop.scenario.schema import CommunicationSpec
from khop.stepping.disturbance import Disturbances
from khop.stepping.implicit import ActiveSets, BlockLassoSet, Pieces
from khop.stepping.kernels import EulerKernel, kernel_choice

__all__ = [
    "METHODS",
    "ClosedLoop",
    "ImplicitBlocks",
    "LoopState",
    "Method",
    "euler_init",
    "euler_step",
    "implicit_init",
    "implicit_step",
    "nominal_control",
    "plant_step",
]


@dataclass(frozen=True, slots=True, eq=False)
class ClosedLoop:
    """Everything a step needs: the pair structure, the model, the controller, the gains.

    With ``centralised=True`` the controller is fed true states everywhere (the
    reference that the observers are compared against); the observers still
    run, so their errors can be read off the same way.  ``communication``
    (``[communication]``, None when perfect) and ``disturbance`` (``[agents]
    disturbance``) model an imperfect world: :mod:`khop.stepping.perturbed` steps them.
    """

    structure: PairStructure
    model: AgentModel
    controller: TaskController
    gains: ObserverGains
    centralised: bool = False
    communication: CommunicationSpec | None = None
    disturbance: Disturbances | None = None

    @property
    def perturbed(self) -> bool:
        """Whether the run models a channel or disturbances (:mod:`~khop.stepping.perturbed`)."""
        return self.communication is not None or self.disturbance is not None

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
    warm: tuple[ActiveSets, ActiveSets] | None = None
    resolved: int = 0
    u: np.ndarray | None = None


def euler_init(loop: ClosedLoop, dt: float) -> EulerKernel | None:
    """The fused kernel's layout and buffers for this run, or ``None`` for the numpy path.

    :func:`khop.stepping.kernels.kernel_choice` decides (numba for large runs, or
    ``KHOP_KERNEL``).  The kernel computes a linear drift ``A xhat`` itself;
    a nonlinear model's drift is computed with numpy and passed in.
    """
    st, model = loop.structure, loop.model
    if kernel_choice(st.n_pairs) == "numpy":
        return None
    gains = loop.gains.per_target(st)
    if gains is None:  # gains that vary within a block: only numpy handles them
        return None
    linear = None if model.is_zero or model.nonlinearity else model.A
    return EulerKernel.build(st, loop.gains.G, linear, *gains)


def plant_step(
    model: AgentModel, x: np.ndarray, u: np.ndarray, dt: float, disturbance: np.ndarray | None
) -> np.ndarray:
    """``x + dt (f(x) + A x + u + d)``, the explicit plant step of both methods, (n, N)."""
    x_dot = u if model.is_zero else model.drift(x) + u
    if disturbance is not None:
        x_dot = x_dot + disturbance
    return x + dt * x_dot


def euler_step(
    loop: ClosedLoop,
    aux: EulerKernel | None,
    state: LoopState,
    dt: float,
    u: np.ndarray,
    disturbance: np.ndarray | None = None,
) -> LoopState:
    """One forward-Euler step of agents and observers, with ``u`` the input at ``state``.

    With ``aux`` from :func:`euler_init` the observers take the fused kernel
    (the same floats); the returned estimates then live in ``aux``'s buffers
    and are overwritten two steps later.  ``disturbance``, shape (n, N),
    enters the plant only.
    """
    model = loop.model
    fused = None
    if aux is not None:
        drift = model.drift(state.xhat) if model.nonlinearity else None
        fused = aux.advance(state.x, u, state.xhat, state.uhat, dt, drift)
    if fused is None:  # the numpy path, or a non-finite value for numpy to report
        xhat_dot, uhat_dot = observer_rates(
            loop.structure, model, loop.gains, state.x, u, state.xhat, state.uhat
        )
        fused = state.xhat + dt * xhat_dot, state.uhat + dt * uhat_dot
    x_next = plant_step(model, state.x, u, dt, disturbance)
    return LoopState(x=x_next, xhat=fused[0], uhat=fused[1])


@dataclass(frozen=True, slots=True, eq=False)
class ImplicitBlocks:
    """The implicit method's per-run constants: one :class:`BlockLassoSet` per observer.

    ``scratch`` holds two ``(n_pairs, N)`` work arrays for the right-hand
    sides, reused every step: at 10^5 agents a fresh 50 MB array per
    intermediate costs about as much in page faults as the arithmetic.
    """

    state: BlockLassoSet
    input: BlockLassoSet
    scratch: dict = field(default_factory=dict, repr=False)

    def work(self, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The two work arrays, of ``shape``."""
        if self.scratch.get("shape") != shape:
            self.scratch.update(shape=shape, arrays=(np.empty(shape), np.empty(shape)))
        return self.scratch["arrays"]


def implicit_init(loop: ClosedLoop, dt: float, coupling=None) -> ImplicitBlocks:
    """Build the per-target problems of both observers for step ``dt``.

    ``coupling`` replaces the pair structure's ``M`` (anything with ``M``,
    ``target`` and ``n_pairs``): :mod:`khop.stepping.perturbed` gives ``diag(n_p)``,
    one problem per pair, where no agent can solve jointly with its neighbours.
    """
    st, g = loop.structure, loop.gains
    coupling = st if coupling is None else coupling
    omega, theta, pi = g.by_target(st)
    dim = loop.model.dim
    pieces = Pieces.of(coupling)  # both observers solve per piece of the same M_l
    return ImplicitBlocks(
        state=BlockLassoSet.build(coupling, dim, g.G, dt * omega, dt * theta, pieces),
        input=BlockLassoSet.build(coupling, dim, None, np.zeros(len(omega)), dt * pi, pieces),
    )


def implicit_step(
    loop: ClosedLoop,
    blocks: ImplicitBlocks,
    state: LoopState,
    dt: float,
    u: np.ndarray,
    disturbance: np.ndarray | None = None,
) -> LoopState:
    """One semi-implicit step: explicit plant, implicit sign terms in both observers.

    1. ``x+ = x + h (f(x) + A x + u + d)`` (``d`` the ``disturbance``, if any).
    2. State observer: with ``r = x_l+ - xhat - h (f(xhat) + A xhat + uhat)``
       per pair, solve each target's lasso for ``w = (M ⊗ G) x~+`` and set
       ``xhat+ = x_l+ - x~+``.
    3. ``u+ = q(x+, xhat+)``, the input the agents apply next.
    4. Input observer: with ``r = u_l+ - uhat``, solve for ``(M ⊗ I) u~+``
       and set ``uhat+ = u_l+ - u~+``.
    """
    st, model = loop.structure, loop.model
    drift = None if model.is_zero else model.drift
    x_next = plant_step(model, state.x, u, dt, disturbance)
    explicit = state.uhat if drift is None else drift(state.xhat) + state.uhat
    true_next = np.take(x_next, st.target, axis=0)
    r, scaled = blocks.work(true_next.shape)  # r is read only within this step
    np.subtract(true_next, state.xhat, out=r)
    r -= np.multiply(explicit, dt, out=scaled)
    r = r.ravel()
    warm_x = blocks.state.cold_start(r) if state.warm is None else state.warm[0]
    # None: every error exactly zero (after reaching), the estimate is the true value.
    err_x, warm_x, bad_x = blocks.state.step(r, warm_x)
    xhat_next = true_next if err_x is None else true_next - err_x.reshape(true_next.shape)

    u_next = loop.input(x_next, xhat_next)
    u_true = np.take(u_next, st.target, axis=0)
    r_u = np.subtract(u_true, state.uhat, out=scaled).ravel()
    warm_u = blocks.input.cold_start(r_u) if state.warm is None else state.warm[1]
    err_u, warm_u, bad_u = blocks.input.step(r_u, warm_u)
    uhat_next = u_true if err_u is None else u_true - err_u.reshape(u_true.shape)
    return LoopState(x_next, xhat_next, uhat_next, (warm_x, warm_u), bad_x + bad_u, u_next)


def nominal_control(loop: ClosedLoop, aux: object, state: LoopState) -> np.ndarray:
    """``u`` at ``state``: the one its step computed, else the controller's, (n, N)."""
    return loop.input(state.x, state.xhat) if state.u is None else state.u


@dataclass(frozen=True, slots=True)
class Method:
    """A time-stepping method: ``init(loop, dt) -> aux`` once, then per step
    ``u = control(loop, aux, state)`` and ``step(loop, aux, state, dt, u)``."""

    name: str
    init: Callable[[ClosedLoop, float], object]
    step: Callable[[ClosedLoop, object, LoopState, float, np.ndarray], LoopState]
    description: str
    control: Callable[[ClosedLoop, object, LoopState], np.ndarray] = nominal_control


#: Methods by name.
METHODS: dict[str, Method] = {
    "euler": Method(
        "euler",
        euler_init,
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
