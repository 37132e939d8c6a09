"""Stepping an imperfect world: a modelled channel and disturbances on the plants.

A loop with ``[communication]`` other than perfect, or with ``[agents]
disturbance``, is stepped by its method wrapped here (:func:`perturbed`, as
diffrax wraps a solver; :func:`khop.stepping.methods.method_for` picks): one registry of methods,
:data:`khop.stepping.methods.METHODS`.  A perfect loop is never wrapped, so its
floats are today's, bit for bit.  Per step ``k`` (the state's own index):

1. :func:`perturbed_control` hands the channel (:class:`khop.stepping.channel.ChannelRuntime`)
   this step's states and estimates, computes ``u(k)`` with each agent's
   1-hop terms as it received them (``state_delay``), and hands it ``u(k)``;
2. the step builds each innovation from the received values
   (:func:`khop.control.observer.summed_received`, the same rank-by-rank sum) and
   moves the plant with ``d(k)`` added.

Euler is the paper's update with received values in place of the true
ones (numpy only: the fused kernel reads true values).

The implicit method steps the plant first, so the relayed truth of the new
step is there to be received, as the perfect implicit step uses it.  How it
treats the estimates depends on the channel:

* estimates exact (no ``estimate_delay``, no ``loss``; only relays
  perturbed): all agents' problems are solved jointly as with a perfect
  channel.  The innovation is ``xi = M x~+ + delta``, ``delta_p`` the sum over
  ``p``'s relays of (received - true); with ``y = x~+ + M^{-1} delta`` it is
  the perfect step's problem in ``y``, its residual shifted by ``M^{-1}
  delta``.  With ``delta = 0`` it is the perfect step, float for float.
* otherwise no agent knows its neighbours' next estimates: each solves its
  own, from its neighbours' estimates as received at the start of the step
  (as Euler reads them), each advanced over the step by the explicit part of
  the neighbour's own update (``f(E) + A E + Uhat``, all of it in the
  neighbour's messages), so that at agreement it is the next step's truth
  and the step adds no lag of its own.  Per pair ``xi_p = n_p (c_p -
  E+_p)``, ``c_p`` the mean of what it received, and backward Euler on the
  sign terms is the problem of :mod:`khop.stepping.implicit` with ``M`` replaced by
  ``diag(n_p)`` and the true value by ``c_p``.

Without a channel (a disturbance only) both methods are those of
:mod:`khop.stepping.methods` as they are, the plant taking ``d``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np
import scipy.sparse as sp

from khop.control.observer import rates_from_innovations, summed_received
from khop.errors import KhopInputError
from khop.scenario.schema import CHANNEL_KEYS
from khop.stepping.channel import Channel, ChannelRuntime
from khop.stepping.disturbance import disturbances_of
from khop.stepping.methods import (
    ClosedLoop,
    ImplicitBlocks,
    LoopState,
    Method,
    implicit_init,
    plant_step,
)

__all__ = [
    "THROUGH_CHANNEL",
    "ChannelForm",
    "PerturbedAux",
    "perturbation",
    "perturbations_of",
    "perturbed",
    "perturbed_control",
    "require_ideal",
]


def perturbations_of(scenario, labels, dim: int) -> dict:
    """A scenario's ``communication`` (None when perfect) and ``disturbance`` (None when
    there is none), as :class:`~khop.stepping.methods.ClosedLoop` takes them, for ``labels``."""
    comm = scenario.communication
    return {
        "communication": None if comm.perfect else comm,
        "disturbance": disturbances_of(scenario.agents.disturbance, labels, dim),
    }


def perturbation(loop: ClosedLoop) -> dict | None:
    """What a loop models beyond the paper's world, for summaries: ``{"communication":
    {key: value} of the keys set, "disturbance": [tables]}``; None for the paper's."""
    if not loop.perturbed:
        return None
    comm = loop.communication
    channel = None
    if comm is not None:
        channel = {
            key: (list(value.uniform) if hasattr(value, "uniform") else value)
            for key in CHANNEL_KEYS
            if (value := getattr(comm, key)) != 0.0
        }
        channel["seed"] = comm.seed
    tables = None
    if loop.disturbance is not None:
        tables = [
            {"type": t.kind, "amplitude": t.amplitude.tolist(), "agents": len(t.rows)}
            for t in loop.disturbance.terms
        ]
    return {"communication": channel, "disturbance": tables}


