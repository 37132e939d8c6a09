"""Error measures of a run: estimation-error norms and the times they settle.

Pure functions of recorded arrays, shared by the run summary, the
comparison and the studies, so that "converged" means one thing everywhere.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["EXACT_RTOL", "converged_at", "error_norms", "reached_at", "within_bound"]

#: "Exactly zero", relative to the largest magnitude of the estimated quantity:
#: what the implicit method reaches and forward Euler never does.
EXACT_RTOL = 1e-12


def error_norms(structure, true: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """Norm of all estimation errors *of* each agent, over time.

    Parameters
    ----------
    structure : PairStructure
    true : ndarray, shape (n_samples, n, N)
    estimate : ndarray, shape (n_samples, n_pairs, N)

    Returns
    -------
    ndarray, shape (n_samples, n)
        ``||x~_l(t)||``: zero for agents nobody estimates.
    """
    err2 = ((true[:, structure.target] - estimate) ** 2).sum(axis=-1)
    out = np.zeros(true.shape[:2])
    np.add.at(out, (slice(None), structure.target), err2)
    return np.sqrt(out)


def reached_at(t: np.ndarray, error: np.ndarray, tolerance: float) -> np.ndarray:
    """First recorded time each error is below ``tolerance``, shape (m,); NaN if never."""
    below = error < tolerance
    out = np.full(error.shape[1], np.nan)
    hit = below.any(axis=0)
    out[hit] = t[np.argmax(below[:, hit], axis=0)]
    return out


def converged_at(t: np.ndarray, error: np.ndarray, tolerance: float) -> np.ndarray:
    """First recorded time after which each error stays below ``tolerance``.

    Parameters
    ----------
    t : ndarray, shape (n_samples,)
    error : ndarray, shape (n_samples, m)

    Returns
    -------
    ndarray, shape (m,)
        NaN where the error is not below tolerance at the end.
    """
    above = error >= tolerance
    last_above = np.where(
        above.any(axis=0), above.shape[0] - 1 - np.argmax(above[::-1], axis=0), -1
    )
    out = np.full(error.shape[1], np.nan)
    ok = last_above < len(t) - 1
    out[ok] = t[last_above[ok] + 1]
    return out


def within_bound(measured: float, bound: float) -> bool | None:
    """Whether a measured convergence time is within its bound (None: no bound)."""
    if math.isnan(bound):
        return None
    if math.isnan(measured):
        return False
    return bool(measured <= bound)
