"""Each agent's estimation-error norm: ``||x~_l|| = sqrt(sum_i ||xhat_{i,l} - x_l||^2)``.

The measures every recorded sample keeps (:mod:`khop.results.recording`),
and what the design and the recording plan read at ``t = 0``.

Two paths give the same floats.  Both square each component's error, sum a
pair's components in order, then add the pairs of a target in pair order
starting from zero, as ``np.add.at`` did: numpy does it with one
``np.bincount`` per sample (which accumulates in input order), the compiled
pass (:func:`compiled_norms`) in one sweep over each target's block, reading
every estimate once.  The compiled pass serves runs whose Euler step is
compiled too; numpy's pairwise summation changes the order of a sum over
eight or more components, so wider states keep numpy's.
"""

from __future__ import annotations

import numpy as np

from khop.network.jit import compiled

__all__ = ["COMPILED_MAX_DIM", "compiled_norms", "error_norms"]

#: States up to this many components may use the compiled pass: below eight,
#: numpy sums a pair's components one after another, as the pass does.
COMPILED_MAX_DIM = 7


def error_norms(structure, true: np.ndarray, estimate: np.ndarray, *, kernel: str = "numpy"):
    """Norm of all estimation errors *of* each agent, over time.

    Parameters
    ----------
    structure : PairStructure
    true : ndarray, shape (n_samples, n, N)
    estimate : ndarray, shape (n_samples, n_pairs, N)
    kernel : {"numpy", "numba"}
        ``"numba"``: the compiled pass (:func:`compiled_norms`), where ``N``
        allows it (:data:`COMPILED_MAX_DIM`); the same floats either way.

    Returns
    -------
    ndarray, shape (n_samples, n)
        ``||x~_l(t)||``: zero for agents nobody estimates.
    """
    samples, n, dim = true.shape
    if kernel == "numba" and dim <= COMPILED_MAX_DIM:
        out = np.empty((samples, n))
        pass_ = compiled_norms()
        for s in range(samples):
            pass_(true[s], estimate[s], structure.target_ptr, out[s])
        if np.isfinite(out).all():
            return out
        # An overflow or a NaN: numpy's path meets it under the caller's errstate.
    out = np.empty((samples, n))
    target = structure.target
    for s in range(samples):
        err2 = ((true[s, target] - estimate[s]) ** 2).sum(axis=-1)
        out[s] = np.bincount(target, weights=err2, minlength=n)
        if not np.isfinite(out[s]).all():
            # bincount ignores np.errstate: a sum that overflows goes again through
            # np.add.at (the same floats), which raises under the caller's errstate.
            out[s] = 0.0
            np.add.at(out[s], target, err2)
    return np.sqrt(out, out=out)


def norms_pass(true, estimate, ptr, out):
    """One sample's norms, each target's block once (numba compiles it).

    ``true`` shape (n, N), ``estimate`` shape (n_pairs, N), ``ptr`` the
    blocks' bounds shape (n + 1,); writes ``||x~_l||`` into ``out`` shape (n,).
    """
    n, dim = true.shape
    for ell in range(n):
        total = 0.0
        for p in range(ptr[ell], ptr[ell + 1]):
            pair = 0.0
            for c in range(dim):
                d = true[ell, c] - estimate[p, c]
                pair += d * d
            total += pair
        out[ell] = np.sqrt(total)


def compiled_norms():
    """:func:`norms_pass` compiled by numba (:func:`khop.network.jit.compiled`)."""
    return compiled(norms_pass)
