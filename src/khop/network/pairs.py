"""Each pair's innovation terms, ``M = blockdiag(M_l)`` and the blocks' spectra, sparse.

Every function here works on sparse matrices and flat arrays, in time and
memory that follow the pairs, never ``n x n``: each pair's innovation terms
(:class:`InnovationTerms`) and the spectra of the blocks ``M_l``, batched by
block size (:func:`block_spectra`).  :func:`khop.network.graph.pair_structure`
puts them together with the hop levels (:func:`hop_levels`, re-exported).

From :data:`NUMBA_MIN_AGENTS` agents on, with numba installed (the ``fast``
extra), the loops that numpy does through sorts and sparse look-ups run
compiled (:func:`numba_kernel`), visiting the agents in :func:`locality_order`:
the same integers and floats, every array the numpy path's bit for bit
(``tests/test_setup_speed_pairs.py``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.network.tasks import NUMBA_MIN_AGENTS, hop_levels, locality_order, numba_kernel, renamed

__all__ = [
    "NUMBA_MIN_AGENTS",
    "PhaseClock",
    "InnovationTerms",
    "block_spectra",
    "dense_blocks",
    "entries",
    "hop_levels",
    "innovation_terms",
    "locality_order",
    "numba_kernel",
]

#: Batched eigenvalue problems are built in stacks of at most this many floats.
_STACK_FLOATS = 2**20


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


def innovation_terms(
    estimator, target, adjacency, scheme, *, graph=None
) -> tuple[InnovationTerms, sp.csr_array]:
    """Lay out every pair's terms (:class:`InnovationTerms`) and ``M = blockdiag(L_l + H_l)``.

    A candidate is a (pair, neighbour of its estimator) and becomes a term
    when the neighbour estimates the target or relays it.  ``M`` has, per
    pair, ``-1`` for each estimate the pair receives and its number of terms
    on the diagonal.  Compiled for large networks (:func:`_pair_terms`, on
    the adjacency ``graph`` :func:`renamed`, found if not given), else
    vectorised over pairs, in chunks of consecutive pairs so that the working
    memory stays bounded (:data:`_CHUNK_CANDIDATES`): the same arrays.

    Returns
    -------
    terms : InnovationTerms
    M : scipy.sparse.csr_array, shape (n_pairs, n_pairs)
    """
    n, n_pairs = adjacency.shape[0], len(estimator)
    adj = adjacency if adjacency.has_sorted_indices else adjacency.sorted_indices()
    target_ptr = np.searchsorted(target, np.arange(n + 1)).astype(np.intp)
    walk = numba_kernel(_pair_terms, n)
    if walk is not None and adj.has_canonical_format and np.all(adj.data != 0):
        indptr, indices, order, rank = renamed(adj) if graph is None else graph
        # Each pair's terms, pair-major, in one slot per neighbour of its estimator (and
        # one for its own value), each as its place in the target's block (-1: the relayed
        # truth).  The narrowest integers that hold them, and temporaries updated in place:
        # fresh memory costs a page fault per 4 KiB, gigabytes of them at 10^6 agents.
        length = np.diff(adj.indptr).astype(np.int32)[estimator]
        length += 1
        terms = int(length.sum(dtype=np.int64))
        small = np.int32 if max(n_pairs + n, terms) < 2**31 else np.int64
        room = np.zeros(n_pairs + 1, small)
        np.cumsum(length, out=room[1:])
        del length
        block = np.int16 if np.diff(target_ptr).max(initial=0) < 2**15 else small
        found = np.empty(terms, block)
        count, coupled = np.empty(n_pairs, small), np.empty(n_pairs, small)
        walk(target_ptr, rank[estimator], indptr, indices, order, scheme == "khop", room, found,
             count, coupled)  # fmt: skip
        layout = _layout(count, coupled, placed=True)
        place = numba_kernel(_place_terms, n)
        place(target_ptr, count, coupled, room, found, *layout[:3], *layout[4:])
        del found
        return _terms_and_M(count, *layout)
    # Pairs are sorted by (target, estimator), so they are the CSR of "pair + 1
    # at [target, estimator]" as they stand: look each (l, j) up there.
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
    layout = _layout(count, coupled)
    _, position, offsets, _, source, indptr, indices, data = layout
    while chunks:  # each chunk's terms are freed once placed
        a, b, here, src = chunks.pop(0)
        row = np.repeat(np.arange(b - a), here)
        rank = np.arange(len(row)) - (np.cumsum(here) - here)[row]
        # The pairs with an r-th term are the first counts[r] of `order` (it sorts by
        # descending count), so a term's slot is offsets[r] + position: a scatter, no sort.
        source[offsets[rank] + position[a + row]] = src
        _laplacian_rows(a, row, src, here, n_pairs, indptr, indices, data)
    return _terms_and_M(count, *layout)


def _layout(count: np.ndarray, coupled: np.ndarray, placed: bool = False) -> tuple:
    """Where each pair's terms and ``M``'s rows go, from the pairs' term counts.

    Returns ``(order, position, offsets, counts, source, indptr, indices,
    data)``, the last four to be filled: ``source`` rank-major (rank ``r`` at
    ``offsets[r]:offsets[r + 1]``, pair ``order[c]`` at ``c``), ``M``'s rows
    ``coupled + 1`` long (the diagonal among the coupled sources).  With
    ``placed``, ``order``, ``position`` and ``indptr`` are left for
    :func:`_place_terms` to fill as well.
    """
    n_pairs = len(count)
    max_terms = int(count.max(initial=0))
    counts = np.bincount(count, minlength=max_terms + 1)[::-1].cumsum()[::-1][1:].astype(np.intp)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.intp)
    source = np.empty(int(offsets[-1]), dtype=np.intp)
    order, position = np.empty(n_pairs, dtype=np.intp), np.empty(n_pairs, dtype=np.intp)
    indptr = np.zeros(n_pairs + 1, np.int64)
    if not placed:
        # Descending count, ties by pair: a stable sort of max - count, by radix on 16 bits.
        key = max_terms - count if max_terms >= 2**16 else (max_terms - count).astype(np.uint16)
        order[:] = np.argsort(key, kind="stable")
        position[order] = np.arange(n_pairs)
        np.cumsum(coupled + 1, out=indptr[1:])
    nnz = n_pairs + int(coupled.sum())
    index_type = np.int32 if nnz < 2**31 and n_pairs < 2**31 else np.int64
    indices, data = np.empty(nnz, dtype=index_type), np.empty(nnz)
    return order, position, offsets, counts, source, indptr, indices, data


def _terms_and_M(count, order, position, offsets, counts, source, indptr, indices, data):
    """The filled :func:`_layout` as :class:`InnovationTerms` and ``M``."""
    n_pairs = len(count)
    M = sp.csr_array((data, indices, indptr.astype(indices.dtype)), shape=(n_pairs, n_pairs))
    if not count.all():  # a pair without terms (none in a connected graph) keeps no diagonal
        M.eliminate_zeros()
    return InnovationTerms(order, position, counts, source, offsets), M


def _pair_terms(target_ptr, estimator, indptr, indices, order, khop, room, found, count,
                coupled) -> None:  # fmt: skip
    """Each pair's terms, pair-major (plain Python that numba compiles).

    On the :func:`renamed` graph (``estimator`` by new names too), target by
    target (``l = order[t]``, its neighbours row ``t``): ``l``'s neighbours
    (khop) and then its estimators, with their places in its block, are
    marked in ``mark``; then each pair ``p = (i, l)`` walks ``i``'s
    neighbours ``j`` in their (old) ascending order: ``j``'s estimate of
    ``l`` if it has one, else ``v_l`` if ``j`` relays it; then (predecessor)
    ``v_l`` when ``i == l``, as :func:`_chunk_terms` finds them.  Pair
    ``p``'s terms go to ``found[room[p]:]`` (an estimate as its place in the
    block, ``v_l`` as -1), their number to ``count[p]``, that of other
    pairs' estimates to ``coupled[p]``.
    """
    n = len(target_ptr) - 1
    # mark[j] = (l, place of (j, l)) where j estimates l, (-2 - l, -1) where it neighbours
    # l: one cache line for both looks, and valid for the target whose number it holds.
    mark = np.full((n, 2), -1, np.int64)
    for t in range(n):
        l = order[t]
        first, stop = target_ptr[l], target_ptr[l + 1]
        if khop:
            for e in range(indptr[t], indptr[t + 1]):
                mark[indices[e], 0] = -2 - l
        for q in range(first, stop):
            mark[estimator[q], 0], mark[estimator[q], 1] = l, q - first
        for p in range(first, stop):
            i, at, terms, estimates = estimator[p], room[p], 0, 0
            for e in range(indptr[i], indptr[i + 1]):
                j = indices[e]
                if mark[j, 0] == l:
                    found[at + terms], terms, estimates = mark[j, 1], terms + 1, estimates + 1
                elif khop and mark[j, 0] == -2 - l:
                    found[at + terms], terms = -1, terms + 1
            if not khop and i == t:
                found[at + terms], terms = -1, terms + 1
            count[p], coupled[p] = terms, estimates


def _place_terms(target_ptr, count, coupled, room, found, order, position, offsets, source,
                 indptr, indices, data) -> None:  # fmt: skip
    """Pair ``p``'s terms (``found[room[p]:]``, :func:`_pair_terms`) to their rank-major slots
    ``source[offsets[r] + position[p]]``, and ``M``'s row ``p``: the coupled sources
    (ascending, as the neighbours are) with the diagonal, ``count[p]``, slotted in among
    them, as :func:`_laplacian_rows` writes it (plain Python that numba compiles).

    In pair order, so ``order`` (descending count, ties by pair: a counting
    sort), ``position`` and ``indptr`` are filled on the way, as :func:`_layout`
    computes them.
    """
    n_pairs = len(count)
    # The next free place of each term count's pairs: after all those with more terms.
    start = np.zeros(len(offsets), np.int64)
    for p in range(n_pairs):
        start[count[p]] += 1
    for c in range(len(start) - 2, -1, -1):
        start[c] += start[c + 1]
    start[: len(start) - 1], start[len(start) - 1] = start[1:].copy(), 0
    for l in range(len(target_ptr) - 1):
        for p in range(target_ptr[l], target_ptr[l + 1]):
            at, pending, slot = start[count[p]], True, indptr[p]
            start[count[p]], position[p], order[at] = at + 1, at, p
            indptr[p + 1] = slot + coupled[p] + 1
            for r in range(count[p]):
                q = found[room[p] + r]
                q = n_pairs + l if q < 0 else target_ptr[l] + q
                source[offsets[r] + at] = q
                if q < n_pairs:
                    if pending and q > p:  # the diagonal's place
                        indices[slot], data[slot], slot, pending = p, count[p], slot + 1, False
                    indices[slot], data[slot], slot = q, -1.0, slot + 1
            if pending:
                indices[slot], data[slot] = p, count[p]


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
    relays = entries(adj, j, l) != 0 if scheme == "khop" else np.zeros_like(estimates)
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


def _stacks(M: sp.csr_array, target_ptr: np.ndarray, reuse: bool = False):
    """Dense blocks of ``M``, stacked by size: yields ``(targets, stack)``,
    ``stack[b]`` the block of ``targets[b]``, shape (len(targets), s, s).

    Pairs are grouped by target, so block ``l``'s rows are the pairs
    ``target_ptr[l] : target_ptr[l + 1]``: each stack gathers only its own
    entries, in memory bounded by :data:`_STACK_FLOATS`.  With ``reuse`` every
    stack is a view of one buffer, overwritten by the next (fresh memory costs
    a page fault per 4 KiB: gigabytes of them at 10^6 agents).
    """
    sizes = np.diff(target_ptr)
    row_length = np.diff(M.indptr)
    fill = numba_kernel(_fill_stack, len(sizes))
    buffer = np.empty(_STACK_FLOATS if reuse else 0)
    for size in np.flatnonzero(np.bincount(sizes)[1:]) + 1:  # np.unique's, without hashing
        group = np.flatnonzero(sizes == size)
        chunk = max(1, _STACK_FLOATS // (size * size))
        for start in range(0, len(group), chunk):
            targets = group[start : start + chunk]
            first, floats = target_ptr[targets], len(targets) * size * size
            stack = buffer[:floats] if floats <= len(buffer) else np.empty(floats)
            stack = stack.reshape(len(targets), size, size)
            stack.fill(0.0)
            if fill is not None:  # compiled: the same entries, placed without index arrays
                fill(M.indptr, M.indices, M.data, first, stack)
                yield targets, stack
                continue
            pairs = (first[:, None] + np.arange(size)).ravel()
            length = row_length[pairs]
            entry = np.repeat(M.indptr[pairs] - np.cumsum(length) + length, length)
            entry += np.arange(len(entry))
            rows = np.repeat(pairs, length)
            which = np.repeat(np.repeat(np.arange(len(targets)), size), length)
            offset = first[which]
            stack[which, rows - offset, M.indices[entry] - offset] = M.data[entry]
            yield targets, stack


def _fill_stack(indptr, indices, data, first, stack) -> None:
    """``stack[b]`` = the block of rows and columns ``first[b]:first[b] + s`` of the CSR
    ``indptr, indices, data`` (plain Python that numba compiles; ``stack`` zeroed)."""
    size = stack.shape[1]
    for b in range(len(first)):
        start = first[b]
        for r in range(size):
            for e in range(indptr[start + r], indptr[start + r + 1]):
                stack[b, r, indices[e] - start] = data[e]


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
    for targets, stack in _stacks(M, target_ptr, reuse=True):  # each used before the next
        size = stack.shape[1]
        at = target_ptr[targets][:, None] + np.arange(size)
        values[at] = np.linalg.eigvalsh(stack)
    return values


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
