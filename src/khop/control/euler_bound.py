"""Forward Euler's stability bound for the observers' linear part, per target.

The observers' linear part is ``xhat' = A_l xhat - omega_l (M_l ⊗ G) xhat``
per target block; forward Euler is stable for a step below ``2 / |mu|``-type
bounds of its modes ``A_l - omega_l lambda_j(M_l) G``, found here from each
block's eigenvalues (:attr:`khop.network.graph.PairStructure.eigenvalues`).
"""

from __future__ import annotations

import numpy as np

from khop.control.dynamics import AgentModel
from khop.control.g_matrix import block_eigenvalues
from khop.control.premises import as_team
from khop.control.team import Team
from khop.network.graph import PairStructure

__all__ = ["MARGINAL_RTOL", "euler_dt_max", "euler_dt_max_per_target"]

#: A mode ``mu`` of a matrix ``J`` is marginal (neither decays nor grows) when
#: ``|Re mu| <= MARGINAL_RTOL ||J||_F``.  Computed eigenvalues carry errors of
#: ``eps ||J||`` (``eps^(1/m) ||J||`` in a defective m-block, whose spurious
#: step bounds ``2 |Re mu| / |mu|^2`` stay above ``2 / ||J||`` once ``|Re mu|``
#: exceeds ``eps^(2/m) ||J||``): 1e-9 covers blocks up to m = 3.
MARGINAL_RTOL = 1e-9


#: Modes ``A - c G`` whose eigenvalues :func:`euler_dt_max` computes at once.
_MODES_AT_ONCE = 2**18


def euler_dt_max(structure: PairStructure, A, G: np.ndarray, omega: np.ndarray) -> float:
    """Largest step for which forward Euler is stable on the observers' linear part.

    The smallest of :func:`euler_dt_max_per_target` (same arguments): ``inf``
    when there are no pairs or no decaying mode, 0 if some mode grows.
    """
    return float(np.min(euler_dt_max_per_target(structure, A, G, omega), initial=np.inf))


def euler_dt_max_per_target(
    structure: PairStructure, A, G: np.ndarray, omega: np.ndarray
) -> np.ndarray:
    """Forward Euler's stability bound on each target's observer linear part, shape (n,).

    The linear part of the state-error dynamics of target ``l`` is
    ``I ⊗ A_l - omega_l (M_l ⊗ G)``, with ``A_l`` that target's own;
    with ``M_l = T diag(lambda_j) T^T`` it splits into the ``N x N`` blocks
    ``A_l - omega_l lambda_j G``.  Euler is stable iff ``|1 + dt mu| < 1``
    for every eigenvalue ``mu`` of every block, i.e. ``dt < -2 Re(mu) /
    |mu|^2``.

    Modes with ``|Re mu| <= MARGINAL_RTOL ||block||_F`` are marginal: zero
    modes (``omega_l = 0`` with a singular ``A_l``) and rotations, along which
    the continuous error does not decay either and no step size helps; they
    set no bound.  Exact ``>= 0`` tests would let round-off (``Re mu =
    +-1e-17``) decide between ``0``, a spurious tiny bound and ``inf``.

    Parameters
    ----------
    structure : PairStructure
    A : ndarray of shape (N, N), Team or AgentModel
        One ``A`` for every target, or the team (each target its own model's).
    G : ndarray, shape (N, N)
    omega : ndarray, shape (n,)

    Returns
    -------
    ndarray, shape (n,)
        ``inf`` where the target has no pairs or no decaying mode; 0 where
        some mode grows, ``Re mu > MARGINAL_RTOL ||block||_F``, so that no
        step is stable.
    """
    n = structure.network.n
    sizes = structure.block_sizes()
    c = np.repeat(omega, sizes) * structure.eigenvalues
    target = np.repeat(np.arange(n), sizes)  # each mode's target
    single, stacked, group = _drift_of_targets(A, n)
    bound = np.full(n, np.inf)
    # In chunks of modes: the N x N blocks of 10^7 modes would take gigabytes at once.
    for start in range(0, c.size, _MODES_AT_ONCE):
        chunk = c[start : start + _MODES_AT_ONCE]
        owner = target[start : start + _MODES_AT_ONCE]
        drift = single[None, :, :] if single is not None else stacked[group[owner]]
        blocks = drift - chunk[:, None, None] * G[None, :, :]
        mu = block_eigenvalues(blocks)  # eigvals' floats, without LAPACK where diagonal
        # Each block's round-off scale: its own norm (see MARGINAL_RTOL).
        tol = MARGINAL_RTOL * np.linalg.norm(blocks, axis=(1, 2))[:, None]
        np.minimum.at(bound, owner[np.any(mu.real > tol, axis=1)], 0.0)
        mask = mu.real < -tol
        decaying = mu[mask]
        if decaying.size:
            rows = np.nonzero(mask)[0]  # the block of each decaying mode, in mu[mask]'s order
            np.minimum.at(bound, owner[rows], -2.0 * decaying.real / np.abs(decaying) ** 2)
    return bound


def _drift_of_targets(A, n: int):
    """``(A, None, None)`` for one ``A``, or ``(None, stacked A_g, group)`` for a team."""
    if isinstance(A, (Team, AgentModel)):
        team = as_team(A, n)
        if team.is_homogeneous:
            return team.model.A, None, None
        return None, np.stack([m.A for m in team.models]), team.group
    return np.asarray(A, dtype=float), None, None
