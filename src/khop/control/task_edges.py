"""Task graph edges for the controllers: checked against the network and ``k``, and the
warning a disconnected task graph deserves."""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from khop.errors import KhopInputError, KhopWarning, listed
from khop.network.generators import unique_pairs
from khop.network.graph import PairStructure
from khop.network.pairs import entries

__all__ = ["task_edge_ends", "task_edge_indices", "warn_if_disconnected", "within_k"]


def task_edge_indices(structure: PairStructure, task_edges) -> np.ndarray:
    """Task edges as sorted index pairs, each checked against the network and ``k``."""
    return within_k(structure, task_edge_ends(structure.network, task_edges))


def task_edge_ends(network, task_edges) -> np.ndarray:
    """Task edges given by labels as index pairs, shape (m, 2), as given (unknown labels and
    self-loops refused); :func:`within_k` checks their distance."""
    index = {v: i for i, v in enumerate(network.labels)}
    ends = []
    for edge in task_edges:
        edge = tuple(edge)
        if len(edge) != 2:
            raise KhopInputError(
                f"[controller] task edge {list(edge)!r} is not a pair of agent labels"
            )
        a, b = edge
        for v in (a, b):
            if v not in index:
                raise KhopInputError(
                    f"[controller] task edge {[a, b]!r} names unknown agent {v!r}; "
                    f"agents are {listed(network.labels)}"
                )
        if index[a] == index[b]:
            raise KhopInputError(f"[controller] task edge {[a, b]!r} is a self-loop")
        ends.append((index[a], index[b]))
    return np.array(ends, dtype=np.intp).reshape(-1, 2)


def within_k(structure: PairStructure, ends: np.ndarray) -> np.ndarray:
    """``ends``, shape (m, 2), sorted and unique, once every edge is checked to be within k."""
    network = structure.network
    if not len(ends):
        raise KhopInputError("[controller] task_edges is empty; give at least one task edge")
    # Within k hops is what the sparse hop matrix holds; the first edge beyond is named.
    beyond = np.flatnonzero(entries(structure.hops, ends[:, 0], ends[:, 1]) == 0)
    if beyond.size:
        i, j = ends[beyond[0]]
        d = structure.distance(int(i), int(j))
        a, b = network.labels[i], network.labels[j]
        raise KhopInputError(
            f"[controller] task edge {[a, b]!r} joins agents {d} hops apart, beyond k = "
            f"{structure.k}; raise k to at least {d} or drop the edge"
        )
    return unique_pairs(ends[:, 0], ends[:, 1], network.n)  # np.unique's rows, one sort


def warn_if_disconnected(structure: PairStructure, edges: np.ndarray) -> None:
    """The set-ISS arguments need a connected task graph; say so when it is not."""
    n = structure.network.n
    task = sp.csr_array((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    count, label = connected_components(task, directed=False)
    if count > 1:
        labels = structure.network.labels
        groups = [[labels[i] for i in np.flatnonzero(label == c)] for c in range(min(count, 4))]
        shown = "; ".join(
            "{" + ", ".join(repr(v) for v in g[:6]) + (", ..." if len(g) > 6 else "") + "}"
            for g in groups
        )
        warnings.warn(
            f"the task graph is disconnected ({count} components: {shown}"
            f"{'; ...' if count > 4 else ''}); the objective is reached within each component "
            "only",
            KhopWarning,
            stacklevel=3,
        )
