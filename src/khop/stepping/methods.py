"""Time-stepping methods for the closed loop: what one step of a run does.

A :class:`Method` is an ``init``/``control``/``step`` triple over a frozen
:class:`LoopState` (after jax-md's integrators and diffrax's solvers):
``init`` builds what a run needs once (for the implicit method, the
per-target problems for this step size), ``control`` gives the input at a
state, ``step`` advances one step and returns a new state whose step index
``k`` is one more.  The index lives in the state, so a method holds nothing
that counts steps; which arrays of a returned state a later step may
overwrite is part of the contract (:class:`Method`, "Buffer lifetimes").
:func:`khop.engines.local.integrate` owns the rest of the bookkeeping
(recording, progress), so a method only writes one step.  A modelled
channel or disturbance wraps a method (:func:`khop.stepping.perturbed.perturbed`);
it is not a method of its own.

Two methods:

* ``"euler"``: forward Euler on everything, the paper's method.  Sign terms
  chatter: the error settles on a floor of order ``theta dt``.
* ``"implicit"``: backward Euler on the observers' ``omega``, ``theta`` and
  ``pi`` terms with the set-valued sign, the rest explicit
  (:mod:`khop.stepping.implicit`).  Errors reach exactly zero in finite time and stay
  there, as in continuous time.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from khop.control.controllers import TaskController
from khop.control.dynamics import AgentModel
from khop.control.observer import ObserverGains, observer_rates
from khop.control.team import RowModels, Team
from khop.errors import KhopInputError
from khop.network.graph import PairStructure
from khop.scenario.schema import CommunicationSpec
from khop.stepping.disturbance import Disturbances
from khop.stepping.implicit import ActiveSets, BlockLassoSet, Pieces
from khop.stepping.kernels import KERNEL_ENV, KERNELS, NUMBA_MIN_PAIRS, EulerKernel

__all__ = [
    "kernel_choice",
    "method_for",
    "numba_installed",
    "EULER",
    "IMPLICIT",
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
    """Everything a step needs: the pair structure, the team, the controller, the gains.

    ``team`` is every agent's model (:class:`~khop.control.team.Team`; an
    :class:`~khop.control.dynamics.AgentModel` is taken as everyone's); the
    loop keeps the models of its rows: ``plants`` (one row per agent) and
    ``targets`` (one row per pair, its target's model).

    With ``centralised=True`` the controller is fed true states everywhere (the
    reference that the observers are compared against); the observers still
    run, so their errors can be read off the same way.  ``communication``
    (``[communication]``, None when perfect) and ``disturbance`` (``[agents]
    disturbance``) model an imperfect world: :func:`khop.stepping.perturbed.perturbed`
    wraps a method to step them.
    """

    structure: PairStructure
    team: Team
    controller: TaskController
    gains: ObserverGains
    centralised: bool = False
    communication: CommunicationSpec | None = None
    disturbance: Disturbances | None = None
    plants: RowModels = field(init=False, repr=False)
    targets: RowModels = field(init=False, repr=False)

    def __post_init__(self):
        if isinstance(self.team, AgentModel):  # the paper's team: one model for everyone
            object.__setattr__(self, "team", Team.homogeneous(self.team, self.structure.network.n))
        object.__setattr__(self, "plants", self.team.agents)
        object.__setattr__(self, "targets", self.team.rows(self.structure.target))

    @property
    def perturbed(self) -> bool:
        """Whether the run models a channel or disturbances (:mod:`~khop.stepping.perturbed`
        wraps its method)."""
        return self.communication is not None or self.disturbance is not None

    def input(self, x: np.ndarray, xhat: np.ndarray) -> np.ndarray:
        """Control inputs from true neighbour states and estimates, shape (n, m)."""
        if self.centralised:
            return self.controller.centralised_input(x)
        return self.controller.input(x, xhat)


@dataclass(frozen=True, slots=True, eq=False)
class LoopState:
    """The closed loop's state at step ``k``, time ``k dt``.

    A method's ``step`` returns a new one; what it may share with the buffers
    of the run is in :class:`Method` ("Buffer lifetimes").

    Attributes
    ----------
    x : ndarray, shape (n, N)
    xhat : ndarray, shape (n_pairs, N)
    uhat : ndarray, shape (n_pairs, m)
    warm : tuple of ActiveSets, optional
        The implicit method's warm start (state observer, input observer):
        solver bookkeeping, not part of the dynamics.
    resolved : int
        Blocks the implicit step had to re-solve (0 once every error slides).
    u : ndarray, shape (n, m), optional
        The control input at this state, when the step that made it had to
        compute it anyway (the implicit input observer needs ``u(t+h)``).
    k : int
        The step index: 0 for the initial state, ``state.k + 1`` for what
        ``step(..., state, ...)`` returns.  A perturbed run reads its
        disturbance ``d(k)`` and its channel's step from it.
    """

    x: np.ndarray
    xhat: np.ndarray
    uhat: np.ndarray
    warm: tuple[ActiveSets, ActiveSets] | None = None
    resolved: int = 0
    u: np.ndarray | None = None
    k: int = 0


def numba_installed() -> bool:
    """Whether numba imports (asked only when a run would use it: importing it is slow).

    An installed numba that does not import (built for another numpy) counts as absent.
    """
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def kernel_choice(n_pairs: int) -> str:
    """The Euler step a run of ``n_pairs`` pairs takes: ``"numba"`` (fused) or ``"numpy"``.

    :data:`KERNEL_ENV` (``KHOP_KERNEL``) decides when set to ``numpy`` or
    ``numba``; unset, empty or ``auto``, numba is used when it is installed
    and ``n_pairs >= NUMBA_MIN_PAIRS``.  Below that numba is not even imported.

    Raises
    ------
    KhopInputError
        On an unknown value, or ``numba`` when numba is not installed.
    """
    wanted = os.environ.get(KERNEL_ENV, "").strip().lower() or "auto"
    if wanted not in KERNELS:
        raise KhopInputError(
            f"{KERNEL_ENV}={os.environ[KERNEL_ENV]!r} is not one of {', '.join(KERNELS)}"
        )
    if wanted == "auto":  # small runs do not even look for numba
        return "numba" if n_pairs >= NUMBA_MIN_PAIRS and numba_installed() else "numpy"
    if wanted == "numba" and not numba_installed():
        raise KhopInputError(
            f"{KERNEL_ENV}=numba but numba is not installed; install khop[fast] or unset it"
        )
    return wanted


def euler_init(loop: ClosedLoop, dt: float) -> EulerKernel | None:
    """The fused kernel's layout and buffers for this run, or ``None`` for the numpy path.

    :func:`kernel_choice` decides (numba for large runs, or
    ``KHOP_KERNEL``).  The kernel computes a linear drift ``A_l xhat`` and the
    input term ``B_l uhat`` itself, with each target's model; a nonlinear
    model's drift is computed with numpy and passed in.
    """
    st, team = loop.structure, loop.team
    if kernel_choice(st.n_pairs) == "numpy":
        return None
    gains = loop.gains.per_target(st)
    if gains is None:  # gains that vary within a block: only numpy handles them
        return None
    models = team.models
    linear = None
    if not any(m.nonlinearity for m in models) and any(np.any(m.A) for m in models):
        linear = np.stack([m.A for m in models])
    B = np.stack([m.input_matrix for m in models]) if team.has_input_matrix else None
    return EulerKernel.build(st, loop.gains.G, linear, *gains, B=B, block_model=team.group)


def plant_step(
    plants: RowModels, x: np.ndarray, u: np.ndarray, dt: float, disturbance: np.ndarray | None
) -> np.ndarray:
    """``x + dt (f_i(x) + A_i x + B_i u + d)``, the explicit plant step of both methods, (n, N).

    ``plants`` gives each row's model (:attr:`ClosedLoop.plants`).
    """
    x_dot = plants.rate(x, u)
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
    and are overwritten two steps later (:class:`Method`, "Buffer
    lifetimes").  ``u``, shape (n, m); ``disturbance``, shape (n, N), enters the plant only.
    """
    fused = None
    if aux is not None:
        nonlinear = any(m.nonlinearity for m in loop.team.models)
        drift = loop.targets.drift(state.xhat) if nonlinear else None
        fused = aux.advance(state.x, u, state.xhat, state.uhat, dt, drift)
    if fused is None:  # the numpy path, or a non-finite value for numpy to report
        xhat_dot, uhat_dot = observer_rates(
            loop.structure, loop.targets, loop.gains, state.x, u, state.xhat, state.uhat
        )
        fused = state.xhat + dt * xhat_dot, state.uhat + dt * uhat_dot
    x_next = plant_step(loop.plants, state.x, u, dt, disturbance)
    return LoopState(x=x_next, xhat=fused[0], uhat=fused[1], k=state.k + 1)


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
    dim, input_dim = loop.team.dim, loop.team.input_dim
    pieces = Pieces.of(coupling)  # both observers solve per piece of the same M_l
    return ImplicitBlocks(
        state=BlockLassoSet.build(coupling, dim, g.G, dt * omega, dt * theta, pieces),
        input=BlockLassoSet.build(
            coupling, input_dim, None, np.zeros(len(omega)), dt * pi, pieces
        ),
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

    1. ``x+ = x + h (f_i(x) + A_i x + B_i u + d)`` (``d`` the ``disturbance``, if any).
    2. State observer: with ``r = x_l+ - xhat - h (f_l(xhat) + A_l xhat + B_l uhat)``
       per pair, solve each target's lasso for ``w = (M ⊗ G) x~+`` and set
       ``xhat+ = x_l+ - x~+``.
    3. ``u+ = q(x+, xhat+)``, the input the agents apply next.
    4. Input observer: with ``r = u_l+ - uhat``, solve for ``(M ⊗ I) u~+``
       and set ``uhat+ = u_l+ - u~+``.
    """
    st = loop.structure
    x_next = plant_step(loop.plants, state.x, u, dt, disturbance)
    explicit = loop.targets.rate(state.xhat, state.uhat)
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
    # The input estimates are (n_pairs, m): the work array fits them only when m = N.
    into = scaled if u_true.shape == scaled.shape else None
    r_u = np.subtract(u_true, state.uhat, out=into).ravel()
    warm_u = blocks.input.cold_start(r_u) if state.warm is None else state.warm[1]
    err_u, warm_u, bad_u = blocks.input.step(r_u, warm_u)
    uhat_next = u_true if err_u is None else u_true - err_u.reshape(u_true.shape)
    return LoopState(
        x_next, xhat_next, uhat_next, (warm_x, warm_u), bad_x + bad_u, u_next, state.k + 1
    )


def nominal_control(loop: ClosedLoop, aux: object, state: LoopState) -> np.ndarray:
    """``u`` at ``state``: the one its step computed, else the controller's, (n, N)."""
    return loop.input(state.x, state.xhat) if state.u is None else state.u


@dataclass(frozen=True, slots=True)
class Method:
    """A time-stepping method: three functions over a frozen :class:`LoopState`.

    * ``aux = init(loop, dt)``, once per run: the per-run constants (the
      fused kernel's layout, the implicit problems for this step size) and
      the buffers the run's steps reuse.
    * ``u = control(loop, aux, state)``: the input at ``state``, shape (n, N).
    * ``step(loop, aux, state, dt, u)``: the state one step later, with
      ``k = state.k + 1``.  The methods of :data:`METHODS` also take
      ``disturbance=d``, shape (n, N), added to the plants' rate only
      (:func:`plant_step`); :func:`khop.stepping.perturbed.perturbed` passes
      the loop's ``d(k)``.

    Neither ``control`` nor ``step`` writes into the arrays of the state or
    the ``u`` it is given, and the step index is the state's own, so a
    method keeps no count of its own.  Steps are taken in order from one
    ``aux``: a run's buffers (below) and its random streams (a channel's
    losses, a noise disturbance) assume it.

    Attributes
    ----------
    name, description : str
    init, control, step : callable
        As above.

    Notes
    -----
    Buffer lifetimes: a returned state's arrays are fresh, except

    * ``"euler"`` with the fused kernel (``aux`` an
      :class:`~khop.stepping.kernels.EulerKernel`): ``xhat`` and ``uhat`` of
      the state returned by step ``j`` are views of one of ``aux``'s two
      buffers.  Step ``j + 1`` reads them and writes the other buffer, step
      ``j + 2`` writes them: they hold while their state is the current or
      the previous one, and are overwritten by the second step after the one
      that made them.  A caller that keeps a state longer copies its
      ``xhat`` and ``uhat`` (:func:`khop.engines.local.integrate`'s
      recorders copy every sample they keep); ``x`` is fresh every step.
    * through a channel (:func:`khop.stepping.perturbed.perturbed`), the
      channel's rings belong to the run (``aux``) for its whole length:
      ``control`` and ``step`` copy into them what they are handed, so a
      state never shares memory with them.

    The implicit method's work arrays (:meth:`ImplicitBlocks.work`) are
    read only within the step that fills them.
    """

    name: str
    init: Callable[[ClosedLoop, float], object]
    step: Callable[..., LoopState]
    description: str
    control: Callable[[ClosedLoop, object, LoopState], np.ndarray] = nominal_control


#: The paper's method.
EULER = Method(
    "euler",
    euler_init,
    euler_step,
    "forward Euler, the paper's method (error floor of order theta dt)",
)
#: Backward Euler on the sign terms.
IMPLICIT = Method(
    "implicit",
    implicit_init,
    implicit_step,
    "backward Euler on the sign terms: exact finite-time convergence",
)
#: The methods, by name: the one registry (a channel or disturbance wraps one of them,
#: :func:`method_for`).
METHODS: dict[str, Method] = {"euler": EULER, "implicit": IMPLICIT}


def method_for(loop: ClosedLoop, name: str) -> Method:
    """The method that steps ``loop``: ``METHODS[name]``, wrapped by
    :func:`~khop.stepping.perturbed.perturbed` when the loop models a channel or disturbances.

    A perfect loop gets ``METHODS[name]`` itself, so its floats are the
    paper world's, bit for bit.

    Raises
    ------
    KhopInputError
        For a name that is not a key of :data:`METHODS`.
    """
    if name not in METHODS:
        raise KhopInputError(f"unknown method {name!r}; valid: {', '.join(METHODS)}")
    method = METHODS[name]
    if not loop.perturbed:
        return method
    from khop.stepping.perturbed import perturbed  # the wrapper, for the loops that need it

    return perturbed(method)
