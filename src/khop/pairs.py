"""The sparse, vectorised parts of the pair structure: hop levels, terms, block spectra.

Every function here works on sparse matrices and flat arrays, in time and
memory that follow the pairs (and the pairs within k hops), never ``n x n``:
the breadth-first search from every agent at once bounded at k hops
(:func:`hop_levels`), each pair's innovation terms (:class:`InnovationTerms`)
and the spectra of the blocks ``M_l``, batched by block size
(:func:`block_spectra`).  :func:`khop.graph.pair_structure` puts them together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = [
    "InnovationTerms",
    "block_extremes",
    "block_spectra",
    "dense_blocks",
    "entries",
    "hop_levels",
    "innovation_terms",
]

#: Batched eigenvalue problems are built in stacks of at most this many floats.
_STACK_FLOATS = 2**23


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


def entries(matrix: sp.csr_array, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``matrix[rows[m], cols[m]]`` for every ``m``, 0 where absent; vectorised, shape (len(rows),).

    scipy's element lookup searches each row's own (sorted) indices, so the
    cost is ``O(m log(row length))`` with the row in cache for runs of the
    same row, and nothing ``n x n`` is formed.
    """
    matrix = sp.csr_array(matrix)
    matrix.sum_duplicates()  # sorted, unique indices within each row
    rows = np.asarray(rows, dtype=np.intp)
    if not len(rows):
        return np.zeros(0, dtype=matrix.dtype)
    return np.asarray(matrix[rows, np.asarray(cols, dtype=np.intp)]).ravel()


def _is_edge(adj: sp.csr_array, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Whether each ``(rows[m], cols[m])`` is an edge of ``adj``."""
    return entries(adj, rows, cols) != 0


@dataclass(frozen=True, slots=True, eq=False)
class InnovationTerms:
    """Each pair's innovation as a sum of differences, in the order agent ``i`` adds them.

    Row ``p = (i, l)`` is ``sum_r (S[source_r] - E_p)`` with ``S = [E; v]``,
    the estimates (``n_pairs`` rows) on the true values (``n`` rows): per
    neighbour ``j`` of ``i``, ascending, ``E_(j, l)`` if ``j`` estimates ``l``
    or (khop scheme) ``v_l`` if ``j`` relays it; then (predecessor) ``v_l``
    when ``i == l``.  Pairs are permuted by descending term count (``order``),
    so the ``r``-th terms of all pairs that have one are a contiguous slice,
    for the first ``counts[r]`` pairs of ``order``.

    Attributes
    ----------
    order, position : ndarray of int, shape (n_pairs,)
        The permutation (ties by pair index) and its inverse.
    counts : ndarray of int, shape (max_terms,)
        Pairs with an ``r``-th term, non-increasing.
    source : ndarray of int, shape (n_terms,)
        Indices into ``S``, rank ``r`` at ``offsets[r]:offsets[r + 1]``.
    offsets : ndarray of int, shape (max_terms + 1,)
    """

    order: np.ndarray
    position: np.ndarray
    counts: np.ndarray
    source: np.ndarray
    offsets: np.ndarray

    def sources_of(self, pair: int) -> np.ndarray:
        """The ``S`` indices of one pair's terms, in summation order."""
        c = int(self.position[pair])
        return self.source[self.offsets[np.flatnonzero(self.counts > c)] + c]


def innovation_terms(estimator, target, adjacency, scheme) -> InnovationTerms:
    """Lay out every pair's terms (:class:`InnovationTerms`), vectorised over pairs."""
    n, n_pairs = adjacency.shape[0], len(estimator)
    adj = adjacency if adjacency.has_sorted_indices else adjacency.sorted_indices()
    # One candidate per (pair, neighbour j of its estimator), j ascending within a pair.
    length = np.diff(adj.indptr)[estimator]
    row = np.repeat(np.arange(n_pairs), length)
    start = np.repeat(adj.indptr[estimator] - np.cumsum(length) + length, length)
    j = adj.indices[start + np.arange(len(row))]
    l = target[row]
    # Pairs are sorted by (target, estimator), so they are the CSR of "pair + 1
    # at [target, estimator]" as they stand: look each (l, j) up there.
    target_ptr = np.searchsorted(target, np.arange(n + 1)).astype(np.intp)
    pair_at = sp.csr_array((np.arange(1, n_pairs + 1), estimator, target_ptr), shape=(n, n))
    q = entries(pair_at, l, j) - 1
    estimates = q >= 0
    # j relays x_l when j ~ l: look (j, l) up among the sorted adjacency keys.
    relays = _is_edge(adj, j, l) if scheme == "khop" else np.zeros_like(estimates)
    row, src = row[estimates | relays], np.where(estimates, q, n_pairs + l)[estimates | relays]
    if scheme == "predecessor":  # the target's own value, after the messages
        own = np.flatnonzero(estimator == target)
        sort = np.argsort(np.concatenate([row, own]), kind="stable")
        row = np.concatenate([row, own])[sort]
        src = np.concatenate([src, n_pairs + target[own]])[sort]
    count = np.bincount(row, minlength=n_pairs)
    rank = np.arange(len(row)) - (np.cumsum(count) - count)[row]
    order = np.argsort(-count, kind="stable").astype(np.intp)
    position = np.empty(n_pairs, dtype=np.intp)
    position[order] = np.arange(n_pairs)
    counts = np.bincount(rank).astype(np.intp) if len(rank) else np.zeros(0, dtype=np.intp)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.intp)
    # The pairs with an r-th term are the first counts[r] of `order` (it sorts by
    # descending count), so a term's slot is offsets[r] + position: a scatter, no sort.
    source = np.empty(len(src), dtype=np.intp)
    source[offsets[rank] + position[row]] = src
    return InnovationTerms(order, position, counts, source, offsets)


