"""The channel between neighbours: delayed, lost and noisy messages, by ring buffers.

The paper assumes a perfect channel (its Assumption 3: every agent has, at
every instant, its neighbours' states and inputs and can pass them on).
``[communication]`` relaxes it.  Every value an agent receives is a
*message*: a neighbour's estimate ``xhat^j_l`` or ``uhat^j_l``, a relayed
true state or input ``x_l``, ``u_l`` (the 2-hop propagation), or a
neighbour's own state ``x_j`` (the controller's 1-hop terms).  Each kind
has its delay in whole steps, fixed or drawn per message from
``{uniform = [lo, hi]}``:

* estimates: ``estimate_delay``;
* neighbours' own states: ``state_delay``;
* relayed states and inputs: ``state_delay + relay_delay`` (the first hop
  as any neighbour's value, the second adding the relay's delay; two
  independent draws when random, one loss for the pair of hops).

A message is lost with probability ``loss``; relayed true states carry
Gaussian noise of standard deviation ``noise``, drawn once per message.  A
receiver uses the newest message that has arrived: the one sent at the
latest step ``s`` with ``s + delay_s <= k``, or, when none of those it could
have in the window has arrived, the value it held before.  Before ``t = 0``
the history is constant: every receiver starts holding the values of step 0.

Everything is vectorised over messages: each kind of value keeps a ring
buffer of its last ``hi + 1`` steps (:class:`Ring`), and each kind of
message (:class:`Link`) gathers from it.  A fixed delay without loss is a
single gather from the ring; random delays and loss keep per message the
value held and the step it was sent at, and the delays drawn for the
messages of the last ``hi + 1`` steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.control.observer import summed_received
from khop.errors import KhopInputError
from khop.scenario.checks import delay_steps
from khop.scenario.schema import CommunicationSpec, Uniform

__all__ = ["Channel", "ChannelRuntime", "Delay", "Link", "Ring"]

#: The delay recorded for a lost message: it never arrives.
_NEVER = np.iinfo(np.int32).max


@dataclass(frozen=True, slots=True)
class Delay:
    """A delay in whole steps: ``lo`` to ``hi`` (uniform, per message), or fixed at ``lo == hi``."""

    lo: int
    hi: int

    @classmethod
    def of(cls, value: float | Uniform, dt: float, where: str) -> Delay:
        """Steps of a ``[communication]`` delay (seconds, or ``{uniform = [lo, hi]}``)."""
        ends = value.uniform if isinstance(value, Uniform) else (value, value)
        steps = [delay_steps(end, dt) for end in ends]
        if any(s is None or s < 0 for s in steps):
            raise KhopInputError(
                f"[communication] {where} = {value!r} is not a whole number of steps "
                f"dt = {dt:g} at or above 0"
            )
        return cls(int(steps[0]), int(steps[1]))

    @property
    def fixed(self) -> bool:
        """Whether every message has the same delay."""
        return self.lo == self.hi


@dataclass(frozen=True, slots=True)
class Channel:
    """``[communication]`` in steps of one run.

    Attributes
    ----------
    relay, estimate, state : Delay
        ``relay`` is what the relay hop adds: a relayed value is ``state``
        plus ``relay`` steps old.
    loss : float
        Probability that a message is lost.
    noise : float
        Standard deviation of the noise on relayed true states.
    seed : int
    """

    relay: Delay
    estimate: Delay
    state: Delay
    loss: float
    noise: float
    seed: int

    @classmethod
    def from_spec(cls, spec: CommunicationSpec, dt: float) -> Channel:
        """The channel of ``spec`` for steps of ``dt`` (each delay a whole number of them)."""
        return cls(
            relay=Delay.of(spec.relay_delay, dt, "relay_delay"),
            estimate=Delay.of(spec.estimate_delay, dt, "estimate_delay"),
            state=Delay.of(spec.state_delay, dt, "state_delay"),
            loss=float(spec.loss),
            noise=float(spec.noise),
            seed=int(spec.seed),
        )


class Ring:
    """The last ``length`` steps of one kind of value (states, inputs, estimates).

    Parameters
    ----------
    length : int
        Steps kept: ``1 +`` the longest delay of any link reading it.
    """

    def __init__(self, length: int):
        self.length = max(1, int(length))
        self.values: np.ndarray | None = None  # shape (length, rows, N), at the first push

    def push(self, k: int, values: np.ndarray) -> None:
        """Keep the values of step ``k`` (``k = 0, 1, ...`` in order), shape (rows, N).

        Step 0 fills every slot: the history before ``t = 0`` is constant.
        """
        if self.values is None or k == 0:
            self.values = np.repeat(values[None], self.length, axis=0)
        else:
            self.values[k % self.length] = values


class Link:
    """One kind of message: ``m`` receivers' values gathered from a :class:`Ring`.

    Parameters
    ----------
    ring : Ring
    source : ndarray of int, shape (m,)
        The ring row each message carries.
    delays : tuple of Delay
        Summed per message (one draw each): ``(state, relay)`` for relays.
    loss, noise : float
    rng : numpy.random.Generator
        This link's own stream for delays and losses, so that links draw
        independently of each other.
    noise_rng : numpy.random.Generator, optional
        The noise's own stream (needed with ``noise > 0``), so that turning
        noise on changes no delay and no loss.

    Attributes
    ----------
    held : ndarray, shape (m, N)
        What each receiver holds, after :meth:`deliver`.
    """

    def __init__(self, ring: Ring, source, delays, loss: float, noise: float, rng, noise_rng=None):
        self.ring = ring
        self.source = np.asarray(source, dtype=np.intp)
        self.delays = tuple(delays)
        self.lo = sum(d.lo for d in self.delays)
        self.hi = sum(d.hi for d in self.delays)
        self.loss, self.noise, self.rng, self.noise_rng = float(loss), float(noise), rng, noise_rng
        # Fixed and never lost: the message of step k - lo is always the newest.
        self.simple = all(d.fixed for d in self.delays) and self.loss == 0.0
        self.held: np.ndarray | None = None
        # The delays drawn for the messages of the last hi + 1 steps, and the step each
        # held value was sent at: only where a message may be late or lost.
        m = len(self.source)
        self.drawn = None if self.simple else np.zeros((self.hi + 1, m), dtype=np.int32)
        self.sent_at = None if self.simple else np.zeros(m, dtype=np.int64)

    def send(self, k: int) -> None:
        """Draw the delay (or loss) of each message sent at step ``k``, after the ring's push."""
        if k == 0:  # every receiver starts with the values of step 0
            self.held = self._gathered(self.slot(0))
        if self.simple:
            return
        m = len(self.source)
        delay = np.zeros(m, dtype=np.int32)
        for d in self.delays:
            delay += d.lo if d.fixed else self.rng.integers(d.lo, d.hi + 1, m, dtype=np.int32)
        if self.loss > 0:
            delay[self.rng.random(m) < self.loss] = _NEVER
        self.drawn[k % (self.hi + 1)] = delay

    def slot(self, k: int) -> np.ndarray:
        """The ring's values of step ``k - lo`` (step 0 before it), shape (rows, N), read-only:
        what a fixed link delivers at step ``k``, before the gather by ``source``."""
        return self.ring.values[max(k - self.lo, 0) % self.ring.length]

    def deliver(self, k: int) -> np.ndarray:
        """Update :attr:`held` for step ``k`` and return it (read-only); once per step,
        after :meth:`send`."""
        if self.simple:
            if k > 0:
                self.held = self._gathered(self.slot(k))
            return self.held
        if self.lo == self.hi:  # fixed but lossy: the message of k - lo, unless it was lost
            if k >= self.lo:
                arrived = self.drawn[(k - self.lo) % (self.hi + 1)] != _NEVER
                np.copyto(self.held, self._gathered(self.slot(k)), where=arrived[:, None])
            return self.held
        newest = np.full(len(self.source), -1, dtype=np.int64)
        for age in range(self.lo, min(self.hi, k) + 1):  # newest first
            s = k - age
            arrived = (self.drawn[s % (self.hi + 1)] <= age) & (newest < 0)
            newest[arrived] = s
        fresh = newest > self.sent_at
        if fresh.any():
            which = np.flatnonzero(fresh)
            sent = newest[which] % self.ring.length
            values = self.ring.values[sent, self.source[which]]
            self.held[which] = self._noisy(values)
            self.sent_at[which] = newest[which]
        return self.held

    def _gathered(self, slot: np.ndarray) -> np.ndarray:
        return self._noisy(np.take(slot, self.source, axis=0))

    def _noisy(self, values: np.ndarray) -> np.ndarray:
        if self.noise > 0:
            values += self.noise * self.noise_rng.standard_normal(values.shape)
        return values


