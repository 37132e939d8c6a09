"""An MPI rank's own share of the set-up: its blocks and the team's O(n) parts, no whole structure.

Every rank builds the network (it is O(n + edges) and deterministic), rank
0 partitions it (METIS, weighted without the pairs: :func:`agent_weights`),
and then each rank builds only the target blocks of its own agents
(:func:`khop.network.graph.pair_structure` with ``targets``): their k-hop
sets, innovation terms, spectra and gains.  What is global comes from
small collectives:

- the block sizes (one integer per agent) give every pair its global index;
- the task picks: each rank draws its own rows' keys from the scenario's one
  stream (:func:`khop.network.tasks.keys_at`) and the picks are gathered;
- the controller (O(n + task edges) on every rank) asks each task edge's
  distance and pair index of the rank that owns the edge's target;
- the design's per-target arrays are gathered, ``input_rate_bound =
  "auto"`` (which reads the partners' gains) computed from them on every
  rank, and the warnings worded over the whole team (:func:`bound_warnings`).

Each block is computed from the same values in the same order as on one
process, so every float of a rank's share equals the 1-process run's
(``tests/test_mpi_build.py``).  Rank 0 also gets the run's
:class:`~khop.system.System` as the output reads it (:func:`output_system`):
the network, team, controller, design and ``x0`` whole, and of the pairs
only their index (each pair's estimator and target), not their operators.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from khop.control.controllers import TaskController
from khop.control.design import ObserverDesign, bound_warnings, design_observer
from khop.control.from_scenario import (
    controller_of,
    design_arguments,
    guarded_design,
    initial_states,
)
from khop.control.observer import ObserverGains
from khop.control.premises import premise_bounds
from khop.control.task_edges import task_edge_ends
from khop.control.team_spec import team_from_spec
from khop.engines.mpi.partition import LocalPart, check_ranks, partition_graph, share
from khop.engines.mpi.transport import Transport, agree
from khop.errors import KhopInputError, KhopWarning
from khop.network.generators import Network, unique_pairs
from khop.network.graph import PairStructure, pair_structure
from khop.network.pairs import InnovationTerms, PhaseClock, entries
from khop.network.tasks import keys_at, refuse_lonely, task_candidates, task_picks
from khop.scenario.spec import Scenario
from khop.stepping.budget import machine_memory, pair_count_check
from khop.stepping.methods import ClosedLoop, LoopState
from khop.stepping.perturbed import perturbations_of
from khop.system import System, check_plant, network_of, replace_cached, warn_beyond_diameter

__all__ = ["RankBuild", "TaskView", "agent_weights", "build_rank"]


@dataclass(frozen=True, slots=True, eq=False)
class RankBuild:
    """What a rank built: its blocks and the run's O(n) parts.

    Attributes
    ----------
    own : PairStructure
        The rank's target blocks (every other block empty), global agent
        indices, its own pair indices (ascending global order).
    pairs : ndarray of int, shape (own.n_pairs,)
        The global index of each of its pairs.
    pair_ptr : ndarray of int, shape (n + 1,)
        The run's block bounds: target ``l``'s pairs are ``pair_ptr[l]:pair_ptr[l + 1]``.
    membership : ndarray of int, shape (n,)
        Each agent's rank.
    controller : TaskController
        The whole law, its estimate columns in global pair indices.
    design : ObserverDesign
        The whole design (every target's values).
    x0 : ndarray, shape (n, N)
    system : System or None
        Rank 0's: the run as the output reads it (:func:`output_system`).
    setup_seconds : tuple of (str, float)
        This rank's set-up phases and their wall times.
    """

    scenario: Scenario
    own: PairStructure
    pairs: np.ndarray
    pair_ptr: np.ndarray
    membership: np.ndarray
    team: object
    controller: TaskController
    design: ObserverDesign
    x0: np.ndarray
    system: System | None
    setup_seconds: tuple[tuple[str, float], ...] = ()

    @property
    def structure(self) -> _Blocks:
        """The run's blocks (bounds and extreme eigenvalues), as the premises read them."""
        return _Blocks(self.own.network, self.pair_ptr, self.design.eig_min, self.design.eig_max)

    def initial_view(self) -> LoopState:
        """The run's initial state for reading (:meth:`khop.system.System.initial_view`)."""
        spec, team, n_pairs = self.scenario.observer, self.team, int(self.pair_ptr[-1])
        return LoopState(
            x=self.x0,
            xhat=np.broadcast_to(float(spec.xhat0), (n_pairs, team.dim)),
            uhat=np.broadcast_to(float(spec.uhat0), (n_pairs, team.input_dim)),
        )

    def part(self, rank: int, ranks: int) -> LocalPart:
        """This rank's :class:`~khop.engines.mpi.partition.LocalPart` (its blocks, in local
        indices, and the halo plan)."""
        rows = np.arange(self.own.n_pairs)
        return share(
            self.own, rows, rows, self.pairs, self.pair_ptr, self.controller, self.design,
            self.team, self.membership, rank, ranks,
        )  # fmt: skip

    def initial_state(self, part: LocalPart) -> LoopState:
        """``part``'s rows of the run's initial state (:meth:`khop.system.System.initial_state`)."""
        spec, team = self.scenario.observer, self.team
        return LoopState(
            x=self.x0[part.agents].copy(),
            xhat=np.full((len(part.pairs), team.dim), float(spec.xhat0)),
            uhat=np.full((len(part.pairs), team.input_dim), float(spec.uhat0)),
        )


@dataclass(frozen=True, slots=True, eq=False)
class TaskView:
    """The pair facts a controller reads for its task edges, answered by the edges' owners.

    Stands for a :class:`~khop.network.graph.PairStructure` in
    :func:`khop.control.controllers.make_controller`: ``hops`` and
    ``pair_of`` hold the task edges' entries only (both orientations), with
    global pair indices, and ``n_pairs`` is the run's.
    """

    network: Network
    k: int
    hops: sp.csr_array
    pair_of: sp.csr_array
    n_pairs: int

    def distance(self, i: int, j: int) -> int:
        """``d(i, j)``: the hop matrix's entry, else a breadth-first search."""
        d = int(entries(self.hops, [i], [j])[0])
        if d or i == j:
            return d
        return int(csgraph.shortest_path(self.network.adjacency, unweighted=True, indices=i)[j])


def agent_weights(network: Network) -> np.ndarray:
    """METIS vertex weights without the pairs: ``1 + d_i + sum_{j ~ i} d_j``, shape (n,).

    An agent's step work follows its block, ``|K_i|``, which the pairs would
    give only after the k-hop search every rank is about to share out; the
    two-hop count bounds it and grows with it.
    """
    adjacency = sp.csr_array(network.adjacency)
    pattern = sp.csr_array(
        (np.ones(adjacency.nnz, np.int64), adjacency.indices, adjacency.indptr), adjacency.shape
    )
    degree = np.diff(adjacency.indptr).astype(np.int64)
    work = 1 + degree + pattern @ degree
    total = int(work.sum())  # METIS sums in 32-bit integers: scale huge graphs' weights down
    return work if total < 2**30 else 1 + (work * (2**30 / total)).astype(np.int64)


def build_rank(
    scenario: Scenario, transport: Transport, *, phase=None, scheme: str | None = None
) -> RankBuild:
    """Build this rank's share of ``scenario``, every rank at once (module docstring).

    Raises
    ------
    RankFailure
        On every rank, when any rank's set-up failed (its message names the scenario).
    """
    machine_memory()
    clock = PhaseClock(phase)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", KhopWarning)
        built = _build(scenario, transport, clock, scheme)
    for w in caught:  # rank 0 passes the build's warnings on (the CLI silences the others)
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    messages = tuple(str(w.message) for w in caught if issubclass(w.category, KhopWarning))
    system = built.system
    if system is not None:
        system = replace_cached(system, warnings=messages, setup_seconds=clock.finish())
    return dataclasses.replace(built, system=system, setup_seconds=clock.finish())


def _within(scenario: Scenario, transport: Transport, fn):
    """:func:`agree` on ``fn``, a bad input's message starting with the scenario's source."""

    def named():
        try:
            return fn()
        except KhopInputError as exc:
            raise exc.within(scenario.source) from None

    return agree(transport, named)


def _build(scenario: Scenario, transport: Transport, phase, scheme) -> RankBuild:
    rank, ranks = transport.rank, transport.size
    obs, net = scenario.observer, scenario.network
    phase("network")

    def graph():
        network = network_of(scenario)
        check_ranks(ranks, network.n)
        return network, team_from_spec(scenario.agents, network.labels)

    network, team = _within(scenario, transport, graph)
    n = network.n
    membership = np.zeros(n, dtype=np.int64)
    if rank == 0:
        membership[:] = _within(
            scenario, transport, lambda: partition_graph(network, ranks, agent_weights(network))
        )
    else:
        _within(scenario, transport, lambda: None)
    membership = transport.bcast(membership).astype(np.intp)
    agents = np.flatnonzero(membership == rank)

    def blocks():
        check = pair_count_check(scenario, n, team.dim, team.input_dim, None)
        return pair_structure(
            network, net.k, scheme or obs.scheme, phase=phase, on_pairs=check,
            targets=membership == rank,
        )  # fmt: skip

    own = _within(scenario, transport, blocks)
    sizes = _gathered(transport, membership, [np.diff(own.target_ptr)[agents]])[0]
    pair_ptr = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
    own_sizes = np.diff(own.target_ptr)[agents]
    pairs = np.repeat(pair_ptr[agents] - own.target_ptr[agents], own_sizes) + np.arange(
        own.n_pairs
    )
    farthest = max(transport.allgather(int(own.hops.data.max(initial=0))))
    warn_beyond_diameter(farthest, n, net.k)

    phase("controller")
    ends = _within(scenario, transport, lambda: _task_ends(scenario, own, membership, transport))
    view = _task_view(own, ends, membership, pairs, int(pair_ptr[-1]), transport)
    controller = _within(
        scenario, transport,
        lambda: controller_of(scenario, view, team, {"task_edges": None, "task_index": ends}),
    )  # fmt: skip
    x0 = initial_states(scenario, n)

    phase("observer design")
    design = _within(
        scenario, transport,
        lambda: guarded_design(
            scenario, lambda: _design(own, team, obs, controller, x0, membership, transport)
        ),
    )  # fmt: skip
    for message in design.warnings:
        warnings.warn(message, KhopWarning, stacklevel=2)
    system = None
    if rank == 0:
        phase("plant step bound")
        system = _within(
            scenario, transport,
            lambda: output_system(scenario, own, pairs, pair_ptr, membership, transport, team,
                                  controller, design, x0),
        )  # fmt: skip
    else:
        _gather_estimators(transport, own, membership, pair_ptr)  # rank 0 keeps the pair index
        _within(scenario, transport, lambda: None)
    return RankBuild(
        scenario, own, pairs, pair_ptr, membership, team, controller, design, x0, system
    )


def _gathered(transport: Transport, membership: np.ndarray, arrays: list) -> list[np.ndarray]:
    """Per-agent arrays, each given as this rank's agents' rows, whole on every rank (floats)."""
    mine = np.stack([np.asarray(a, dtype=float) for a in arrays])
    out = [np.empty(len(membership)) for _ in arrays]
    for r, part in enumerate(transport.allgather(mine)):
        rows = np.flatnonzero(membership == r)
        for value, column in zip(out, part, strict=True):
            value[rows] = column
    return out


def _task_ends(scenario: Scenario, own: PairStructure, membership, transport) -> np.ndarray:
    """The task edges as index pairs ``i < j``, sorted and unique, the same on every rank.

    Generated picks: every rank picks for its own rows, drawing their keys
    at their places in the one stream over every agent's candidates.
    """
    ctrl, network = scenario.controller, own.network
    if ctrl.task is None:
        ends = task_edge_ends(network, ctrl.task_edges)
        return unique_pairs(ends[:, 0], ends[:, 1], network.n) if len(ends) else ends
    rows, cols, partners = task_candidates(network, ctrl.task, own.hops)
    counts = _gathered(transport, membership, [partners[membership == transport.rank]])[0]
    counts = counts.astype(np.int64)
    refuse_lonely(network, ctrl.task, np.flatnonzero(counts == 0))
    starts = np.concatenate([[0], np.cumsum(counts)])
    mine = np.repeat(starts[:-1] - np.concatenate([[0], np.cumsum(partners)])[:-1], partners)
    key = keys_at(ctrl.task.seed, mine + np.arange(len(rows)))
    picked = np.stack(task_picks(rows, cols, partners, key, ctrl.task.per_agent), axis=1)
    every = np.concatenate(transport.allgather(picked.astype(np.int64)))
    return unique_pairs(every[:, 0], every[:, 1], network.n)


def _task_view(own, ends, membership, pairs, n_pairs, transport) -> TaskView:
    """Each task edge's distance and (both ways) pair index, from its target's owner."""
    network, n = own.network, own.network.n
    rows = np.concatenate([ends[:, 0], ends[:, 1]]).astype(np.intp)
    cols = np.concatenate([ends[:, 1], ends[:, 0]]).astype(np.intp)
    asked = np.flatnonzero(membership[cols] == transport.rank)  # row cols[m] is this rank's
    distance = entries(own.hops, cols[asked], rows[asked]).astype(np.int64)  # d is symmetric
    local = entries(own.pair_of, rows[asked], cols[asked]).astype(np.int64)
    index = np.where(local > 0, pairs[np.maximum(local - 1, 0)] + 1, 0)
    answers = transport.allgather(np.stack([asked, distance, index]))
    d, p = np.zeros(len(rows), np.int64), np.zeros(len(rows), np.int64)
    for at, dist, idx in answers:
        d[at], p[at] = dist, idx
    hops = sp.csr_array((d[d > 0].astype(np.int8), (rows[d > 0], cols[d > 0])), shape=(n, n))
    pair_of = sp.csr_array((p[p > 0], (rows[p > 0], cols[p > 0])), shape=(n, n))
    return TaskView(network, own.k, hops, pair_of, n_pairs)


def _design(own, team, obs, controller, x0, membership, transport) -> ObserverDesign:
    """The design of the rank's targets, then gathered whole (module docstring)."""
    input_bound, rate = premise_bounds(own, team, obs, controller, x0)
    arguments = design_arguments(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)  # worded over the whole team below
        if callable(rate):  # "auto": d_udot,i reads its partners' gains, on other ranks too
            first = design_observer(own, team, **arguments, input_bound=input_bound)
            omega, theta, bound, error0, lmin, lmax, size = _gathered(
                transport, membership,
                [a[membership == transport.rank] for a in (
                    first.omega, first.theta, np.broadcast_to(rate.keywords["input_bound"],
                                                              (len(membership),)),
                    rate.keywords["state_error0"], own.eig_min, own.eig_max, own.block_sizes(),
                )],
            )  # fmt: skip
            whole = _Blocks(own.network, np.concatenate([[0], np.cumsum(size)]), lmin, lmax)
            rate = rate.func(
                whole, *rate.args[1:], input_bound=bound, state_error0=error0,
                omega=omega, theta=theta, G=first.G,
            )  # fmt: skip
        design = design_observer(
            own, team, **arguments, input_bound=input_bound, input_rate_bound=rate
        )
    per_target = [  # the (n,) arrays; G, the scalars and the warnings are every rank's
        f.name for f in dataclasses.fields(design)
        if np.shape(getattr(design, f.name)) == (len(membership),)
        and isinstance(getattr(design, f.name), np.ndarray)
    ]  # fmt: skip
    mine = membership == transport.rank
    values = _gathered(transport, membership, [getattr(design, name)[mine] for name in per_target])
    merged = dict(zip(per_target, values, strict=True))
    merged["block_size"] = merged["block_size"].astype(design.block_size.dtype)
    per = merged["euler_dt_max_per_target"]
    merged["euler_dt_max"] = float(np.min(per, initial=np.inf))
    whole = dataclasses.replace(design, **merged)
    return dataclasses.replace(whole, warnings=bound_warnings(whole, own.network.labels))


@dataclass(frozen=True, slots=True, eq=False)
class _Blocks:
    """The run's blocks as ``auto_input_rate_bound`` reads them: sizes and extreme eigenvalues."""

    network: Network
    target_ptr: np.ndarray
    eig_min: np.ndarray
    eig_max: np.ndarray

    def block_sizes(self) -> np.ndarray:
        return np.diff(self.target_ptr)

    def target_of(self, pairs: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.target_ptr, pairs, side="right") - 1

    @property
    def n_pairs(self) -> int:
        return int(self.target_ptr[-1])


def output_system(
    scenario, own, pairs, pair_ptr, membership, transport, team, controller, design, x0
) -> System:
    """Rank 0's :class:`System`: the run's O(n) parts whole, and the pair index gathered.

    Its structure holds each pair's estimator and target (what the reports
    and the recording plan read) and the blocks' extreme eigenvalues, but no
    operator (``M``, the innovation terms, the hop matrix, ``pair_of``, the
    spectra are empty): it describes the run, the ranks step it.  The
    plant's step bound is computed here, once.
    """
    estimator = _gather_estimators(transport, own, membership, pair_ptr)
    n = own.network.n
    target = np.repeat(np.arange(n, dtype=np.intp), np.diff(pair_ptr))
    empty_int = np.zeros(0, dtype=np.intp)
    index = PairStructure(
        network=own.network,
        k=own.k,
        scheme=own.scheme,
        hops=sp.csr_array((n, n), dtype=np.int8),
        estimator=estimator,
        target=target,
        target_ptr=pair_ptr,
        pin=np.zeros(0),
        M=sp.csr_array((0, 0)),
        eig_min=design.eig_min,
        eig_max=design.eig_max,
        eigenvalues=np.zeros(0),
        pair_of=sp.csr_array((n, n), dtype=np.intp),
        terms=InnovationTerms(empty_int, empty_int, empty_int, empty_int, np.zeros(1, np.intp)),
    )
    del pairs
    gains = ObserverGains(G=design.G, omega=design.omega, theta=design.theta, pi=design.pi)
    loop = ClosedLoop(
        index, team, controller, gains, **perturbations_of(scenario, own.network.labels, team.dim)
    )
    system = System(
        scenario=scenario, structure=index, team=team, controller=controller, design=design,
        loop=loop, x0=x0,
    )  # fmt: skip
    check_plant(system)
    return system


def _gather_estimators(transport, own, membership, pair_ptr) -> np.ndarray | None:
    """Every pair's estimator, in the run's pair order, on rank 0 (None elsewhere)."""
    counts = np.bincount(membership, weights=np.diff(pair_ptr), minlength=transport.size)
    root = transport.rank == 0
    received = np.empty(int(pair_ptr[-1])) if root else None
    transport.gatherv(own.estimator.astype(float), received, counts.astype(np.int64))
    if not root:
        return None
    estimator, off = np.empty(int(pair_ptr[-1]), dtype=np.intp), 0
    for r, count in enumerate(counts.astype(np.int64)):
        at = np.flatnonzero(membership == r)
        estimator[_ranges(pair_ptr[at], pair_ptr[at + 1])] = received[off : off + count]
        off += count
    return estimator


def _ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The indices ``lo[0]:hi[0], lo[1]:hi[1], ...`` in one array."""
    length = hi - lo
    return np.repeat(lo - np.cumsum(length) + length, length) + np.arange(int(length.sum()))
