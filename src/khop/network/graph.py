"""K-hop neighbourhoods and the observers' pair operators on a communication graph.

The graph itself is a :class:`Network` (:mod:`khop.network.generators`, re-exported here).

The observer's unknowns are the pairs ``(i, l)``: estimator ``i`` holds an
estimate of agent ``l``.  Grouped by *target* ``l``, the estimators of ``l``
form a block, and the paper's state innovation for every pair at once is

    xi_l = h_l x_l^T - M_l E_l,      M_l = L_l + H_l,

with ``E_l`` the block of estimates of ``x_l`` (one row per estimator),
``L_l`` the Laplacian of the subgraph induced by the estimators and
``H_l = diag(h_l)`` the pinning weights (see ``docs/design-notes.md``).
:class:`PairStructure` holds that index and the block-diagonal operator
``M = blockdiag(M_l)``, built once, for the spectra the design needs.

The observers sum the differences each agent receives instead (layout:
:class:`InnovationTerms`): at agreement each is ``fl(a - a) = +0``, where
the product's ``(deg + h) x_l`` rounds and ``sign`` would see ``+-1e-16``.

Two schemes share the code:

* ``"khop"`` (the paper): the estimators of ``l`` are the agents at
  shortest-path distance 2..k from ``l``, pinned by ``h_l[i] = |N_i ∩ N_l|``,
  the common neighbours that relay the true ``x_l``.
* ``"predecessor"`` (the earlier k-hop observer the paper improves on): every
  agent of the closed k-hop ball of ``l`` estimates ``x_l`` and only ``l``
  itself is pinned.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from khop.errors import KhopInputError
from khop.network.generators import Network
from khop.network.pairs import (
    InnovationTerms,
    block_spectra,
    dense_blocks,
    entries,
    hop_levels,
    innovation_terms,
    numba_kernel,
)
from khop.network.tasks import renamed

__all__ = [
    "SCHEMES",
    "Network",
    "PairStructure",
    "hop_distances",
    "khop_sets",
    "pair_structure",
]

SCHEMES = ("khop", "predecessor")

#: ``M_l`` is positive definite to round-off when ``lmin > _PD_SLACK |K_l| lmax``.
_PD_SLACK = 16.0 * float(np.finfo(float).eps)


def hop_distances(network: Network) -> np.ndarray:
    """All shortest-path hop distances.

    Returns
    -------
    ndarray of int, shape (n, n)
        ``d[i, j]`` is the number of edges on a shortest path from ``i`` to ``j``.
    """
    dist = csgraph.shortest_path(network.adjacency, directed=False, unweighted=True)
    return dist.astype(np.intp)


def khop_sets(network: Network, k: int, distances: np.ndarray | None = None) -> list[np.ndarray]:
    """The paper's k-hop neighbourhoods ``N_i^{k-hop}``: agents at distance 2..k.

    The paper's wording ("a p-hop path with non-repeating edges,
    2 <= p <= k") would admit 1-hop neighbours that close a triangle; its
    intent ("2-hop distant or more") and its example fix shortest-path
    distance, which is what this returns.

    By the sparse breadth-first search of :func:`khop.network.tasks.hop_levels`,
    as the pair structure finds them, unless ``distances`` (all-pairs, shape
    ``(n, n)``) are given.

    Returns
    -------
    list of ndarray of int, length n
        ``sets[i]`` holds the indices ``j`` with ``2 <= d(i, j) <= k``, ascending.
    """
    _check_k(k)
    if distances is not None:
        return [np.flatnonzero((row >= 2) & (row <= k)) for row in distances]
    within = sp.csr_array(
        sum(level.astype(np.int8) for level in hop_levels(network.adjacency, k)[1:])
    )
    within.sort_indices()
    return np.split(within.indices.astype(np.intp), within.indptr[1:-1])


def _check_k(k) -> None:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise KhopInputError(f"k = {k!r} is not an integer; k is the hop radius, an integer >= 2")
    if k < 2:
        raise KhopInputError(
            f"k = {k} is below 2; the observers estimate agents 2..k hops away, so k >= 2"
        )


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


def pair_rows(adjacency: sp.csr_array, k: int, scheme: str):
    """The hop matrix and every target's estimators, by a compiled search; or None.

    The compiled path of what :func:`hop_levels`, its sums and ``adjacency @
    adjacency`` give :func:`khop.network.graph.pair_structure`: one
    breadth-first search per agent, bounded at ``k`` hops, on the
    :func:`renamed` graph (:func:`_hop_rows`).  ``d`` is symmetric, so row
    ``l`` of the hop matrix lists ``l``'s estimators as well.  None where
    :func:`numba_kernel` declines, or for an adjacency that is not canonical
    CSR with 64-bit indices (the numpy path's products would index
    differently) or holds explicit zeros.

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
    hop_ptr, columns, distance, target_ptr, estimators, common = search(
        *graph[:3], k, 2 if scheme == "khop" else 1
    )
    hops = sp.csr_array((distance, columns, hop_ptr), shape=(n, n))
    target_ptr, estimators = (a.astype(np.intp, copy=False) for a in (target_ptr, estimators))
    return hops, target_ptr, estimators, common, graph


