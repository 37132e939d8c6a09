"""One rank's share of a run: its agents, their target blocks, and what crosses to other ranks.

A rank owns a set of agents ``P`` (a METIS part of the communication
graph): their plants, their controllers and the target blocks of ``l in P``
(every pair ``(i, l)`` whatever rank ``i`` is on).  An innovation term of
pair ``(i, l)`` is an estimate of the same target or the true ``x_l`` /
``u_l``, so the observers need nothing from other ranks.  What crosses is
what the controllers read: ``x_j`` of a 1-hop task neighbour ``j`` and the
estimate ``xhat^i_j`` of a farther task partner ``j`` (it lives in ``j``'s
block), where ``j`` is on another rank.  :class:`LocalPart` holds the
rank's pair structure, gains and controller in local indices and that halo
plan; nothing here needs MPI, so tests can run every part in one process.

Each local row is computed from the same values in the same order as in
the 1-process run: the innovation terms keep each pair's order, and the
controller's sparse rows keep their entries' storage order, so a rank's
rows equal the 1-process rows bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.control.controllers import TaskController
from khop.control.input_gains import TeamGains
from khop.control.observer import ObserverGains
from khop.control.team import Team
from khop.engines.mpi.local_structure import local_structure, rows_of
from khop.errors import KhopInputError
from khop.network.graph import Network, PairStructure, block_of
from khop.stepping.methods import ClosedLoop, LoopState
from khop.system import System

__all__ = [
    "HaloController",
    "LocalPart",
    "block_work",
    "check_ranks",
    "local_part",
    "local_team",
    "owned_pairs",
    "partition_agents",
    "partition_graph",
    "share",
]


def check_ranks(ranks: int, n: int) -> None:
    """Refuse fewer than one rank or more ranks than agents, saying what would work."""
    if ranks < 1:
        raise KhopInputError(f"--ranks {ranks}: give at least 1 rank")
    if ranks > n:
        raise KhopInputError(
            f"{ranks} MPI ranks for {n} agents: every rank needs an agent; "
            f"use at most {n} ranks (mpiexec -n {n}, or --ranks {n})"
        )


def block_work(structure: PairStructure) -> np.ndarray:
    """Work per agent, shape (n,): 1 (its plant) + pairs + innovation terms of its block.

    A step's cost follows the pairs and their terms, so METIS balances these.
    """
    terms = structure.terms
    # Pair p has a term of rank r iff its place in ``order`` is below counts[r].
    per_pair = np.zeros(structure.n_pairs, dtype=np.int64)
    per_pair[terms.order] = np.searchsorted(-terms.counts, -np.arange(structure.n_pairs), "left")
    per_target = np.bincount(structure.target, weights=per_pair + 1, minlength=structure.network.n)
    work = 1 + per_target.astype(np.int64)
    # METIS sums the weights in 32-bit integers: scale huge networks' weights down.
    total = int(work.sum())
    return work if total < 2**30 else 1 + (work * (2**30 / total)).astype(np.int64)


def partition_graph(network: Network, parts: int, weights: np.ndarray) -> np.ndarray:
    """Every agent's rank among ``parts``: METIS (pymetis) on the communication graph,
    vertices weighted by ``weights`` (shape (n,), integers), shape (n,)."""
    n = network.n
    check_ranks(parts, n)
    if parts == 1:
        return np.zeros(n, dtype=np.intp)
    import pymetis

    adj = sp.csr_array(network.adjacency)
    adj.sort_indices()
    xadj, adjncy = adj.indptr.astype(np.int64), adj.indices.astype(np.int64)
    if hasattr(pymetis, "CSRAdjacency"):  # pymetis >= 2025.2; older ones take xadj, adjncy
        graph = {"adjacency": pymetis.CSRAdjacency(adj_starts=xadj, adjacent=adjncy)}
    else:
        graph = {"xadj": xadj, "adjncy": adjncy}
    _, membership = pymetis.part_graph(parts, **graph, vweights=weights)
    return np.asarray(membership, dtype=np.intp)


def partition_agents(structure: PairStructure, parts: int) -> np.ndarray:
    """Assign every agent to one of ``parts`` ranks: METIS (pymetis) on the communication graph.

    Vertices are weighted by :func:`block_work`, so ranks get similar work;
    the cut follows the communication graph, so task partners (within k
    hops) mostly share a rank and little crosses.

    Returns
    -------
    ndarray of int, shape (n,)
        The rank of each agent.
    """
    check_ranks(parts, structure.network.n)
    return partition_graph(structure.network, parts, block_work(structure))


def owned_pairs(structure: PairStructure, membership: np.ndarray, rank: int) -> np.ndarray:
    """Global indices of the pairs whose target is on ``rank``, ascending (whole blocks)."""
    return np.flatnonzero(membership[structure.target] == rank)


@dataclass(frozen=True, slots=True, eq=False)
class LocalPart:
    """A rank's share of a system, in local indices.

    Local agents are the rank's agents in ascending global order; local
    pairs are their target blocks, in ascending global order (so grouped by
    target, as in a :class:`~khop.network.graph.PairStructure`).  The controller reads
    ``x_ext = [x_own; halo x]`` and ``e_ext = [xhat_own[est_own]; halo xhat]``,
    the halo ordered by sending rank, then by global index.

    Attributes
    ----------
    rank, ranks : int
    agents : ndarray of int, shape (n_own,)
        Global indices of the rank's agents.
    pairs : ndarray of int, shape (n_own_pairs,)
        Global indices of the rank's pairs.
    loop : ClosedLoop
        Local pair structure, team (the local agents' models, :func:`local_team`)
        and gains; its controller is a placeholder until the engine wraps
        :attr:`controller` with an exchange.
    controller : TaskController
        The owned agents' control law over ``x_ext`` rows (rows past
        ``n_own`` are the halo's, empty) and ``e_ext`` columns.
    est_own : ndarray of int, shape (n_est_own,)
        Local pairs that the rank's own controllers read.
    send_agents, send_pairs : tuple of ndarray of int, length ranks
        Local agent / pair indices each rank needs from this one.
    recv_agents, recv_pairs : tuple of ndarray of int, length ranks
        Global agent / pair indices this rank receives from each rank, in order.
    """

    rank: int
    ranks: int
    agents: np.ndarray
    pairs: np.ndarray
    loop: ClosedLoop
    controller: TaskController
    est_own: np.ndarray
    send_agents: tuple[np.ndarray, ...]
    send_pairs: tuple[np.ndarray, ...]
    recv_agents: tuple[np.ndarray, ...]
    recv_pairs: tuple[np.ndarray, ...]

    @property
    def n_own(self) -> int:
        """Agents on this rank."""
        return len(self.agents)

    def initial_state(self, state: LoopState) -> LoopState:
        """This rank's rows of a global state."""
        return LoopState(
            x=state.x[self.agents].copy(),
            xhat=state.xhat[self.pairs].copy(),
            uhat=state.uhat[self.pairs].copy(),
        )


@dataclass(frozen=True, slots=True, eq=False)
class HaloController:
    """A rank's controller: fetch the halo rows, then apply the local law.

    ``exchange(x, xhat) -> (x_ext, e_ext)`` is the engine's collective, so
    the time-stepping methods call ``loop.input`` as on one process (the
    implicit step calls it in the middle of a step).
    """

    controller: TaskController
    exchange: object
    n_own: int

    def input(self, x: np.ndarray, xhat: np.ndarray) -> np.ndarray:
        """The owned agents' inputs, shape (n_own, m)."""
        x_ext, e_ext = self.exchange(x, xhat)
        return self.controller.input(x_ext, e_ext)[: self.n_own]

    def centralised_input(self, x: np.ndarray) -> np.ndarray:
        raise KhopInputError("the centralised reference run is not available under MPI")


def local_part(system: System, membership: np.ndarray, rank: int, ranks: int) -> LocalPart:
    """Build ``rank``'s :class:`LocalPart` from the full system and the partition.

    Every rank holds the full system, so each one derives every other
    rank's needs itself: the halo plan takes no messages to set up.
    """
    st = system.structure
    pairs = owned_pairs(st, membership, rank)
    pair_local = np.full(st.n_pairs, -1, dtype=np.intp)
    pair_local[pairs] = np.arange(len(pairs))
    return share(
        st, pairs, pair_local, pairs, st.target_ptr, system.controller, system.design,
        system.team, membership, rank, ranks,
    )  # fmt: skip


def share(
    st,
    rows,
    pair_local,
    pairs,
    pair_ptr,
    ctrl,
    design,
    team,
    membership,
    rank,
    ranks,
    *,
    own_blocks: bool = False,
) -> LocalPart:
    """A rank's :class:`LocalPart` from a structure that holds its blocks.

    Parameters
    ----------
    st : PairStructure
        The whole run's, or the rank's own (:func:`khop.engines.mpi.build.build_rank`).
    rows : ndarray of int
        The rank's pairs in ``st``, ascending.
    pair_local : ndarray of int, shape (st.n_pairs,)
        Each pair of ``st``'s local index (``-1``: not the rank's).
    pairs : ndarray of int
        The rank's pairs' global indices, ascending (the controller's columns).
    pair_ptr : ndarray of int, shape (n + 1,)
        The run's block bounds, for the target (so the rank) of a global pair.
    ctrl, design, team
        The whole run's controller, design and team.
    own_blocks : bool
        ``st`` holds the rank's blocks alone, and is spent (:func:`_local_structure`).
    """
    n = st.network.n
    agents = np.flatnonzero(membership == rank)
    agent_local = np.full(n, -1, dtype=np.intp)
    agent_local[agents] = np.arange(len(agents))

    def pair_owner(columns):
        return membership[block_of(pair_ptr, columns)]

    # What each rank's controllers read that lives elsewhere (every rank computes all of it).
    true_part, est_part = sp.csr_array(ctrl.true_part), sp.csr_array(ctrl.estimate_part)
    row_of_x = np.repeat(np.arange(n), np.diff(true_part.indptr))
    row_of_e = np.repeat(np.arange(n), np.diff(est_part.indptr))
    reader_x, col_x = membership[row_of_x], true_part.indices
    reader_e, col_e = membership[row_of_e], est_part.indices
    owner_e = pair_owner(col_e)
    need_x = [np.unique(col_x[(reader_x == r) & (membership[col_x] != r)]) for r in range(ranks)]
    need_e = [np.unique(col_e[(reader_e == r) & (owner_e != r)]) for r in range(ranks)]
    send_agents = tuple(agent_local[need[membership[need] == rank]] for need in need_x)
    send_pairs = tuple(np.searchsorted(pairs, need[pair_owner(need) == rank]) for need in need_e)
    recv_agents = tuple(need_x[rank][membership[need_x[rank]] == s] for s in range(ranks))
    recv_pairs = tuple(need_e[rank][pair_owner(need_e[rank]) == s] for s in range(ranks))
    halo_x, halo_e = np.concatenate(recv_agents), np.concatenate(recv_pairs)
    x_ext = agent_local.copy()
    x_ext[halo_x] = len(agents) + np.arange(len(halo_x))
    est_own = np.unique(col_e[(reader_e == rank) & (owner_e == rank)])
    # e_ext: [own estimates read here; the halo's], as a lookup over the columns read (no
    # array over every pair of the run).
    e_ext = _Lookup(np.concatenate([est_own, halo_e]))
    n_ext = len(agents) + len(halo_x)
    controller = _local_controller(ctrl, agents, n_ext, x_ext, e_ext, len(est_own) + len(halo_e))

    structure = local_structure(st, agents, rows, agent_local, pair_local, own_blocks=own_blocks)
    local_targets = agents[structure.target]
    gains = ObserverGains(
        G=design.G,
        omega=design.omega[local_targets][:, None],
        theta=design.theta[local_targets][:, None],
        pi=design.pi[local_targets][:, None],
    )
    loop = ClosedLoop(structure, local_team(team, agents), controller, gains)
    return LocalPart(
        rank=rank,
        ranks=ranks,
        agents=agents,
        pairs=pairs,
        loop=loop,
        controller=controller,
        est_own=np.searchsorted(pairs, est_own),
        send_agents=send_agents,
        send_pairs=send_pairs,
        recv_agents=recv_agents,
        recv_pairs=recv_pairs,
    )


@dataclass(frozen=True, slots=True, eq=False)
class _Lookup:
    """``keys[m] -> m`` as an index map (``lookup[keys]``), -1 for a key not held."""

    keys: np.ndarray

    def __getitem__(self, asked: np.ndarray) -> np.ndarray:
        order = np.argsort(self.keys, kind="stable")
        sorted_keys = self.keys[order]
        at = np.minimum(np.searchsorted(sorted_keys, asked), max(len(sorted_keys) - 1, 0))
        if not len(sorted_keys):
            return np.full(len(asked), -1, dtype=np.intp)
        return np.where(sorted_keys[at] == asked, order[at], -1).astype(np.intp)


def local_team(team: Team, agents: np.ndarray) -> Team:
    """The team of a rank's agents, local agent ``a`` being global ``agents[a]``.

    The same model objects and group names, each local agent in its global
    agent's group, so the local plants (one row per local agent) and the
    local pairs' targets (local indices) take their global agents' models.
    """
    return Team(team.models, team.group[np.asarray(agents, dtype=np.intp)], team.names)


def _local_controller(ctrl, agents, n_ext, x_ext, e_ext, n_est) -> TaskController:
    """The owned rows of the control law; the halo's rows are empty (zero degree and bias).

    Each owned row keeps its agent's gains ``K_i, D_i``; the halo's rows (whose
    inputs are never used) take group 0's.
    """
    dim = ctrl.bias.shape[1]
    padded = np.zeros((n_ext, 1)), np.zeros((n_ext, dim)), np.zeros((n_ext, ctrl.offsets.shape[1]))
    degree, bias, offsets = padded
    degree[: len(agents)], bias[: len(agents)] = ctrl.degree[agents], ctrl.bias[agents]
    offsets[: len(agents)] = ctrl.offsets[agents]
    input_gains = ctrl.input_gains
    if input_gains is not None:
        group = np.zeros(n_ext, dtype=np.int64)
        group[: len(agents)] = input_gains.group[agents]
        input_gains = TeamGains(input_gains.groups, group)
    return TaskController(
        kind=ctrl.kind,
        task_edges=ctrl.task_edges,
        feedback=ctrl.feedback,
        damping=ctrl.damping,
        true_part=rows_of(sp.csr_array(ctrl.true_part), agents, x_ext, (n_ext, n_ext)),
        estimate_part=rows_of(sp.csr_array(ctrl.estimate_part), agents, e_ext, (n_ext, n_est)),
        adjacency=sp.csr_array((n_ext, n_ext)),  # the centralised law is not served here
        degree=degree,
        bias=bias,
        offsets=offsets,
        input_gains=input_gains,
    )
