"""Stepping an imperfect world: a modelled channel and disturbances on the plants.

A loop with ``[communication]`` other than perfect, or with ``[agents]
disturbance``, is stepped by the methods here instead of those of
:mod:`khop.methods`; a perfect loop never comes here, so its floats are
today's, bit for bit.  Per step ``k``:

1. :func:`perturbed_control` hands the channel this step's states and
   estimates, then computes ``u(k)`` with each agent's 1-hop terms as it
   received them (``state_delay``), and hands the channel ``u(k)``;
2. the step builds each innovation from the received values
   (:func:`khop.observer.summed_received`, the same rank-by-rank sum) and
   moves the plant with ``d(k)`` added.

Euler is the paper's update with received values in place of the true
ones (numpy only: the fused kernel reads true values).  The implicit method
with a channel cannot solve all agents' problems together, as it does with
a perfect one: with messages from the past no agent knows its neighbours'
next estimates.  So each agent solves its own: per pair, the innovation is
``xi_p = n_p (c_p - E+_p)`` with ``c_p`` the mean of what it received, and
backward Euler on the sign terms is the problem of :mod:`khop.implicit` with
``M`` replaced by ``diag(n_p)`` and the true value by ``c_p``
(docs/robustness.md).  Without a channel (a disturbance only), both methods
are those of :mod:`khop.methods`, the plant taking ``d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.channel import Channel, Link, Ring
from khop.errors import KhopInputError
from khop.implicit import BlockLassoSet, Pieces
from khop.methods import (
    METHODS,
    ClosedLoop,
    LoopState,
    Method,
    euler_step,
    implicit_step,
    plant_step,
)
from khop.observer import rates_from_innovations, summed_received

__all__ = ["PERTURBED", "ChannelRuntime", "PerturbedRun", "perturbed_control", "require_ideal"]


def require_ideal(system, what: str) -> None:
    """Refuse a modelled channel or disturbance for an engine (``what``) that runs the
    paper's perfect world only: the MPI, agents and deploy engines."""
    if system.loop.perturbed:
        raise KhopInputError(
            f"{system.scenario.source}: {what} runs the paper's perfect channel and exact "
            "plants; [communication] and [agents] disturbance are modelled by the local "
            "engine (khop run without --engine or --ranks)"
        )


