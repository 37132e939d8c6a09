"""One agent's view: the messages it receives and its observers' update from them alone.

The vectorised observer (:mod:`khop.control.observer`) computes every pair at once
from global arrays.  This module computes the same update the way one agent
would, from what it holds (its own state, input and estimates) and what its
1-hop neighbours sent it in this step, so that a per-agent runtime (one
process per agent over middleware) and the vectorised simulator share the
maths and can be tested against each other.  The agent's task law, from its
1-hop partners' states and its own estimates, is
:func:`khop.control.controllers.agent_input`, the same floats as its row of
the vectorised law.

Communication accounting
------------------------
Per step, agent ``i`` sends to each communication neighbour ``j`` (``N``
state and ``m`` input floats per item; ``m = N`` without an input matrix):

* its own state and input: ``N + m`` floats;
* (k-hop scheme only) the true state and input of each of its neighbours
  ``m' != j`` that ``j`` estimates: ``N + m`` each.  This is the relay of the
  paper's Assumption 3: ``i`` is a common neighbour of ``j`` and ``m``, one of
  the ``h_j[m] = |N_j ∩ N_m|`` that pin ``j``'s estimate of ``m``;
* its own state and input estimates of every target ``l`` that ``j`` also
  estimates: ``N + m`` each (the off-diagonal couplings of ``M_l``).

The predecessor follows the same rule on its own estimator sets (balls of
radius k).  Only the target is pinned, by itself, so nothing is relayed.
Its ball contains the target, so the target keeps an estimate of itself,
and its neighbours' observers couple to that estimate through ``M_l^pre``.
The target therefore sends that estimate as well as its true state.  The
centralised reference has no observer: each agent receives the true state
(``N`` floats) of each task neighbour over a direct link, not over the
communication graph.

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
messages are exactly what :func:`communication_load` counts.

The agent adds one difference per message, messages in ascending sender
order, its own term last: the order of :class:`khop.network.graph.InnovationTerms`,
which the vectorised observer follows, so the two agree bit for bit (and each
difference is exactly ``+0.0`` when the estimates agree with the truth).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from khop.control.design import ObserverDesign
from khop.control.observer import rates_from_innovations
from khop.control.team import RowModels, Team
from khop.network.graph import PairStructure

__all__ = [
    "COMMUNICATION_RULE",
    "AgentObserver",
    "CommunicationLoad",
    "Message",
    "agent_observer",
    "agent_observers",
    "communication_load",
    "messages_from",
]

#: One sentence per accounting rule, stored in ``compare.json`` beside the counts.
COMMUNICATION_RULE = (
    "per step, agent i sends to each neighbour j: its own state and input (N + m floats, "
    "N states and m inputs); (khop only) the true state and input of each neighbour "
    "m' != j of i that j estimates (N + m each, the relay of Assumption 3); its state and "
    "input estimates of every target that j also estimates (N + m each). Predecessor: the "
    "same rule on its ball-shaped "
    "estimator sets, so no relays, and each target also sends its estimate of itself. "
    "Centralised: each agent receives the true state (N floats) of each task neighbour "
    "over a direct link."
)


@dataclass(frozen=True, slots=True, eq=False)
class Message:
    """What agent ``sender`` sends its neighbour ``receiver`` in one step.

    Attributes
    ----------
    sender, receiver : int
        Agent indices.
    state : ndarray, shape (N,)
    input : ndarray, shape (m,)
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
        """Number of floats on the wire: ``(N + m) (1 + relays + estimates)``."""
        return (self.state.size + self.input.size) * (1 + len(self.relayed) + len(self.estimates))


@dataclass(frozen=True, slots=True, eq=False)
class AgentObserver:
    """Agent ``index``'s two observers: its targets, their gains and their models.

    Attributes
    ----------
    index : int
    targets : ndarray of int, shape (eta,)
        The agents it estimates (``K_i`` for the khop scheme), ascending.
    omega, theta, pi : ndarray, shape (eta, 1)
        The gains of each target (indexed by the estimated agent).
    G : ndarray, shape (N, N)
    models : RowModels
        Each target's own model, in ``targets`` order.
    """

    index: int
    targets: np.ndarray
    omega: np.ndarray
    theta: np.ndarray
    pi: np.ndarray
    G: np.ndarray
    models: RowModels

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
        state : ndarray, shape (N,)
        input : ndarray, shape (m,)
            The agent's own.
        xhat : ndarray, shape (eta, N)
        uhat : ndarray, shape (eta, m)
            Its estimates, one row per target in ``targets`` order.
        received : iterable of Message
            This step's messages addressed to it.

        Returns
        -------
        xi : ndarray, shape (eta, N)
        rho : ndarray, shape (eta, m)
        """
        row = {int(l): r for r, l in enumerate(self.targets)}
        xi = np.zeros_like(xhat)
        rho = np.zeros_like(uhat)
        # Sender order, then the own term: the summation order of the vectorised
        # observer, so that the floats agree exactly (a neighbour sends each
        # target at most once, as an estimate or as a relay).
        for message in sorted(received, key=lambda m: m.sender):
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
        """The paper's observer right-hand sides for this agent alone, shapes (eta, N) and
        (eta, m)."""
        xi, rho = self.innovations(state, input, xhat, uhat, received)
        return rates_from_innovations(
            xi, rho, self.omega, self.theta, self.pi, self.G, self.models, xhat, uhat
        )


def agent_observers(
    structure: PairStructure, design: ObserverDesign, team: Team
) -> list[AgentObserver]:
    """Every agent's observer, in agent order."""
    return [
        agent_observer(i, structure.targets_of(i), design, team)
        for i in range(structure.network.n)
    ]


