"""Small strictly convex lasso problems, solved exactly: the implicit step's kernel.

Each problem is ``min_w 1/2 w^T Q w - r^T w + lam ||w||_1`` with ``Q``
symmetric positive definite, whose optimality condition is the set-valued
``0 in Q w - r + lam Sgn(w)``, ``Sgn(0) = [-1, 1]``.  :mod:`khop.stepping.implicit`
builds one per target (and connected piece) and batches them; this module
solves one:

* :func:`lasso_pdas`, a primal-dual active-set (semismooth Newton) iteration,
  exact in one step once its active set and signs are right;
* :func:`lasso_homotopy`, the piecewise-linear path from ``lam = |r|_inf``
  down, finitely many breakpoints, for when the iteration cycles;
* :func:`solve_lasso`, both in that order, its answer checked by
  :func:`kkt_residual`;
* :func:`lasso_pdas_batch`, the same iteration for a stack of problems at
  once, in the error variable ``e = A^{-1} w``: the implicit step's problems
  are ``Q = A^{-1} + g I`` with ``A = M_l ⊗ G`` sparse, so ``A`` is at hand
  and ``Q`` (dense) is never formed;
* :class:`LassoStack`, such a stack laid over the entries of a flat
  vector, finished by :func:`solve_lasso_error` where the iteration cycles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "RTOL",
    "LassoStack",
    "kkt_residual",
    "lasso_homotopy",
    "lasso_pdas",
    "lasso_pdas_batch",
    "solve_lasso",
    "solve_lasso_error",
]

#: Relative slack in the optimality check, for round-off only.
RTOL = 1e-12

#: Below this many floats a stack's problems are solved in one call, shared matrices or not.
_SHARE_FLOATS = 2**12


def kkt_residual(Q: np.ndarray, r: np.ndarray, lam: float, w: np.ndarray) -> float:
    """Distance of ``w`` from the set-valued optimality condition ``0 in Q w - r + lam Sgn(w)``.

    Returns ``max_i`` of ``|z_i - lam sign(w_i)|`` where ``w_i != 0`` and
    ``max(|z_i| - lam, 0)`` where ``w_i == 0``, with ``z = r - Q w``.
    """
    z = r - Q @ w
    nz = w != 0
    res_active = np.abs(z[nz] - lam * np.sign(w[nz]))
    res_zero = np.maximum(np.abs(z[~nz]) - lam, 0.0)
    return float(max(res_active.max(initial=0.0), res_zero.max(initial=0.0)))


def _solve_active(Q, r, lam, active, sign):
    w = np.zeros_like(r)
    if active.any():
        idx = np.flatnonzero(active)
        w[idx] = np.linalg.solve(Q[np.ix_(idx, idx)], r[idx] - lam * sign[idx])
    return w


def _optimal(Q, r, lam, w, active, sign) -> bool:
    """Optimality up to round-off: active entries keep their sign, inactive duals stay in the box.

    An active entry that is zero to round-off (``lam = 0`` with a structurally
    zero solution entry, say) counts as having its sign.
    """
    scale = RTOL * (np.abs(r).max(initial=0.0) + lam + 1e-300)
    z = r - Q @ w
    w_tol = RTOL * (np.abs(w).max(initial=0.0) + 1e-300)
    return bool(
        np.all(w[active] * sign[active] > -w_tol) and np.all(np.abs(z[~active]) <= lam + scale)
    )


def lasso_pdas(
    Q: np.ndarray,
    r: np.ndarray,
    lam: float,
    active: np.ndarray | None = None,
    sign: np.ndarray | None = None,
    max_iter: int | None = None,
):
    """Primal-dual active-set (semismooth Newton) iteration for the lasso.

    Uses ``w = prox_{c lam |.|}(w + c z)`` to predict the active set and its
    signs, then solves ``Q_AA w_A = r_A - lam s_A`` exactly.  Locally it
    terminates in one step once the active set is right.

    Returns
    -------
    (w, active, sign) or None
        ``None`` if it did not settle within ``max_iter`` iterations.
    """
    m = len(r)
    if active is None:
        active = np.abs(r) > lam
        sign = np.where(active, np.sign(r), 0.0)
    # A large c weights the dual residual: measured on the observers' blocks it
    # settles in about one iteration and, unlike c = 1 / max diag(Q), never cycles.
    c = 1.0 / np.min(np.diag(Q))
    seen = set()
    for _ in range(max_iter or 2 * m + 5):
        w = _solve_active(Q, r, lam, active, sign)
        if _optimal(Q, r, lam, w, active, sign):
            return w, active, np.where(active, sign, 0.0)
        key = active.tobytes() + np.sign(sign).tobytes()
        if key in seen:
            return None  # cycling: let the homotopy finish it
        seen.add(key)
        v = w + c * (r - Q @ w)
        active = np.abs(v) > c * lam
        sign = np.where(active, np.sign(v), 0.0)
    return None


def lasso_homotopy(Q: np.ndarray, r: np.ndarray, lam: float, max_breaks: int | None = None):
    """Exact lasso solution by following the piecewise-linear path from ``|r|_inf`` to ``lam``.

    For ``lam' >= |r|_inf`` the solution is 0; below, on each segment the
    active set ``A`` and signs ``s`` are fixed and ``w_A(lam') = Q_AA^{-1}(r_A
    - lam' s_A)``.  A breakpoint is where an active entry crosses zero or an
    inactive dual ``|z_i(lam')|`` reaches ``lam'``.  With ``Q`` positive
    definite the path is unique and has finitely many breakpoints.

    Returns
    -------
    (w, active, sign)
    """
    m = len(r)
    w = np.zeros(m)
    active = np.zeros(m, dtype=bool)
    sign = np.zeros(m)
    r_exact = r
    lam_c = np.abs(r).max(initial=0.0)
    if lam >= lam_c:
        return w, active, sign
    # Ties (several events at one breakpoint) are common on symmetric graphs and
    # make the path's next active set ambiguous.  Follow the path of a slightly
    # perturbed r, whose breakpoints are distinct, then re-solve the found
    # active set with the exact r.
    ramp = (np.arange(1, m + 1) * 0.6180339887498949) % 1.0
    r = r + 1e-8 * lam_c * (ramp - 0.5)
    lam_c = np.abs(r).max()
    j = int(np.argmax(np.abs(r)))
    active[j], sign[j] = True, np.sign(r[j])
    # Entries that changed at the current breakpoint sit exactly on their own
    # event there; only a later event (clearly below lam_c) counts for them.
    # Other entries may have an event at lam_c itself (ties, common on
    # symmetric graphs): those are processed one by one at zero length.
    changed = np.zeros(m, dtype=bool)
    changed[j] = True
    for _ in range(max_breaks or 20 * m + 20):
        idx = np.flatnonzero(active)
        Q_AA = Q[np.ix_(idx, idx)]
        a = np.linalg.solve(Q_AA, r[idx])
        b = np.linalg.solve(Q_AA, sign[idx])
        inact = np.flatnonzero(~active)
        Q_IA = Q[np.ix_(inact, idx)]
        c = r[inact] - Q_IA @ a  # z_I(lam') = c + lam' d
        d = Q_IA @ b
        best, event = lam, None
        near = lam_c * (1 - 1e-13)
        with np.errstate(divide="ignore", invalid="ignore"):
            cross = a / b  # w_i(lam') = a_i - lam' b_i = 0
            up = c / (1.0 - d)  # an inactive entry joins with z_i = +lam'
            down = -c / (1.0 + d)  # ... or with z_i = -lam'
        cross[changed[idx] & (cross >= near)] = -np.inf
        for values in (up, down):
            values[changed[inact] & (values >= near)] = -np.inf
        ceiling = lam_c * (1 + 1e-13)
        for values, kind, owners, new_sign in (
            (cross, "drop", idx, 0.0),
            (up, "add", inact, 1.0),
            (down, "add", inact, -1.0),
        ):
            valid = np.flatnonzero((values <= ceiling) & (values > best))
            if valid.size:
                k = valid[np.argmax(values[valid])]
                best, event = values[k], (kind, owners[k], new_sign)
        if event is None:
            w[:] = 0.0
            w[idx] = np.linalg.solve(Q_AA, r_exact[idx] - lam * sign[idx])
            return w, active, np.where(active, sign, 0.0)
        if best < near:
            changed[:] = False
        lam_c = min(best, lam_c)
        k = int(event[1])
        changed[k] = True
        active[k], sign[k] = event[0] == "add", event[2]
    raise RuntimeError("lasso homotopy did not terminate")  # pragma: no cover


def solve_lasso(Q, r, lam, active=None, sign=None):
    """Solve ``min 1/2 w^T Q w - r^T w + lam ||w||_1`` exactly, warm-started if given.

    Returns
    -------
    w, active, sign : ndarray, shape (m,)
    """
    if lam == 0:  # no l1 term: a plain linear solve
        w = np.linalg.solve(Q, r)
        return w, w != 0, np.sign(w)
    found = lasso_pdas(Q, r, lam, active, sign)
    if found is None:
        found = lasso_homotopy(Q, r, lam)
        if kkt_residual(Q, r, lam, found[0]) > 1e-9 * (np.abs(r).max(initial=0.0) + lam):
            # A degenerate path (ties at a breakpoint): polish from its active set.
            found = lasso_pdas(Q, r, lam, found[1], found[2], max_iter=10 * len(r) + 50)
            if found is None:  # pragma: no cover - never seen on 3000 random problems
                raise RuntimeError("the implicit step's l1 problem was not solved to round-off")
    return found


def solve_lasso_error(A, r, lam, gain, active=None, sign=None):
    """:func:`solve_lasso` for ``Q = A^{-1} + gain I``, returning the error ``e = A^{-1} w``.

    Forms the dense ``Q``: for the few problems :func:`lasso_pdas_batch` leaves.

    Returns
    -------
    e, active, sign : ndarray, shape (m,)
        ``e`` exactly 0 where the active set is empty.
    """
    R = np.linalg.inv(A)
    w, active, sign = solve_lasso(R + gain * np.eye(len(R)), r, lam, active, sign)
    e = R @ w if active.any() else np.zeros_like(r)
    return e, active, sign


def lasso_pdas_batch(
    A: np.ndarray,
    r: np.ndarray,
    lam: np.ndarray,
    gain: np.ndarray,
    active: np.ndarray,
    sign: np.ndarray,
    per: int = 1,
    max_iter: int = 12,
    c: np.ndarray | None = None,
):
    """The primal-dual active-set iteration for a stack of problems ``Q = A^{-1} + gain I``.

    Problem ``b`` is ``min 1/2 w^T Q_b w - r_b^T w + lam_b ||w||_1`` with
    ``Q_b = A[b // per]^{-1} + gain_b I``, ``A`` symmetric positive definite,
    solved for the error ``e = A^{-1} w`` (what the implicit step wants) from
    ``w_I = 0`` and ``e_A + gain w_A = r_A - lam s_A``: one ``m x m`` system
    per problem and iteration, rows ``e_i + gain (A e)_i`` (active) or ``(A
    e)_i`` (inactive), nonsingular as ``Q_AA`` is.  Check and update ``w + c
    z`` are :func:`lasso_pdas`'s (``c`` from ``A``'s diagonal, not ``Q``'s).

    Parameters
    ----------
    A : ndarray, shape (c, m, m)
    r : ndarray, shape (B, m)
        ``B = c per``: ``per`` consecutive problems share each matrix.
    lam, gain : ndarray, shape (B,)
    active : ndarray of bool, shape (B, m)
        The first guess (modified in place into the answer).
    sign : ndarray, shape (B, m)
        ``+-1`` on the guess's active entries, 0 elsewhere (modified in place).
    per : int
    max_iter : int
        Iterations before a problem is given up (``done`` false): the caller
        finishes those with :func:`solve_lasso_error`.
    c : ndarray, shape (B,), optional
        The update's weights, if known (:class:`LassoStack` keeps them).

    Returns
    -------
    e : ndarray, shape (B, m)
        ``A^{-1} w``; exactly 0 for a problem whose active set is empty.
    active, sign : ndarray, shape (B, m)
    first : ndarray of bool, shape (B,)
        Whether the first guess was already optimal.
    done : ndarray of bool, shape (B,)
    """
    B, m = r.shape
    if B == 0:
        return np.zeros((0, m)), active, sign, np.zeros(0, bool), np.zeros(0, bool)
    c = _weights(A, gain, per) if c is None else c
    scale = RTOL * (np.abs(r).max(axis=1) + lam + 1e-300)
    # The working set: the problems not yet optimal, with their current guess.
    todo, rt, lt, gt, st, ct = None, r, lam, gain, scale, c
    a, s = active, sign
    for it in range(max_iter):
        et, wt = _guess(A, per, todo, a, s, rt, lt, gt)
        w_tol = RTOL * (np.abs(wt).max(axis=1, keepdims=True) + 1e-300)
        zt = rt - et  # the inactive duals (w_I = 0 there); lam s on active entries
        ok = np.where(a, wt * s > -w_tol, np.abs(zt) <= (lt + st)[:, None]).all(axis=1)
        if it == 0:
            if ok.all():  # the warm start was right (after the first steps, the rule)
                return et, active, sign, ok, ok
            first, done, e = ok.copy(), ok.copy(), et  # the guess's a, s are active, sign
        else:
            at = todo[ok]
            e[at], active[at], sign[at], done[at] = et[ok], a[ok], s[ok], True
        bad = ~ok
        if not bad.any():
            break
        todo = np.flatnonzero(bad) if todo is None else todo[bad]
        rt, lt, gt, st, ct = (v[bad] for v in (rt, lt, gt, st, ct))
        a, s, wt, zt = a[bad], s[bad], wt[bad], zt[bad]
        v = wt + ct[:, None] * np.where(a, lt[:, None] * s, zt)
        a = np.abs(v) > (ct * lt)[:, None]
        s = np.where(a, np.sign(v), 0.0)
    else:
        active[todo], sign[todo] = a, s  # the last guess, for the caller's solver
    return e, active, sign, first, done


def _system(A, active, gain):
    """The guess's matrices: rows ``(A e)_i`` (inactive) or ``e_i + gain (A e)_i`` (active)."""
    m = active.shape[1]
    K = A * np.where(active, gain[:, None], 1.0)[:, :, None]
    K.reshape(-1, m * m)[:, :: m + 1] += active
    return K


def _guess(A, per, todo, active, sign, r, lam, gain):
    """``e`` and ``w = A e`` (0 off the active set) for guessed active sets and signs.

    ``todo`` is None for the whole stack (problem ``b`` uses ``A[b // per]``),
    else the stack positions of the problems given.  An empty active set
    gives ``e = +0`` exactly, a full one with ``gain = 0`` ``e = r - lam s``
    (the system is ``I``), and the problems of one matrix with one active set
    share one factorisation: while reaching, most entries are active, so the
    ``N`` components of a piece mostly do.
    """
    B, m = r.shape
    rhs = np.where(active, r - lam[:, None] * sign, 0.0)
    e = np.zeros((B, m))
    full = active.all(axis=1)
    trivial = full & (gain == 0)
    if trivial.any():
        e[trivial] = rhs[trivial]
    rest = ~trivial & active.any(axis=1)
    if todo is None and per > 1 and B * m * m > _SHARE_FLOATS:
        a3, g2, rest2 = active.reshape(-1, per, m), gain.reshape(-1, per), rest.reshape(-1, per)
        shared = np.flatnonzero(
            rest2.all(axis=1) & (a3 == a3[:, :1]).all(axis=(1, 2)) & (g2 == g2[:, :1]).all(axis=1)
        )
        if shared.size:
            K = _system(A[shared], a3[shared, 0], g2[shared, 0])
            rhs3 = rhs.reshape(-1, per, m)[shared].transpose(0, 2, 1)
            e.reshape(-1, per, m)[shared] = np.linalg.solve(K, rhs3).transpose(0, 2, 1)
            rest2[shared] = False
    idx = np.flatnonzero(rest)
    if idx.size:
        K = _system(A[(idx if todo is None else todo[idx]) // per], active[idx], gain[idx])
        e[idx] = np.linalg.solve(K, rhs[idx][:, :, None])[:, :, 0]
    if todo is None:  # broadcast each matrix over its problems instead of copying it
        Ae = np.matmul(A[:, None], e.reshape(-1, per, m, 1)).reshape(B, m)
    else:
        Ae = np.matmul(A[todo // per], e[:, :, None])[:, :, 0]
    return e, np.where(active, Ae, 0.0)


@dataclass(frozen=True, slots=True, eq=False)
class LassoStack:
    """Problems ``Q = A^{-1} + gain I`` over the entries of a flat vector, padded to one size.

    Problem ``b`` owns the entries ``at[b][mask[b]]`` of the vector (``m``
    unknowns, padded) and uses ``A[b // per]``: ``per`` problems may share a
    matrix (the components of one piece, for ``G = g I``).  Padded unknowns
    have an identity row and column in ``A``; with ``r = 0`` there they stay
    inactive with ``e = 0``.

    Attributes
    ----------
    at : ndarray of int, shape (B, m)
    mask : ndarray of bool, shape (B, m)
    A : ndarray, shape (B / per, m, m)
    lam, gain, c : ndarray, shape (B,)
        ``c`` is the active-set update's weight (:func:`lasso_pdas_batch`).
    per : int
    """

    at: np.ndarray
    mask: np.ndarray
    A: np.ndarray
    lam: np.ndarray
    gain: np.ndarray
    c: np.ndarray
    per: int

    @classmethod
    def build(cls, at, mask, A, lam, gain, per: int = 1) -> LassoStack:
        """A stack, with its update weights ``c``."""
        return cls(at, mask, A, lam, gain, _weights(A, gain, per), per)

    def rows(self, groups: np.ndarray) -> LassoStack:
        """The sub-stack of the matrices ``groups`` (positions in ``A``) and their problems."""
        per = self.per
        b = (groups[:, None] * per + np.arange(per)).ravel()
        return LassoStack(
            self.at[b], self.mask[b], self.A[groups], self.lam[b], self.gain[b], self.c[b], per
        )

    def solve(self, r: np.ndarray, error: np.ndarray, sign: np.ndarray) -> tuple[int, np.ndarray]:
        """Solve from the warm ``sign``; write the error ``e`` and the new signs in place.

        Parameters
        ----------
        r, error : ndarray, shape (n,)
        sign : ndarray of int8, shape (n,)
            ``+-1`` on active entries, 0 elsewhere.

        Returns
        -------
        resolved : int
            Problems whose warm start was not optimal.
        live : ndarray of bool, shape (B / per,)
            Matrices with an active entry in one of their problems.
        """
        at, mask, per = self.at, self.mask, self.per
        rb, sb = r[at], sign[at].astype(float)
        dense = mask.all()
        if not dense:  # padding: r = 0 and inactive, so it stays e = 0
            rb, sb = np.where(mask, rb, 0.0), np.where(mask, sb, 0.0)
        e, act, sb, first, done = lasso_pdas_batch(
            self.A, rb, self.lam, self.gain, sb != 0, sb, per, c=self.c
        )
        for b in np.flatnonzero(~done):  # it cycled: the exact per-problem solver
            e[b], act[b], sb[b] = solve_lasso_error(
                self.A[b // per], rb[b], self.lam[b], self.gain[b], act[b], sb[b]
            )
        if dense:  # (the signs are 0 off the active set)
            error[at], sign[at] = e, sb
        else:
            error[at[mask]], sign[at[mask]] = e[mask], sb[mask]
        return int(np.count_nonzero(~first)), act.reshape(len(self.A), -1).any(axis=1)


def _weights(A: np.ndarray, gain: np.ndarray, per: int) -> np.ndarray:
    """The update weight ``c`` of :func:`lasso_pdas_batch`, per problem.

    Large ``c`` weights the dual residual, as in :func:`lasso_pdas`: ``1 /
    (gain + 1 / max A_ii)`` bounds its ``1 / min diag(Q)`` from above
    (``(A^{-1})_ii >= 1 / A_ii``), without ``A^{-1}``.
    """
    diag_max = np.diagonal(A, axis1=1, axis2=2).max(axis=1)
    return 1.0 / (gain + 1.0 / np.repeat(diag_max, per))
