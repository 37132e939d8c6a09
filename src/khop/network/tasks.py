"""Hops: who is how many hops from whom, the task graphs picked by hops, formation offsets.

:func:`hop_levels` finds every agent's hop distances up to a radius, by
sparse products (the numpy path of :mod:`khop.network.graph`'s search).
``[controller] task = { type = "hops", hops = [2, 3], per_agent = m, seed = s }``
lets each agent pick ``m`` partners, at random among the agents exactly
``h`` hops away for ``h`` in ``hops`` (each at most k, so the observers can
serve it); the task graph is the union of those picks, undirected.
``offsets = { shape = "lattice" | "circle" | "random", spacing = ... }``
places agent ``i`` at the ``i``-th point of the shape.  Both are built with
sparse and vectorised operations, linear in the pairs they touch.

The set-up's compiled loops (here, in :mod:`khop.network.pairs` and
:mod:`khop.network.graph`) are chosen by :func:`numba_kernel` and walk the
graph :func:`renamed` in :func:`locality_order`, so that an agent's
neighbourhood lies close in memory to the last one's.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

from khop.errors import KhopInputError
from khop.network.generators import Network, unique_pairs
from khop.network.jit import compiled

__all__ = [
    "NUMBA_MIN_AGENTS",
    "hop_levels",
    "keys_at",
    "locality_order",
    "numba_kernel",
    "offsets_of",
    "refuse_lonely",
    "renamed",
    "task_candidates",
    "task_edges_of",
    "task_picks",
]

#: From this many agents on the set-up's loops run compiled (:func:`numba_kernel`):
#: importing numba and loading its cached kernels costs about half a second once
#: per process, which a set-up of fewer agents (well under a second) would not repay.
NUMBA_MIN_AGENTS = 20_000


def numba_kernel(function: Callable, agents: int) -> Callable | None:
    """``function`` compiled by numba, or None where the numpy path is taken.

    ``KHOP_KERNEL=numpy`` (the step kernels' switch) keeps every numpy path and
    ``KHOP_KERNEL=numba`` compiles at every size.  ``cache=True`` keeps the
    machine code on disk between processes; no fastmath, so the arithmetic is
    the plain Python's, operation for operation.

    Parameters
    ----------
    function : callable
        Plain Python that numba can compile (its loops run as Python when not).
    agents : int
        The network's size: below :data:`NUMBA_MIN_AGENTS` numba is not even imported.

    Returns
    -------
    callable or None
        None below the threshold, with ``KHOP_KERNEL=numpy``, or without numba
        (or with one that does not import).
    """
    wanted = os.environ.get("KHOP_KERNEL", "").strip().lower()
    if wanted == "numpy" or (wanted != "numba" and agents < NUMBA_MIN_AGENTS):
        return None
    try:
        return compiled(function)
    except ImportError:
        return None


def hop_levels(adjacency, max_hops: int) -> list[sp.csr_array]:
    """Who is exactly ``h`` hops from whom, for ``h = 1..max_hops``.

    A breadth-first search from every agent at once, by sparse products
    bounded at ``max_hops``: memory follows the pairs within that distance,
    never ``n x n``.

    Returns
    -------
    list of scipy.sparse.csr_array of bool, shape (n, n)
        ``levels[h - 1][i, j]`` is true iff ``d(i, j) == h``.
    """
    step = sp.csr_array(adjacency, dtype=np.int8)
    step.data[:] = 1
    n = step.shape[0]
    reached = sp.eye_array(n, dtype=np.int8, format="csr") + step
    frontier = step
    levels = [step.astype(bool)]
    for _ in range(2, max_hops + 1):
        grown = frontier @ step
        grown.data[:] = 1
        # New at this level: reached now but not before (grown - grown * reached).
        fresh = (grown - grown.multiply(reached)).tocsr()
        fresh.eliminate_zeros()
        fresh.data[:] = 1
        levels.append(fresh.astype(bool))
        reached = reached + fresh
        reached.data[:] = 1
        frontier = fresh
    return levels


def locality_order(adjacency: sp.csr_array) -> np.ndarray:
    """The agents in reverse Cuthill-McKee order: neighbours close together.

    Only the order in which the compiled loops visit agents (their results do
    not depend on it): agents' indices carry no geometry (a generated graph's
    are random), so in index order each agent's neighbourhood is a new set of
    cache misses, and in this order mostly the last one's.

    Returns
    -------
    ndarray of int64, shape (n,)
        A permutation of the agents.
    """
    matrix = sp.csr_matrix((np.ones(len(adjacency.indices)), adjacency.indices, adjacency.indptr))
    return reverse_cuthill_mckee(matrix, symmetric_mode=True).astype(np.int64)


def renamed(adjacency: sp.csr_array) -> tuple[np.ndarray, ...]:
    """The adjacency with its agents renamed in :func:`locality_order`, for compiled loops.

    Returns
    -------
    indptr, indices : ndarray of int
        Row ``r``: agent ``order[r]``'s neighbours, by their new names, in
        their old (ascending) order, the order the sums add them in.
    order, rank : ndarray of int, shape (n,)
        The new names' agents, and each agent's new name (int32 below 2^31 agents).
    """
    order = locality_order(adjacency)
    rank = np.empty(len(order), np.int32 if len(order) < 2**31 else np.int64)  # half the bytes
    rank[order] = np.arange(len(order))
    degree = np.diff(adjacency.indptr)[order]
    indptr = np.zeros(len(order) + 1, np.int64)
    np.cumsum(degree, out=indptr[1:])
    entry = np.repeat(adjacency.indptr[order] - indptr[:-1], degree) + np.arange(indptr[-1])
    return indptr, rank[adjacency.indices[entry]], order, rank


def task_edges_of(network: Network, spec, hops=None) -> np.ndarray:
    """The task edges a :class:`~khop.scenario.schema.TaskSpec` picks, as agent index pairs.

    Parameters
    ----------
    network : Network
    spec : TaskSpec
    hops : scipy.sparse.csr_array, optional
        ``d(i, j)`` for agents up to some radius at least ``max(spec.hops)``
        apart (:attr:`khop.network.graph.PairStructure.hops`, already built for the
        run); found by :func:`hop_levels` when not given.

    Returns
    -------
    ndarray of int, shape (m, 2)
        Index pairs ``i < j``, sorted and unique (``network.labels`` names them).

    Raises
    ------
    KhopInputError
        If some agent has no partner at any of the given hop distances.
    """
    if hops is None:
        levels = hop_levels(network.adjacency, max(spec.hops))
        hops = sum(h * level.astype(np.int8) for h, level in enumerate(levels, start=1))
    rows, cols, partners = task_candidates(network, spec, hops)
    refuse_lonely(network, spec, np.flatnonzero(partners == 0))
    key = np.random.default_rng(spec.seed).random(len(rows))
    return unique_pairs(*task_picks(rows, cols, partners, key, spec.per_agent), network.n)


def task_candidates(network: Network, spec, hops) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every agent's candidate partners at ``spec.hops``, row-major (rows, then columns).

    Returns
    -------
    rows, cols : ndarray of int, shape (c,)
        The candidates ``(i, j)``, ``i`` ascending, then ``j``.
    partners : ndarray of int, shape (n,)
        Candidates per agent (0 for a row ``hops`` does not hold).
    """
    if sp.issparse(hops) and hops.format == "csr" and hops.has_canonical_format:
        # Row-major already, as the per-row pick below needs; np.isin's answer, by
        # one comparison per distance.
        wanted = np.zeros(hops.nnz, dtype=bool)
        for h in set(spec.hops):
            wanted |= hops.data == h
        partners = np.diff(np.concatenate([[0], np.cumsum(wanted)])[hops.indptr])
        rows = np.repeat(np.arange(network.n, dtype=hops.indices.dtype), partners)
        cols = hops.indices[wanted]
    else:
        found = sp.coo_array(hops)
        wanted = np.isin(found.data, list(spec.hops))
        order = np.lexsort((found.col[wanted], found.row[wanted]))  # row-major order
        rows, cols = found.row[wanted][order], found.col[wanted][order]
        partners = np.bincount(rows, minlength=network.n)
    return rows, cols, partners


