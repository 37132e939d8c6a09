"""Stepping an imperfect world: a modelled channel and disturbances on the plants.

A loop with ``[communication]`` other than perfect, or with ``[agents]
disturbance``, is stepped by the methods here instead of those of
:mod:`khop.stepping.methods`; a perfect loop never comes here, so its floats are
today's, bit for bit.  Per step ``k``:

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
:mod:`khop.stepping.methods`, the plant taking ``d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.control.observer import rates_from_innovations, summed_received
from khop.errors import KhopInputError
from khop.scenario.schema import CHANNEL_KEYS
from khop.stepping.channel import Channel, ChannelRuntime
from khop.stepping.disturbance import disturbances_of
from khop.stepping.methods import (
    METHODS,
    ClosedLoop,
    ImplicitBlocks,
    LoopState,
    Method,
    euler_step,
    implicit_init,
    implicit_step,
    nominal_control,
    plant_step,
)

__all__ = [
    "PERTURBED",
    "PerturbedRun",
    "perturbation",
    "perturbations_of",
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


@dataclass(eq=False)
class PerturbedRun:
    """A perturbed run's state beside the loop's: the method's own, the channel, the clock.

    Attributes
    ----------
    inner : object
        What the method's ``init`` built: the fused kernel or the implicit
        problems; with a channel, the implicit problems and their
        factorisation (:class:`_Joint`) or the decoupled ones.
    channel : ChannelRuntime or None
    disturbance : callable or None
        ``d(k, t)``, shape (n, N) (:meth:`khop.stepping.disturbance.Disturbances.runtime`).
    dt : float
    k : int
        The step about to be taken.
    """

    inner: object
    channel: ChannelRuntime | None
    disturbance: object
    dt: float
    k: int = 0

    def disturbance_now(self) -> np.ndarray | None:
        """``d(k)`` of the step about to be taken (None without a disturbance)."""
        if self.disturbance is None:
            return None
        return self.disturbance(self.k, self.k * self.dt)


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


def _init(name: str):
    def init(loop: ClosedLoop, dt: float) -> PerturbedRun:
        channel = None
        if loop.communication is not None:
            channel = ChannelRuntime(
                loop.structure, loop.controller, Channel.from_spec(loop.communication, dt)
            )
        if channel is None or name == "euler":
            inner = METHODS[name].init(loop, dt) if channel is None else None
        elif channel.exact_estimates:
            from scipy.sparse.linalg import splu

            M = sp.csc_matrix(loop.structure.M)
            inner = _Joint(implicit_init(loop, dt), splu(M) if M.shape[0] else None)
        else:
            inner = _decoupled_blocks(loop, dt)
        disturbance = None if loop.disturbance is None else loop.disturbance.runtime()
        return PerturbedRun(inner, channel, disturbance, dt)

    return init


def _decoupled_blocks(loop: ClosedLoop, dt: float) -> ImplicitBlocks:
    """Both observers' per-pair problems, ``Q = (n_p G)^{-1} + h omega I`` (state)."""
    st = loop.structure
    alone = _Decoupled(sp.csr_array(sp.diags_array(st.M.diagonal())), st.target, st.n_pairs)
    return implicit_init(loop, dt, alone)


def _control(loop: ClosedLoop, ch: ChannelRuntime, k: int, x, xhat) -> np.ndarray:
    """``u(k)`` from the 1-hop states as received at step ``k`` (after ``x(k)`` was pushed)."""
    if loop.centralised:
        return loop.controller.centralised_input(x)
    return loop.controller.input_received(ch.neighbour_states(k), x, xhat)


def perturbed_control(loop: ClosedLoop, run: PerturbedRun, state: LoopState) -> np.ndarray:
    """``u(k)``: the controller with each agent's 1-hop terms as the channel delivered them."""
    ch, k = run.channel, run.k
    if ch is None:
        return nominal_control(loop, run, state)
    for name, values in (("x", state.x), ("xhat", state.xhat), ("uhat", state.uhat)):
        ch.push(name, k, values)  # the implicit step may have pushed them already
    u = _control(loop, ch, k, state.x, state.xhat) if state.u is None else state.u
    ch.push("u", k, u)
    return u


