"""The dense construction of the pair structure, as khop built it before it scaled.

All-pairs hop distances and one dense block per target, in a Python loop:
quadratic in memory and slow, but plain.  ``tests/test_pairs.py`` holds the
sparse, linear construction in :func:`khop.network.graph.pair_structure` to it.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from khop.network.graph import Network, hop_distances

__all__ = ["dense_pair_parts"]


def dense_pair_parts(network: Network, k: int, scheme: str = "khop") -> dict:
    """Estimators, targets, pins, ``M``, the blocks and their extreme eigenvalues."""
    n = network.n
    dist = hop_distances(network)
    adj = network.adjacency
    if scheme == "khop":
        member = (dist >= 2) & (dist <= k)
        common = (adj @ adj).toarray()
    else:
        member = dist <= k
        common = np.eye(n)
    targets, estimators = (a.astype(np.intp) for a in np.nonzero(member.T))
    target_ptr = np.zeros(n + 1, dtype=np.intp)
    np.cumsum(np.bincount(targets, minlength=n), out=target_ptr[1:])
    pin = common[estimators, targets].astype(float)
    adj_dense = adj.toarray()
    blocks = []
    eig_min, eig_max = np.full(n, np.nan), np.full(n, np.nan)
    for l in range(n):
        idx = estimators[target_ptr[l] : target_ptr[l + 1]]
        sub = adj_dense[np.ix_(idx, idx)]
        block = np.diag(sub.sum(axis=1) + pin[target_ptr[l] : target_ptr[l + 1]]) - sub
        blocks.append(block)
        if len(idx):
            ev = np.linalg.eigvalsh(block)
            eig_min[l], eig_max[l] = ev[0], ev[-1]
    M = sp.csr_array(sp.block_diag(blocks, format="csr") if len(targets) else (0, 0))
    M.eliminate_zeros()
    return {
        "estimator": estimators,
        "target": targets,
        "target_ptr": target_ptr,
        "pin": pin,
        "M": M,
        "blocks": blocks,
        "eig_min": eig_min,
        "eig_max": eig_max,
        "distances": dist,
    }