class ChannelRuntime:
    """One run's rings and links, laid out on the innovation terms and the controller.

    Every term of a pair's innovation (:class:`khop.network.pairs.InnovationTerms`)
    is a message: a neighbour's estimate (``estimate_delay``), a relayed
    true value (``state_delay + relay_delay``, noisy for states), or, for
    the predecessor scheme, the agent's own value (no channel).  The
    controller's 1-hop terms are messages too (``state_delay``).

    Values are handed in with :meth:`push` (once per kind and step, in
    order: a second push of the same step is ignored, so that a step may
    hand in the next step's states before the loop does) and read with
    :meth:`received` and :meth:`neighbour_states`.

    Parameters
    ----------
    structure : PairStructure
    controller : TaskController
    channel : Channel
    """

    #: Which links read which ring.
    READERS = {
        "x": ("relayed x", "neighbours"),
        "xhat": ("estimates x",),
        "u": ("relayed u",),
        "uhat": ("estimates u",),
    }

    def __init__(self, structure, controller, channel: Channel):
        st = structure
        terms, n_pairs = st.terms, st.n_pairs
        source = terms.source.astype(np.intp)
        # The pair each term belongs to: rank r's terms are the first counts[r] pairs of order.
        pair = np.concatenate([terms.order[:c] for c in terms.counts.tolist()] or [[]])
        pair = pair.astype(np.intp)
        relayed = source >= n_pairs
        own = relayed & (st.estimator[pair] == st.target[pair])
        self.estimate_at = np.flatnonzero(~relayed)
        # Whose estimate each estimate term carries (a pair's target): its model advances it.
        self.estimate_targets = st.target[source[self.estimate_at]]
        self.estimate_models = None  # khop.control.team.RowModels, set by the first use
        self.relay_at = np.flatnonzero(relayed & ~own)
        self.own_at = np.flatnonzero(own)
        self.own_source = source[self.own_at] - n_pairs
        self.relay_source = source[self.relay_at] - n_pairs
        self.terms, self.source, self.n_terms = terms, source, len(source)
        self.channel = channel
        neighbours = sp.csr_array(controller.true_part)
        self.neighbours = neighbours
        relay, est, state = (channel.state, channel.relay), (channel.estimate,), (channel.state,)
        relay_hi = sum(d.hi for d in relay)
        self.rings = {
            "x": Ring(max(relay_hi, channel.state.hi) + 1),
            "u": Ring(relay_hi + 1),
            "xhat": Ring(channel.estimate.hi + 1),
            "uhat": Ring(channel.estimate.hi + 1),
        }
        self.pushed = dict.fromkeys(self.rings, -1)
        # One stream per link for delays and losses, and one for the noise.
        streams = [np.random.default_rng(s) for s in np.random.SeedSequence(channel.seed).spawn(6)]
        rings, loss = self.rings, channel.loss

        def link(ring, rows, delays, noise, stream):
            return Link(rings[ring], rows, delays, loss, noise, stream, streams[5])

        est_rows = source[self.estimate_at]
        self.links = {
            "relayed x": link("x", self.relay_source, relay, channel.noise, streams[0]),
            "estimates x": link("xhat", est_rows, est, 0.0, streams[1]),
            "neighbours": link("x", neighbours.indices, state, 0.0, streams[2]),
            "relayed u": link("u", self.relay_source, relay, 0.0, streams[3]),
            "estimates u": link("uhat", est_rows, est, 0.0, streams[4]),
        }
        self.delivered = dict.fromkeys(self.links, -1)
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

    @property
    def exact_estimates(self) -> bool:
        """Whether every estimate arrives at once and is never lost (only relays are perturbed)."""
        return self.channel.estimate == Delay(0, 0) and self.channel.loss == 0.0

    def push(self, name: str, k: int, values: np.ndarray) -> None:
        """Hand in the values of step ``k`` of one kind (``"x"``, ``"u"``, ``"xhat"``,
        ``"uhat"``), shape (rows, N); steps in order, a repeated step ignored."""
        if self.pushed[name] >= k:
            return
        self.rings[name].push(k, values)
        self.pushed[name] = k
        for reader in self.READERS[name]:
            self.links[reader].send(k)

    def _deliver(self, name: str, k: int) -> np.ndarray:
        link = self.links[name]
        if self.delivered[name] != k:
            link.deliver(k)
            self.delivered[name] = k
        return link.held

    def neighbour_states(self, k: int) -> np.ndarray:
        """The 1-hop task partners' states as received at step ``k``, shape (nnz(C_true), N):
        one row per entry of ``C_true`` in its storage order, as
        :meth:`~khop.control.controllers.TaskController.input_received` reads them."""
        link = self.links["neighbours"]
        if link.simple:
            return np.take(link.slot(k), self.neighbours.indices, axis=0)
        return self._deliver("neighbours", k)

    def received(self, kind: str, own: np.ndarray, estimates_at: int, relays_at: int):
        """What every term carries, shape (n_terms, N), in the terms' order (a fresh array).

        ``kind`` is ``"x"`` (states) or ``"u"`` (inputs); estimates as received
        at step ``estimates_at``, relays at step ``relays_at``; ``own`` the
        agents' own values, for the predecessor's self terms.
        """
        estimates, relayed = self.links[f"estimates {kind}"], self.links[f"relayed {kind}"]
        if self.whole[kind]:
            truth = own if self.own_at.size else relayed.slot(relays_at)
            stacked = np.concatenate([estimates.slot(estimates_at), truth])
            return np.take(stacked, self.source, axis=0)
        held = [
            self._deliver(f"estimates {kind}", estimates_at),
            self._deliver(f"relayed {kind}", relays_at),
            np.take(own, self.own_source, axis=0),
        ]
        return np.take(np.concatenate(held), self.order, axis=0)

    def estimates(self, kind: str, k: int) -> np.ndarray:
        """The estimates the estimate terms carry at step ``k``, shape (n_estimate_terms, N),
        in the order of ``estimate_at``; read-only."""
        return self._deliver(f"estimates {kind}", k)

    def relay_offsets(self, kind: str, truth: np.ndarray, k: int) -> np.ndarray | None:
        """``delta_p = sum over p's relays (received - true)``, (n_pairs, N), at step ``k``;
        None where every relayed value is exact (the implicit step's shift)."""
        values = self._deliver(f"relayed {kind}", k)
        off = np.zeros((self.n_terms, truth.shape[1]))
        off[self.relay_at] = values - np.take(truth, self.relay_source, axis=0)
        if not off.any():
            return None
        zeros = np.zeros((len(self.terms.order), truth.shape[1]))
        return summed_received(self.terms, off, zeros)