def agent_observer(
    index: int, targets: np.ndarray, design: ObserverDesign, team: Team
) -> AgentObserver:
    """Agent ``index``'s observer for its ``targets`` (ascending), gains from ``design``."""
    return AgentObserver(
        index=index,
        targets=targets,
        omega=design.omega[targets][:, None],
        theta=design.theta[targets][:, None],
        pi=design.pi[targets][:, None],
        G=design.G,
        models=team.rows(targets),
    )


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
    x : ndarray, shape (n, N)
    u : ndarray, shape (n, m)
    xhat : ndarray, shape (n_pairs, N)
    uhat : ndarray, shape (n_pairs, m)

    Returns
    -------
    list of Message
        One per neighbour, ascending.
    """
    network = structure.network
    neighbours = network.neighbors(sender)
    own_targets = set(structure.targets_of(sender).tolist())
    out = []
    for receiver in neighbours:
        wanted = structure.targets_of(receiver).tolist()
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


# --------------------------------------------------------------- accounting
@dataclass(frozen=True, slots=True, eq=False)
class CommunicationLoad:
    """What the agents store and send per step under one observer scheme.

    Directed links ``i -> j`` are listed once per direction.

    Attributes
    ----------
    dim : int
        State dimension ``N``.
    input_dim : int
        Input dimension ``m``.
    sender, receiver : ndarray of int, shape (n_links,)
        Agent indices of each directed link.
    relayed : ndarray of int, shape (n_links,)
        Neighbour states (and inputs) ``i`` relays to ``j``.
    shared_estimates : ndarray of int, shape (n_links,)
        Targets whose estimates ``i`` sends to ``j``.
    estimates_stored : ndarray of int, shape (n,)
        State estimates each agent keeps (its pairs as estimator).
    """

    dim: int
    input_dim: int
    sender: np.ndarray
    receiver: np.ndarray
    relayed: np.ndarray
    shared_estimates: np.ndarray
    estimates_stored: np.ndarray

    @property
    def floats(self) -> np.ndarray:
        """Floats sent per step on each directed link, shape (n_links,)."""
        return (self.dim + self.input_dim) * (1 + self.relayed + self.shared_estimates)

    def floats_sent(self) -> np.ndarray:
        """Floats each agent sends per step to all its neighbours, shape (n,)."""
        n = len(self.estimates_stored)
        return np.bincount(self.sender, weights=self.floats, minlength=n).astype(int)

    @property
    def floats_total(self) -> int:
        """Floats all agents send per step."""
        return int(self.floats.sum())

    @property
    def estimates_total(self) -> int:
        """State estimates stored by all agents (the number of pairs)."""
        return int(self.estimates_stored.sum())


def communication_load(
    structure: PairStructure, dim: int, input_dim: int | None = None
) -> CommunicationLoad:
    """Count stored estimates and per-step floats for a pair structure.

    Parameters
    ----------
    structure : PairStructure
        The ``"khop"`` or ``"predecessor"`` pair structure.
    dim : int
        State dimension ``N``.
    input_dim : int, optional
        Input dimension ``m`` (default ``N``, the paper's ``B = I``).

    Returns
    -------
    CommunicationLoad
        Under the rule in this module's docstring.
    """
    n = structure.network.n
    adj = structure.network.adjacency.toarray() > 0
    est = np.zeros((n, n), dtype=bool)  # est[i, l]: i estimates l
    est[structure.estimator, structure.target] = True
    sender, receiver = np.nonzero(adj)
    # Targets both ends estimate: exactly the couplings of M_l between neighbours.
    shared = (est[sender] & est[receiver]).sum(axis=1)
    if structure.scheme == "khop":
        # i relays x_m to j for m in N_i \ {j} with j estimating m (then d(j, m) = 2).
        relay = adj[sender] & est[receiver]
        relay[np.arange(len(sender)), receiver] = False
        relayed = relay.sum(axis=1)
    else:
        relayed = np.zeros(len(sender), dtype=int)
    stored = np.bincount(structure.estimator, minlength=n)
    return CommunicationLoad(
        dim=int(dim),
        input_dim=int(dim if input_dim is None else input_dim),
        sender=sender.astype(np.intp),
        receiver=receiver.astype(np.intp),
        relayed=relayed.astype(int),
        shared_estimates=shared.astype(int),
        estimates_stored=stored.astype(int),
    )