class ChannelRuntime:
    """The rings and links of one run's channel (:mod:`khop.channel`), laid out on the terms.

    Every term of a pair's innovation (:class:`khop.pairs.InnovationTerms`)
    is a message: a neighbour's estimate (``estimate_delay``), a relayed
    true value (``state_delay + relay_delay``, noisy for states), or, for
    the predecessor scheme, the agent's own value (no channel).  The
    controller's 1-hop terms are messages too (``state_delay``).

    Parameters
    ----------
    loop : ClosedLoop
    channel : Channel
    """

    def __init__(self, loop: ClosedLoop, channel: Channel):
        st = loop.structure
        terms, n_pairs = st.terms, st.n_pairs
        source = terms.source.astype(np.intp)
        # The pair each term belongs to: rank r's terms are the first counts[r] pairs of order.
        pair = np.concatenate([terms.order[:c] for c in terms.counts.tolist()] or [[]])
        pair = pair.astype(np.intp)
        relayed = source >= n_pairs
        own = relayed & (st.estimator[pair] == st.target[pair])
        self.estimate_at = np.flatnonzero(~relayed)
        self.relay_at = np.flatnonzero(relayed & ~own)
        self.own_at = np.flatnonzero(own)
        self.own_source = source[self.own_at] - n_pairs
        self.terms = terms
        self.n_terms = len(source)
        neighbours = sp.csr_array(loop.controller.true_part)
        relay, est, state = (channel.state, channel.relay), (channel.estimate,), (channel.state,)
        longest_x = max(sum(d.hi for d in relay), channel.state.hi)
        self.rings = {
            "x": Ring(longest_x + 1),
            "u": Ring(sum(d.hi for d in relay) + 1),
            "xhat": Ring(channel.estimate.hi + 1),
            "uhat": Ring(channel.estimate.hi + 1),
        }
        streams = np.random.SeedSequence(channel.seed).spawn(5)
        rings, loss = self.rings, channel.loss

        def link(ring, rows, delays, noise, stream):
            return Link(rings[ring], rows, delays, loss, noise, np.random.default_rng(stream))

        rel_rows, est_rows = source[self.relay_at] - n_pairs, source[self.estimate_at]
        self.links = {
            "relayed x": link("x", rel_rows, relay, channel.noise, streams[0]),
            "estimates x": link("xhat", est_rows, est, 0.0, streams[1]),
            "neighbours": link("x", neighbours.indices, state, 0.0, streams[2]),
            "relayed u": link("u", rel_rows, relay, 0.0, streams[3]),
            "estimates u": link("uhat", est_rows, est, 0.0, streams[4]),
        }
        # Term r carries row order[r] of [estimates held; relays held; own values].
        self.order = np.empty(self.n_terms, dtype=np.intp)
        parts = (self.estimate_at, self.relay_at, self.own_at)
        starts = np.cumsum([0] + [len(at) for at in parts])
        for at, first in zip(parts, starts[:-1], strict=True):
            self.order[at] = first + np.arange(len(at))
        # Fixed delays, no loss, no noise, and not both relays and own terms (the
        # schemes have one or the other): whole delayed arrays, one gather, as the
        # perfect channel does.
        self.whole = {
            kind: self.links[f"relayed {kind}"].simple
            and self.links[f"estimates {kind}"].simple
            and self.links[f"relayed {kind}"].noise == 0
            and not (self.relay_at.size and self.own_at.size)
            for kind in ("x", "u")
        }
        self.source = source
        self.neighbours = neighbours
        nnz = len(neighbours.indices)
        # Sums each agent's received neighbour states in the order C_true @ x adds them.
        self.gather = sp.csr_array(
            (np.ones(nnz), np.arange(nnz), neighbours.indptr), shape=(neighbours.shape[0], nnz)
        )

    def push_states(self, k: int, x, xhat, uhat) -> None:
        """Send this step's states and estimates (step ``k``, in order from 0)."""
        for name, values in (("x", x), ("xhat", xhat), ("uhat", uhat)):
            self.rings[name].push(k, values)
        for name in ("relayed x", "estimates x", "neighbours", "estimates u"):
            self.links[name].send(k)

    def push_inputs(self, k: int, u) -> None:
        """Send this step's inputs (after :meth:`push_states`)."""
        self.rings["u"].push(k, u)
        self.links["relayed u"].send(k)

    def neighbour_states(self, k: int) -> np.ndarray:
        """``C_true y``: each agent's sum of its received 1-hop states, (n, N)."""
        link = self.links["neighbours"]
        if link.simple:
            return self.neighbours @ link.slot(k)
        return self.gather @ link.deliver(k)

    def received(self, k: int, kind: str, own: np.ndarray) -> np.ndarray:
        """What every term carries at step ``k``, shape (n_terms, N), in the terms' order.

        ``kind`` is ``"x"`` (states) or ``"u"`` (inputs); ``own`` the agents'
        own values, for the predecessor's self terms.  A fresh array (the
        caller may overwrite it).
        """
        estimates, relayed = self.links[f"estimates {kind}"], self.links[f"relayed {kind}"]
        if self.whole[kind]:
            truth = own if self.own_at.size else relayed.slot(k)
            return np.take(np.concatenate([estimates.slot(k), truth]), self.source, axis=0)
        held = [estimates.deliver(k), relayed.deliver(k), np.take(own, self.own_source, axis=0)]
        return np.take(np.concatenate(held), self.order, axis=0)


@dataclass(eq=False)
class PerturbedRun:
    """A perturbed run's state beside the loop's: the method's own, the channel, the clock.

    Attributes
    ----------
    inner : object
        What the method's ``init`` built (the fused kernel, the implicit
        problems), or the decoupled implicit problems with a channel.
    channel : ChannelRuntime or None
    disturbance : callable or None
        ``d(k, t)``, shape (n, N) (:meth:`khop.disturbance.Disturbances.runtime`).
    dt : float
    k : int
        The step about to be taken.
    """

    inner: object
    channel: ChannelRuntime | None
    disturbance: object
    dt: float
    k: int = 0

    def push(self) -> np.ndarray | None:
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


