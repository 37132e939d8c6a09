"""Team controllers on a task graph, fed by true neighbour states and k-hop estimates.

Agent ``i``'s controller sees the true states of its 1-hop neighbours and its
own estimates ``xhat^i_j`` of the agents 2..k hops away.  For a task edge
``(i, j)`` it uses ``y_ij = x_j`` when ``j`` is a communication neighbour and
``y_ij = xhat^i_j`` otherwise (the paper's equation (56)).  A task edge to an
agent farther than k hops cannot be served and is refused at set-up.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.errors import KhopInputError, closest
from khop.graph import PairStructure

__all__ = ["CONTROLLERS", "TaskController", "make_controller", "objective_error"]

CONTROLLERS = {
    "consensus": "u_i = sum over task neighbours j of (y_ij - x_i)",
    "formation": "u_i = sum over task neighbours j of ((y_ij - c_j) - (x_i - c_i)), offsets c",
}


@dataclass(frozen=True, slots=True, eq=False)
class TaskController:
    """A linear task-graph controller ``u = gain (C_true x + C_est xhat - D x + b)``.

    Consensus (``kind = "consensus"``): under perfect knowledge ``u = -L_T x``,
    and with estimates ``u = -L_T x - v``, ``v_i = sum_{j in N^T_i \\ N_i}
    x~^i_j``.  The paper's (57) shows ``||x||_A <= e^{-lambda_2 t}
    ||x(0)||_A + sup ||v|| / lambda_2`` (``A`` the consensus set): set-ISS
    with respect to the estimation error, so Theorem 3 gives consensus once
    the observers converge.

    Formation (``kind = "formation"``): the same argument applied to
    ``z_i = x_i - c_i``, which obeys the consensus dynamics; the set is
    ``{x : x_i - c_i = x_j - c_j}``.

    Attributes
    ----------
    kind : str
    task_edges : ndarray of int, shape (m, 2)
        Undirected task edges as agent indices.
    gain : float
    true_part : scipy.sparse.csr_array, shape (n, n)
        ``C_true[i, j] = 1`` for task edges served by the true ``x_j``.
    estimate_part : scipy.sparse.csr_array, shape (n, n_pairs)
        ``C_est[i, p] = 1`` for task edges served by the estimate of pair ``p = (i, j)``.
    degree : ndarray, shape (n, 1)
        Task degrees.
    bias : ndarray, shape (n, N)
        ``L_T c`` for a formation, zero for consensus.
    offsets : ndarray, shape (n, N)
        Formation offsets ``c`` (zero for consensus).
    """

    kind: str
    task_edges: np.ndarray
    gain: float
    true_part: sp.csr_array
    estimate_part: sp.csr_array
    degree: np.ndarray
    bias: np.ndarray
    offsets: np.ndarray

    def input(self, x: np.ndarray, xhat: np.ndarray) -> np.ndarray:
        """Control inputs of all agents.

        Parameters
        ----------
        x : ndarray, shape (n, N)
        xhat : ndarray, shape (n_pairs, N)

        Returns
        -------
        ndarray, shape (n, N)
        """
        u = self.true_part @ x + self.estimate_part @ xhat - self.degree * x + self.bias
        return self.gain * u if self.gain != 1.0 else u

    def centralised_input(self, x: np.ndarray) -> np.ndarray:
        """The same law with true states everywhere (the reference controller), shape (n, N)."""
        lap_x = self.degree * x - self._adjacency() @ x
        return self.gain * (-lap_x + self.bias)

    def _adjacency(self) -> sp.csr_array:
        n = self.degree.shape[0]
        e = self.task_edges
        return sp.csr_array(
            (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)
        )

    def objective_error(self, x: np.ndarray) -> np.ndarray:
        """See :func:`objective_error`; shape ``(...,)`` for ``x`` of shape ``(..., n, N)``."""
        return objective_error(x, self.offsets)


def objective_error(x: np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
    """Largest distance of an agent from the agents' mean, after removing offsets.

    Parameters
    ----------
    x : ndarray, shape (..., n, N)
    offsets : ndarray, shape (n, N), optional

    Returns
    -------
    ndarray, shape (...)
    """
    z = x if offsets is None else x - offsets
    dev = z - z.mean(axis=-2, keepdims=True)
    return np.linalg.norm(dev, axis=-1).max(axis=-1)


def make_controller(
    structure: PairStructure,
    kind: str,
    task_edges: Iterable[Sequence[Hashable]],
    dim: int,
    *,
    offsets=None,
    gain: float = 1.0,
) -> TaskController:
    """Build a task-graph controller served by the observer of ``structure``.

    Parameters
    ----------
    structure : PairStructure
    kind : {"consensus", "formation"}
    task_edges : iterable of (label, label)
    dim : int
        State dimension ``N``.
    offsets : array_like, shape (n, N), optional
        Formation offsets ``c_i``, one row per agent in label order.
    gain : float

    Raises
    ------
    KhopInputError
        For an unknown kind or label, a self-loop, or a task edge whose
        endpoints are farther apart than ``k`` hops (naming the edge and
        its distance).
    """
    if kind not in CONTROLLERS:
        raise KhopInputError(
            f"unknown controller type {kind!r}{closest(kind, CONTROLLERS)}; "
            f"valid: {', '.join(CONTROLLERS)}"
        )
    network = structure.network
    n = network.n
    if not np.isfinite(gain) or gain <= 0:
        raise KhopInputError(f"controller.gain = {gain} is not a positive number")
    pairs = set()
    for edge in task_edges:
        edge = tuple(edge)
        if len(edge) != 2:
            raise KhopInputError(f"task edge {list(edge)!r} is not a pair of agent labels")
        a, b = edge
        for v in (a, b):
            if v not in network.labels:
                raise KhopInputError(
                    f"task edge {[a, b]!r} names unknown agent {v!r}; "
                    f"agents are {list(network.labels)!r}"
                )
        i, j = network.index(a), network.index(b)
        if i == j:
            raise KhopInputError(f"task edge {[a, b]!r} is a self-loop")
        d = int(structure.distances[i, j])
        if d > structure.k:
            raise KhopInputError(
                f"task edge {[a, b]!r} joins agents {d} hops apart, beyond k = {structure.k}; "
                f"raise k to at least {d} or drop the edge"
            )
        pairs.add((min(i, j), max(i, j)))
    if not pairs:
        raise KhopInputError("controller.task_edges is empty; give at least one task edge")
    edges = np.array(sorted(pairs), dtype=np.intp)
    directed = np.r_[edges, edges[:, ::-1]]
    rows, cols = directed[:, 0], directed[:, 1]
    adjacent = structure.distances[rows, cols] == 1
    true_part = sp.csr_array(
        (np.ones(adjacent.sum()), (rows[adjacent], cols[adjacent])), shape=(n, n)
    )
    far = ~adjacent
    pair_idx = np.array(
        [structure.pair_index(i, j) for i, j in zip(rows[far], cols[far], strict=True)],
        dtype=np.intp,
    )
    if np.any(pair_idx < 0):  # cannot happen for distance 2..k, kept as a guard
        raise KhopInputError("a task edge has no estimate to serve it")
    estimate_part = sp.csr_array(
        (np.ones(far.sum()), (rows[far], pair_idx)), shape=(n, structure.n_pairs)
    )
    degree = np.bincount(rows, minlength=n).astype(float)[:, None]
    if kind == "formation":
        if offsets is None:
            raise KhopInputError("controller.offsets is required for a formation")
        c = np.asarray(offsets, dtype=float)
        if c.shape != (n, dim):
            raise KhopInputError(
                f"controller.offsets has shape {c.shape}, expected ({n}, {dim}): one row per agent"
            )
        if not np.all(np.isfinite(c)):
            raise KhopInputError("controller.offsets contains NaN or infinity")
    else:
        c = np.zeros((n, dim))
    adjacency = sp.csr_array((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    bias = degree * c - adjacency @ c  # L_T c
    return TaskController(
        kind=kind,
        task_edges=edges,
        gain=float(gain),
        true_part=true_part,
        estimate_part=estimate_part,
        degree=degree,
        bias=bias,
        offsets=c,
    )
