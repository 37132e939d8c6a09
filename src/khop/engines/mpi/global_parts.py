"""The run's O(n) parts, put together from the ranks' shares (:mod:`khop.engines.mpi.build`).

Each step here is local to a rank; :func:`khop.engines.mpi.build.build_rank`
runs them under checkpoints (``agree``) and the collectives between them
outside any, so that a rank that fails is heard at the next checkpoint and
no rank waits in a collective the others never reach: per-agent arrays
gathered (:func:`gathered`), the task picks drawn each at its place in the one
stream (:func:`task_candidates_of`, :func:`task_picks_of`), each task edge's facts
from its target's owner (:func:`task_answers`, :func:`task_view`), and the
design in two passes (:func:`design_first`, :func:`design_second`,
:func:`design_whole`).
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.control.design import ObserverDesign, bound_warnings, design_observer
from khop.control.from_scenario import controller_error, design_arguments
from khop.control.premises import premise_bounds
from khop.control.task_edges import task_edge_ends
from khop.engines.mpi.transport import Transport
from khop.errors import KhopInputError, KhopWarning
from khop.network.generators import Network
from khop.network.graph import PairStructure, block_of, hop_distance
from khop.network.pairs import entries
from khop.network.tasks import keys_at, refuse_lonely, task_candidates, task_picks
from khop.scenario.spec import Scenario

__all__ = [
    "Blocks",
    "DesignStep",
    "TaskView",
    "design_first",
    "design_second",
    "design_whole",
    "gathered",
    "task_answers",
    "task_candidates_of",
    "task_picks_of",
    "task_view",
]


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
        return hop_distance(self.hops, self.network.adjacency, i, j)


def gathered(transport: Transport, membership: np.ndarray, arrays: list) -> list[np.ndarray]:
    """Per-agent arrays, each given as this rank's agents' rows, whole on every rank (floats)."""
    mine = np.stack([np.asarray(a, dtype=float) for a in arrays])
    out = [np.empty(len(membership)) for _ in arrays]
    for r, part in enumerate(transport.allgather(mine)):
        rows = np.flatnonzero(membership == r)
        for value, column in zip(out, part, strict=True):
            value[rows] = column
    return out


def task_candidates_of(scenario: Scenario, own: PairStructure):
    """A rank's local first step towards the task edges: ``(given, candidates)``.

    ``given``: the ``task_edges`` as index pairs, as written (None for generated
    picks); ``candidates``: :func:`task_candidates` of the rank's rows (None for
    given edges).
    """
    ctrl = scenario.controller
    if ctrl.task is None:
        try:
            return task_edge_ends(own.network, ctrl.task_edges), None
        except KhopInputError as exc:
            raise controller_error(exc) from None
    return None, task_candidates(own.network, ctrl.task, own.hops)


def task_picks_of(scenario: Scenario, network: Network, candidates, counts) -> np.ndarray:
    """A rank's picks, shape (p, 2), once every agent's candidate ``counts`` are known:
    its rows' keys drawn at their places in the one stream over every agent's candidates."""
    spec = scenario.controller.task
    rows, cols, partners = candidates
    refuse_lonely(network, spec, np.flatnonzero(counts == 0))
    starts = np.concatenate([[0], np.cumsum(counts)])
    mine = np.repeat(starts[:-1] - np.concatenate([[0], np.cumsum(partners)])[:-1], partners)
    key = keys_at(spec.seed, mine + np.arange(len(rows)))
    return np.stack(task_picks(rows, cols, partners, key, spec.per_agent), axis=1).astype(np.int64)


def task_answers(own: PairStructure, ends, membership, pairs, rank: int) -> np.ndarray:
    """What this rank answers of the task edges (``ends`` unique): for each directed edge
    whose target is its own, the distance and the global pair index + 1, shape (3, a)."""
    rows, cols = _directed(ends)
    asked = np.flatnonzero(membership[cols] == rank)  # row cols[m] is this rank's
    distance = entries(own.hops, cols[asked], rows[asked]).astype(np.int64)  # d is symmetric
    local = entries(own.pair_of, rows[asked], cols[asked]).astype(np.int64)
    index = np.zeros(len(local), np.int64)
    hit = local > 0
    index[hit] = pairs[local[hit] - 1] + 1
    return np.stack([asked.astype(np.int64), distance, index])


def task_view(own: PairStructure, ends, answers, n_pairs: int) -> TaskView:
    """The :class:`TaskView` of the task edges ``ends`` from every rank's :func:`task_answers`."""
    network, n = own.network, own.network.n
    rows, cols = _directed(ends)
    d, p = np.zeros(len(rows), np.int64), np.zeros(len(rows), np.int64)
    for at, dist, idx in answers:
        d[at], p[at] = dist, idx
    hops = sp.csr_array((d[d > 0].astype(np.int8), (rows[d > 0], cols[d > 0])), shape=(n, n))
    pair_of = sp.csr_array((p[p > 0], (rows[p > 0], cols[p > 0])), shape=(n, n))
    return TaskView(network, own.k, hops, pair_of, n_pairs)


