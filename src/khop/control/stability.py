"""The plant under its nominal controller, its explicit step's bound, and the recommended steps.

Both methods step the plant explicitly, so a run's step must stay below the
forward-Euler bound of the nominal closed loop ``x_i' = A_i x_i + B_i q_i(x)``
(the controller on true states, each agent through its own model).  For a
team of one model and khop's task laws ``B q(x) = -(L_T ⊗ B K) x - (I ⊗ B D)
x + c``, so with ``L_T = Q Λ Q^T`` (symmetric) the Jacobian is similar to
``blockdiag_j(A - λ_j B K - B D)``: its eigenvalues are those of ``N x N``
blocks, one per eigenvalue of ``L_T``.  Small systems are solved densely,
exactly as read off the controller; large ones use that structure (for a
heterogeneous team only as a heuristic, :func:`_sampled_spectrum`).

:func:`recommended_steps` turns these bounds and the observers' into the
step each method is recommended to run with.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from khop.control.design import MARGINAL_RTOL

__all__ = [
    "DENSE_LIMIT",
    "LAMBDA_SAMPLES",
    "NominalSpectrum",
    "nominal_spectrum",
    "plant_dt_max",
    "recommended_steps",
    "round_down",
]

#: Above this many unknowns ``n N`` the dense Jacobian (``O((nN)^3)``) gives way
#: to the per-eigenvalue blocks.
DENSE_LIMIT = 600
#: Points of ``[0, λ_max(L_T)]`` at which the blocks are evaluated above
#: :data:`DENSE_LIMIT`.
LAMBDA_SAMPLES = 4001


@dataclass(frozen=True, slots=True, eq=False)
class NominalSpectrum:
    """The eigenvalues of the nominal closed loop ``x_i' = A_i x_i + B_i q_i(x)`` (true states).

    Attributes
    ----------
    eigenvalues : ndarray of complex, shape (n N,)
    scale : float
        ``||J||_F``: a mode with ``|Re mu| <= MARGINAL_RTOL scale`` is marginal
        (the objective's invariant directions, e.g. the consensus value, and
        rotations from ``A``; see :data:`khop.control.design.MARGINAL_RTOL`).
    """

    eigenvalues: np.ndarray
    scale: float

    def growing(self) -> np.ndarray:
        """The modes that grow, ``Re mu > MARGINAL_RTOL ||J||``, largest real part first."""
        mu = self.eigenvalues[self.eigenvalues.real > MARGINAL_RTOL * self.scale]
        return mu[np.argsort(-mu.real)]

    def decaying(self) -> np.ndarray:
        """The modes that decay, ``Re mu < -MARGINAL_RTOL ||J||``."""
        return self.eigenvalues[self.eigenvalues.real < -MARGINAL_RTOL * self.scale]


def nominal_spectrum(loop) -> NominalSpectrum:
    """Eigenvalues of the plant under its nominal (centralised) controller.

    The nominal closed loop ``x_i' = A_i x_i + B_i q_i(x)``, every agent with
    its own ``A_i`` and ``B_i`` (``loop.team``), is affine for khop's
    controllers (the Lipschitz drifts ``f_i`` are not included).  Up to
    :data:`DENSE_LIMIT` unknowns its Jacobian is read off column by column
    (``q``'s columns from ``loop.controller.centralised_input``) and its
    eigenvalues computed densely; above, :func:`_sampled_spectrum`.
    """
    team = loop.team
    n, dim = loop.structure.network.n, team.dim
    if n * dim > DENSE_LIMIT:
        return _sampled_spectrum(loop)
    base = loop.controller.centralised_input(np.zeros((n, dim)))
    size = n * dim
    jac = np.empty((size, size))
    unit = np.zeros((n, dim))
    for col in range(size):
        unit.flat[col] = 1.0
        du = loop.controller.centralised_input(unit) - base
        jac[:, col] = _linear_rate(team, unit, du).ravel()
        unit.flat[col] = 0.0
    # ||J||_F scaled by its largest entry first: the plain sum of squares
    # overflows for entries near 1e154 and beyond.
    peak = float(np.abs(jac).max(initial=0.0))
    scale = peak * float(np.linalg.norm(jac / peak)) if peak > 0 else 0.0
    return NominalSpectrum(np.linalg.eigvals(jac), scale)


def _linear_rate(team, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``A_i x_i + B_i u_i`` for every agent, shape (n, N): ``x @ A.T + u`` for one
    model without input matrix (the floats of a team-free loop)."""
    if team.is_homogeneous:
        model = team.model
        return x @ model.A.T + (u if model.B is None else u @ model.B.T)
    out = np.empty(x.shape)
    for g, model in enumerate(team.models):
        rows = team.members(g)
        pushed = u[rows] if model.B is None else u[rows] @ model.B.T
        out[rows] = x[rows] @ model.A.T + pushed
    return out


def plant_dt_max(loop, spectrum: NominalSpectrum | None = None) -> float:
    """Largest stable forward-Euler step of the plant under its nominal (centralised) controller.

    The Euler condition ``dt < -2 Re(mu) / |mu|^2`` applied to the decaying
    eigenvalues of :func:`nominal_spectrum`.  Zero and purely imaginary modes
    carry no stability bound; round-off moves them off the axis by about
    ``eps ||J||`` (more in a defective block), so "decaying" is judged
    relative to ``||J||``, the same rule as the observers' bound.

    Returns
    -------
    float
        ``inf`` when the nominal loop has no decaying mode.
    """
    decaying = (spectrum or nominal_spectrum(loop)).decaying()
    if decaying.size == 0:
        return float("inf")
    size = np.abs(decaying)
    # -2 Re(mu) / |mu|^2 as (-2 Re(mu) / |mu|) / |mu|: |mu|^2 underflows to 0 for |mu| < 1e-154.
    return float(np.min((-2.0 * decaying.real / size) / size))


def _sampled_spectrum(loop) -> NominalSpectrum:
    """The block eigenvalues ``eig(A - λ B K - B D)`` for ``λ`` across ``[0, λ_max(L_T)]``.

    ``λ_max`` comes from a sparse eigensolver (Lanczos); the blocks are
    evaluated at ``λ = 0``, ``λ_max`` and :data:`LAMBDA_SAMPLES` points
    between.  The Laplacian's true eigenvalues lie in that interval, so for
    a team of one model and the common laws the bound is exact: with ``A =
    0``, ``B = I`` and ``K = k I`` the blocks are ``-k λ`` and the bound ``2 /
    (k λ_max)``; in general the grid covers the spectrum to within ``λ_max /
    4000``.

    A heterogeneous team is sampled per group, ``eig(A_g - λ B_g K_g - B_g
    D_g)`` over the same grid.  That is a heuristic there: the groups are
    coupled through ``L_T``, so the Jacobian does not split into these
    blocks, and its eigenvalues need not lie among theirs.
    """
    from scipy.sparse.linalg import eigsh

    ctrl, team = loop.controller, loop.team
    laplacian = sp.diags(np.asarray(ctrl.degree).ravel()) - sp.csr_array(ctrl.adjacency)
    top = float(
        eigsh(
            sp.csr_matrix(laplacian, dtype=float),
            k=1,
            which="LA",
            return_eigenvectors=False,
            tol=1e-10,
        )[0]
    )
    lams = np.linspace(0.0, top, LAMBDA_SAMPLES)
    if team.is_homogeneous and len(ctrl.gains.groups) == 1:
        blocks = _group_blocks(team.model, ctrl.gains.groups[0], lams)
        mu = np.linalg.eigvals(blocks).ravel()
        # ||J||_F of the whole loop, for the marginal test: n copies of the blocks' scale.
        scale = float(np.sqrt(loop.structure.network.n) * np.linalg.norm(blocks[-1]))
        return NominalSpectrum(mu, scale)
    # One (model, gains) pair per set of agents that share both.
    pairs, counts = np.unique(
        np.stack([team.group, ctrl.gains.group], axis=1), axis=0, return_counts=True
    )
    mus, square = [], 0.0
    for (g, k), count in zip(pairs, counts, strict=True):
        blocks = _group_blocks(team.models[g], ctrl.gains.groups[k], lams)
        mus.append(np.linalg.eigvals(blocks).ravel())
        square += count * float(np.linalg.norm(blocks[-1])) ** 2
    return NominalSpectrum(np.concatenate(mus), float(np.sqrt(square)))


def _group_blocks(model, gains, lams: np.ndarray) -> np.ndarray:
    """``A - λ B K - B D`` for every ``λ`` of ``lams``, shape (len(lams), N, N)."""
    K, D = gains.feedback, gains.damping
    if model.B is not None:
        K, D = model.B @ K, model.B @ D
    return model.A[None] - lams[:, None, None] * K[None] - D[None]


def round_down(value: float) -> float | None:
    """``value`` rounded down to two significant digits (0.0125 -> 0.012); None if not > 0."""
    if not math.isfinite(value) or value < 1e-300:  # 10**exp would underflow below
        return None
    exp = math.floor(math.log10(value)) - 1
    return round(math.floor(value / 10**exp) * 10**exp, max(0, -exp))


def recommended_steps(
    design,
    plant_bound: float,
    tolerance: float,
    floor_factor: Mapping[str, float],
    input_dim: int | None = None,
) -> dict[str, float | None]:
    """The step each method is recommended to run with.

    * ``euler``: half of the smaller stability bound (observers, plant), and
      small enough that the chattering floors stay below half the tolerance:
      ``floor_factor[side] * gain_l * dt * sqrt(|K_l| C) <= tolerance / 2``
      for every target, with ``theta_l`` and ``C = N`` for the state and
      ``pi_l`` and ``C = m`` for the input (the floor of
      :func:`khop.results.metrics.euler_floor`).
    * ``implicit``: the observers impose no bound; a tenth of the plant's
      bound keeps the plant's explicit step accurate.

    Parameters
    ----------
    design : ObserverDesign
        The gains ``theta, pi``, shape (n,), ``block_size`` (``|K_l|``),
        ``G`` (N x N) and ``euler_dt_max``.
    plant_bound : float
        :func:`plant_dt_max` (``inf`` when the plant gives none).
    tolerance : float
    floor_factor : mapping
        ``{"state", "input"}`` -> how far above the order-of-magnitude floor
        the measured one lies (:data:`khop.results.metrics.FLOOR_FACTOR`).
    input_dim : int, optional
        ``m``, the inputs' dimension (default ``N``).

    Returns
    -------
    dict
        ``{"euler", "implicit"}``, each rounded down to two significant
        digits (:func:`round_down`); None where no positive step results.
    """
    live = design.block_size > 0
    dim = design.G.shape[0]
    widths = {"state": dim, "input": dim if input_dim is None else input_dim}
    euler = min(0.5 * design.euler_dt_max, 0.5 * plant_bound)
    for side, gain in (("state", design.theta), ("input", design.pi)):
        # The floor is linear in dt: the dt at which the worst target's floor is tol / 2.
        spread = np.sqrt(design.block_size[live] * widths[side])
        per_dt = floor_factor[side] * float(np.max(gain[live] * spread, initial=0.0))
        if per_dt > 0:
            euler = min(euler, tolerance / (2.0 * per_dt))
    return {"euler": round_down(euler), "implicit": round_down(0.1 * plant_bound)}
