"""The compiled k-hop search: every target's estimators and the hop matrix in one pass.

:func:`pair_rows` is what :func:`khop.network.graph.pair_structure` runs for
large networks in place of the sparse products of
:func:`khop.network.tasks.hop_levels`: the same arrays, one bounded
breadth-first search per agent, on the graph relabelled for locality.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from khop.network.tasks import numba_kernel, renamed

__all__ = ["pair_rows"]


def pair_rows(adjacency: sp.csr_array, k: int, scheme: str, wanted: np.ndarray | None = None):
    """The hop matrix and every target's estimators, by a compiled search; or None.

    The compiled path of what :func:`hop_levels`, its sums and ``adjacency @
    adjacency`` give :func:`khop.network.graph.pair_structure`: one
    breadth-first search per agent, bounded at ``k`` hops, on the
    :func:`renamed` graph (:func:`_hop_rows`).  ``d`` is symmetric, so row
    ``l`` of the hop matrix lists ``l``'s estimators as well.  None where
    :func:`numba_kernel` declines, or for an adjacency that is not canonical
    CSR with 64-bit indices (the numpy path's products would index
    differently) or holds explicit zeros.  With ``wanted`` (bool, shape
    (n,)) only those agents are searched from: the other rows are empty.

    Returns
    -------
    hops : scipy.sparse.csr_array of int8, shape (n, n)
        ``d(i, j)`` for ``1 <= d <= k``, columns ascending (the numpy path's).
    target_ptr, estimators : ndarray of int
        Target ``l``'s estimators, ascending, at ``target_ptr[l]:target_ptr[l + 1]``:
        shapes (n + 1,) and (n_pairs,).
    common : ndarray of int32, shape (n_pairs,)
        ``|N_i ∩ N_l|`` per pair (0 beyond 2 hops).
    graph : tuple of ndarray
        The :func:`renamed` graph, for :func:`innovation_terms`.
    """
    n = adjacency.shape[0]
    search = numba_kernel(_hop_rows, n)
    index = (adjacency.indices.dtype, adjacency.indptr.dtype)
    if search is None or index != (np.int64, np.int64) or n >= 2**31:
        return None
    if not adjacency.has_canonical_format or not np.all(adjacency.data != 0):
        return None
    graph = renamed(adjacency)
    wanted = np.ones(n, np.bool_) if wanted is None else np.asarray(wanted, np.bool_)
    hop_ptr, columns, distance, target_ptr, estimators, common = search(
        *graph[:3], k, 2 if scheme == "khop" else 1, wanted
    )
    hops = sp.csr_array((distance, columns, hop_ptr), shape=(n, n))
    target_ptr, estimators = (a.astype(np.intp, copy=False) for a in (target_ptr, estimators))
    return hops, target_ptr, estimators, common, graph


def _rows_of(matrix: sp.csr_array, wanted: np.ndarray) -> sp.csr_array:
    """``matrix`` with the rows not ``wanted`` emptied (the same shape, entries in order)."""
    keep = np.repeat(np.asarray(wanted, dtype=bool), np.diff(matrix.indptr))
    indptr = np.zeros(matrix.shape[0] + 1, dtype=matrix.indptr.dtype)
    np.cumsum(np.where(wanted, np.diff(matrix.indptr), 0), out=indptr[1:])
    return sp.csr_array((matrix.data[keep], matrix.indices[keep], indptr), shape=matrix.shape)


def _hop_rows(indptr, indices, order, k, first, wanted):
    """The search of :func:`pair_rows`: plain Python that numba compiles.

    From each agent (new name ``r``, old ``order[r]``: :func:`renamed`) level
    by level to ``k`` hops, counting for each level-2 agent the level-1 ones
    that reach it (its common neighbours); the row, by old names ascending,
    goes to a buffer that grows as needed, then every row to its place in
    index order.  Pairs are the agents at levels ``first..k``, and for
    ``first = 1`` (the predecessor's closed ball) the agent itself among them.
    Only agents (old names) with ``wanted`` set are searched from.

    Returns
    -------
    hop_ptr, columns, distance : the hop matrix's CSR (int64, int64, int8)
    pair_ptr, estimators, common : the pairs' CSR by target (int64, int64, int32)
    """
    n = len(indptr) - 1
    seen = np.full(n, -1, np.int64)  # the last search to reach each agent: nothing to clear
    level, shared = np.zeros(n, np.int8), np.zeros(n, np.int32)
    queue, start, length = np.empty(n, np.int64), np.zeros(n, np.int64), np.zeros(n, np.int64)
    # Room for 64 agents a row (pages untouched cost nothing); more is grown into.
    found, depth = np.empty(64 * n, np.int64), np.empty(64 * n, np.int8)
    common, used = np.empty(64 * n, np.int32), 0
    for r in range(n):
        if not wanted[order[r]]:
            continue
        seen[r], level[r], queue[0], head, tail = r, 0, r, 0, 1
        for h in range(1, k + 1):
            stop = tail
            while head < stop:
                u = queue[head]
                head += 1
                for e in range(indptr[u], indptr[u + 1]):
                    v = indices[e]
                    if seen[v] != r:
                        seen[v], level[v], shared[v], queue[tail] = r, h, 1, v
                        tail += 1
                    elif h == 2 and level[v] == 2:
                        shared[v] += 1
        row = queue[1:tail]
        for m in range(len(row)):  # old name and new, in one key, sorted by the old
            row[m] = (order[row[m]] << 31) | row[m]
        row.sort()
        if used + len(row) > len(found):  # grow the buffers: amortised, by half again
            size = max(used + len(row), len(found) * 3 // 2)
            found = np.concatenate((found[:used], np.empty(size - used, np.int64)))
            depth = np.concatenate((depth[:used], np.empty(size - used, np.int8)))
            common = np.concatenate((common[:used], np.empty(size - used, np.int32)))
        start[order[r]], length[order[r]] = used, len(row)
        for m in range(len(row)):
            v = row[m] & (2**31 - 1)
            found[used + m], depth[used + m] = row[m] >> 31, level[v]
            common[used + m] = shared[v] if level[v] == 2 else 0
        used += len(row)
    hop_ptr, pair_ptr = np.zeros(n + 1, np.int64), np.zeros(n + 1, np.int64)
    for i in range(n):
        inside = 0
        for m in range(start[i], start[i] + length[i]):
            inside += depth[m] >= first
        hop_ptr[i + 1] = hop_ptr[i] + length[i]
        pair_ptr[i + 1] = pair_ptr[i] + inside + (first == 1 and wanted[i])
    columns, distance = np.empty(hop_ptr[n], np.int64), np.empty(hop_ptr[n], np.int8)
    estimators, pair_common = np.empty(pair_ptr[n], np.int64), np.empty(pair_ptr[n], np.int32)
    for i in range(n):
        at, own = pair_ptr[i], first == 1 and wanted[i]  # own: i itself still to slot in
        for m in range(length[i]):
            v, h, c = found[start[i] + m], depth[start[i] + m], common[start[i] + m]
            columns[hop_ptr[i] + m], distance[hop_ptr[i] + m] = v, h
            if own and v > i:
                estimators[at], pair_common[at], at, own = i, 0, at + 1, False
            if h >= first:
                estimators[at], pair_common[at], at = v, c, at + 1
        if own:
            estimators[at], pair_common[at] = i, 0
    return hop_ptr, columns, distance, pair_ptr, estimators, pair_common
