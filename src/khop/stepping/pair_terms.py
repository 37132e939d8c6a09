"""Each pair's innovation terms laid out contiguously, as the fused kernels read them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.network.pairs import InnovationTerms

__all__ = ["PairTerms", "pair_terms"]


@dataclass(frozen=True, slots=True, eq=False)
class PairTerms:
    """Each pair's innovation terms, contiguous (CSR): pair ``p``'s at ``ptr[p]:ptr[p + 1]``.

    The transpose of :class:`khop.network.pairs.InnovationTerms` (terms grouped by
    rank), in the same summation order within each pair.

    Attributes
    ----------
    ptr : ndarray of int64, shape (n_pairs + 1,)
    source : ndarray of int64, shape (n_terms,)
        Indices into ``S = [E; v]`` as in ``InnovationTerms.source``: below
        ``n_pairs`` an estimate row, else the true value of agent ``source - n_pairs``.
    """

    ptr: np.ndarray
    source: np.ndarray


def pair_terms(terms: InnovationTerms) -> PairTerms:
    """Regroup the terms by pair, vectorised (no Python loop over pairs or terms).

    One pass per rank ``r`` (a few dozen): its terms belong to the first
    ``counts[r]`` pairs of ``order``, so each is placed at its pair's start
    plus ``r``.  The working memory is a pair-sized array, not a term-sized
    one (at 10^6 agents, 32 million pairs but 210 million terms).
    """
    n_pairs, n_terms = len(terms.order), len(terms.source)
    # A pair has an r-th term iff its place in `order` is below counts[r].
    per_pair = np.searchsorted(-terms.counts, -terms.position, side="left")
    ptr = np.zeros(n_pairs + 1, dtype=np.int64)
    np.cumsum(per_pair, out=ptr[1:])
    source = np.empty(n_terms, dtype=np.int64)
    for r, count in enumerate(terms.counts.tolist()):
        start = int(terms.offsets[r])
        source[ptr[terms.order[:count]] + r] = terms.source[start : start + count]
    return PairTerms(ptr, source)
