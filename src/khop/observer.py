"""The paper's k-hop state and input observers, vectorised over all pairs.

For every pair ``p = (i, l)`` (estimator ``i``, target ``l``)::

    xi_p    = h_p x_l - sum_q M[p, q] xhat_q          (state innovation)
    xhat_p' = f(xhat_p) + A xhat_p + omega_l G xi_p + theta_l sign(G xi_p) + uhat_p
    rho_p   = h_p u_l - sum_q M[p, q] uhat_q          (input innovation)
    uhat_p' = pi_l sign(rho_p)

with ``sign(v) = +1`` for ``v >= 0`` and ``-1`` otherwise, as the paper
defines it.  ``M`` couples only pairs with the same target whose estimators
are 1-hop neighbours, so each row of ``xi`` uses only what estimator ``i``
holds and what its neighbours send: the relayed true ``x_l`` (``h_p`` of
them) and their own estimates of ``x_l``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.design import ObserverDesign
from khop.dynamics import AgentModel
from khop.graph import PairStructure

__all__ = [
    "ObserverGains",
    "innovation",
    "observer_rates",
    "rates_from_innovations",
    "sign",
    "signed",
]


def sign(v: np.ndarray) -> np.ndarray:
    """The paper's sign: ``+1`` where ``v >= 0``, ``-1`` elsewhere (so ``sign(0) = +1``)."""
    return np.where(v >= 0, 1.0, -1.0)


def signed(gain: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``gain * sign(v)`` with the paper's ``sign(0) = +1``, in one pass.

    ``v + 0.0`` turns ``-0.0`` into ``+0.0``, so ``copysign`` gives ``+gain`` at zero.
    """
    return np.copysign(gain, v + 0.0)


@dataclass(frozen=True, slots=True, eq=False)
class ObserverGains:
    """Per-pair gains, gathered once from a design by each pair's target.

    Attributes
    ----------
    G : ndarray, shape (N, N)
    omega, theta, pi : ndarray, shape (n_pairs, 1)
        Column vectors so that they broadcast over components.
    """

    G: np.ndarray
    omega: np.ndarray
    theta: np.ndarray
    pi: np.ndarray

    @classmethod
    def from_design(cls, structure: PairStructure, design: ObserverDesign) -> ObserverGains:
        """Index the design's per-target gains by each pair's target."""
        t = structure.target
        return cls(
            G=design.G,
            omega=design.omega[t][:, None],
            theta=design.theta[t][:, None],
            pi=design.pi[t][:, None],
        )


def innovation(structure: PairStructure, true: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """``h_p v_l - (M E)_p`` for every pair: ``xi`` for states, ``rho`` for inputs.

    Parameters
    ----------
    structure : PairStructure
    true : ndarray, shape (n, N)
        True states (or inputs) of all agents.
    estimate : ndarray, shape (n_pairs, N)
        Every pair's estimate.

    Returns
    -------
    ndarray, shape (n_pairs, N)
    """
    # np.take is several times faster than fancy indexing for this row gather.
    relayed = np.take(true, structure.target, axis=0)
    relayed *= structure.pin[:, None]
    return relayed - structure.M @ estimate


def observer_rates(
    structure: PairStructure,
    model: AgentModel,
    gains: ObserverGains,
    x: np.ndarray,
    u: np.ndarray,
    xhat: np.ndarray,
    uhat: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Right-hand sides of both observers (the paper's equations (12) and (44)).

    Parameters
    ----------
    x, u : ndarray, shape (n, N)
        True states and inputs.
    xhat, uhat : ndarray, shape (n_pairs, N)
        State and input estimates.

    Returns
    -------
    xhat_dot, uhat_dot : ndarray, shape (n_pairs, N)
    """
    dim = x.shape[1]
    # One sparse product serves both observers: M @ [xhat | uhat].
    both = innovation(
        structure, np.concatenate([x, u], axis=1), np.concatenate([xhat, uhat], axis=1)
    )
    return rates_from_innovations(
        both[:, :dim], both[:, dim:], gains.omega, gains.theta, gains.pi, gains.G, model, xhat, uhat
    )


def rates_from_innovations(xi, rho, omega, theta, pi, G, model, xhat, uhat):
    """Both observers' right-hand sides from their innovations, for any set of rows.

    ``xhat' = f(xhat) + A xhat + omega G xi + theta sign(G xi) + uhat`` and
    ``uhat' = pi sign(rho)``: the one formula that the vectorised observer and
    the per-agent view (:mod:`khop.agent`) share.

    Parameters
    ----------
    xi, rho, xhat, uhat : ndarray, shape (m, N)
    omega, theta, pi : ndarray, shape (m, 1)
        Each row's gains (those of its target).
    G : ndarray, shape (N, N)
    model : AgentModel

    Returns
    -------
    xhat_dot, uhat_dot : ndarray, shape (m, N)
    """
    # G is symmetric, so G xi_p for every row p is xi @ G.
    g_xi = xi @ G
    xhat_dot = omega * g_xi + signed(theta, g_xi) + uhat
    if not model.is_zero:
        xhat_dot += model.drift(xhat)
    return xhat_dot, signed(pi, rho)
