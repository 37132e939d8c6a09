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
All blocks are held in padded batches.  Each step first tries, for every
block at once, the previous step's active set and signs (with its cached
inverse of ``Q_AA``): after reaching, the guess ``w = 0`` is exact and one
vectorised optimality check settles every block.  Blocks whose guess fails
are solved exactly, one by one, by a primal-dual active-set (semismooth
Newton) iteration from the guess, and, should that cycle, by the lasso
homotopy from ``lam = |r|_inf`` down to ``lam``, which terminates in finitely
many breakpoints (both in :mod:`khop.lasso`, re-exported here).  Either way
the answer is checked against the set-valued optimality condition.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import connected_components

from khop.graph import PairStructure
from khop.lasso import RTOL as _RTOL
from khop.lasso import kkt_residual, lasso_homotopy, lasso_pdas, solve_lasso

__all__ = [
    "ActiveSets",
    "BlockLasso",
    "BlockLassoSet",
    "kkt_residual",
    "lasso_homotopy",
    "lasso_pdas",
    "solve_lasso",
]

#: A batch of problems may pad to at most this many times its unknowns.
WASTE = 4.0


# ------------------------------------------------------------- many blocks
def _target_blocks(M, pairs, dim, G, isotropic, linear_gain, lam):
    """The problems of one connected piece of one target: ``(flat indices, Q, R, lam)``.

    ``R = (M ⊗ G)^{-1}`` maps ``w`` back to the error; ``Q = R + h omega I``.
    With ``G = g I`` the piece splits further into one problem per component.
    """
    Minv = np.linalg.inv(M)
    if isotropic:
        R = Minv / G[0, 0]
        Q = R + linear_gain * np.eye(len(M))
        return [(pairs * dim + c, Q, R, lam) for c in range(dim)]
    R = np.kron(Minv, np.linalg.inv(G))
    Q = R + linear_gain * np.eye(len(R))
    flat = (pairs[:, None] * dim + np.arange(dim)[None, :]).ravel()
    return [(flat, Q, R, lam)]


def _problems(structure: PairStructure, dim: int, G, linear_gain, lam) -> list:
    """Every problem of one observer: ``(flat indices, Q, R, lam)``, per connected piece.

    ``M_l`` is block-diagonal over the connected components of the subgraph
    induced by ``K_l`` (no Laplacian entries between them), and so is ``Q``:
    one problem per component (a star's leaves give 1x1 problems).
    """
    G = np.eye(dim) if G is None else G
    isotropic = np.allclose(G, G[0, 0] * np.eye(dim), rtol=0, atol=1e-14 * abs(G[0, 0]))
    problems = []
    for l, M in enumerate(structure.blocks):
        if M.size == 0:
            continue
        first = structure.target_ptr[l]
        count, label = connected_components(M != 0, directed=False)
        for c in range(count):
            members = np.flatnonzero(label == c)
            problems.extend(
                _target_blocks(
                    M[np.ix_(members, members)],
                    first + members,
                    dim,
                    G,
                    isotropic,
                    linear_gain[l],
                    lam[l],
                )
            )
    return problems


@dataclass(frozen=True, slots=True, eq=False)
class ActiveSets:
    """Warm start for a :class:`BlockLasso`: per block, the active set, signs and ``Q_AA^{-1}``.

    Attributes
    ----------
    active : ndarray of bool, shape (B, m)
    sign : ndarray, shape (B, m)
        ``+1``/``-1`` on active entries, 0 elsewhere.
    inverse : ndarray, shape (B, m, m)
        ``Q_AA^{-1}`` embedded in the active rows and columns, 0 elsewhere.
    """

    active: np.ndarray
    sign: np.ndarray
    inverse: np.ndarray


