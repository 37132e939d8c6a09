"""One agent's view: the messages it receives and its observers' update from them alone.

The vectorised observer (:mod:`khop.observer`) computes every pair at once
from global arrays.  This module computes the same update the way one agent
would, from what it holds (its own state, input and estimates) and what its
1-hop neighbours sent it in this step, so that a per-agent runtime (one
process per agent over middleware) and the vectorised simulator share the
maths and can be tested against each other.

What a neighbour sends (the paper's Assumption 3)
-------------------------------------------------
Agent ``j`` sends to its neighbour ``i``, per step, a :class:`Message` with

* its own state and input;
* the true state and input of each of *its* neighbours ``m`` that ``i``
  estimates (``j`` is then a common neighbour of ``i`` and ``m``: one of the
  ``h = |N_i ∩ N_m|`` relays that pin ``i``'s estimate of ``m``);
* its own state and input estimates of every target that ``i`` also
  estimates.

Then agent ``i``'s innovation for target ``l`` is the paper's

    xi^i_l = sum over messages with an estimate of l:  (xhat^j_l - xhat^i_l)
           + sum over messages relaying x_l:           (x_l - xhat^i_l)
           + (x_i - xhat^i_i) if i estimates itself (the predecessor scheme),

which is row ``(i, l)`` of ``h ∘ x[target] - M E``.  The floats in the
messages are exactly what :func:`khop.compare.communication_load` counts.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from khop.design import ObserverDesign
from khop.dynamics import AgentModel
from khop.graph import PairStructure
from khop.observer import rates_from_innovations

__all__ = ["AgentObserver", "Message", "agent_observers", "messages_from"]


@dataclass(frozen=True, slots=True, eq=False)
class Message:
    """What agent ``sender`` sends its neighbour ``receiver`` in one step.

    Attributes
    ----------
    sender, receiver : int
        Agent indices.
    state, input : ndarray, shape (N,)
        The sender's own.
    relayed : dict of int to (ndarray, ndarray)
        Target ``m`` -> (``x_m``, ``u_m``), for the sender's neighbours that
        the receiver estimates.
    estimates : dict of int to (ndarray, ndarray)
        Target ``l`` -> (``xhat^sender_l``, ``uhat^sender_l``), for targets both estimate.
    """

    sender: int
    receiver: int
    state: np.ndarray
    input: np.ndarray
    relayed: dict = field(default_factory=dict)
    estimates: dict = field(default_factory=dict)

    def floats(self) -> int:
        """Number of floats on the wire: ``2N (1 + relays + estimates)``."""
        return 2 * self.state.size * (1 + len(self.relayed) + len(self.estimates))


@dataclass(frozen=True, slots=True, eq=False)
class AgentObserver:
    """Agent ``index``'s two observers: its targets, their gains and the shared model.

    Attributes
    ----------
    index : int
    targets : ndarray of int, shape (eta,)
        The agents it estimates (``K_i`` for the khop scheme), ascending.
    omega, theta, pi : ndarray, shape (eta, 1)
        The gains of each target (indexed by the estimated agent).
    G : ndarray, shape (N, N)
    model : AgentModel
    """

    index: int
    targets: np.ndarray
    omega: np.ndarray
    theta: np.ndarray
    pi: np.ndarray
    G: np.ndarray
    model: AgentModel

    def innovations(
        self,
        state: np.ndarray,
        input: np.ndarray,
        xhat: np.ndarray,
        uhat: np.ndarray,
        received: Iterable[Message],
    ) -> tuple[np.ndarray, np.ndarray]:
        """``xi^i`` and ``rho^i`` from the agent's own data and the messages it received.

        Parameters
        ----------
        state, input : ndarray, shape (N,)
            The agent's own.
        xhat, uhat : ndarray, shape (eta, N)
            Its estimates, one row per target in ``targets`` order.
        received : iterable of Message
            This step's messages addressed to it.

        Returns
        -------
        xi, rho : ndarray, shape (eta, N)
        """
        row = {int(l): r for r, l in enumerate(self.targets)}
        xi = np.zeros_like(xhat)
        rho = np.zeros_like(uhat)
        for message in received:
            for source in (message.estimates, message.relayed):
                for l, (x_l, u_l) in source.items():
                    r = row[l]
                    xi[r] += x_l - xhat[r]
                    rho[r] += u_l - uhat[r]
        own = row.get(self.index)
        if own is not None:  # the agent knows its own state exactly
            xi[own] += state - xhat[own]
            rho[own] += input - uhat[own]
        return xi, rho

    def rates(self, state, input, xhat, uhat, received) -> tuple[np.ndarray, np.ndarray]:
        """The paper's observer right-hand sides for this agent alone, shapes (eta, N)."""
        xi, rho = self.innovations(state, input, xhat, uhat, received)
        return rates_from_innovations(
            xi, rho, self.omega, self.theta, self.pi, self.G, self.model, xhat, uhat
        )


def agent_observers(
    structure: PairStructure, design: ObserverDesign, model: AgentModel
) -> list[AgentObserver]:
    """Every agent's observer, in agent order."""
    out = []
    for i in range(structure.network.n):
        targets = structure.estimated_by(i)
        out.append(
            AgentObserver(
                index=i,
                targets=targets,
                omega=design.omega[targets][:, None],
                theta=design.theta[targets][:, None],
                pi=design.pi[targets][:, None],
                G=design.G,
                model=model,
            )
        )
    return out


def messages_from(
    structure: PairStructure,
    sender: int,
    x: np.ndarray,
    u: np.ndarray,
    xhat: np.ndarray,
    uhat: np.ndarray,
) -> list[Message]:
    """The messages agent ``sender`` sends to each neighbour this step.

    Only rows the sender itself holds are read: ``x[sender]``, ``u[sender]``,
    its neighbours' true states (which it senses or receives), and its own
    estimates (pair rows with estimator ``sender``).

    Parameters
    ----------
    structure : PairStructure
    sender : int
    x, u : ndarray, shape (n, N)
    xhat, uhat : ndarray, shape (n_pairs, N)

    Returns
    -------
    list of Message
        One per neighbour, ascending.
    """
    network = structure.network
    neighbours = network.neighbors(sender)
    own_targets = set(structure.estimated_by(sender).tolist())
    out = []
    for receiver in neighbours:
        wanted = structure.estimated_by(receiver).tolist()
        relayed = {}
        if structure.scheme == "khop":
            for m in neighbours:
                if m != receiver and m in wanted:
                    relayed[int(m)] = (x[m], u[m])
        estimates = {}
        for l in wanted:
            if l in own_targets:
                p = structure.pair_index(sender, l)
                estimates[int(l)] = (xhat[p], uhat[p])
        out.append(Message(sender, int(receiver), x[sender], u[sender], relayed, estimates))
    return out