def _directed(ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows = np.concatenate([ends[:, 0], ends[:, 1]]).astype(np.intp)
    return rows, np.concatenate([ends[:, 1], ends[:, 0]]).astype(np.intp)


@dataclass(frozen=True, slots=True, eq=False)
class DesignStep:
    """Between the design's passes: the premises' bounds, and what goes to every rank."""

    input_bound: object
    rate: object
    first: ObserverDesign | None  # the first pass (``input_rate_bound = "auto"`` only)
    shared: list | None  # this rank's rows of the arrays the rate bound reads


def design_first(own, team, obs, controller, x0, mine) -> DesignStep:
    """The premises' bounds and, for ``input_rate_bound = "auto"`` (which reads the partners'
    gains, on other ranks too), a first pass whose gains every rank will read."""
    input_bound, rate = premise_bounds(own, team, obs, controller, x0)
    if not callable(rate):
        return DesignStep(input_bound, rate, None, None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)  # worded over the whole team at the end
        first = design_observer(own, team, **design_arguments(obs), input_bound=input_bound)
    bound = np.broadcast_to(rate.keywords["input_bound"], (len(mine),))
    shared = [first.omega, first.theta, bound, rate.keywords["state_error0"]]
    shared += [own.eig_min, own.eig_max, own.block_sizes()]
    return DesignStep(input_bound, rate, first, [a[mine] for a in shared])


def design_second(own, team, obs, step: DesignStep, whole: list | None):
    """The rank's design (``whole``: the gathered :attr:`DesignStep.shared`), and its rows
    of each per-target array, for every rank: ``(design, names, rows)``."""
    rate = step.rate
    if whole is not None:  # d_udot computed whole, as one process does it in its design order
        omega, theta, bound, error0, lmin, lmax, size = whole
        blocks = Blocks(own.network, np.concatenate([[0], np.cumsum(size)]), lmin, lmax)
        rate = rate.func(
            blocks, *rate.args[1:], input_bound=bound, state_error0=error0,
            omega=omega, theta=theta, G=step.first.G,
        )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)  # worded over the whole team at the end
        design = design_observer(
            own, team, **design_arguments(obs), input_bound=step.input_bound, input_rate_bound=rate
        )
    n = own.network.n
    names = [  # the (n,) arrays; G, the scalars and the warnings are every rank's
        f.name for f in dataclasses.fields(design)
        if isinstance(getattr(design, f.name), np.ndarray)
        and np.shape(getattr(design, f.name)) == (n,)
    ]  # fmt: skip
    return design, names


def design_whole(design: ObserverDesign, names: list[str], values: list, labels) -> ObserverDesign:
    """The rank's design with every per-target array gathered whole, the Euler bound the
    smallest of all, and the gain warnings worded over the whole team."""
    merged = dict(zip(names, values, strict=True))
    merged["block_size"] = merged["block_size"].astype(design.block_size.dtype)
    merged["euler_dt_max"] = float(np.min(merged["euler_dt_max_per_target"], initial=np.inf))
    whole = dataclasses.replace(design, **merged)
    return dataclasses.replace(whole, warnings=bound_warnings(whole, labels))


@dataclass(frozen=True, slots=True, eq=False)
class Blocks:
    """The run's blocks as ``auto_input_rate_bound`` reads them: sizes and extreme eigenvalues."""

    network: Network
    target_ptr: np.ndarray
    eig_min: np.ndarray
    eig_max: np.ndarray

    def block_sizes(self) -> np.ndarray:
        return np.diff(self.target_ptr)

    def target_of(self, pairs: np.ndarray) -> np.ndarray:
        return block_of(self.target_ptr, pairs)

    @property
    def n_pairs(self) -> int:
        return int(self.target_ptr[-1])
