"""The paper's k-hop state and input observers, vectorised over all pairs.

For every pair ``p = (i, l)`` (estimator ``i``, target ``l``)::

    xi_p    = h_p x_l - sum_q M[p, q] xhat_q          (state innovation)
    xhat_p' = f_l(xhat_p) + A_l xhat_p + B_l uhat_p + omega_l G xi_p + theta_l sign(G xi_p)
    rho_p   = h_p u_l - sum_q M[p, q] uhat_q          (input innovation)
    uhat_p' = pi_l sign(rho_p)

with target ``l``'s own model ``f_l, A_l, B_l`` (:class:`khop.control.team.Team`;
the paper's identical agents with ``B = I`` are a team of one model) and
``uhat_p`` in ``R^m``.

with ``sign(v) = +1`` for ``v >= 0`` and ``-1`` otherwise, as the paper
defines it.  ``M`` couples only pairs with the same target whose estimators
are 1-hop neighbours, so each row of ``xi`` uses only what estimator ``i``
holds and what its neighbours send: the relayed true ``x_l`` (``h_p`` of
them) and their own estimates of ``x_l``.

Exact arithmetic at agreement
-----------------------------
``xi_p`` is evaluated as the paper writes it, a sum of differences
``(xhat_q - xhat_p)`` and ``(x_l - xhat_p)``, one per message, added in the
order of :class:`khop.network.graph.InnovationTerms`.  When every estimate equals the
truth each difference is exactly ``+0.0``, so ``sign(G xi) = +1`` as in
continuous time; the product form ``h x - M E`` leaves ``+-1e-16`` there,
which ``sign`` would turn into ``+-theta``.  Every later operation is
elementwise with a fixed order (``G xi_p`` included, no BLAS), so a row's
result does not depend on which other rows are computed with it, and the
per-agent update (:mod:`khop.control.agent`) equals this one bit for bit.

Large runs step with a fused kernel instead (:mod:`khop.stepping.kernels`, numba):
the same operations in the same order, one pass per target's block, so the
same floats; this module stays the reference and the path without numba.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.control.design import ObserverDesign
from khop.control.dynamics import FEW_ROWS, AgentModel, apply_rows
from khop.control.team import RowModels
from khop.network.graph import PairStructure
from khop.network.pairs import InnovationTerms

__all__ = [
    "ObserverGains",
    "innovation",
    "observer_rates",
    "rates_from_innovations",
    "sign",
    "signed",
    "summed_received",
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

    def by_target(self, structure: PairStructure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``omega, theta, pi`` of each block's first pair, shape (n,) each (0 where empty).

        Every pair of a target carries the target's gain when the gains come
        from a design (:meth:`from_design`).
        """
        n = len(structure.target_ptr) - 1
        has = structure.block_sizes() > 0
        first = structure.target_ptr[:-1][has]
        out = []
        for per_pair in (self.omega[:, 0], self.theta[:, 0], self.pi[:, 0]):
            gain = np.zeros(n)
            gain[has] = per_pair[first]
            out.append(gain)
        return tuple(out)

    def per_target(self, structure: PairStructure) -> tuple[np.ndarray, ...] | None:
        """:meth:`by_target`, or ``None`` when some block's pairs do not all carry the
        same gains (gains built by hand), which a per-target kernel cannot represent."""
        gains = self.by_target(structure)
        t = structure.target
        per_pair = (self.omega[:, 0], self.theta[:, 0], self.pi[:, 0])
        if any(not np.array_equal(g[t], p) for g, p in zip(gains, per_pair, strict=True)):
            return None
        return gains