def _hop_rows(indptr, indices, order, k, first):
    """The search of :func:`pair_rows`: plain Python that numba compiles.

    From each agent (new name ``r``, old ``order[r]``: :func:`renamed`) level
    by level to ``k`` hops, counting for each level-2 agent the level-1 ones
    that reach it (its common neighbours); the row, by old names ascending,
    goes to a buffer that grows as needed, then every row to its place in
    index order.  Pairs are the agents at levels ``first..k``, and for
    ``first = 1`` (the predecessor's closed ball) the agent itself among them.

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
        pair_ptr[i + 1] = pair_ptr[i] + inside + (first == 1)
    columns, distance = np.empty(hop_ptr[n], np.int64), np.empty(hop_ptr[n], np.int8)
    estimators, pair_common = np.empty(pair_ptr[n], np.int64), np.empty(pair_ptr[n], np.int32)
    for i in range(n):
        at, own = pair_ptr[i], first == 1  # own: i itself still to slot in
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


@dataclass(frozen=True, slots=True, eq=False)
class PairStructure:
    """The observer's pair index and operators for one scheme.

    Pairs are grouped by target: the pairs estimating agent ``l`` are
    ``target_ptr[l]:target_ptr[l + 1]``, ordered by estimator index.  Built
    from sparse operations (:mod:`khop.network.pairs`): nothing here is ``n x n`` dense.

    Attributes
    ----------
    network : Network
    k : int
    scheme : {"khop", "predecessor"}
    hops : scipy.sparse.csr_array of int8, shape (n, n)
        ``d(i, j)`` for agents ``1..k`` hops apart, absent beyond
        (:meth:`distance` finds the rest).
    estimator, target : ndarray of int, shape (n_pairs,)
        Who estimates whom, for each pair.
    target_ptr : ndarray of int, shape (n + 1,)
        Block boundaries, as in CSR.
    pin : ndarray of float, shape (n_pairs,)
        ``h``: how many relays of the true target state reach each pair.
    M : scipy.sparse.csr_array, shape (n_pairs, n_pairs)
        ``blockdiag(M_l)``.
    eig_min, eig_max : ndarray of float, shape (n,)
        Extreme eigenvalues of each ``M_l``; NaN where ``K_l`` is empty.
    eigenvalues : ndarray of float, shape (n_pairs,)
        Every eigenvalue of every ``M_l``: target ``l``'s, ascending, at
        :meth:`block` ``(l)``.
    pair_of : scipy.sparse.csr_array of int, shape (n, n)
        ``pair_of[i, l] - 1`` is the pair index of ``(i, l)``; 0 where ``i``
        does not estimate ``l``.
    terms : InnovationTerms
        The innovation as a sum of received differences (what the observers use).
    """

    network: Network
    k: int
    scheme: str
    hops: sp.csr_array
    estimator: np.ndarray
    target: np.ndarray
    target_ptr: np.ndarray
    pin: np.ndarray
    M: sp.csr_array
    eig_min: np.ndarray
    eig_max: np.ndarray
    eigenvalues: np.ndarray
    pair_of: sp.csr_array
    terms: InnovationTerms
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def n_pairs(self) -> int:
        """Number of (estimator, target) pairs."""
        return len(self.estimator)

    @property
    def blocks(self) -> tuple[np.ndarray, ...]:
        """``M_l`` for every target, dense, shape ``(|K_l|, |K_l|)``; built on first use."""
        if "blocks" not in self._cache:
            self._cache["blocks"] = dense_blocks(self.M, self.target_ptr)
        return self._cache["blocks"]

    def distance(self, i: int, j: int) -> int:
        """The hop distance ``d(i, j)`` (a breadth-first search when beyond ``k``)."""
        if i == j:
            return 0
        d = int(entries(self.hops, [i], [j])[0])
        if d:
            return d
        return int(csgraph.shortest_path(self.network.adjacency, unweighted=True, indices=i)[j])

    def block(self, target: int) -> slice:
        """The slice of pairs whose target is ``target``."""
        return slice(int(self.target_ptr[target]), int(self.target_ptr[target + 1]))

    def block_sizes(self) -> np.ndarray:
        """``|K_l|`` for every target, shape (n,)."""
        return np.diff(self.target_ptr)

    def targets_of(self, i: int) -> np.ndarray:
        """Targets that agent ``i`` estimates (its ``K_i`` for the khop scheme), ascending."""
        return np.sort(self.target[self.estimator == i])

    def pair_index(self, estimator: int, target: int) -> int:
        """Index of the pair ``(estimator, target)``; ``-1`` if there is none."""
        return int(self.pair_of[estimator, target]) - 1


def pair_structure(
    network: Network,
    k: int,
    scheme: str = "khop",
    *,
    phase: Callable[[str], None] | None = None,
    on_pairs: Callable[[int], None] | None = None,
) -> PairStructure:
    """Build the pair index and ``M = blockdiag(M_l)`` for a scheme, in sparse operations.

    Parameters
    ----------
    network : Network
    k : int
        Hop radius, ``k >= 2``.
    scheme : {"khop", "predecessor"}
        ``"khop"``: estimators of ``l`` at distance 2..k, ``h = |N_i ∩ N_l|``.
        ``"predecessor"``: the closed k-hop ball of ``l``, only ``l`` pinned.
    phase : callable, optional
        Called as ``phase(name)`` as each step starts (k-hop sets, innovation
        terms, spectra of ``M_l``), for progress displays.
    on_pairs : callable, optional
        Called as ``on_pairs(n_pairs)`` once the k-hop sets are known, before
        anything that grows with the pairs is built: the place to refuse a
        network too large for the machine (:func:`khop.stepping.budget.pair_count_check`).

    Raises
    ------
    KhopInputError
        On a bad ``k`` or scheme.  A non-positive-definite ``M_l`` would
        contradict the paper's Lemma 2 for a connected graph; it raises too.
    """
    _check_k(k)
    if scheme not in SCHEMES:
        raise KhopInputError(f"unknown observer scheme {scheme!r}; valid: {', '.join(SCHEMES)}")
    phase = phase or (lambda name: None)
    n = network.n
    adj = sp.csr_array(network.adjacency)
    adj.sort_indices()
    phase("k-hop sets")
    searched = pair_rows(adj, k, scheme)  # compiled, for large networks; the same arrays
    if searched is not None:
        hops, target_ptr, estimators, common, graph = searched
    else:
        graph, levels = None, hop_levels(adj, k)
        hops = sum(h * level.astype(np.int8) for h, level in enumerate(levels, start=1)).tocsr()
        first = 2 if scheme == "khop" else 1
        member = sum(level.astype(np.int8) for level in levels[first - 1 :])
        if scheme == "predecessor":  # the closed ball: the target estimates itself
            member = member + sp.eye_array(n, dtype=np.int8, format="csr")
        # member[i, l]: i estimates l.  Target-major, estimators ascending: CSR of the transpose.
        by_target = sp.csr_array(member.T)
        by_target.sort_indices()
        target_ptr = by_target.indptr.astype(np.intp)
        estimators = by_target.indices.astype(np.intp)
    targets = np.repeat(np.arange(n, dtype=np.intp), np.diff(target_ptr))
    if on_pairs is not None:
        on_pairs(len(targets))
    if scheme == "khop":
        # Common neighbours relay the true target state: h[(i, l)] = |N_i ∩ N_l|.
        counted = entries(adj @ adj, estimators, targets) if searched is None else common
        pin = counted.astype(float)
    else:
        pin = (estimators == targets).astype(float)
    phase("innovation terms")
    terms, M = innovation_terms(estimators, targets, adj, scheme, graph=graph)
    phase("spectra of M_l")
    eigenvalues = block_spectra(M, target_ptr)
    eig_min, eig_max = block_extremes(eigenvalues, target_ptr)
    live = ~np.isnan(eig_min)
    # Backward stable: each eigenvalue is within ~|K_l| eps ||M_l|| of an exact one.
    bad = np.flatnonzero(live & (eig_min <= _PD_SLACK * np.diff(target_ptr) * eig_max))
    if bad.size:
        l = bad[0]
        raise KhopInputError(
            f"M for agent {network.labels[l]!r} is not positive definite "
            f"(smallest eigenvalue {eig_min[l]:.3g}); "
            "the paper's Lemma 2 needs a connected graph"
        )
    # by_target holds the pairs in pair order: its transpose is "pair + 1 at [i, l]".
    pair_of = sp.csr_array(
        (np.arange(1, len(targets) + 1, dtype=np.intp), estimators, target_ptr), shape=(n, n)
    ).T.tocsr()
    pair_of.sort_indices()
    return PairStructure(
        network=network,
        k=int(k),
        scheme=scheme,
        hops=hops,
        estimator=estimators,
        target=targets,
        target_ptr=target_ptr,
        pin=pin,
        M=M,
        eig_min=eig_min,
        eig_max=eig_max,
        eigenvalues=eigenvalues,
        pair_of=pair_of,
        terms=terms,
    )
