"""What one agent knows before a run: its neighbours, its targets, its gains, its links.

The paper's Assumption 2 gives every agent the static facts of the scenario:
its 1-hop neighbours, its k-hop set and the gains designed from the
theorems.  :func:`agent_plans` extracts them from a built
:class:`~khop.system.System`, one :class:`AgentPlan` per agent, holding
only that agent's rows; the per-agent runtime (:mod:`khop.engines.deploy.runtime`)
needs nothing else.

What flows on a link
--------------------
A synchronous round ``r`` is two exchanges on every directed link ``i -> j``
(:class:`~khop.engines.deploy.wire.Kind`):

* ``STATE``: ``x_i(r)``, then the relayed inputs ``u_a(r - 1)`` of the
  agents ``a`` that ``i`` relays to ``j`` (none in round 0);
* ``INPUT``: ``u_i(r)``, the relayed states ``x_a(r)``, then ``i``'s
  estimates ``xhat^i_l(r)`` and ``uhat^i_l(r)`` of the targets ``l`` both
  estimate.

A state (or state estimate) is ``N`` floats, an input (or input estimate)
``m`` (:attr:`AgentModel.input_dim`, the same for every agent; ``m = N``
without an input matrix).

Two exchanges are the fewest that serve the paper's step: ``u_i(r)`` needs
the neighbours' ``x_j(r)``, so it can only be sent after them, and a relay
of ``u_m(r)`` can only follow ``m``'s ``INPUT``; it rides on the next
round's ``STATE``, which is why the observers' update of round ``r``
completes when round ``r + 1``'s states arrive.  A round carries exactly
the floats of :class:`khop.control.agent.Message`, ``(N + m) (1 + relays +
estimates)`` per link.  The asynchronous mode sends all of them in one ``FULL`` message
per step, in the order ``x_i, u_i``, relayed states, relayed inputs,
estimated states, estimated inputs.

Models
------
A team may mix models (:class:`khop.control.team.Team`): a plan holds the
agent's own :class:`~khop.control.dynamics.AgentModel` (its plant) and,
in its observer, each target's (:attr:`AgentPlan.target_models`: ``A_l``,
``B_l``, the drift's kind and amplitude), the objects of the system it was
made from.

Files
-----
:func:`write_plan` and :func:`read_plan` write and read one plan as a
self-describing file (:mod:`khop.engines.deploy.plan_file`: a JSON header,
raw float64 and int64 arrays), every float kept bit for bit;
:func:`khop.engines.deploy.launcher.write_plan_set` writes a whole team's
(``khop plan``) with an index.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from khop.control.agent import AgentObserver, agent_observer
from khop.control.dynamics import AgentModel
from khop.control.task_terms import FeedbackGains, agent_input
from khop.engines.deploy.wire import Kind
from khop.results.trajectory import run_length

__all__ = [
    "AgentLaw",
    "AgentPlan",
    "Link",
    "agent_plans",
    "read_plan",
    "scenario_keys",
    "write_plan",
]


@dataclass(frozen=True, slots=True, eq=False)
class Link:
    """One neighbour and what the two of them exchange, as seen by the agent.

    Attributes
    ----------
    peer : int
        The neighbour's index.
    relay_out : ndarray of int, shape (r_out,)
        Positions, in the agent's neighbour list, of the neighbours whose
        true state and input it relays to ``peer`` (``peer`` estimates them).
    relay_in : ndarray of int, shape (r_in,)
        Agents whose state and input ``peer`` relays to the agent, ascending.
    shared : ndarray of int, shape (s,)
        Targets both estimate, ascending.
    shared_rows : ndarray of int, shape (s,)
        The agent's estimate rows of those targets.
    """

    peer: int
    relay_out: np.ndarray
    relay_in: np.ndarray
    shared: np.ndarray
    shared_rows: np.ndarray

    def floats(
        self, kind: Kind, round: int, dim: int, input_dim: int | None = None, *,
        incoming: bool = False,
    ) -> int:  # fmt: skip
        """Values in one message of ``kind`` on this link (sent, or ``incoming``).

        ``dim`` is ``N``, the floats of a state; ``input_dim`` is ``m``, those
        of an input (default ``N``).
        """
        m = dim if input_dim is None else input_dim
        relays = len(self.relay_in if incoming else self.relay_out)
        shared = len(self.shared)
        if kind == Kind.STATE:  # x_i, then the relayed inputs of the round before
            return dim + m * (relays if round > 0 else 0)
        if kind == Kind.INPUT:  # u_i, relayed states, estimated states and inputs
            return m + dim * relays + (dim + m) * shared
        if kind == Kind.FULL:
            return (dim + m) * (1 + relays + shared)
        return 0


@dataclass(frozen=True, slots=True, eq=False)
class AgentLaw:
    """Agent ``i``'s row of the task controller (:class:`khop.control.controllers.TaskController`).

    ``u_i = (sum_j (y_ij - x_i) + b_i) K^T - x_i K_d^T``, the true neighbour states, then the
    estimates, in the order of the sparse rows, so that the floats are the vectorised law's
    (:func:`khop.control.controllers.agent_input`).

    Attributes
    ----------
    true_neighbours : ndarray of int
        Positions in the agent's neighbour list of the task neighbours it sees.
    estimate_rows : ndarray of int
        Its estimate rows of the task neighbours 2..k hops away.
    bias : ndarray, shape (N,)
    gains : FeedbackGains
        The agent's own ``K_i`` and ``D_i``, shape (m, N) each
        (``TaskController.gains.of(i)``).
    """

    true_neighbours: np.ndarray
    estimate_rows: np.ndarray
    bias: np.ndarray
    gains: FeedbackGains

    def input(self, x: np.ndarray, neighbour_x: np.ndarray, xhat: np.ndarray) -> np.ndarray:
        """``u_i``, shape (m,), from ``x_i`` (N,), the neighbours' states (d, N), its estimates."""
        received = np.concatenate([neighbour_x[self.true_neighbours], xhat[self.estimate_rows]])
        return agent_input(x, received, self.bias, self.gains)