@dataclass(frozen=True, slots=True, eq=False)
class BlockLasso:
    """A batch of independent small lasso problems, one per block, padded to a common size.

    Block ``b`` owns the entries ``index[b, :size[b]]`` of a flat vector (a
    ``(n_pairs, N)`` array raveled row-major) and solves
    ``min 1/2 w^T Q_b w - r_b^T w + lam_b ||w||_1``; its error is
    ``R_b w``.

    Attributes
    ----------
    index : ndarray of int, shape (B, m)
        Flat indices, padded with 0 (masked).
    mask : ndarray of bool, shape (B, m)
    size : ndarray of int, shape (B,)
    Q, R : ndarray, shape (B, m, m)
        Zero-padded.
    lam : ndarray, shape (B,)
    """

    index: np.ndarray
    mask: np.ndarray
    size: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    lam: np.ndarray

    @classmethod
    def build(
        cls,
        structure: PairStructure,
        dim: int,
        G: np.ndarray | None,
        linear_gain: np.ndarray,
        lam: np.ndarray,
    ) -> BlockLasso:
        """Blocks for one observer.

        Parameters
        ----------
        structure : PairStructure
        dim : int
            ``N``.
        G : ndarray, shape (N, N), or None
            ``None`` for the input observer (``G`` replaced by ``I``).
        linear_gain : ndarray, shape (n,)
            ``h omega_l`` per target (zeros for the input observer).
        lam : ndarray, shape (n,)
            ``h theta_l`` or ``h pi_l`` per target.
        """
        return cls.from_problems(_problems(structure, dim, G, linear_gain, lam))

    @classmethod
    def from_problems(cls, blocks: list) -> BlockLasso:
        """One padded batch from a list of ``(flat indices, Q, R, lam)``."""
        B = len(blocks)
        m = max((len(b[0]) for b in blocks), default=1)
        index = np.zeros((B, m), dtype=np.intp)
        mask = np.zeros((B, m), dtype=bool)
        Qs = np.zeros((B, m, m))
        Rs = np.zeros((B, m, m))
        lams = np.zeros(B)
        size = np.zeros(B, dtype=np.intp)
        for b, (flat, Q, R, lb) in enumerate(blocks):
            k = len(flat)
            index[b, :k], mask[b, :k], size[b] = flat, True, k
            Qs[b, :k, :k], Rs[b, :k, :k], lams[b] = Q, R, lb
        return cls(index, mask, size, Qs, Rs, lams)

    @staticmethod
    def _any_active(warm: ActiveSets) -> bool:
        return bool(warm.active.any())

    @property
    def n_blocks(self) -> int:
        """Number of blocks ``B``."""
        return len(self.size)

    def cold_start(self, r_flat: np.ndarray) -> ActiveSets:
        """Guess from ``clip(r / lam)``: ``|r| > lam`` active, with the sign of ``r``."""
        r = np.where(self.mask, r_flat[self.index], 0.0)
        active = (np.abs(r) > self.lam[:, None]) & self.mask
        sign = np.where(active, np.sign(r), 0.0)
        inverse = np.zeros_like(self.Q)
        busy = active.any(axis=1)
        scalar = busy & (self.size == 1)
        inverse[scalar, 0, 0] = 1.0 / self.Q[scalar, 0, 0]
        for b in np.flatnonzero(busy & ~scalar):
            idx = np.flatnonzero(active[b])
            inverse[b][np.ix_(idx, idx)] = np.linalg.inv(self.Q[b][np.ix_(idx, idx)])
        return ActiveSets(active, sign, inverse)

    def solve(self, r_flat: np.ndarray, warm: ActiveSets) -> tuple[np.ndarray, ActiveSets, int]:
        """Solve every block; returns the flat error ``R w``, the new warm start, blocks re-solved.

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
            How many blocks the guess did not settle.
        """
        r = np.where(self.mask, r_flat[self.index], 0.0)
        lam = self.lam[:, None]
        abs_r = np.abs(r)
        scale = _RTOL * (abs_r.max(axis=1) + self.lam + 1e-300)
        if not self._any_active(warm) and np.all(abs_r <= lam + scale[:, None]):
            # Every error of this batch slides at zero: the guess w = 0 holds.
            return np.zeros_like(r_flat), warm, 0
        w = np.zeros_like(r)
        busy = np.flatnonzero(warm.active.any(axis=1))
        ok = np.ones(self.n_blocks, dtype=bool)
        if busy.size:
            rb = r[busy] - lam[busy] * warm.sign[busy]
            w[busy] = np.einsum("bij,bj->bi", warm.inverse[busy], rb)
            z = r[busy] - np.einsum("bij,bj->bi", self.Q[busy], w[busy])
            act = warm.active[busy]
            w_tol = _RTOL * (np.abs(w[busy]).max(axis=1, keepdims=True) + 1e-300)
            good_active = np.where(act, w[busy] * warm.sign[busy] > -w_tol, True).all(axis=1)
            good_zero = np.where(act, True, np.abs(z) <= lam[busy] + scale[busy, None]).all(axis=1)
            ok[busy] = good_active & good_zero
        idle = np.setdiff1d(np.arange(self.n_blocks), busy, assume_unique=True)
        if idle.size:
            ok[idle] = (np.abs(r[idle]) <= lam[idle] + scale[idle, None]).all(axis=1)
        bad = np.flatnonzero(~ok)
        if bad.size:
            active, sign, inverse = warm.active.copy(), warm.sign.copy(), warm.inverse.copy()
            # One-entry problems have a closed form, soft thresholding: all at once.
            scalar = bad[self.size[bad] == 1]
            if scalar.size:
                q, rr = self.Q[scalar, 0, 0], r[scalar, 0]
                ws = np.sign(rr) * np.maximum(np.abs(rr) - self.lam[scalar], 0.0) / q
                w[scalar] = 0.0
                w[scalar, 0] = ws
                active[scalar, 0] = ws != 0
                sign[scalar, 0] = np.sign(ws)
                inverse[scalar, 0, 0] = np.where(ws != 0, 1.0 / q, 0.0)
            for b in bad[self.size[bad] > 1]:
                k = self.size[b]
                Q = self.Q[b, :k, :k]
                wb, ab, sb = solve_lasso(Q, r[b, :k], self.lam[b], active[b, :k], sign[b, :k])
                w[b] = 0.0
                w[b, :k] = wb
                active[b] = False
                active[b, :k] = ab
                sign[b] = 0.0
                sign[b, :k] = sb
                inverse[b] = 0.0
                idx = np.flatnonzero(ab)
                if idx.size:
                    inverse[b][np.ix_(idx, idx)] = np.linalg.inv(Q[np.ix_(idx, idx)])
            warm = ActiveSets(active, sign, inverse)
        error = np.zeros_like(r_flat)
        nonzero = np.flatnonzero(warm.active.any(axis=1))
        if nonzero.size:
            e = np.einsum("bij,bj->bi", self.R[nonzero], w[nonzero])
            m = self.mask[nonzero]
            error[self.index[nonzero][m]] = e[m]
        return error, warm, int(bad.size)


