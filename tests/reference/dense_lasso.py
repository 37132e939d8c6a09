"""The implicit step's lasso solvers as khop had them before the implicit method scaled.

A verbatim copy of ``src/khop/lasso.py`` at commit 0d3ac54 (one problem at a
time: primal-dual active set, homotopy fallback), kept as the oracle that
``tests/test_implicit_scale.py`` holds the batched solver to.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "RTOL",
    "kkt_residual",
    "lasso_homotopy",
    "lasso_pdas",
    "solve_lasso",
]

#: Relative slack in the optimality check, for round-off only.
RTOL = 1e-12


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
