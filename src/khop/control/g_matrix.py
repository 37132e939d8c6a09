"""Lemma 3's matrix ``G``: one for the whole team, checked against every agent's ``A``.

Condition (26), ``G^T A + A^T G - 2 G^T G < 0``, involves the drift's linear
part ``A``.  A heterogeneous team has one ``A_l`` per group, and khop keeps
one ``G`` for all: the observer law ``omega_l G xi + theta_l sign(G xi)`` and
the fused Euler kernel's single ``G`` stay as they are, and ``G`` must then
satisfy (26) for every ``A_l`` (docs/design-notes.md, "Heterogeneous teams
and input matrices").  ``G = g I`` passes iff ``g > max_l lambda_max((A_l +
A_l^T) / 2)``; ``"auto"`` takes ``g = max(1, 2 max_l lambda_max(...))``.

:mod:`khop.control.design` re-exports :func:`make_G` and :func:`g_condition`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from khop.errors import KhopInputError

__all__ = ["block_eigenvalues", "g_condition", "make_G"]

#: ``dgeev`` scales a matrix whose largest entry lies outside ``[2^-459, 2^459]``
#: (``sqrt(safe minimum) / precision``, and its inverse); these bounds lie inside.
_UNSCALED = (1e-130, 1e130)


def _drift_matrices(A) -> list[np.ndarray]:
    """``A`` as a list of ``N x N`` matrices: one matrix, or one per group."""
    if isinstance(A, np.ndarray) and A.ndim == 2:
        return [A]
    return [np.asarray(a, dtype=float) for a in A]


def make_G(G, A, names: Sequence[str] | None = None) -> np.ndarray:
    """Turn a scalar ``g`` or an ``N x N`` matrix into ``G`` and check it.

    Parameters
    ----------
    G : float or array_like, shape (N, N) or "auto"
        ``"auto"`` picks ``g = max(1, 2 max_l lambda_max((A_l + A_l^T) / 2))``.
    A : ndarray of shape (N, N), or a sequence of them
        The drift's linear part: one matrix, or one per group of the team.
    names : sequence of str, optional
        The groups' names (one per matrix of ``A``), for the message that
        names the group whose ``A`` a given ``G`` fails.

    Returns
    -------
    ndarray, shape (N, N)

    Raises
    ------
    KhopInputError
        If ``G`` is not symmetric positive definite or fails condition (26)
        for some ``A_l``.
    """
    As = _drift_matrices(A)
    dim = As[0].shape[0]
    sym_a_max = max(float(np.linalg.eigvalsh((a + a.T) / 2)[-1]) for a in As)
    if isinstance(G, str):
        if G != "auto":
            raise KhopInputError(
                f"[observer] G = {G!r}; give a number g (G = g I), a matrix or 'auto'"
            )
        G = max(1.0, 2.0 * sym_a_max)
    if isinstance(G, bool):
        raise KhopInputError(f"[observer] G = {G!r}; give a number g (G = g I), a matrix or 'auto'")
    try:
        G = G if np.ndim(G) == 0 else np.asarray(G, dtype=float)
    except (TypeError, ValueError):
        raise KhopInputError(
            f"[observer] G is not a number or a {dim} x {dim} numeric matrix"
        ) from None
    if np.ndim(G) == 0:
        g = float(G)
        if not np.isfinite(g):
            raise KhopInputError("[observer] G is NaN or infinity")
        if g <= 0:
            raise KhopInputError(f"[observer] G = {g} is not positive; G = g I needs g > 0")
        matrix = g * np.eye(dim)
    else:
        matrix = np.asarray(G, dtype=float)
        if matrix.shape != (dim, dim):
            raise KhopInputError(f"[observer] G has shape {matrix.shape}, expected ({dim}, {dim})")
        if not np.all(np.isfinite(matrix)):
            raise KhopInputError("[observer] G contains NaN or infinity")
        if not np.allclose(matrix, matrix.T, rtol=0, atol=1e-12 * max(1.0, np.abs(matrix).max())):
            raise KhopInputError(
                "[observer] G is not symmetric; G must be symmetric positive definite"
            )
        # Exactly symmetric from here on: the observers compute G xi_p from G's
        # columns, and the design and the implicit step assume G = G^T.
        matrix = (matrix + matrix.T) / 2
        if np.linalg.eigvalsh(matrix)[0] <= 0:
            raise KhopInputError(
                "[observer] G is not positive definite (smallest eigenvalue "
                f"{np.linalg.eigvalsh(matrix)[0]:.4g}); G must be symmetric positive definite"
            )
    conditions = [g_condition(matrix, a) for a in As]
    failing = [g for g, worst in enumerate(conditions) if worst >= 0]
    if failing:
        first = failing[0]
        which = (
            f" for group {names[first]!r}'s A"
            + (f" (and {len(failing) - 1} more group(s))" if len(failing) > 1 else "")
            if names is not None and len(As) > 1
            else ""
        )
        every = " for every group" if len(As) > 1 else ""
        raise KhopInputError(
            f"[observer] G fails the condition G^T A + A^T G - 2 G^T G < 0{which} (largest "
            f"eigenvalue {conditions[first]:.4g}); G = g I passes{every} for any g > "
            f"{max(sym_a_max, 0.0):.4g}"
        )
    return matrix


def g_condition(G: np.ndarray, A) -> float:
    """Largest eigenvalue of ``G^T A + A^T G - 2 G^T G``; negative means (26) holds.

    ``A`` is one ``N x N`` matrix or a sequence of them (one per group): the
    worst, largest, value over them.
    """
    worst = -np.inf
    for a in _drift_matrices(A):
        lhs = G.T @ a + a.T @ G - 2.0 * G.T @ G
        worst = max(worst, float(np.linalg.eigvalsh((lhs + lhs.T) / 2)[-1]))
    return worst


def block_eigenvalues(blocks: np.ndarray) -> np.ndarray:
    """``np.linalg.eigvals(blocks)``, read off the diagonals when every block is diagonal.

    The observers' blocks ``A_l - c G`` are diagonal for the paper's agents
    (``A = 0``, ``G = g I``).  On a diagonal matrix LAPACK's ``dgeev`` finds
    every eigenvalue isolated while balancing (``dgebal``: row and column
    swaps, no scaling), so ``dhseqr`` copies the diagonal out as it stands: the
    same floats, in the swaps' order, which :func:`khop.control.design.euler_dt_max_per_target`
    does not see (it takes ``any`` and minima).  ``dgeev`` would first scale a
    block whose largest entry lies outside :data:`_UNSCALED` (and cannot be
    trusted on non-finite ones): those keep ``eigvals``.

    Parameters
    ----------
    blocks : ndarray, shape (m, N, N)

    Returns
    -------
    ndarray, shape (m, N)
        Real where every block's eigenvalues are (as ``eigvals`` returns them).
    """
    diagonal = np.diagonal(blocks, axis1=1, axis2=2)
    size = np.abs(blocks)
    # Every entry 0 or in range: so is every block's largest (whole-array tests, fast).
    plain = size.max(initial=0.0) <= _UNSCALED[1] and np.all((size == 0) | (size >= _UNSCALED[0]))
    if plain and np.count_nonzero(blocks) == np.count_nonzero(diagonal):
        return diagonal.copy()
    return np.linalg.eigvals(blocks)