def require_ideal(system, what: str) -> None:
    """Refuse a modelled channel or disturbance for an engine (``what``) that runs the
    paper's perfect world only: the MPI, agents and deploy engines."""
    if system.loop.perturbed:
        raise KhopInputError(
            f"{system.scenario.source}: {what} runs the paper's perfect channel and exact "
            "plants; [communication] and [agents] disturbance are modelled by the local "
            "engine (khop run without --engine or --ranks)"
        )


@dataclass(frozen=True, slots=True, eq=False)
class PerturbedAux:
    """What a wrapped method's ``init`` builds: the method's own part, the channel, ``d``.

    Attributes
    ----------
    inner : object
        Without a channel, what the wrapped method's ``init`` built (the
        fused kernel or the implicit problems); with one, what its channel
        form needs (:data:`THROUGH_CHANNEL`): nothing for Euler, the implicit
        problems and ``M``'s factorisation (:class:`_Joint`) or the per-pair ones.
    channel : ChannelRuntime or None
        The run's rings and links, owned by the run for its whole length:
        ``control`` hands in step ``k``'s values (the implicit step, step
        ``k + 1``'s), the steps read what was received; the rings keep
        copies, so no state shares memory with them.
    disturbance : callable or None
        ``d(k, t)``, shape (n, N) (:meth:`khop.stepping.disturbance.Disturbances.runtime`);
        a noise disturbance draws once per step, so steps are taken in order.
    dt : float
    """

    inner: object
    channel: ChannelRuntime | None
    disturbance: object
    dt: float

    def disturbance_at(self, k: int) -> np.ndarray | None:
        """``d(k)``, the disturbance over step ``k`` (None without a disturbance)."""
        if self.disturbance is None:
            return None
        return self.disturbance(k, k * self.dt)


@dataclass(frozen=True, slots=True, eq=False)
class _Decoupled:
    """``M = diag(n_p)``: the pairs' problems, one each, for :class:`BlockLassoSet`."""

    M: sp.csr_array
    target: np.ndarray
    n_pairs: int


@dataclass(frozen=True, slots=True, eq=False)
class _Joint:
    """The perfect step's problems, and ``M``'s factorisation for the relays' shift."""

    blocks: ImplicitBlocks
    M: object  # scipy.sparse.linalg.SuperLU of M


@dataclass(frozen=True, slots=True)
class ChannelForm:
    """How a method steps through a modelled channel.

    Attributes
    ----------
    init : callable
        ``init(loop, dt, channel) -> inner``: the problems the form needs.
    step : callable
        ``step(loop, aux, state, dt, u, d) -> LoopState``, with ``aux`` a
        :class:`PerturbedAux` and ``d`` the disturbance over the step (or None).
    """

    init: Callable[[ClosedLoop, float, ChannelRuntime], object]
    step: Callable[..., LoopState]


def perturbed(method: Method) -> Method:
    """``method`` wrapped to step a modelled channel and disturbances (as diffrax wraps a solver).

    The wrapped ``init`` returns a :class:`PerturbedAux`.  Without a channel
    (a disturbance only), ``control`` and ``step`` are ``method``'s own on
    ``aux.inner``, the step given ``d(k)`` for the state's ``k``.  With one,
    ``control`` hands the channel the state's values and computes ``u(k)``
    from what each agent received (:func:`perturbed_control`), and ``step``
    is the method's form in :data:`THROUGH_CHANNEL` (module docstring).

    Raises
    ------
    KhopInputError
        From ``init``, when the loop has a channel and ``method`` has no
        channel form.
    """
    return Method(
        method.name,
        partial(_init, method),
        partial(_step, method),
        method.description,
        partial(_control, method),
    )


