"""The sparse, vectorised parts of the pair structure: hop levels, terms, block spectra.

Every function here works on sparse matrices and flat arrays, in time and
memory that follow the pairs (and the pairs within k hops), never ``n x n``:
the breadth-first search from every agent at once bounded at k hops
(:func:`hop_levels`), each pair's innovation terms (:class:`InnovationTerms`)
and the spectra of the blocks ``M_l``, batched by block size
(:func:`block_spectra`).  :func:`khop.network.graph.pair_structure` puts them together.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = [
    "PhaseClock",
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


#: Candidate terms examined at once: bounds the set-up's working memory
#: (about 40 bytes a candidate) whatever the number of pairs.
_CHUNK_CANDIDATES = 2**20


def innovation_terms(estimator, target, adjacency, scheme) -> tuple[InnovationTerms, sp.csr_array]:
    """Lay out every pair's terms (:class:`InnovationTerms`) and ``M = blockdiag(L_l + H_l)``.

    Vectorised over pairs, in chunks of consecutive pairs so that the working
    memory stays bounded (:data:`_CHUNK_CANDIDATES`): a candidate is a
    (pair, neighbour of its estimator) and becomes a term when the neighbour
    estimates the target or relays it.  ``M`` has, per pair, ``-1`` for each
    estimate the pair receives and its number of terms on the diagonal.

    Returns
    -------
    terms : InnovationTerms
    M : scipy.sparse.csr_array, shape (n_pairs, n_pairs)
    """
    n, n_pairs = adjacency.shape[0], len(estimator)
    adj = adjacency if adjacency.has_sorted_indices else adjacency.sorted_indices()
    # Pairs are sorted by (target, estimator), so they are the CSR of "pair + 1
    # at [target, estimator]" as they stand: look each (l, j) up there.
    target_ptr = np.searchsorted(target, np.arange(n + 1)).astype(np.intp)
    pair_at = sp.csr_array((np.arange(1, n_pairs + 1), estimator, target_ptr), shape=(n, n))
    length = np.diff(adj.indptr)[estimator]
    ends = np.cumsum(length)
    cuts = np.searchsorted(
        ends, np.arange(_CHUNK_CANDIDATES, int(ends[-1:].sum()), _CHUNK_CANDIDATES)
    )
    bounds = np.unique(np.concatenate([[0], cuts, [n_pairs]])).tolist()
    chunks = [
        _chunk_terms(a, b, estimator, target, length, adj, pair_at, scheme)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]
    count = np.zeros(n_pairs, dtype=np.intp)  # terms per pair
    coupled = np.zeros(n_pairs, dtype=np.intp)  # of them, other pairs' estimates
    for a, b, here, src in chunks:
        count[a:b], coupled[a:b] = (
            here,
            np.bincount(np.repeat(np.arange(b - a), here)[src < n_pairs], minlength=b - a),
        )
    order = np.argsort(-count, kind="stable").astype(np.intp)
    position = np.empty(n_pairs, dtype=np.intp)
    position[order] = np.arange(n_pairs)
    max_terms = int(count.max(initial=0))
    counts = np.bincount(count, minlength=max_terms + 1)[::-1].cumsum()[::-1][1:].astype(np.intp)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.intp)
    source = np.empty(int(offsets[-1]), dtype=np.intp)
    # M row by row: each pair's coupled sources and its diagonal.
    indptr = np.concatenate([[0], np.cumsum(coupled + 1)])
    index_type = np.int32 if indptr[-1] < 2**31 and n_pairs < 2**31 else np.int64
    indices, data = np.empty(int(indptr[-1]), dtype=index_type), np.empty(int(indptr[-1]))
    while chunks:  # each chunk's terms are freed once placed
        a, b, here, src = chunks.pop(0)
        row = np.repeat(np.arange(b - a), here)
        rank = np.arange(len(row)) - (np.cumsum(here) - here)[row]
        # The pairs with an r-th term are the first counts[r] of `order` (it sorts by
        # descending count), so a term's slot is offsets[r] + position: a scatter, no sort.
        source[offsets[rank] + position[a + row]] = src
        _laplacian_rows(a, row, src, here, n_pairs, indptr, indices, data)
    M = sp.csr_array((data, indices, indptr.astype(index_type)), shape=(n_pairs, n_pairs))
    M.eliminate_zeros()  # a pair without terms (none in a connected graph) keeps no diagonal
    return InnovationTerms(order, position, counts, source, offsets), M


def _chunk_terms(a, b, estimator, target, length, adj, pair_at, scheme):
    """Terms of pairs ``a..b-1``: ``(a, b, terms per pair, sources)``, pair-major, in
    summation order."""
    n_pairs = len(estimator)
    est, ln = estimator[a:b], length[a:b]
    row = np.repeat(np.arange(b - a, dtype=np.intp), ln)
    # One candidate per (pair, neighbour j of its estimator), j ascending within a pair.
    start = np.repeat(adj.indptr[est] - np.cumsum(ln) + ln, ln)
    j = adj.indices[start + np.arange(len(row))]
    l = target[a + row]
    q = entries(pair_at, l, j) - 1
    estimates = q >= 0
    # j relays x_l when j ~ l.
    relays = _is_edge(adj, j, l) if scheme == "khop" else np.zeros_like(estimates)
    keep = estimates | relays
    row, src = row[keep], np.where(estimates, q, n_pairs + l)[keep]
    if scheme == "predecessor":  # the target's own value, after the messages
        own = np.flatnonzero(est == target[a:b])
        sort = np.argsort(np.concatenate([row, own]), kind="stable")
        row = np.concatenate([row, own])[sort]
        src = np.concatenate([src, n_pairs + target[a + own]])[sort]
    # Rows are ascending: their counts say them.  Sources fit 32 bits below 2^31 rows.
    small = n_pairs + adj.shape[0] < 2**31
    return a, b, np.bincount(row, minlength=b - a), src.astype(np.int32 if small else np.intp)


def _laplacian_rows(a, row, src, count, n_pairs, indptr, indices, data) -> None:
    """Write rows ``a..`` of ``M`` (CSR ``indptr, indices, data``), columns ascending.

    ``row`` is each term's pair less ``a``.  A pair's coupled sources (other
    pairs' estimates) are ascending already (neighbours ascending, and within
    a target pairs follow their estimators), so the diagonal, the pair's
    number of terms, only has to be slotted in among them.
    """
    coupled = src < n_pairs
    c_row, c_src = row[coupled], src[coupled]
    size = len(count)
    per_row = np.bincount(c_row, minlength=size)
    k = np.arange(len(c_row)) - (np.cumsum(per_row) - per_row)[c_row]
    own = a + c_row
    below = np.bincount(c_row[c_src < own], minlength=size)
    ptr = indptr[a : a + size]
    at = ptr[c_row] + k + (c_src > own)
    indices[at], data[at] = c_src, -1.0
    at = ptr + below
    indices[at], data[at] = a + np.arange(size), count


def _stacks(M: sp.csr_array, target_ptr: np.ndarray):
    """Dense blocks of ``M``, stacked by size: yields ``(targets, stack)``,
    ``stack[b]`` the block of ``targets[b]``, shape (len(targets), s, s).

    Pairs are grouped by target, so block ``l``'s rows are the pairs
    ``target_ptr[l] : target_ptr[l + 1]``: each stack gathers only its own
    entries, in memory bounded by :data:`_STACK_FLOATS`.
    """
    sizes = np.diff(target_ptr)
    row_length = np.diff(M.indptr)
    for size in np.unique(sizes[sizes > 0]):
        group = np.flatnonzero(sizes == size)
        chunk = max(1, _STACK_FLOATS // (size * size))
        for start in range(0, len(group), chunk):
            targets = group[start : start + chunk]
            first = target_ptr[targets]
            pairs = (first[:, None] + np.arange(size)).ravel()
            length = row_length[pairs]
            entry = np.repeat(M.indptr[pairs] - np.cumsum(length) + length, length)
            entry += np.arange(len(entry))
            rows = np.repeat(pairs, length)
            which = np.repeat(np.repeat(np.arange(len(targets)), size), length)
            offset = first[which]
            stack = np.zeros((len(targets), size, size))
            stack[which, rows - offset, M.indices[entry] - offset] = M.data[entry]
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


class PhaseClock:
    """Names the current set-up phase to a callback and times each phase.

    The set-up's steps (:func:`khop.network.graph.pair_structure` among them)
    call it with each phase's name; :meth:`finish` gives ``((name, seconds), ...)``.
    """

    def __init__(self, callback: Callable[[str], None] | None):
        self.callback = callback
        self.times: list[tuple[str, float]] = []
        self.name: str | None = None
        self.started = time.perf_counter()

    def __call__(self, name: str) -> None:
        self._close()
        self.name, self.started = name, time.perf_counter()
        if self.callback is not None:
            self.callback(name)

    def _close(self) -> None:
        if self.name is not None:
            self.times.append((self.name, time.perf_counter() - self.started))
            self.name = None

    def finish(self) -> tuple[tuple[str, float], ...]:
        self._close()
        return tuple(self.times)
