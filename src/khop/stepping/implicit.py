"""Chattering-free time stepping: backward Euler on the observers' sign terms.

Forward Euler on ``theta sign(G xi)`` never reaches zero: the error settles on
a floor of order ``theta dt``.  Treating the ``omega`` and ``theta`` terms of
the state observer (and the ``pi`` term of the input observer) implicitly,
with the set-valued sign ``Sgn(0) = [-1, 1]``, reproduces the continuous
system's finite-time convergence exactly (after Acary and Brogliato, "Implicit
Euler numerical scheme and chattering-free implementation of sliding mode
systems", Systems & Control Letters 59, 2010).

The step, per target ``l``
--------------------------
With ``x~+ = 1 x_l(t+h)^T - E+`` the next state-estimation error and
``e_pred = 1 x_l(t+h)^T - E - h (f(E) + A E + Uhat)`` the error the explicit
part alone would leave, the implicit step is
``x~+ = e_pred - h omega (M ⊗ G) x~+ - h theta Sgn((M ⊗ G) x~+)``.  In
``w = (M ⊗ G) x~+`` this is the optimality condition of the strictly convex
problem (a small lasso)::

    min_w 1/2 w^T Q w - r^T w + lam ||w||_1,
    Q = (M ⊗ G)^{-1} + h omega I,   r = e_pred,   lam = h theta.

The input observer gives the same problem with ``Q = (M ⊗ I)^{-1}``,
``r = 1 u_l(t+h)^T - Uhat`` and ``lam = h pi``.  With ``G = g I`` both split
further by component.  The solution ``w = 0`` (the estimate *equals* the true
value) holds exactly iff ``|r|_inf <= lam``: once an error is zero it stays
exactly zero while ``|u~|_inf <= theta`` (state) or ``|du/dt|_inf <= pi``
(input), the discrete counterpart of Theorems 1 and 2.

Solving
-------
``M_l`` is block-diagonal over the connected pieces of the subgraph induced
by ``K_l``, and so is ``Q``: one problem per piece (and component, for
``G = g I``).  Nothing dense is kept between steps: ``Q`` is dense (it holds
``M_l^{-1}``) and all of them would not fit at 10^5 agents, while ``M_l ⊗ G``
is the sparse ``M`` the pair structure already holds.  The warm start is one
sign per unknown (:class:`ActiveSets`).  Each step:

1. one vectorised check over all unknowns: a problem with no active entry
   whose ``|r| <= lam`` has ``w = 0`` (after reaching, that is every
   problem, and the step ends there);
2. the other pieces are solved, grouped by size into stacks (bounded in
   memory) gathered from the sparse ``M``: the primal-dual active-set
   iteration from the warm start, for the whole stack at once, in the error
   variable (:func:`khop.stepping.lasso.lasso_pdas_batch`);
3. the few that iteration leaves (it may cycle) get the dense ``Q`` on
   demand and :func:`khop.stepping.lasso.solve_lasso` (with its homotopy fallback).

Either way the answer is checked against the set-valued optimality condition.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from khop.network.graph import PairStructure
from khop.stepping.lasso import RTOL as _RTOL
from khop.stepping.lasso import LassoStack

__all__ = ["ActiveSets", "BlockLassoSet", "Pieces"]

#: A stack of problems solved at once holds at most this many floats per array.
STACK_FLOATS = 2**22

#: Pieces of several sizes share a stack (padded) while it holds at most this many floats.
SMALL_STACK = 2**15

#: An observer whose dense stacks hold at most this many floats in all keeps them.
CACHE_FLOATS = 2**20


@dataclass(frozen=True, slots=True, eq=False)
class Pieces:
    """The connected pieces of every ``M_l``, numbered by size: the unit of the solve.

    Piece ``p`` holds the pairs ``pairs[ptr[p]:ptr[p + 1]]`` (ascending), all
    of one target; pieces of one size are consecutive, smallest first.  Size
    classes (``classes[k]:classes[k + 1]``) are the pieces solved in one
    stack, padded to its largest: one size each, except where several sizes
    together are too few to pay for a call of their own (:data:`SMALL_STACK`).

    Attributes
    ----------
    pairs : ndarray of int, shape (n_pairs,)
    ptr : ndarray of int, shape (n_pieces + 1,)
    piece_of, local : ndarray of int, shape (n_pairs,)
        Each pair's piece, and its position in it.
    target : ndarray of int, shape (n_pieces,)
    classes : ndarray of int, shape (n_classes + 1,)
    """

    pairs: np.ndarray
    ptr: np.ndarray
    piece_of: np.ndarray
    local: np.ndarray
    target: np.ndarray
    classes: np.ndarray

    @classmethod
    def of(cls, structure: PairStructure) -> Pieces:
        """The pieces, from the connected components of ``M = blockdiag(M_l)`` (linear in pairs).

        ``M`` has no entries between targets, so no component crosses one.
        """
        n_pairs = structure.n_pairs
        if n_pairs == 0:
            empty = np.zeros(0, dtype=np.intp)
            return cls(empty, np.zeros(1, dtype=np.intp), empty, empty, empty, np.zeros(1, int))
        _, label = connected_components(structure.M, directed=False)
        size = np.bincount(label)
        pairs = np.lexsort((np.arange(n_pairs), label, size[label])).astype(np.intp)
        new = np.flatnonzero(np.diff(label[pairs])) + 1
        ptr = np.concatenate([[0], new, [n_pairs]]).astype(np.intp)
        piece_of = np.empty(n_pairs, dtype=np.intp)
        piece_of[pairs] = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
        local = np.empty(n_pairs, dtype=np.intp)
        local[pairs] = np.arange(n_pairs) - ptr[piece_of[pairs]]
        target = structure.target[pairs[ptr[:-1]]]
        return cls(pairs, ptr, piece_of, local, target, _size_classes(np.diff(ptr)))

    @property
    def n_pieces(self) -> int:
        """Number of pieces."""
        return len(self.ptr) - 1

    @property
    def sizes(self) -> np.ndarray:
        """Pairs per piece, shape (n_pieces,), non-decreasing."""
        return np.diff(self.ptr)

    def concat(self, pieces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pairs of ``pieces``, one piece after the other, and where each piece begins.

        Returns
        -------
        pairs : ndarray of int, shape (sum of the pieces' sizes,)
        starts : ndarray of int, shape (len(pieces),)
            Offsets into ``pairs`` (for ``reduceat``).
        """
        lengths = np.diff(self.ptr)[pieces]
        starts = np.cumsum(lengths) - lengths
        at = np.repeat(self.ptr[pieces] - starts, lengths) + np.arange(lengths.sum())
        return self.pairs[at], starts

    def members(self, pieces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pairs of ``pieces`` (ascending), padded to the largest: ``(index, mask)``, (c, m)."""
        lengths = np.diff(self.ptr)[pieces]
        mask = np.arange(lengths[-1]) < lengths[:, None]
        return self.pairs[
            np.where(mask, self.ptr[pieces][:, None] + np.arange(len(mask[0])), 0)
        ], mask

    def matrices(self, M: sp.csr_array, index: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Dense ``M`` of each piece from its rows, identity on the padding, shape (c, m, m)."""
        c, m = index.shape
        rows = index[mask]
        begin, end = M.indptr[rows], M.indptr[rows + 1]
        length = end - begin
        entry = np.repeat(begin - np.cumsum(length) + length, length) + np.arange(length.sum())
        stack = np.zeros(c * m * m)
        row_of = np.repeat(np.flatnonzero(mask.ravel()) * m, length)  # flat row starts
        stack[row_of + self.local[M.indices[entry]]] = M.data[entry]
        pad = np.flatnonzero(~mask.ravel())
        stack[pad * m + pad % m] = 1.0  # padding: inactive, e = 0, never joins
        return stack.reshape(c, m, m)


def _size_classes(sizes: np.ndarray) -> np.ndarray:
    """Boundaries of the size classes of :class:`Pieces` (``sizes`` non-decreasing)."""
    value, first, count = np.unique(sizes, return_index=True, return_counts=True)
    bounds, members, actual = [0], 0, 0
    for s, start, c in zip(value.tolist(), first.tolist(), count.tolist(), strict=True):
        if members and (members + c) * s * s > max(SMALL_STACK, actual + c * s * s):
            bounds.append(start)
            members, actual = 0, 0
        members, actual = members + c, actual + c * s * s
    return np.array(bounds + [len(sizes)], dtype=np.intp)


@dataclass(frozen=True, slots=True, eq=False)
class ActiveSets:
    """Warm start for a :class:`BlockLassoSet`: the active entries and their signs.

    Attributes
    ----------
    sign : ndarray of int8, shape (n_pairs, N)
        ``+1``/``-1`` on active entries of ``w``, 0 elsewhere.
    busy : ndarray of int
        The pieces with an active entry, ascending.
    """

    sign: np.ndarray
    busy: np.ndarray


@dataclass(frozen=True, slots=True, eq=False)
class BlockLassoSet:
    """One observer's problems: per piece of each ``M_l``, ``Q = (M_piece ⊗ G)^{-1} + gain I``.

    Problem ``b`` is piece ``b // N``, component ``b % N`` when ``G = g I``
    (``isotropic``), else piece ``b`` with all components.  Held: the sparse
    ``M`` and per-piece constants.  The dense stacks of ``M_piece ⊗ G`` are
    gathered per step for the pieces that need a solve, unless all of them
    together are small (at most :data:`CACHE_FLOATS`): then they are kept.

    Attributes
    ----------
    pieces : Pieces
    M : scipy.sparse.csr_array, shape (n_pairs, n_pairs)
    G : ndarray, shape (N, N)
        The identity for the input observer.
    isotropic : bool
    gain, lam : ndarray, shape (n_pieces,)
        ``h omega_l`` (zeros for the input observer) and ``h theta_l`` or ``h pi_l``.
    lam_flat : ndarray, shape (n_pairs, N)
        ``lam`` of each unknown's target, for the vectorised check.
    lam_min : float
        Its minimum, for a cheaper first check.
    stack_floats : int
        Memory bound of one stack (:data:`STACK_FLOATS`).
    keep : bool
        Whether the stacks are kept between steps (all of them together at
        most ``cache_floats``, :data:`CACHE_FLOATS`, at :meth:`build`).
    """

    pieces: Pieces
    M: sp.csr_array
    G: np.ndarray
    isotropic: bool
    gain: np.ndarray
    lam: np.ndarray
    lam_flat: np.ndarray
    lam_min: float
    stack_floats: int = STACK_FLOATS
    keep: bool = False
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    @classmethod
    def build(
        cls,
        structure: PairStructure,
        dim: int,
        G: np.ndarray | None,
        linear_gain: np.ndarray,
        lam: np.ndarray,
        pieces: Pieces | None = None,
        stack_floats: int = STACK_FLOATS,
        cache_floats: int = CACHE_FLOATS,
    ) -> BlockLassoSet:
        """The problems of one observer: per-piece constants only, linear in pairs.

        Parameters
        ----------
        structure : PairStructure
        dim : int
            ``N``.
        G : ndarray, shape (N, N), or None
            ``None`` for the input observer (``G`` replaced by ``I``).
        linear_gain, lam : ndarray, shape (n,)
            Per target: ``h omega_l`` (zeros for the input observer) and
            ``h theta_l`` or ``h pi_l``.
        pieces : Pieces, optional
            Shared by both observers (the same pieces); found if not given.
        stack_floats, cache_floats : int
            Memory bounds (tests shrink them to force many stacks, or none kept).
        """
        G = np.eye(dim) if G is None else np.asarray(G, dtype=float)
        isotropic = bool(np.allclose(G, G[0, 0] * np.eye(dim), rtol=0, atol=1e-14 * abs(G[0, 0])))
        pieces = Pieces.of(structure) if pieces is None else pieces
        gain, lam = np.asarray(linear_gain, float), np.asarray(lam, float)
        M = sp.csr_array(structure.M)
        keep = (pieces.sizes.astype(float) ** 2).sum() * dim**2 <= cache_floats
        return cls(
            pieces, M, G, isotropic, gain[pieces.target], lam[pieces.target],
            np.repeat(lam[structure.target], dim).reshape(-1, dim),
            float(lam[structure.target].min(initial=np.inf)), stack_floats, keep,
        )  # fmt: skip

    @property
    def dim(self) -> int:
        """``N``."""
        return len(self.G)

    @property
    def n_blocks(self) -> int:
        """Number of problems."""
        return self.pieces.n_pieces * (self.dim if self.isotropic else 1)

    def problem(self, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Problem ``b`` in dense form, as the per-block solver had it: ``(flat, Q, R, lam)``.

        ``flat`` indexes the raveled ``(n_pairs, N)`` unknowns, ``R =
        (M_piece ⊗ G)^{-1}`` maps ``w`` to the error and ``Q = R + gain I``.
        """
        N = self.dim
        p, comp = divmod(b, N) if self.isotropic else (b, None)
        index, mask = self.pieces.members(np.array([p]))
        Minv = np.linalg.inv(self.pieces.matrices(self.M, index, mask)[0])
        if self.isotropic:
            flat, R = index[0] * N + comp, Minv / self.G[0, 0]
        else:
            flat = (index[0][:, None] * N + np.arange(N)).ravel()
            R = np.kron(Minv, np.linalg.inv(self.G))
        return flat, R + self.gain[p] * np.eye(len(R)), R, float(self.lam[p])

    def cold_start(self, r_flat: np.ndarray) -> ActiveSets:
        """Guess from ``clip(r / lam)``: ``|r| > lam`` active, with the sign of ``r``."""
        r = r_flat.reshape(-1, self.dim)
        active = np.abs(r) > self.lam_flat
        sign = np.where(active, np.sign(r), 0).astype(np.int8)
        return ActiveSets(sign, np.unique(self.pieces.piece_of[active.any(axis=1)]))

    def solve(self, r_flat: np.ndarray, warm: ActiveSets) -> tuple[np.ndarray, ActiveSets, int]:
        """Solve every problem: the flat error ``R w``, the new warm start, problems re-solved.

        Parameters
        ----------
        r_flat : ndarray, shape (n_pairs * N,)
        warm : ActiveSets

        Returns
        -------
        error : ndarray, shape (n_pairs * N,)
            ``R_b w_b`` scattered back (exact zeros where ``w_b = 0``).
        warm : ActiveSets
        resolved : int
            How many problems the warm start did not settle.
        """
        error, warm, resolved = self.step(r_flat, warm)
        return (np.zeros(len(r_flat)) if error is None else error), warm, resolved

    def step(
        self, r_flat: np.ndarray, warm: ActiveSets
    ) -> tuple[np.ndarray | None, ActiveSets, int]:
        """:meth:`solve`, with ``None`` for an error that is exactly zero everywhere."""
        if (
            not warm.busy.size
            and max(r_flat.max(initial=0.0), -r_flat.min(initial=0.0)) <= self.lam_min
        ):
            # Every error slides at zero, |r| <= min lam (two reads of r, after reaching).
            return None, warm, 0
        r = r_flat.reshape(-1, self.dim)
        abs_r = np.abs(r)
        over = abs_r > self.lam_flat
        if not warm.busy.size and not over.any():
            # Every error slides at zero: the guess w = 0 holds for every problem.
            return None, warm, 0
        if len(warm.busy) == self.pieces.n_pieces:  # reaching on a small network: no idle piece
            solve = warm.busy
        else:
            todo = np.zeros(self.pieces.n_pieces, dtype=bool)
            todo[self.pieces.piece_of[over.any(axis=1)]] = True
            todo[warm.busy] = False
            idle = np.flatnonzero(todo)
            todo[idle[self._slides(abs_r, idle)]] = False
            todo[warm.busy] = True
            solve = np.flatnonzero(todo)
            if not solve.size:
                return None, warm, 0
        error = np.zeros(r.size)
        sign = warm.sign.copy()
        resolved, busy = 0, []
        classes = self.pieces.classes
        cuts = np.searchsorted(solve, classes) if len(classes) > 2 else [0, len(solve)]
        for k in np.flatnonzero(np.diff(cuts)):
            group = solve[cuts[k] : cuts[k + 1]]
            at = 0
            for stack in self._stacks(k, group):
                bad, live = stack.solve(r_flat, error, sign.reshape(-1))
                resolved += bad
                busy.append(group[at : at + len(live)][live])
                at += len(live)
        return error, ActiveSets(sign, np.concatenate(busy)), resolved

    def _slides(self, abs_r: np.ndarray, pieces: np.ndarray) -> np.ndarray:
        """Whether ``w = 0`` is optimal to round-off for every problem of each idle piece.

        ``|r_i| <= lam + RTOL (|r|_inf + lam)`` for all ``i``, the problem's
        maximum taken per component (isotropic) or over the piece.
        """
        if not pieces.size:
            return np.zeros(0, dtype=bool)
        pairs, starts = self.pieces.concat(pieces)
        peak = np.maximum.reduceat(abs_r[pairs], starts)
        if not self.isotropic:
            peak = peak.max(axis=1, keepdims=True)
        lam = self.lam[pieces, None]
        return np.all(peak <= lam + _RTOL * (peak + lam + 1e-300), axis=1)

    def _stacks(self, k: int, pieces: np.ndarray):
        """Stacks for ``pieces`` of size class ``k``: from the cache, or gathered in chunks."""
        first, last = self.pieces.classes[k], self.pieces.classes[k + 1]
        if self.keep:
            if k not in self._cache:
                self._cache[k] = self._stack(np.arange(first, last))
            full = self._cache[k]
            yield full if len(pieces) == last - first else full.rows(pieces - first)
            return
        per = (self.dim if self.isotropic else self.dim**2) * int(self.pieces.sizes[last - 1]) ** 2
        chunk = max(1, self.stack_floats // per)
        for at in range(0, len(pieces), chunk):
            yield self._stack(pieces[at : at + chunk])

    def _stack(self, pieces: np.ndarray) -> LassoStack:
        """Gather the stack of ``pieces`` from the sparse ``M``."""
        N = self.dim
        index, mask = self.pieces.members(pieces)  # (c, s)
        Ms = self.pieces.matrices(self.M, index, mask)
        c, s = index.shape
        lam, gain = self.lam[pieces], self.gain[pieces]
        if self.isotropic:  # (M_piece ⊗ g I) splits: problem (piece, component)
            at = (index[:, None, :] * N + np.arange(N)[None, :, None]).reshape(c * N, s)
            mask = np.repeat(mask, N, axis=0)
            return LassoStack.build(
                at, mask, self.G[0, 0] * Ms, np.repeat(lam, N), np.repeat(gain, N), N
            )
        # One problem per piece, unknowns pair-major.
        m = s * N
        at = (index[:, :, None] * N + np.arange(N)).reshape(c, m)
        mask = np.repeat(mask, N, axis=1)
        A = (Ms[:, :, None, :, None] * self.G[None, None, :, None, :]).reshape(c, m, m)
        if not mask.all():  # the padding's identity, scaled by G in the product
            pad = np.flatnonzero(~mask.ravel())
            A.reshape(c * m, m)[pad] = 0.0
            A[pad // m, pad % m, pad % m] = 1.0
        return LassoStack.build(at, mask, A, lam, gain)
