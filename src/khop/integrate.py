"""Fixed-step integration of the closed loop: agents, controllers and both observers.

A method is an ``init``/``step`` pair over a frozen :class:`LoopState`
(after jax-md's integrators): ``init`` builds what a run needs once (for the
implicit method, the per-target problems for this step size), ``step``
advances one step.  :func:`integrate` owns the bookkeeping (step count,
recording every m-th step, progress) so that a method only writes one step.

Two methods:

* ``"euler"``: forward Euler on everything, the paper's method.  Sign terms
  chatter: the error settles on a floor of order ``theta dt``.
* ``"implicit"``: backward Euler on the observers' ``omega``, ``theta`` and
  ``pi`` terms with the set-valued sign, the rest explicit
  (:mod:`khop.implicit`).  Errors reach exactly zero in finite time and stay
  there, as in continuous time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from khop.controllers import TaskController
from khop.design import MARGINAL_RTOL
from khop.dynamics import AgentModel
from khop.errors import KhopInputError
from khop.graph import PairStructure
from khop.implicit import ActiveSets, BlockLassoSet
from khop.observer import ObserverGains, observer_rates

__all__ = [
    "METHODS",
    "ClosedLoop",
    "ImplicitBlocks",
    "LoopState",
    "Method",
    "Trajectory",
    "euler_step",
    "implicit_init",
    "implicit_step",
    "NominalSpectrum",
    "integrate",
    "nominal_spectrum",
    "plant_dt_max",
    "recorded_steps",
    "step_times",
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


@dataclass(frozen=True, slots=True, eq=False)
class NominalSpectrum:
    """The eigenvalues of the nominal closed loop ``x' = A x + q(x)`` (true states).

    Attributes
    ----------
    eigenvalues : ndarray of complex, shape (n N,)
    scale : float
        ``||J||_F``: a mode with ``|Re mu| <= MARGINAL_RTOL scale`` is marginal
        (the objective's invariant directions, e.g. the consensus value, and
        rotations from ``A``; see :data:`khop.design.MARGINAL_RTOL`).
    """

    eigenvalues: np.ndarray
    scale: float

    def growing(self) -> np.ndarray:
        """The modes that grow, ``Re mu > MARGINAL_RTOL ||J||``, largest real part first."""
        mu = self.eigenvalues[self.eigenvalues.real > MARGINAL_RTOL * self.scale]
        return mu[np.argsort(-mu.real)]

    def decaying(self) -> np.ndarray:
        """The modes that decay, ``Re mu < -MARGINAL_RTOL ||J||``."""
        return self.eigenvalues[self.eigenvalues.real < -MARGINAL_RTOL * self.scale]


def nominal_spectrum(loop: ClosedLoop) -> NominalSpectrum:
    """Eigenvalues of the plant under its nominal (centralised) controller.

    The nominal closed loop ``x' = A x + q(x)`` is affine for khop's
    controllers; its Jacobian is read off column by column (dense: the
    Lipschitz drift ``f`` is not included).
    """
    n, dim = loop.structure.network.n, loop.model.dim
    base = loop.controller.centralised_input(np.zeros((n, dim)))
    size = n * dim
    jac = np.empty((size, size))
    unit = np.zeros((n, dim))
    for col in range(size):
        unit.flat[col] = 1.0
        du = loop.controller.centralised_input(unit) - base
        jac[:, col] = (unit @ loop.model.A.T + du).ravel()
        unit.flat[col] = 0.0
    # ||J||_F scaled by its largest entry first: the plain sum of squares
    # overflows for entries near 1e154 and beyond.
    peak = float(np.abs(jac).max(initial=0.0))
    scale = peak * float(np.linalg.norm(jac / peak)) if peak > 0 else 0.0
    return NominalSpectrum(np.linalg.eigvals(jac), scale)


def plant_dt_max(loop: ClosedLoop, spectrum: NominalSpectrum | None = None) -> float:
    """Largest stable forward-Euler step of the plant under its nominal (centralised) controller.

    The Euler condition ``dt < -2 Re(mu) / |mu|^2`` applied to the decaying
    eigenvalues of :func:`nominal_spectrum`.  Zero and purely imaginary modes
    carry no stability bound; round-off moves them off the axis by about
    ``eps ||J||`` (more in a defective block), so "decaying" is judged
    relative to ``||J||``, the same rule as the observers' bound.

    Returns
    -------
    float
        ``inf`` when the nominal loop has no decaying mode.
    """
    decaying = (spectrum or nominal_spectrum(loop)).decaying()
    if decaying.size == 0:
        return float("inf")
    size = np.abs(decaying)
    # -2 Re(mu) / |mu|^2 as (-2 Re(mu) / |mu|) / |mu|: |mu|^2 underflows to 0 for |mu| < 1e-154.
    return float(np.min((-2.0 * decaying.real / size) / size))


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
