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
* relayed states and inputs: ``state_delay + relay_delay`` (the relaying
  neighbour forwards what it holds of its own neighbour, one hop older
  again; two independent draws when random).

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

from khop.errors import KhopInputError
from khop.schema import CommunicationSpec, Uniform
from khop.validate import delay_steps

__all__ = ["Channel", "Delay", "Link", "Ring"]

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
        This link's own stream, so that links draw independently of each other.

    Attributes
    ----------
    held : ndarray, shape (m, N)
        What each receiver holds, after :meth:`deliver`.
    """

    def __init__(self, ring: Ring, source, delays, loss: float, noise: float, rng):
        self.ring = ring
        self.source = np.asarray(source, dtype=np.intp)
        self.delays = tuple(delays)
        self.lo = sum(d.lo for d in self.delays)
        self.hi = sum(d.hi for d in self.delays)
        self.loss, self.noise, self.rng = float(loss), float(noise), rng
        # Fixed and never lost: the message of step k - lo is always the newest.
        self.simple = all(d.fixed for d in self.delays) and self.loss == 0.0
        self.held: np.ndarray | None = None
        self.sent_at = np.zeros(len(self.source), dtype=np.int64)
        self.drawn = np.zeros((self.hi + 1, len(self.source)), dtype=np.int32)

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

    def received(self, k: int) -> np.ndarray:
        """:meth:`deliver` (the name tests and readers look for)."""
        return self.deliver(k)

    def _gathered(self, slot: np.ndarray) -> np.ndarray:
        return self._noisy(np.take(slot, self.source, axis=0))

    def _noisy(self, values: np.ndarray) -> np.ndarray:
        if self.noise > 0:
            values += self.noise * self.rng.standard_normal(values.shape)
        return values
