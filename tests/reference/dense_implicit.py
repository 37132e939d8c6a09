"""The implicit method's dense per-block solver as khop had it before it scaled.

A copy of ``src/khop/implicit.py`` at commit 0d3ac54, with ``implicit_init``
and ``implicit_step`` of ``src/khop/methods.py`` at that commit: every
block's ``Q``, ``R`` and ``Q_AA^{-1}`` dense and padded, each re-solve one
block at a time.  Quadratic in memory, but plain: ``tests/test_implicit_scale.py``
holds the batched, on-demand solver of :mod:`khop.stepping.implicit` to it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.sparse.csgraph import connected_components

from khop.network.graph import PairStructure
from tests.reference.dense_lasso import RTOL as _RTOL
from tests.reference.dense_lasso import solve_lasso

__all__ = ["ActiveSets", "BlockLasso", "BlockLassoSet", "reference_init", "reference_step"]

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


def reference_init(loop, dt: float) -> tuple[BlockLassoSet, BlockLassoSet]:
    """Build the per-target problems of both observers for step ``dt``."""
    st, g = loop.structure, loop.gains
    n = st.network.n
    omega = np.zeros(n)
    theta = np.zeros(n)
    pi = np.zeros(n)
    # Gains are stored per pair; every pair of a target carries the target's gain.
    has = st.block_sizes() > 0
    first = st.target_ptr[:-1][has]
    omega[has], theta[has], pi[has] = g.omega[first, 0], g.theta[first, 0], g.pi[first, 0]
    dim = loop.team.model.dim  # the reference: one model, B = I
    return (
        BlockLassoSet.build(st, dim, g.G, dt * omega, dt * theta),
        BlockLassoSet.build(st, dim, None, np.zeros(n), dt * pi),
    )


def reference_step(loop, blocks, state, dt: float, u: np.ndarray):
    """One semi-implicit step: explicit plant, implicit sign terms in both observers.

    1. ``x+ = x + h (f(x) + A x + u)``.
    2. State observer: with ``r = x_l+ - xhat - h (f(xhat) + A xhat + uhat)``
       per pair, solve each target's lasso for ``w = (M ⊗ G) x~+`` and set
       ``xhat+ = x_l+ - x~+``.
    3. ``u+ = q(x+, xhat+)``, the input the agents apply next.
    4. Input observer: with ``r = u_l+ - uhat``, solve for ``(M ⊗ I) u~+``
       and set ``uhat+ = u_l+ - u~+``.
    """
    st, model = loop.structure, loop.team.model
    drift = None if model.is_zero else model.drift
    x_next = state.x + dt * (u if drift is None else drift(state.x) + u)
    explicit = state.uhat if drift is None else drift(state.xhat) + state.uhat
    true_next = np.take(x_next, st.target, axis=0)
    r = (true_next - state.xhat - dt * explicit).ravel()
    if state.warm is None:
        warm_x = blocks[0].cold_start(r)
    else:
        warm_x = state.warm[0]
    err_x, warm_x, _ = blocks[0].solve(r, warm_x)
    xhat_next = true_next - err_x.reshape(true_next.shape)

    u_next = loop.input(x_next, xhat_next)
    u_true = np.take(u_next, st.target, axis=0)
    r_u = (u_true - state.uhat).ravel()
    warm_u = blocks[1].cold_start(r_u) if state.warm is None else state.warm[1]
    err_u, warm_u, _ = blocks[1].solve(r_u, warm_u)
    uhat_next = u_true - err_u.reshape(u_true.shape)
    warm = (warm_x, warm_u)
    return replace(state, x=x_next, xhat=xhat_next, uhat=uhat_next, warm=warm, u=u_next)