def _channel_form(method: Method) -> ChannelForm:
    if method.name not in THROUGH_CHANNEL:
        raise KhopInputError(
            f"method {method.name!r} cannot step a modelled [communication]; "
            f"use one of {', '.join(THROUGH_CHANNEL)}"
        )
    return THROUGH_CHANNEL[method.name]


def _init(method: Method, loop: ClosedLoop, dt: float) -> PerturbedAux:
    channel = None
    if loop.communication is not None:
        form = _channel_form(method)
        channel = ChannelRuntime(
            loop.structure, loop.controller, Channel.from_spec(loop.communication, dt)
        )
        inner = form.init(loop, dt, channel)
    else:
        inner = method.init(loop, dt)
    disturbance = None if loop.disturbance is None else loop.disturbance.runtime()
    return PerturbedAux(inner, channel, disturbance, dt)


def _control(method: Method, loop: ClosedLoop, aux: PerturbedAux, state: LoopState):
    if aux.channel is None:
        return method.control(loop, aux.inner, state)
    return perturbed_control(loop, aux, state)


def _step(method: Method, loop: ClosedLoop, aux: PerturbedAux, state: LoopState, dt, u):
    d = aux.disturbance_at(state.k)
    if aux.channel is None:
        return method.step(loop, aux.inner, state, dt, u, disturbance=d)
    return _channel_form(method).step(loop, aux, state, dt, u, d)


def _no_problems(loop: ClosedLoop, dt: float, channel: ChannelRuntime) -> None:
    """Euler through a channel reads received values with numpy: no kernel, no problems."""
    return None


def _implicit_problems(loop: ClosedLoop, dt: float, channel: ChannelRuntime):
    """The perfect step's problems where estimates arrive exact, else the per-pair ones."""
    if channel.exact_estimates:
        from scipy.sparse.linalg import splu

        M = sp.csc_matrix(loop.structure.M)
        return _Joint(implicit_init(loop, dt), splu(M) if M.shape[0] else None)
    return _decoupled_blocks(loop, dt)


def _decoupled_blocks(loop: ClosedLoop, dt: float) -> ImplicitBlocks:
    """Both observers' per-pair problems, ``Q = (n_p G)^{-1} + h omega I`` (state)."""
    st = loop.structure
    alone = _Decoupled(sp.csr_array(sp.diags_array(st.M.diagonal())), st.target, st.n_pairs)
    return implicit_init(loop, dt, alone)


def _control_received(loop: ClosedLoop, ch: ChannelRuntime, k: int, x, xhat) -> np.ndarray:
    """``u(k)`` from the 1-hop states as received at step ``k`` (after ``x(k)`` was pushed)."""
    if loop.centralised:
        return loop.controller.centralised_input(x)
    return loop.controller.input_received(ch.neighbour_states(k), x, xhat)


def perturbed_control(loop: ClosedLoop, aux: PerturbedAux, state: LoopState) -> np.ndarray:
    """``u(k)``: the controller with each agent's 1-hop terms as the channel delivered them."""
    ch, k = aux.channel, state.k
    for name, values in (("x", state.x), ("xhat", state.xhat), ("uhat", state.uhat)):
        ch.push(name, k, values)  # the implicit step may have pushed them already
    u = _control_received(loop, ch, k, state.x, state.xhat) if state.u is None else state.u
    ch.push("u", k, u)
    return u