def innovation(structure: PairStructure, true: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """``h_p v_l - (M E)_p`` for every pair: ``xi`` for states, ``rho`` for inputs.

    Evaluated as the sum of received differences (see the module docstring),
    so entries are exactly ``+0.0`` where all of a row's sources equal its
    estimate.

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
    return _summed_differences(structure.terms, np.concatenate([estimate, true]))


def _summed_differences(terms: InnovationTerms, stacked: np.ndarray) -> np.ndarray:
    """``sum_r (stacked[src_r] - E_p)`` per pair, shape (n_pairs, C).

    ``stacked = [E; true]``, shape (n_pairs + n, C); rows ``0..n_pairs-1`` are ``E``.
    """
    # np.take is several times faster than fancy indexing for these row gathers.
    return summed_received(terms, np.take(stacked, terms.source, axis=0), stacked)


def summed_received(terms: InnovationTerms, received: np.ndarray, estimate: np.ndarray):
    """``sum_r (received_r - E_p)`` per pair, the terms added rank by rank, (n_pairs, C).

    Parameters
    ----------
    terms : InnovationTerms
    received : ndarray, shape (n_terms, C)
        What each term carries, in the order of ``terms.source`` (the values
        themselves, or what a channel delivered of them,
        :mod:`khop.stepping.perturbed`); overwritten.
    estimate : ndarray, shape (>= n_pairs, C)
        Every pair's own estimate ``E_p`` in its first ``n_pairs`` rows.
    """
    own = np.take(estimate, terms.order, axis=0)  # order indexes pairs, the first rows
    acc = np.zeros_like(own)
    # Rank by rank, never a reduction: numpy's pairwise sum reorders 8+ terms,
    # and the per-agent update adds its messages one at a time.  Python ints
    # for the bounds: slicing with numpy integers costs more than the arithmetic.
    bounds = terms.offsets.tolist()
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        part = received[start:stop]
        head = acc[: stop - start]
        np.subtract(part, own[: stop - start], out=part)
        np.add(head, part, out=head)
    return np.take(acc, terms.position, axis=0)


def observer_rates(
    structure: PairStructure,
    targets: RowModels,
    gains: ObserverGains,
    x: np.ndarray,
    u: np.ndarray,
    xhat: np.ndarray,
    uhat: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Right-hand sides of both observers (the paper's equations (12) and (44)).

    Parameters
    ----------
    targets : RowModels or AgentModel
        Each pair's target's model (:attr:`khop.stepping.methods.ClosedLoop.targets`;
        one model: everyone's).
    x : ndarray, shape (n, N)
    u : ndarray, shape (n, m)
        True states and inputs.
    xhat : ndarray, shape (n_pairs, N)
    uhat : ndarray, shape (n_pairs, m)
        State and input estimates.

    Returns
    -------
    xhat_dot : ndarray, shape (n_pairs, N)
    uhat_dot : ndarray, shape (n_pairs, m)
    """
    n_pairs, dim = xhat.shape
    if n_pairs >= FEW_ROWS:
        # Two passes over contiguous (rows, N) arrays: interleaving states and
        # inputs into (rows, 2N) costs more in strided copies than it saves.
        xi = innovation(structure, x, xhat)
        rho = innovation(structure, u, uhat)
    else:
        # Few rows: per-call overhead dominates, so one pass over [states | inputs].
        # Columns are independent, so both branches give the same floats.
        stacked = np.empty((n_pairs + len(x), dim + uhat.shape[1]))
        stacked[:n_pairs, :dim], stacked[:n_pairs, dim:] = xhat, uhat
        stacked[n_pairs:, :dim], stacked[n_pairs:, dim:] = x, u
        both = _summed_differences(structure.terms, stacked)
        xi, rho = both[:, :dim], both[:, dim:]
    return rates_from_innovations(
        xi, rho, gains.omega, gains.theta, gains.pi, gains.G, targets, xhat, uhat
    )


def rates_from_innovations(xi, rho, omega, theta, pi, G, targets, xhat, uhat):
    """Both observers' right-hand sides from their innovations, for any set of rows.

    ``xhat' = omega G xi + theta sign(G xi) + B_l uhat + (f_l(xhat) + A_l xhat)``,
    added in that order, and
    ``uhat' = pi sign(rho)``: the one formula that the vectorised observer and
    the per-agent view (:mod:`khop.control.agent`) share.  Each row's result depends
    on that row alone, bit for bit (no BLAS, whose rounding depends on how
    many rows it is given).

    Parameters
    ----------
    xi, xhat : ndarray, shape (rows, N)
    rho, uhat : ndarray, shape (rows, m)
    omega, theta, pi : ndarray, shape (rows, 1)
        Each row's gains (those of its target).
    G : ndarray, shape (N, N)
    targets : RowModels or AgentModel
        Each row's target's model (one model: everyone's).

    Returns
    -------
    xhat_dot : ndarray, shape (rows, N)
    uhat_dot : ndarray, shape (rows, m)
    """
    if isinstance(targets, AgentModel):  # one model for every row (the paper's team)
        targets = RowModels(((targets, None),))
    g_xi = apply_rows(G, xi)
    xhat_dot = omega * g_xi
    xhat_dot += signed(theta, g_xi)
    xhat_dot += targets.input(uhat, xhat.shape[1])
    if not targets.is_zero:
        xhat_dot += targets.drift(xhat)
    return xhat_dot, signed(pi, rho)
