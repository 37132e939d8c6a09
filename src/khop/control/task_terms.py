"""The task laws' floats: one ``(y_ij - x_i)`` per task edge in a fixed order, gains in rows.

Agent ``i``'s consensus term is ``sum over task partners j of (y_ij - x_i)``
(``y_ij`` its partner's true state or its estimate of it).  Summed as the
paper writes it, each difference is ``fl(a - a) = +0.0`` at agreement and a
running sum started at ``+0.0`` never becomes ``-0.0``, so ``u`` is exactly
``+0.0`` there; the product form ``C y - d x`` leaves ``+-1e-16`` (``d x``
rounds unless ``d`` is a power of two), which the input observer's ``sign``
turns into ``-pi``.  The same reasoning as the observer's innovation
(:func:`khop.control.observer.summed_received`).

Order
-----
A row's terms come in *phases*, one sparse matrix each: for the
observer-fed law its 1-hop partners as ``true_part`` stores them, then the
partners served by estimates as ``estimate_part`` stores them; within a
phase, by storage order (ascending column once canonical).  The per-agent
law (:func:`agent_term_sum`) adds the same differences in the same order,
one at a time, so the two agree bit for bit.

Layout
------
Within a phase the rows are permuted by descending term count, so that the
``r``-th terms of all rows are one contiguous slice and the sum runs rank by
rank (``acc[:c_r] += d_r``), never through ``np.add.reduceat`` or ``sum``,
whose pairwise summation reorders eight terms or more.  Each phase gathers
from its own table (``x`` or ``xhat``) rather than from one stacked ``[x;
xhat]``: stacking would copy every estimate each step, where the law reads
only its task partners'.  Few rows (:data:`PADDED_SLOTS`) use an (n, t)
table per phase instead, padded with differences that stay ``+0.0``: fewer
operations where numpy's per-call overhead dominates, the same floats.

The gains ``K`` and ``K_d`` act row by row (:class:`RowGain`), not through
BLAS, whose rounding depends on how many rows it is given: so one agent's
input is the same floats alone as among all (:func:`agent_input`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

__all__ = [
    "PADDED_SLOTS",
    "FeedbackGains",
    "PaddedPhase",
    "RowGain",
    "TermPhase",
    "TermSum",
    "agent_input",
    "agent_term_sum",
    "central_parts",
]

#: Up to this many (rows x longest row) slots the sums use padded (n, t) tables:
#: numpy's per-call overhead dominates there, and they take fewer calls.
PADDED_SLOTS = 2048


@dataclass(frozen=True, slots=True, eq=False)
class TermPhase:
    """One phase's terms of every row, laid out rank by rank.

    Attributes
    ----------
    order : ndarray of int, shape (n,)
        Rows by descending term count, ties by row: rank ``r``'s terms belong
        to rows ``order[:c_r]``.
    bounds : tuple of int
        Rank ``r``'s terms are slots ``bounds[r]:bounds[r + 1]`` (Python ints:
        slicing with numpy integers costs more than the arithmetic).
    entry : ndarray of int, shape (n_terms,)
        The matrix entry (position in its storage) each slot holds.
    source : ndarray of int, shape (n_terms,)
        That entry's column: the row of the table the term reads.
    """

    order: np.ndarray
    bounds: tuple[int, ...]
    entry: np.ndarray
    source: np.ndarray

    @classmethod
    def of(cls, matrix: sp.csr_array) -> TermPhase:
        """The layout of ``matrix``'s entries, row ``i``'s in storage order."""
        counts = np.diff(matrix.indptr)
        # Descending count, ties by row: a stable sort, by radix where counts fit 16 bits.
        top = int(counts.max(initial=0))
        key = top - counts if top >= 2**16 else (top - counts).astype(np.uint16)
        order = np.argsort(key, kind="stable").astype(np.intp)
        position = np.empty_like(order)
        position[order] = np.arange(len(order))
        row = np.repeat(np.arange(len(counts)), counts)
        rank = np.arange(matrix.indptr[-1]) - matrix.indptr[row]
        # Rows with more than r terms are the first c_r of order, so slot = start_r + position.
        per_rank = np.bincount(rank)
        bounds = np.concatenate([[0], np.cumsum(per_rank)]).astype(np.intp)
        entry = np.empty(len(rank), dtype=np.intp)
        entry[bounds[rank] + position[row]] = np.arange(len(rank))
        return cls(order, tuple(bounds.tolist()), entry, matrix.indices[entry].astype(np.intp))

    @property
    def empty(self) -> bool:
        return not len(self.entry)


@dataclass(frozen=True, slots=True, eq=False)
class PaddedPhase:
    """One phase's terms as an (n, t) table, row ``i``'s terms then padding, for few rows.

    Attributes
    ----------
    entry, source : ndarray of int, shape (n, t)
        Row ``i``'s ``r``-th matrix entry and its column (0 where padded).
    live : ndarray of bool, shape (n, t, 1)
        False on the padding, whose differences stay ``+0.0`` (adding ``+0.0``
        to a sum that is never ``-0.0`` leaves its floats as they are).
    """

    entry: np.ndarray
    source: np.ndarray
    live: np.ndarray

    @classmethod
    def of(cls, matrix: sp.csr_array) -> PaddedPhase:
        counts = np.diff(matrix.indptr)
        rank = np.arange(int(counts.max(initial=0)))
        live = rank < counts[:, None]
        entry = np.where(live, matrix.indptr[:-1, None] + rank, 0).astype(np.intp)
        source = np.where(live, matrix.indices[entry], 0)  # entry 0 is valid where padded
        return cls(entry, source.astype(np.intp), live[:, :, None])


@dataclass(frozen=True, slots=True, eq=False)
class TermSum:
    """``sum over phases, then terms, of (v_term - x_row)`` for every row, shape (n, C).

    Attributes
    ----------
    n : int
        Rows.
    sizes : tuple of int
        Terms (matrix entries) per phase.
    phases : tuple of TermPhase
        One per matrix, in summation order.
    into : tuple of ndarray or None
        ``into[k]`` takes the running sums from the previous non-empty
        phase's row order into phase ``k``'s (None for the first one and for
        empty phases).
    position : ndarray of int, shape (n,) or None
        Row ``i``'s place in the last non-empty phase's order (None: no terms).
    padded : tuple of PaddedPhase, or None
        For few rows (:data:`PADDED_SLOTS`), the phases as (n, t) tables:
        fewer, larger operations than rank by rank, the same floats.
    """

    n: int
    sizes: tuple[int, ...]
    phases: tuple[TermPhase, ...]
    into: tuple[np.ndarray | None, ...]
    position: np.ndarray | None
    padded: tuple[PaddedPhase, ...] | None = None

    @classmethod
    def of(cls, matrices: Sequence[sp.csr_array], padded: bool | None = None) -> TermSum:
        """The sums over ``matrices``' entries, all of shape (n, ·), phase by phase.

        ``padded`` chooses the (n, t) tables (default: when ``n`` times the
        longest rows' term counts is at most :data:`PADDED_SLOTS`).
        """
        n, sizes = int(matrices[0].shape[0]), tuple(int(m.indptr[-1]) for m in matrices)
        widths = [int(np.diff(m.indptr).max(initial=0)) for m in matrices]
        if padded is None:
            padded = n * sum(widths) <= PADDED_SLOTS
        if padded:
            return cls(n, sizes, (), (), None, tuple(PaddedPhase.of(m) for m in matrices))
        phases = tuple(TermPhase.of(m) for m in matrices)
        into, before = [], None  # ``before``: the previous non-empty phase's row positions
        for phase in phases:
            if phase.empty:
                into.append(None)
                continue
            into.append(None if before is None else before[phase.order])
            before = np.empty_like(phase.order)
            before[phase.order] = np.arange(len(phase.order))
        return cls(n, sizes, phases, tuple(into), before)

    def __call__(
        self,
        x: np.ndarray,
        tables: Sequence[np.ndarray],
        by_entry: Sequence[bool] = (),
    ) -> np.ndarray:
        """The sums at ``x``, shape (n, C).

        Parameters
        ----------
        x : ndarray, shape (n, C)
            Each row's own value.
        tables : sequence of ndarray
            Per phase, what its matrix's columns index (``x``, ``xhat``, ...).
        by_entry : sequence of bool
            Per phase, True when its table already holds one row per matrix
            entry, in storage order (what a channel delivered), rather than
            one per column.
        """
        if self.padded is not None:
            return self._padded_sum(x, tables, by_entry)
        acc = None
        for k, phase in enumerate(self.phases):
            if phase.empty:
                continue
            picked = phase.entry if k < len(by_entry) and by_entry[k] else phase.source
            # np.take is several times faster than fancy indexing for these row gathers.
            values = np.take(tables[k], picked, axis=0)
            own = np.take(x, phase.order, axis=0)
            acc = np.zeros_like(own) if acc is None else np.take(acc, self.into[k], axis=0)
            bounds = phase.bounds
            for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
                part = values[start:stop]
                head = acc[: stop - start]
                np.subtract(part, own[: stop - start], out=part)
                np.add(head, part, out=head)
        if acc is None:
            return np.zeros((self.n, x.shape[1]))
        return np.take(acc, self.position, axis=0)

    def _padded_sum(self, x, tables, by_entry) -> np.ndarray:
        """The same sums over the (n, t) tables: one gather and one subtraction per phase,
        then one addition per term rank, in natural row order."""
        acc = np.zeros((self.n, x.shape[1]))
        for k, phase in enumerate(self.padded):
            width = phase.entry.shape[1]
            if not width:
                continue
            picked = phase.entry if k < len(by_entry) and by_entry[k] else phase.source
            values = np.take(tables[k], picked, axis=0)  # (n, t, C)
            # Padding is never subtracted: no x_i - x_i, so no inf - inf to raise on.
            differences = np.zeros_like(values)
            np.subtract(values, x[:, None, :], out=differences, where=phase.live)
            for r in range(width):
                acc += differences[:, r]
        return acc


def agent_term_sum(x: np.ndarray, received: np.ndarray) -> np.ndarray:
    """One row of :class:`TermSum`: ``sum_r (received_r - x)``, shape (N,).

    Parameters
    ----------
    x : ndarray, shape (N,)
        The agent's own state.
    received : ndarray, shape (t, N)
        Its terms in the law's order (1-hop partners, then estimates).
    """
    acc = np.zeros_like(x)
    for value in received:
        acc += value - x
    return acc


def central_parts(true_part, adjacency) -> tuple[sp.csr_array, sp.csr_array]:
    """The centralised law's phases: ``true_part``'s entries, then ``adjacency``'s others.

    The others are the partners the observer-fed law serves by estimates; in
    storage order (ascending partner for :func:`make_controller`'s canonical
    matrices, as its estimate columns, ascending pair within one estimator,
    are ascending target), so both laws add the same partners in one order.
    """
    true_part, adjacency = sp.csr_array(true_part), sp.csr_array(adjacency)
    n, width = adjacency.shape
    row = np.repeat(np.arange(n, dtype=np.int64), np.diff(adjacency.indptr))
    true_row = np.repeat(np.arange(true_part.shape[0], dtype=np.int64), np.diff(true_part.indptr))
    others = ~_member(row * width + adjacency.indices, true_row * width + true_part.indices)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(row[others], minlength=n))])
    rest = sp.csr_array(
        (adjacency.data[others], adjacency.indices[others], indptr), shape=adjacency.shape
    )
    return true_part, rest


def _member(values: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``np.isin(values, table)``, by binary search where ``table`` is strictly ascending
    (a canonical CSR's keys): no sort of both, the same booleans."""
    if len(table) < 2 or not np.all(table[1:] > table[:-1]):
        return np.isin(values, table)
    at = np.minimum(np.searchsorted(table, values), len(table) - 1)
    return table[at] == values


@dataclass(frozen=True, slots=True, eq=False)
class RowGain:
    """``v B^T`` for ``v`` of shape (m, N), each row alone, in a fixed order.

    Entry ``(p, c)`` is ``+0.0 + B[c, k1] v[p, k1] + B[c, k2] v[p, k2] + ...``
    over ``B``'s nonzero entries of row ``c``, ``k`` ascending.  Skipping a
    zero entry changes nothing for finite ``v`` (it would add ``+-0.0`` to a
    sum started at ``+0.0``), so flocking's half-zero ``K`` costs half, and its
    all-zero position rows come out ``+0.0``.  The entries are applied one
    diagonal ``k - c = s`` at a time, ``s`` ascending, which gives each entry
    its terms in ascending ``k`` in a few whole-array operations.  BLAS
    (``v @ B.T``) would round by the number of rows, so one agent alone
    would differ from the team in the last bit.

    Attributes
    ----------
    width : int
        ``B``'s rows: the output's columns.
    scale : float or None
        ``k`` when ``B = k I`` (then ``v B^T`` is ``k v``, one multiply).
    diagonals : tuple of (slice or ndarray, slice or ndarray, ndarray)
        Per diagonal: the output columns ``c``, the input columns ``c + s``
        and the coefficients ``B[c, c + s]``.
    """

    width: int
    scale: float | None
    diagonals: tuple

    @classmethod
    def of(cls, B: np.ndarray) -> RowGain:
        B = np.asarray(B, dtype=float)
        if B.shape[0] == B.shape[1] and np.array_equal(B, B[0, 0] * np.eye(*B.shape)) and B[0, 0]:
            return cls(B.shape[0], float(B[0, 0]), ())
        rows, cols = np.nonzero(B)
        diagonals = []
        for shift in np.unique(cols - rows):
            on = cols - rows == shift
            out_cols, in_cols = rows[on], cols[on]
            if np.all(np.diff(out_cols) == 1):  # contiguous: slices are views, no gather
                out_cols = slice(int(out_cols[0]), int(out_cols[-1]) + 1)
                in_cols = slice(int(in_cols[0]), int(in_cols[-1]) + 1)
            diagonals.append((out_cols, in_cols, B[rows[on], cols[on]]))
        return cls(B.shape[0], None, tuple(diagonals))

    def __call__(self, v: np.ndarray) -> np.ndarray:
        """``v B^T``, shape (m, width); ``v`` itself when ``B = I``."""
        if self.scale is not None:
            return v if self.scale == 1.0 else self.scale * v
        out = np.zeros((v.shape[0], self.width))
        for out_cols, in_cols, coefficients in self.diagonals:
            if isinstance(out_cols, slice):
                head = out[:, out_cols]
                head += coefficients * v[:, in_cols]
            else:  # distinct columns within one diagonal, so += does not collide
                out[:, out_cols] += coefficients * v[:, in_cols]
        return out


@dataclass(frozen=True, slots=True, eq=False)
class FeedbackGains:
    """``u = e K^T - x K_d^T`` row by row (:class:`RowGain`): the same floats for one
    agent as for all.

    Attributes
    ----------
    feedback, damping : ndarray, shape (m, N)
        ``K`` and ``K_d`` (``m = N`` without an input matrix).
    """

    feedback: np.ndarray
    damping: np.ndarray
    _K: RowGain = field(init=False, repr=False)
    _K_d: RowGain | None = field(init=False, repr=False)  # None: no damping

    def __post_init__(self):
        object.__setattr__(self, "_K", RowGain.of(self.feedback))
        damped = bool(np.any(self.damping))
        object.__setattr__(self, "_K_d", RowGain.of(self.damping) if damped else None)

    def __call__(self, e: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``e K^T - x K_d^T``, shape (rows, m), for ``e, x`` of shape (rows, N); may return
        ``e`` itself (``K = I``)."""
        u = self._K(e)
        return u if self._K_d is None else u - self._K_d(x)


def agent_input(
    x: np.ndarray, received: np.ndarray, bias: np.ndarray, gains: FeedbackGains
) -> np.ndarray:
    """One agent's input, the same floats as its row of :meth:`TaskController.input`.

    Parameters
    ----------
    x : ndarray, shape (N,)
        The agent's state.
    received : ndarray, shape (t, N)
        Its task partners' values in the law's order: the 1-hop partners'
        states as its row of ``true_part`` stores them, then its estimates as
        its row of ``estimate_part`` stores them.
    bias : ndarray, shape (N,)
        Its row of :attr:`TaskController.bias`.
    gains : FeedbackGains
        :attr:`TaskController.gains`.

    Returns
    -------
    ndarray, shape (N,)
    """
    # Adding a zero bias leaves the sum's floats as they are (it is never -0.0),
    # so this need not know whether the vectorised law skipped it.
    e = agent_term_sum(x, received) + bias
    return gains(e[None], x[None])[0]
