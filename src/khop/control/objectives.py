"""The team objectives' errors: how far the agents are from consensus, a formation, a flock.

Measures on states alone, shared by the controllers (each knows its own
objective, :meth:`khop.control.controllers.TaskController.objective_error`) and
the run summaries.
"""

from __future__ import annotations

import numpy as np

__all__ = ["flocking_error", "objective_error"]


def objective_error(x: np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
    """Largest distance of an agent from the agents' mean, after removing offsets.

    Parameters
    ----------
    x : ndarray, shape (..., n, N)
    offsets : ndarray, shape (n, N), optional

    Returns
    -------
    ndarray, shape (...)
    """
    z = x if offsets is None else x - offsets
    dev = z - z.mean(axis=-2, keepdims=True)
    return np.linalg.norm(dev, axis=-1).max(axis=-1)


def flocking_error(x: np.ndarray, offsets: np.ndarray | None = None) -> np.ndarray:
    """Velocity disagreement plus spacing error of double integrators ``x = [p, v]``.

    ``max_i ||v_i - mean(v)|| + max_i ||(p_i - c_i) - mean(p - c)||``: zero
    exactly on a flock, the offsets' shape translating at a common velocity.

    Parameters
    ----------
    x : ndarray, shape (..., n, N)
        Positions in the first ``N / 2`` components, velocities in the rest.
    offsets : ndarray, shape (n, N / 2), optional
        Position offsets ``c`` (default zero: all positions agree).

    Returns
    -------
    ndarray, shape (...)
    """
    half = x.shape[-1] // 2
    return objective_error(x[..., half:]) + objective_error(x[..., :half], offsets)