def _euler_channel(loop: ClosedLoop, aux: PerturbedAux, state: LoopState, dt, u, d) -> LoopState:
    """The paper's update with received values in place of the true ones (numpy)."""
    g, ch, k = loop.gains, aux.channel, state.k
    xi = summed_received(ch.terms, ch.received("x", state.x, k, k), state.xhat)
    rho = summed_received(ch.terms, ch.received("u", u, k, k), state.uhat)
    xhat_dot, uhat_dot = rates_from_innovations(
        xi, rho, g.omega, g.theta, g.pi, g.G, loop.targets, state.xhat, state.uhat
    )
    x_next = plant_step(loop.plants, state.x, u, dt, d)
    return LoopState(x_next, state.xhat + dt * xhat_dot, state.uhat + dt * uhat_dot, k=k + 1)


def _implicit_channel(loop, aux: PerturbedAux, state: LoopState, dt, u, d) -> LoopState:
    """One implicit step through the channel, joint or per pair (module docstring)."""
    ch, k = aux.channel, state.k
    joint = isinstance(aux.inner, _Joint)
    blocks = aux.inner.blocks if joint else aux.inner
    x_next = plant_step(loop.plants, state.x, u, dt, d)
    ch.push("x", k + 1, x_next)
    explicit = loop.targets.rate(state.xhat, state.uhat)
    warm = state.warm
    solved = []
    u_next = None
    for lasso, kind in ((blocks.state, "x"), (blocks.input, "u")):
        if kind == "x":
            own, estimate = x_next, state.xhat
        else:  # u(t+h), from the new estimates and the 1-hop states received at k + 1
            ch.push("xhat", k + 1, solved[0][0])
            u_next = _control_received(loop, ch, k + 1, x_next, solved[0][0])
            ch.push("u", k + 1, u_next)
            own, estimate = u_next, state.uhat
        target, shift = (_joint_target if joint else _own_target)(loop, aux, k, kind, own, dt)
        r = target - estimate
        if kind == "x":
            r -= dt * explicit
        if shift is not None:
            r += shift
        r = r.ravel()
        start = lasso.cold_start(r) if warm is None else warm[len(solved)]
        err, start, bad = lasso.step(r, start)
        new = target if err is None else target - err.reshape(target.shape)
        solved.append((new if shift is None else new + shift, start, bad))
    (xhat_next, warm_x, bad_x), (uhat_next, warm_u, bad_u) = solved
    return LoopState(x_next, xhat_next, uhat_next, (warm_x, warm_u), bad_x + bad_u, u_next, k + 1)


def _joint_target(loop, aux: PerturbedAux, k: int, kind, own, dt):
    """The perfect step's target, each pair's true ``v_l(t+h)``, and the relays' shift
    ``M^{-1} delta`` (None where every relayed value is exact)."""
    shift = aux.channel.relay_offsets(kind, own, k + 1)
    target = np.take(own, loop.structure.target, axis=0)
    return target, None if shift is None else aux.inner.M.solve(shift)


def _own_target(loop, aux: PerturbedAux, k: int, kind, own, dt):
    """``c_p``, the mean of what pair ``p`` received, where the true value stood; no shift."""
    ch = aux.channel
    received = ch.received(kind, own, k, k + 1)
    if kind == "x":
        # A neighbour's estimate of step k, advanced by the explicit part of its own
        # update (f_l(E) + A_l E + B_l Uhat, all in its messages, l the estimate's
        # target): what it will be at k + 1 once it agrees, so that the step's lag
        # leaves no floor of its own.
        est, u_est = ch.estimates("x", k), ch.estimates("u", k)
        if ch.estimate_models is None:
            ch.estimate_models = loop.team.rows(ch.estimate_targets)
        ahead = ch.estimate_models.rate(est, u_est)
        received[ch.estimate_at] += dt * ahead
    mean = summed_received(ch.terms, received, np.zeros((len(ch.terms.order), own.shape[1])))
    mean /= loop.structure.M.diagonal()[:, None]
    return mean, None


#: Each method's form through a modelled channel, by the method's name: a channel
#: changes what the innovations are built from, which is each method's own business.
THROUGH_CHANNEL: dict[str, ChannelForm] = {
    "euler": ChannelForm(_no_problems, _euler_channel),
    "implicit": ChannelForm(_implicit_problems, _implicit_channel),
}