@dataclass(frozen=True, slots=True, eq=False)
class BlockLassoSet:
    """An observer's problems in batches of similar size.

    Padding every problem to the largest one would make the vectorised check
    cost ``n_blocks x max size`` (a star's 1x1 leaves beside one big block);
    each batch here pads at most ``WASTE`` times its unknowns, and few
    batches keep the per-call overhead low on small networks.
    """

    batches: tuple[BlockLasso, ...]

    @classmethod
    def build(cls, structure, dim, G, linear_gain, lam) -> BlockLassoSet:
        """Like :meth:`BlockLasso.build`, bucketed by problem size."""
        problems = sorted(_problems(structure, dim, G, linear_gain, lam), key=lambda p: -len(p[0]))
        batches, current, total = [], [], 0
        for problem in problems:
            size = len(problem[0])
            # Largest first: the batch's padded size is its first problem's.
            if current and (len(current) + 1) * len(current[0][0]) > WASTE * (total + size):
                batches.append(BlockLasso.from_problems(current))
                current, total = [], 0
            current.append(problem)
            total += size
        if current or not batches:
            batches.append(BlockLasso.from_problems(current))
        return cls(tuple(batches))

    def cold_start(self, r_flat: np.ndarray) -> tuple[ActiveSets, ...]:
        """Each batch's first guess."""
        return tuple(batch.cold_start(r_flat) for batch in self.batches)

    def solve(self, r_flat: np.ndarray, warm: tuple[ActiveSets, ...]):
        """Solve every batch: the flat error, the new warm starts, blocks re-solved."""
        error = np.zeros_like(r_flat)
        new_warm = []
        resolved = 0
        for batch, guess in zip(self.batches, warm, strict=True):
            part, guess, bad = batch.solve(r_flat, guess)
            error += part  # batches own disjoint entries
            new_warm.append(guess)
            resolved += bad
        return error, tuple(new_warm), resolved