def _euler(loop: ClosedLoop, run: PerturbedRun, state: LoopState, dt: float, u) -> LoopState:
    d, ch = run.disturbance_now(), run.channel
    if ch is None:
        out = euler_step(loop, run.inner, state, dt, u, disturbance=d)
    else:
        g, k = loop.gains, run.k
        xi = summed_received(ch.terms, ch.received("x", state.x, k, k), state.xhat)
        rho = summed_received(ch.terms, ch.received("u", u, k, k), state.uhat)
        xhat_dot, uhat_dot = rates_from_innovations(
            xi, rho, g.omega, g.theta, g.pi, g.G, loop.model, state.xhat, state.uhat
        )
        x_next = plant_step(loop.model, state.x, u, dt, d)
        out = LoopState(x_next, state.xhat + dt * xhat_dot, state.uhat + dt * uhat_dot)
    run.k += 1
    return out


def _implicit(loop: ClosedLoop, run: PerturbedRun, state: LoopState, dt: float, u) -> LoopState:
    d, ch = run.disturbance_now(), run.channel
    if ch is None:
        out = implicit_step(loop, run.inner, state, dt, u, disturbance=d)
    else:
        out = _implicit_channel(loop, run, state, dt, u, d)
    run.k += 1
    return out


def _implicit_channel(loop, run, state, dt, u, d) -> LoopState:
    """One implicit step through the channel, joint or per pair (module docstring)."""
    ch, k, model = run.channel, run.k, loop.model
    joint = isinstance(run.inner, _Joint)
    blocks = run.inner.blocks if joint else run.inner
    x_next = plant_step(model, state.x, u, dt, d)
    ch.push("x", k + 1, x_next)
    explicit = state.uhat if model.is_zero else model.drift(state.xhat) + state.uhat
    warm = state.warm
    solved = []
    u_next = None
    for lasso, kind in ((blocks.state, "x"), (blocks.input, "u")):
        if kind == "x":
            own, estimate = x_next, state.xhat
        else:  # u(t+h), from the new estimates and the 1-hop states received at k + 1
            ch.push("xhat", k + 1, solved[0][0])
            u_next = _control(loop, ch, k + 1, x_next, solved[0][0])
            ch.push("u", k + 1, u_next)
            own, estimate = u_next, state.uhat
        target, shift = (_joint_target if joint else _own_target)(loop, run, kind, own, dt)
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
    return LoopState(x_next, xhat_next, uhat_next, (warm_x, warm_u), bad_x + bad_u, u_next)


def _joint_target(loop, run, kind, own, dt):
    """The perfect step's target, each pair's true ``v_l(t+h)``, and the relays' shift
    ``M^{-1} delta`` (None where every relayed value is exact)."""
    shift = run.channel.relay_offsets(kind, own, run.k + 1)
    target = np.take(own, loop.structure.target, axis=0)
    return target, None if shift is None else run.inner.M.solve(shift)


def _own_target(loop, run, kind, own, dt):
    """``c_p``, the mean of what pair ``p`` received, where the true value stood; no shift."""
    ch, k, model = run.channel, run.k, loop.model
    received = ch.received(kind, own, k, k + 1)
    if kind == "x":
        # A neighbour's estimate of step k, advanced by the explicit part of its own
        # update (f(E) + A E + Uhat, all in its messages): what it will be at k + 1
        # once it agrees, so that the step's lag leaves no floor of its own.
        est, u_est = ch.estimates("x", k), ch.estimates("u", k)
        ahead = u_est if model.is_zero else model.drift(est) + u_est
        received[ch.estimate_at] += dt * ahead
    mean = summed_received(ch.terms, received, np.zeros((len(ch.terms.order), own.shape[1])))
    mean /= loop.structure.M.diagonal()[:, None]
    return mean, None


#: The methods of :data:`khop.stepping.methods.METHODS`, for perturbed loops.
PERTURBED: dict[str, Method] = {
    name: Method(name, _init(name), step, METHODS[name].description, perturbed_control)
    for name, step in (("euler", _euler), ("implicit", _implicit))
}
