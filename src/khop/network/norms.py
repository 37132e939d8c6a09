"""Each agent's estimation-error norm: ``||x~_l|| = sqrt(sum_i ||xhat_{i,l} - x_l||^2)``.

The measures every recorded sample keeps (:mod:`khop.results.recording`),
and what the design and the recording plan read at ``t = 0``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["error_norms"]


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
