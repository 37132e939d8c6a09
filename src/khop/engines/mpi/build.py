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
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.control.controllers import TaskController
from khop.control.design import ObserverDesign
from khop.control.from_scenario import controller_of, guarded_design, initial_states
from khop.control.team_spec import team_from_spec
from khop.engines.mpi.engine import RankSetup, check_method, rank_setup, run_rank
from khop.engines.mpi.global_parts import (
    Blocks,
    TaskView,
    design_first,
    design_second,
    design_whole,
    gathered,
    task_answers,
    task_candidates_of,
    task_picks_of,
    task_view,
)
from khop.engines.mpi.output import gather_estimators, output_system
from khop.engines.mpi.partition import (
    LocalPart,
    check_ranks,
    partition_graph,
    share,
)
from khop.engines.mpi.transport import Transport, agree
from khop.engines.run import check_measurable
from khop.errors import KhopInputError, KhopWarning
from khop.network.generators import Network, unique_pairs
from khop.network.graph import PairStructure, pair_structure
from khop.network.pairs import PhaseClock
from khop.results.result import SimulationResult
from khop.scenario.spec import Scenario
from khop.stepping.budget import machine_memory, pair_count_check
from khop.stepping.heap import release_free_memory
from khop.stepping.methods import LoopState
from khop.stepping.perturbed import require_ideal
from khop.system import (
    System,
    initial_loop_state,
    network_of,
    replace_cached,
    warn_beyond_diameter,
)

__all__ = [
    "RankBuild",
    "TaskView",
    "agent_weights",
    "build_rank",
    "prepare_built",
    "simulate_ranks",
]


@dataclass(frozen=True, slots=True, eq=False)
class RankBuild:
    """What a rank built: its blocks and the run's O(n) parts.

    Attributes
    ----------
    network : Network
        The communication graph.
    own : PairStructure or None
        The rank's target blocks (every other block empty), global agent
        indices, its own pair indices (ascending global order); None once
        :meth:`part` has made the rank's part of it.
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
    network: Network
    own: PairStructure | None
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
    def structure(self) -> Blocks:
        """The run's blocks (bounds and extreme eigenvalues), as the premises read them."""
        return Blocks(self.network, self.pair_ptr, self.design.eig_min, self.design.eig_max)

    def initial_view(self) -> LoopState:
        """The run's initial state for reading (:meth:`khop.system.System.initial_view`)."""
        n_pairs = int(self.pair_ptr[-1])
        return initial_loop_state(self.scenario, self.team, self.x0, n_pairs, view=True)

    def part(self, rank: int, ranks: int) -> LocalPart:
        """This rank's :class:`~khop.engines.mpi.partition.LocalPart` (its blocks, in local
        indices, and the halo plan), made once: it takes :attr:`own`'s arrays as they are
        (no second copy of the blocks), and :attr:`own` is None after."""
        own = self.own
        if own is None:
            raise RuntimeError("RankBuild.part() was called already: its blocks are spent")
        object.__setattr__(self, "own", None)  # the part holds what the steps need of it
        rows = np.arange(own.n_pairs)
        return share(
            own, rows, rows, self.pairs, self.pair_ptr, self.controller, self.design,
            self.team, self.membership, rank, ranks, own_blocks=True,
        )  # fmt: skip

    def initial_state(self, part: LocalPart) -> LoopState:
        """``part``'s rows of the run's initial state (:meth:`khop.system.System.initial_state`)."""
        x = self.x0[part.agents]
        return initial_loop_state(self.scenario, self.team, x, len(part.pairs))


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
    release_free_memory()  # the build's temporaries, before the steps' arrays
    system, seconds = built.system, clock.finish()
    if system is not None:
        system = replace_cached(system, warnings=messages, setup_seconds=seconds)
    return dataclasses.replace(built, system=system, setup_seconds=seconds)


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
        check = pair_count_check(scenario, n, team.dim, team.input_dim, None, len(network.edges))
        return pair_structure(
            network, net.k, scheme or obs.scheme, phase=phase, on_pairs=check,
            targets=membership == rank,
        )  # fmt: skip

    own = _within(scenario, transport, blocks)
    # From here: each local step under a checkpoint, each collective outside any (a rank
    # that fails is heard at the next checkpoint; nobody waits in a collective alone).
    own_sizes = np.diff(own.target_ptr)[agents]
    sizes = gathered(transport, membership, [own_sizes])[0]
    pair_ptr = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
    pairs = np.repeat(pair_ptr[agents] - own.target_ptr[agents], own_sizes) + np.arange(own.n_pairs)
    farthest = max(transport.allgather(int(own.hops.data.max(initial=0))))
    warn_beyond_diameter(farthest, n, net.k)

    phase("controller")
    given, candidates = _within(scenario, transport, lambda: task_candidates_of(scenario, own))
    if candidates is not None:  # generated picks: each rank its rows', from the one stream
        counts = gathered(transport, membership, [candidates[2][agents]])[0].astype(np.int64)
        picked = _within(
            scenario, transport, lambda: task_picks_of(scenario, network, candidates, counts)
        )
        every = np.concatenate(transport.allgather(picked))
        given = ends = unique_pairs(every[:, 0], every[:, 1], n)
    else:  # as written (the first edge beyond k is named as one process names it)
        ends = unique_pairs(given[:, 0], given[:, 1], n) if len(given) else given
    answers = _within(scenario, transport, lambda: task_answers(own, ends, membership, pairs, rank))
    view = task_view(own, ends, transport.allgather(answers), int(pair_ptr[-1]))

    def law():
        task = {"task_edges": None, "task_index": given}
        return controller_of(scenario, view, team, task), initial_states(scenario, n)

    controller, x0 = _within(scenario, transport, law)

    phase("observer design")
    mine = membership == rank
    step = _within(
        scenario, transport,
        lambda: guarded_design(
            scenario, lambda: design_first(own, team, obs, controller, x0, mine)
        ),
    )  # fmt: skip
    whole = None if step.shared is None else gathered(transport, membership, step.shared)
    rank_design, names = _within(
        scenario, transport,
        lambda: guarded_design(scenario, lambda: design_second(own, team, obs, step, whole)),
    )  # fmt: skip
    values = gathered(transport, membership, [getattr(rank_design, f)[mine] for f in names])
    design = _within(
        scenario, transport, lambda: design_whole(rank_design, names, values, network.labels)
    )
    for message in design.warnings:
        warnings.warn(message, KhopWarning, stacklevel=2)
    send = _within(scenario, transport, lambda: own.estimator.astype(float))
    estimator = gather_estimators(transport, send, membership, pair_ptr)  # to rank 0
    system = None
    if rank == 0:
        phase("plant step bound")
        system = _within(
            scenario, transport,
            lambda: output_system(scenario, own, estimator, pair_ptr, team, controller, design,
                                  x0),
        )  # fmt: skip
    else:
        _within(scenario, transport, lambda: None)
    return RankBuild(
        scenario, network, own, pairs, pair_ptr, membership, team, controller, design, x0, system
    )