def refuse_lonely(network: Network, spec, lonely: np.ndarray) -> None:
    """Raise, naming the first few, if some agents (``lonely``, ascending) have no partner."""
    if lonely.size:
        shown = ", ".join(repr(network.labels[i]) for i in lonely[:5])
        raise KhopInputError(
            f"[controller] task: {lonely.size} agent(s) have no partner at hops "
            f"{list(spec.hops)} (e.g. {shown}); add hop distances or use task_edges"
        )


def task_picks(rows, cols, partners, key, per_agent: int) -> tuple[np.ndarray, np.ndarray]:
    """Each row's ``per_agent`` candidates of smallest ``key`` (ties: the first), as (rows, cols).

    ``key`` holds one uniform draw per candidate, in the candidates' order:
    the scenario's generator drawn over every agent's candidates in turn
    (an MPI rank draws only its own rows' share: :func:`keys_at`).
    """
    pick = numba_kernel(_first_picks, len(partners))
    if pick is not None:  # compiled: each row's few smallest keys, without a global sort
        keep = np.zeros(len(rows), dtype=bool)
        pick(np.concatenate([[0], np.cumsum(partners)]), key, per_agent, keep)
        return rows[keep], cols[keep]
    order = np.lexsort((key, rows))  # random order within each row
    rows, cols = rows[order], cols[order]
    start = np.searchsorted(rows, np.arange(len(partners)))
    keep = np.arange(len(rows)) - start[rows] < per_agent
    return rows[keep], cols[keep]