def _stacks(M: sp.csr_array, target_ptr: np.ndarray):
    """Dense blocks of ``M``, stacked by size: yields ``(targets, stack)``,
    ``stack[b]`` the block of ``targets[b]``, shape (len(targets), s, s).

    Pairs are grouped by target, so block ``l``'s entries are the contiguous
    run ``M.indptr[target_ptr[l]] : M.indptr[target_ptr[l + 1]]``: each
    stack gathers only its own entries.
    """
    sizes = np.diff(target_ptr)
    rows = np.repeat(np.arange(M.shape[0]), np.diff(M.indptr))
    for size in np.unique(sizes[sizes > 0]):
        group = np.flatnonzero(sizes == size)
        chunk = max(1, _STACK_FLOATS // (size * size))
        for start in range(0, len(group), chunk):
            targets = group[start : start + chunk]
            begin, end = M.indptr[target_ptr[targets]], M.indptr[target_ptr[targets + 1]]
            length = end - begin
            entry = np.repeat(begin - np.cumsum(length) + length, length) + np.arange(length.sum())
            which = np.repeat(np.arange(len(targets)), length)
            first = target_ptr[targets][which]
            stack = np.zeros((len(targets), size, size))
            stack[which, rows[entry] - first, M.indices[entry] - first] = M.data[entry]
            yield targets, stack


def block_spectra(M: sp.csr_array, target_ptr: np.ndarray) -> np.ndarray:
    """Every eigenvalue of every block ``M_l``, batched by block size.

    One LAPACK call per stack of equal-sized blocks; each block's values are
    the ones ``np.linalg.eigvalsh`` gives for it alone (the same routine).

    Returns
    -------
    ndarray, shape (n_pairs,)
        Block ``l``'s eigenvalues, ascending, at ``target_ptr[l]:target_ptr[l + 1]``.
    """
    values = np.empty(M.shape[0])
    for targets, stack in _stacks(M, target_ptr):
        size = stack.shape[1]
        at = target_ptr[targets][:, None] + np.arange(size)
        values[at] = np.linalg.eigvalsh(stack)
    return values


def block_extremes(values: np.ndarray, target_ptr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest of each block's ascending eigenvalues (:func:`block_spectra`).

    Returns
    -------
    eig_min, eig_max : ndarray, shape (n,)
        NaN where a block is empty.
    """
    n = len(target_ptr) - 1
    eig_min, eig_max = np.full(n, np.nan), np.full(n, np.nan)
    live = np.diff(target_ptr) > 0
    eig_min[live] = values[target_ptr[:-1][live]]
    eig_max[live] = values[target_ptr[1:][live] - 1]
    return eig_min, eig_max


def dense_blocks(M: sp.csr_array, target_ptr: np.ndarray) -> tuple[np.ndarray, ...]:
    """Every block ``M_l`` as a dense array, in target order (empty ones ``(0, 0)``)."""
    n = len(target_ptr) - 1
    blocks: list[np.ndarray] = [np.zeros((0, 0))] * n
    for targets, stack in _stacks(M, target_ptr):
        for b, l in enumerate(targets):
            blocks[l] = stack[b]
    return tuple(blocks)
