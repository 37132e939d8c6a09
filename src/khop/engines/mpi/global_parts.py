"""The run's O(n) parts, put together from the ranks' shares (:mod:`khop.engines.mpi.build`).

Small collectives, each the same on every rank: per-agent arrays gathered
(:func:`gathered`), the task picks drawn each at its place in the one stream
(:func:`task_ends`), each task edge's facts from its target's owner
(:func:`task_view`), and the design (:func:`shared_design`).
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from khop.control.design import ObserverDesign, bound_warnings, design_observer
from khop.control.from_scenario import design_arguments
from khop.control.premises import premise_bounds
from khop.control.task_edges import task_edge_ends
from khop.engines.mpi.transport import Transport
from khop.errors import KhopWarning
from khop.network.generators import Network, unique_pairs
from khop.network.graph import PairStructure, block_of
from khop.network.pairs import entries
from khop.network.tasks import keys_at, refuse_lonely, task_candidates, task_picks
from khop.scenario.spec import Scenario

__all__ = ["Blocks", "TaskView", "gathered", "shared_design", "task_ends", "task_view"]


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


def gathered(transport: Transport, membership: np.ndarray, arrays: list) -> list[np.ndarray]:
    """Per-agent arrays, each given as this rank's agents' rows, whole on every rank (floats)."""
    mine = np.stack([np.asarray(a, dtype=float) for a in arrays])
    out = [np.empty(len(membership)) for _ in arrays]
    for r, part in enumerate(transport.allgather(mine)):
        rows = np.flatnonzero(membership == r)
        for value, column in zip(out, part, strict=True):
            value[rows] = column
    return out


def task_ends(scenario: Scenario, own: PairStructure, membership, transport) -> np.ndarray:
    """The task edges as index pairs ``i < j``, sorted and unique, the same on every rank.

    Generated picks: every rank picks for its own rows, drawing their keys
    at their places in the one stream over every agent's candidates.
    """
    ctrl, network = scenario.controller, own.network
    if ctrl.task is None:
        ends = task_edge_ends(network, ctrl.task_edges)
        return unique_pairs(ends[:, 0], ends[:, 1], network.n) if len(ends) else ends
    rows, cols, partners = task_candidates(network, ctrl.task, own.hops)
    counts = gathered(transport, membership, [partners[membership == transport.rank]])[0]
    counts = counts.astype(np.int64)
    refuse_lonely(network, ctrl.task, np.flatnonzero(counts == 0))
    starts = np.concatenate([[0], np.cumsum(counts)])
    mine = np.repeat(starts[:-1] - np.concatenate([[0], np.cumsum(partners)])[:-1], partners)
    key = keys_at(ctrl.task.seed, mine + np.arange(len(rows)))
    picked = np.stack(task_picks(rows, cols, partners, key, ctrl.task.per_agent), axis=1)
    every = np.concatenate(transport.allgather(picked.astype(np.int64)))
    return unique_pairs(every[:, 0], every[:, 1], network.n)


def task_view(own, ends, membership, pairs, n_pairs, transport) -> TaskView:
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


def shared_design(own, team, obs, controller, x0, membership, transport) -> ObserverDesign:
    """The design of the rank's targets, then gathered whole (module docstring)."""
    input_bound, rate = premise_bounds(own, team, obs, controller, x0)
    arguments = design_arguments(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)  # worded over the whole team below
        if callable(rate):  # "auto": d_udot,i reads its partners' gains, on other ranks too
            first = design_observer(own, team, **arguments, input_bound=input_bound)
            omega, theta, bound, error0, lmin, lmax, size = gathered(
                transport, membership,
                [a[membership == transport.rank] for a in (
                    first.omega, first.theta, np.broadcast_to(rate.keywords["input_bound"],
                                                              (len(membership),)),
                    rate.keywords["state_error0"], own.eig_min, own.eig_max, own.block_sizes(),
                )],
            )  # fmt: skip
            whole = Blocks(own.network, np.concatenate([[0], np.cumsum(size)]), lmin, lmax)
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
    values = gathered(transport, membership, [getattr(design, name)[mine] for name in per_target])
    merged = dict(zip(per_target, values, strict=True))
    merged["block_size"] = merged["block_size"].astype(design.block_size.dtype)
    per = merged["euler_dt_max_per_target"]
    merged["euler_dt_max"] = float(np.min(per, initial=np.inf))
    whole = dataclasses.replace(design, **merged)
    return dataclasses.replace(whole, warnings=bound_warnings(whole, own.network.labels))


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