@dataclass(frozen=True, slots=True, eq=False)
class AgentPlan:
    """Everything agent ``index`` holds before the run starts.

    Attributes
    ----------
    index : int
    label : hashable
    n : int
        Agents in the team (for the wire's bounds only).
    dim : int
        ``N``, the floats of a state.
    input_dim : int
        ``m``, the floats of an input.
    dt : float
    steps_total : int
    record_at : ndarray of int
        The recorded steps.
    neighbours : ndarray of int, shape (d,)
        Ascending.
    links : tuple of Link
        One per neighbour, in that order.
    observer : AgentObserver
        Its targets, their gains, ``G`` and their models.
    law : AgentLaw
    model : AgentModel
        Its own (its plant's).
    x0 : ndarray, shape (N,)
    xhat0 : ndarray, shape (eta, N)
    uhat0 : ndarray, shape (eta, m)
        Initial estimates, one row per target.
    pair_rows : ndarray of int, shape (eta,)
        The global pair index of each estimate row (to merge the parts).
    plan_set : bytes
        16 random bytes naming the set of plans made together (one run's team):
        agents of two plan sets do not talk to each other.
    secret : bytes
        32 random bytes shared by the plan set, the key that authenticates every
        message between its agents.
    """

    index: int
    label: object
    n: int
    dim: int
    input_dim: int
    dt: float
    steps_total: int
    record_at: np.ndarray
    neighbours: np.ndarray
    links: tuple[Link, ...]
    observer: AgentObserver
    law: AgentLaw
    model: AgentModel
    x0: np.ndarray
    xhat0: np.ndarray
    uhat0: np.ndarray
    pair_rows: np.ndarray
    plan_set: bytes = b""
    secret: bytes = field(default=b"", repr=False)  # never printed

    @property
    def targets(self) -> np.ndarray:
        return self.observer.targets

    @property
    def target_models(self) -> tuple[AgentModel, ...]:
        """Each target's model, in :attr:`targets` order (what its observer propagates)."""
        models: list[AgentModel | None] = [None] * len(self.targets)
        for model, rows in self.observer.models.parts:
            for r in range(len(models)) if rows is None else rows.tolist():
                models[r] = model
        return tuple(models)

    def position(self, peer: int) -> int:
        """Where ``peer`` sits in :attr:`neighbours` (``-1`` if it is no neighbour)."""
        at = int(np.searchsorted(self.neighbours, peer))
        return at if at < len(self.neighbours) and self.neighbours[at] == peer else -1

    def round_floats(self, *, incoming: bool = False) -> int:
        """Values sent (or received) per synchronous round, after round 0, over all links."""
        return sum(
            link.floats(kind, 1, self.dim, self.input_dim, incoming=incoming)
            for link in self.links
            for kind in (Kind.STATE, Kind.INPUT)
        )


