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
)
from khop.network.search import _hop_rows, _rows_of, pair_rows  # noqa: F401 (graph.pair_rows)

__all__ = [
    "SCHEMES",
    "Network",
    "PairStructure",
    "block_of",
    "hop_distance",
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
        return hop_distance(self.hops, self.network.adjacency, i, j)

    def block(self, target: int) -> slice:
        """The slice of pairs whose target is ``target``."""
        return slice(int(self.target_ptr[target]), int(self.target_ptr[target + 1]))

    def block_sizes(self) -> np.ndarray:
        """``|K_l|`` for every target, shape (n,)."""
        return np.diff(self.target_ptr)

    def targets_of(self, i: int) -> np.ndarray:
        """Targets that agent ``i`` estimates (its ``K_i`` for the khop scheme), ascending."""
        return np.sort(self.target[self.estimator == i])

    def target_of(self, pairs: np.ndarray) -> np.ndarray:
        """The target of each pair (``target[pairs]``), from the block bounds alone."""
        return block_of(self.target_ptr, pairs)

    def pair_index(self, estimator: int, target: int) -> int:
        """Index of the pair ``(estimator, target)``; ``-1`` if there is none."""
        return int(self.pair_of[estimator, target]) - 1


def hop_distance(hops: sp.csr_array, adjacency, i: int, j: int) -> int:
    """``d(i, j)``: ``hops``'s entry (distances within some radius), else a breadth-first
    search of ``adjacency``."""
    if i == j:
        return 0
    d = int(entries(hops, [i], [j])[0])
    if d:
        return d
    return int(csgraph.shortest_path(adjacency, unweighted=True, indices=i)[j])


def block_of(target_ptr: np.ndarray, pairs) -> np.ndarray:
    """The block (target) of each pair index, given the blocks' bounds ``target_ptr``.

    Empty blocks share their bound with the next one: the last block whose
    start is ``<= p`` holds pair ``p``.
    """
    return np.searchsorted(target_ptr, pairs, side="right") - 1


def pair_structure(
    network: Network,
    k: int,
    scheme: str = "khop",
    *,
    phase: Callable[[str], None] | None = None,
    on_pairs: Callable[[int], None] | None = None,
    targets: np.ndarray | None = None,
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
    targets : ndarray of bool, shape (n,), optional
        Build only these targets' blocks (an MPI rank's share): every other
        block is empty, and ``hops`` holds these agents' rows only.  Each
        block, its terms and its spectrum are the whole structure's, bit for
        bit (a pair's terms lie in its own target's block).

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
    searched = pair_rows(adj, k, scheme, targets)  # compiled, for large networks; the same arrays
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
        if targets is not None:  # d is symmetric: row l of either is target l's
            hops, by_target = _rows_of(hops, targets), _rows_of(by_target, targets)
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
