"""The premises' one-pass kernel: every target's block once per step, compiled by numba.

:func:`premise_pass` measures one step the way the numpy batches of
:class:`khop.results.premises.PremiseMonitor` do, in one pass over the pairs
(the squared errors summed over components first, then over the pairs, in
order, so that the two agree to round-off); numba compiles it
(:func:`compiled_pass`) for the runs :func:`monitor_kernel` picks it for.
"""

from __future__ import annotations

import math
import os

from khop.network.jit import compiled
from khop.stepping.kernels import KERNEL_ENV
from khop.stepping.methods import kernel_choice, numba_installed

__all__ = ["MONITOR_NUMBA_WORK", "compiled_pass", "monitor_kernel", "premise_pass"]


def premise_pass(k, x, u, xhat, uhat, ptr, previous, has_previous, lo, hi, box_on, weights,
                 dt, best, at):  # fmt: skip
    """One step's premises in one pass over each target's block (numba compiles it).

    Updates ``best`` and ``at`` (shape (5, n), rows :data:`SUPREMA`) in place
    and returns ``sum_l weights_l ||x~_l||^2``.  Each pair's squared error is
    summed over its components first, then the pairs in order, as the
    numpy batches do; the two agree to round-off.
    """
    n, dim = x.shape
    width = u.shape[1]  # m, the inputs' dimension (N without an input matrix)
    v2 = 0.0
    for ell in range(n):
        ex = 0.0
        eu = 0.0
        outside = 0.0
        if box_on:
            for c in range(dim):
                outside = max(outside, lo[c] - x[ell, c], x[ell, c] - hi[c])
        for p in range(ptr[ell], ptr[ell + 1]):
            sx = 0.0
            su = 0.0
            for c in range(dim):
                d = xhat[p, c] - x[ell, c]
                sx += d * d
                if box_on:
                    outside = max(outside, lo[c] - xhat[p, c], xhat[p, c] - hi[c])
            for c in range(width):
                e = uhat[p, c] - u[ell, c]
                su += e * e
            ex += sx
            eu += su
        rate = 0.0
        size = 0.0
        for c in range(width):
            size += u[ell, c] * u[ell, c]
            if has_previous:
                d = u[ell, c] - previous[ell, c]
                rate += d * d
            previous[ell, c] = u[ell, c]
        v2 += weights[ell] * ex
        values = (math.sqrt(ex), math.sqrt(eu), math.sqrt(rate) / dt, math.sqrt(size), outside)
        for row in range(5 if box_on else 4):
            if values[row] > best[row, ell]:
                best[row, ell] = values[row]
                at[row, ell] = k
    return v2


def compiled_pass():
    """:func:`premise_pass` compiled by numba (:func:`khop.network.jit.compiled`)."""
    return compiled(premise_pass)


#: Pair-steps (``n_pairs x steps``) from which an ``auto`` monitor loads numba even where
#: the Euler step does not: the numpy batches cost about 100 ns more per pair and step
#: than the compiled pass (``benchmarks/premises.py``), and loading numba about 0.7 s.
MONITOR_NUMBA_WORK = 10_000_000


def monitor_kernel(n_pairs: int, steps: int) -> str:
    """``"numba"`` or ``"numpy"`` for a run of ``n_pairs`` pairs and ``steps`` steps.

    The Euler step's choice (:func:`khop.stepping.methods.kernel_choice`:
    ``KHOP_KERNEL``, or numba from ``NUMBA_MIN_PAIRS`` pairs), and numba also
    for a smaller run long enough to repay loading it (:data:`MONITOR_NUMBA_WORK`):
    the paper's scenario never loads it.
    """
    chosen = kernel_choice(n_pairs)
    forced = os.environ.get(KERNEL_ENV, "").strip().lower() not in ("", "auto")
    if chosen == "numpy" and not forced and n_pairs * steps >= MONITOR_NUMBA_WORK:
        return "numba" if numba_installed() else "numpy"
    return chosen