def keys_at(seed: int, positions: np.ndarray, chunk: int = 2**22) -> np.ndarray:
    """``default_rng(seed).random(total)[positions]`` without the whole draw held at once.

    ``positions`` ascending: the draws are made in chunks and each keeps its
    share, so the floats are those of one draw over every candidate.
    """
    rng, out, done = np.random.default_rng(seed), np.empty(len(positions)), 0
    for start in range(0, int(positions[-1]) + 1 if len(positions) else 0, chunk):
        stop = np.searchsorted(positions, start + chunk)
        values = rng.random(min(chunk, int(positions[-1]) + 1 - start))
        out[done:stop] = values[positions[done:stop] - start]
        done = stop
    return out


def _first_picks(row_ptr, key, per_agent, keep) -> None:
    """Mark in ``keep`` each row's first ``per_agent`` entries in a stable sort by ``key``:
    those that ``np.lexsort((key, rows))`` puts first (plain Python that numba compiles).

    A few picks are found by as many scans for the smallest key not yet kept
    (the first of equal ones, as a stable sort has it); more, by a sort.
    """
    for r in range(len(row_ptr) - 1):
        start, stop = row_ptr[r], row_ptr[r + 1]
        if stop - start <= per_agent:
            keep[start:stop] = True
        elif per_agent <= 4:
            for _ in range(per_agent):
                best = -1
                for m in range(start, stop):
                    if not keep[m] and (best < 0 or key[m] < key[best]):
                        best = m
                keep[best] = True
        else:
            ranked = np.argsort(key[start:stop], kind="mergesort")
            for t in range(per_agent):
                keep[start + ranked[t]] = True


def offsets_of(spec, n: int, width: int) -> np.ndarray:
    """Formation offsets of an :class:`~khop.scenario.schema.OffsetsSpec`, shape (n, width)."""
    if spec.shape == "lattice":
        side = math.ceil(n ** (1.0 / width) - 1e-9)
        digits = np.arange(n)[:, None] // side ** np.arange(width)[None, :] % side
        points = digits * spec.spacing
    elif spec.shape == "circle":
        if width < 2:
            raise KhopInputError("[controller] offsets.shape = 'circle' needs 2 or more positions")
        # Neighbours on the circle `spacing` apart: radius spacing / (2 sin(pi / n)).
        radius = spec.spacing / (2 * math.sin(math.pi / n))
        angle = 2 * math.pi * np.arange(n) / n
        points = np.zeros((n, width))
        points[:, 0], points[:, 1] = radius * np.cos(angle), radius * np.sin(angle)
    else:  # random: a box whose side keeps one agent per spacing^width
        side = spec.spacing * n ** (1.0 / width)
        points = np.random.default_rng(spec.seed).uniform(0, side, size=(n, width))
    return points - points.mean(axis=0)