def prepare_built(build, transport: Transport) -> RankSetup:
    """:func:`prepare_rank` for a run the ranks built each their share of
    (:func:`khop.engines.mpi.build.build_rank`): rank 0 checks the run on its
    :class:`~khop.system.System`, each rank lays out its own part.

    Each rank's set-up time (its build's phases, as ``build_system``'s are
    counted, and its part's layout) goes to the summary's ``engine`` block
    (``rank_setup_s``, with ``rank_pairs``).

    Raises
    ------
    RankFailure
        On every rank, when any rank failed.
    """
    sim, system = build.scenario.simulation, build.system
    parted = [0.0]  # the part's wall time: with the build's phases, the rank's set-up

    def checks():
        check_method(sim.method)
        if system is not None:  # rank 0's: the others hold no System
            require_ideal(system, "the MPI engine")
            system.check_step()
            # Memory: each rank checked its own share's estimate when its pairs were known
            # (its pairs, the whole run's recording); a 1-process check here would refuse
            # what the ranks were started to hold.

    agree(transport, checks)

    def share() -> RankSetup:
        started = time.perf_counter()
        part = build.part(transport.rank, transport.size)
        parted[0] = time.perf_counter() - started
        initial = build.initial_state(part)
        return rank_setup(transport, build, part, initial, build.membership, build.pair_ptr)

    setup = agree(transport, share)
    release_free_memory()  # the blocks' arrays the part did not take (hops, pair_of, ...)
    # As build_system's phases count one process's set-up: the method's own set-up, the
    # monitor and the checks are the run's, on one process as here.
    seconds = sum(s for _, s in build.setup_seconds) + parted[0]
    facts = transport.allgather((seconds, len(setup.part.pairs)))
    info = {"rank_setup_s": [s for s, _ in facts], "rank_pairs": [p for _, p in facts]}
    return dataclasses.replace(setup, info=info)


def simulate_ranks(
    scenario, transport: Transport, *, progress: Callable[[int, int], None] | None = None
) -> SimulationResult | None:
    """Build and run ``scenario`` on every rank of ``transport``, each rank building only its
    share (:func:`khop.engines.mpi.build.build_rank`); rank 0 gets the result.

    The result's floats equal :func:`khop.simulate`'s, bit for bit with the Euler method (the
    implicit one to round-off: docs/mpi.md); its system is rank 0's
    :func:`~khop.engines.mpi.output.output_system`, which describes the run but cannot step it.

    Raises
    ------
    RankFailure
        On every rank, when any rank failed.
    """
    build = build_rank(scenario, transport)
    setup = prepare_built(build, transport)
    system = build.system if transport.rank == 0 else build
    trajectory = run_rank(system, transport, setup, progress=progress)
    return None if trajectory is None else check_measurable(SimulationResult(system, trajectory))