def agent_plans(system, agents=None, *, plan_set=None, secret=None) -> list[AgentPlan]:
    """The plans of ``agents`` (indices; default every agent), from a built, checked system.

    Each target's gains come from the design, shared by all its estimators; each
    agent gets its own model and gains, and its targets' models.  ``plan_set``
    (16 bytes) and ``secret`` (32 bytes) are drawn fresh (:mod:`secrets`) unless
    given: plans made in one call belong to one set and share one key.
    """
    plan_set = secrets.token_bytes(16) if plan_set is None else bytes(plan_set)
    secret = secrets.token_bytes(32) if secret is None else bytes(secret)
    st, team = system.structure, system.team
    sim = system.scenario.simulation
    steps_total, record_at = run_length(sim.T, sim.dt, sim.record_every)
    initial = system.initial_state()
    ctrl = system.controller
    # Each agent's pairs as estimator, by target: the estimate rows it holds.
    order = np.lexsort((st.target, st.estimator))
    ptr = np.r_[0, np.cumsum(np.bincount(st.estimator, minlength=st.network.n))]
    rows_of = [order[ptr[i] : ptr[i + 1]] for i in range(st.network.n)]
    targets_of = [st.target[r] for r in rows_of]
    design = system.design
    chosen = range(st.network.n) if agents is None else agents
    plans = []
    for i in chosen:
        i = int(i)
        neighbours = st.network.neighbors(i)
        mine = targets_of[i]
        links = tuple(
            _link(st.scheme, i, int(j), neighbours, st.network.neighbors(int(j)), mine,
                  targets_of[int(j)])
            for j in neighbours
        )  # fmt: skip
        row = dict(zip(mine.tolist(), range(len(mine)), strict=True))
        true_lo, true_hi = ctrl.true_part.indptr[i], ctrl.true_part.indptr[i + 1]
        est_lo, est_hi = ctrl.estimate_part.indptr[i], ctrl.estimate_part.indptr[i + 1]
        est_pairs = ctrl.estimate_part.indices[est_lo:est_hi]
        law = AgentLaw(
            true_neighbours=np.searchsorted(neighbours, ctrl.true_part.indices[true_lo:true_hi]),
            estimate_rows=np.array([row[int(st.target[p])] for p in est_pairs], dtype=np.intp),
            bias=ctrl.bias[i].copy(),
            gains=ctrl.gains.of(i),
        )
        observer = agent_observer(i, mine, design, team)
        plans.append(
            AgentPlan(
                index=i,
                label=st.network.labels[i],
                n=st.network.n,
                dim=team.dim,
                input_dim=team.input_dim,
                dt=sim.dt,
                steps_total=steps_total,
                record_at=record_at,
                neighbours=neighbours,
                links=links,
                observer=observer,
                law=law,
                model=team.model_of(i),
                x0=initial.x[i].copy(),
                xhat0=initial.xhat[rows_of[i]].copy(),
                uhat0=initial.uhat[rows_of[i]].copy(),
                pair_rows=rows_of[i],
                plan_set=plan_set,
                secret=secret,
            )
        )
    return plans


def _link(scheme, i, j, neighbours, peer_neighbours, mine, theirs) -> Link:
    """The link ``i -- j``: relays each way (khop scheme only) and the shared targets."""
    if scheme == "khop":  # i relays to j its neighbours that j estimates, and back
        out = np.flatnonzero(np.isin(neighbours, theirs) & (neighbours != j))
        into = peer_neighbours[np.isin(peer_neighbours, mine) & (peer_neighbours != i)]
    else:  # the predecessor scheme pins each estimate by its target alone: no relays
        out = into = np.empty(0, dtype=np.intp)
    shared, rows, _ = np.intersect1d(mine, theirs, assume_unique=True, return_indices=True)
    return Link(
        peer=j,
        relay_out=out.astype(np.intp),
        relay_in=into.astype(np.intp),
        shared=shared,
        shared_rows=rows.astype(np.intp),
    )


def write_plan(plan: AgentPlan, path: Path, **where) -> Path:
    """Write ``plan``'s file to ``path`` (mode 0600, atomically), the file ``khop agent PLAN``
    reads; ``where`` (labels, run, endpoints) as
    :func:`khop.engines.deploy.plan_file.encode_plan`."""
    from khop.engines.deploy.plan_file import write_plan as write

    return write(plan, path, **where)


def read_plan(path: Path) -> AgentPlan:
    """The plan of the file at ``path`` (:func:`write_plan`); one line if it is none."""
    from khop.engines.deploy.plan_file import read_plan_file

    return read_plan_file(path).plan


def scenario_keys(text: str) -> tuple[bytes, bytes]:
    """The plan set id (16 bytes) and key (32 bytes) of the agents started from a scenario's
    text (``khop agent SCENARIO --id``): derived from it, so that agents started from the same
    file agree.  Only as secret as the file; ``khop plan`` draws them at random."""
    digest = hashlib.blake2b(text.encode(), digest_size=48, person=b"khop plan set").digest()
    return digest[:16], digest[16:]
