"""Generated task graphs and formation offsets, for networks too large to list.

``[controller] task = { type = "hops", hops = [2, 3], per_agent = m, seed = s }``
lets each agent pick ``m`` partners, at random among the agents exactly
``h`` hops away for ``h`` in ``hops`` (each at most k, so the observers can
serve it); the task graph is the union of those picks, undirected.
``offsets = { shape = "lattice" | "circle" | "random", spacing = ... }``
places agent ``i`` at the ``i``-th point of the shape.  Both are built with
sparse and vectorised operations, linear in the pairs they touch.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from khop.errors import KhopInputError
from khop.network.graph import Network
from khop.network.pairs import hop_levels

__all__ = ["offsets_of", "task_edges_of"]


def task_edges_of(network: Network, spec, hops=None) -> np.ndarray:
    """The task edges a :class:`~khop.scenario.schema.TaskSpec` picks, as agent index pairs.

    Parameters
    ----------
    network : Network
    spec : TaskSpec
    hops : scipy.sparse.csr_array, optional
        ``d(i, j)`` for agents up to some radius at least ``max(spec.hops)``
        apart (:attr:`khop.network.graph.PairStructure.hops`, already built for the
        run); found by :func:`khop.network.pairs.hop_levels` when not given.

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
    found = sp.coo_array(hops)
    wanted = np.isin(found.data, list(spec.hops))
    # Row-major order, as the per-row pick below needs.
    order = np.lexsort((found.col[wanted], found.row[wanted]))
    rows, cols = found.row[wanted][order], found.col[wanted][order]
    lonely = np.setdiff1d(np.arange(network.n), rows)
    if lonely.size:
        shown = ", ".join(repr(network.labels[i]) for i in lonely[:5])
        raise KhopInputError(
            f"[controller] task: {lonely.size} agent(s) have no partner at hops "
            f"{list(spec.hops)} (e.g. {shown}); add hop distances or use task_edges"
        )
    rng = np.random.default_rng(spec.seed)
    order = np.lexsort((rng.random(len(rows)), rows))  # random order within each row
    rows, cols = rows[order], cols[order]
    start = np.searchsorted(rows, np.arange(network.n))
    keep = np.arange(len(rows)) - start[rows] < spec.per_agent
    return np.unique(np.sort(np.stack([rows[keep], cols[keep]], axis=1), axis=1), axis=0)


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