def _init(name: str):
    def init(loop: ClosedLoop, dt: float) -> PerturbedRun:
        channel = None
        if loop.communication is not None:
            channel = ChannelRuntime(loop, Channel.from_spec(loop.communication, dt))
        if channel is None:
            inner = METHODS[name].init(loop, dt)
        elif name == "implicit":
            inner = _decoupled_blocks(loop, dt)
        else:
            inner = None
        disturbance = None if loop.disturbance is None else loop.disturbance.runtime()
        return PerturbedRun(inner, channel, disturbance, dt)

    return init


def _decoupled_blocks(loop: ClosedLoop, dt: float) -> tuple[BlockLassoSet, BlockLassoSet]:
    """Both observers' per-pair problems, ``Q = (n_p G)^{-1} + h omega I`` (state)."""
    st, g = loop.structure, loop.gains
    count = st.M.diagonal()
    alone = _Decoupled(sp.csr_array(sp.diags_array(count)), st.target, st.n_pairs)
    omega, theta, pi = g.by_target(st)
    pieces = Pieces.of(alone)
    dim = loop.model.dim
    return (
        BlockLassoSet.build(alone, dim, g.G, dt * omega, dt * theta, pieces),
        BlockLassoSet.build(alone, dim, None, np.zeros(len(omega)), dt * pi, pieces),
    )


def perturbed_control(loop: ClosedLoop, run: PerturbedRun, state: LoopState) -> np.ndarray:
    """``u(k)``: the controller with each agent's 1-hop terms as the channel delivered them."""
    ch = run.channel
    if ch is None:
        return loop.input(state.x, state.xhat) if state.u is None else state.u
    ch.push_states(run.k, state.x, state.xhat, state.uhat)
    if loop.centralised:
        u = loop.controller.centralised_input(state.x)
    else:
        u = loop.controller.input_received(ch.neighbour_states(run.k), state.x, state.xhat)
    ch.push_inputs(run.k, u)
    return u


def _euler(loop: ClosedLoop, run: PerturbedRun, state: LoopState, dt: float, u) -> LoopState:
    d, ch = run.push(), run.channel
    if ch is None:
        out = euler_step(loop, run.inner, state, dt, u, disturbance=d)
    else:
        g, k = loop.gains, run.k
        xi = summed_received(ch.terms, ch.received(k, "x", state.x), state.xhat)
        rho = summed_received(ch.terms, ch.received(k, "u", u), state.uhat)
        xhat_dot, uhat_dot = rates_from_innovations(
            xi, rho, g.omega, g.theta, g.pi, g.G, loop.model, state.xhat, state.uhat
        )
        x_next = plant_step(loop.model, state.x, u, dt, d)
        out = LoopState(x_next, state.xhat + dt * xhat_dot, state.uhat + dt * uhat_dot)
    run.k += 1
    return out


def _implicit(loop: ClosedLoop, run: PerturbedRun, state: LoopState, dt: float, u) -> LoopState:
    d, ch = run.push(), run.channel
    if ch is None:
        out = implicit_step(loop, run.inner, state, dt, u, disturbance=d)
        run.k += 1
        return out
    model, k = loop.model, run.k
    state_blocks, input_blocks = run.inner
    count = loop.structure.M.diagonal()[:, None]
    x_next = plant_step(model, state.x, u, dt, d)
    explicit = state.uhat if model.is_zero else model.drift(state.xhat) + state.uhat
    warm = state.warm
    solved = []
    for blocks, kind, own, estimate, rate in (
        (state_blocks, "x", x_next, state.xhat, explicit),
        (input_blocks, "u", u, state.uhat, None),
    ):
        # c_p, the mean of what pair p received, stands where the true value stood.
        mean = summed_received(ch.terms, ch.received(k, kind, own), np.zeros_like(estimate))
        mean /= count
        r = mean - estimate if rate is None else mean - estimate - dt * rate
        r = r.ravel()
        start = blocks.cold_start(r) if warm is None else warm[len(solved)]
        err, start, bad = blocks.step(r, start)
        solved.append((mean if err is None else mean - err.reshape(mean.shape), start, bad))
    (xhat_next, warm_x, bad_x), (uhat_next, warm_u, bad_u) = solved
    run.k += 1
    return LoopState(x_next, xhat_next, uhat_next, (warm_x, warm_u), bad_x + bad_u)


#: The methods of :data:`khop.methods.METHODS`, for perturbed loops.
PERTURBED: dict[str, Method] = {
    name: Method(name, _init(name), step, METHODS[name].description, perturbed_control)
    for name, step in (("euler", _euler), ("implicit", _implicit))
}
