"""The fused forward-Euler observer step: one pass over each target's block.

The numpy observer (:mod:`khop.control.observer`) makes about ten passes over the
pairs per step (gathers, rank-by-rank sums, ``G xi``, the sign terms, the
update), each allocating a temporary.  :func:`fused_euler_pairs` does it all
in one pass over each target's contiguous block, for every pair ``p``:

1. ``xi_p`` and ``rho_p``: start at ``+0.0``, add ``(S[source] - E_p)`` for
   each of the pair's terms in rank order (:class:`PairTerms`), the order
   :func:`khop.control.observer.innovation` adds them;
2. ``g = G xi_p``, each entry ``xi[0] G[c, 0] + xi[1] G[c, 1] + ...`` as
   :func:`khop.control.dynamics.apply_rows` sums it;
3. ``xhat' = omega g + copysign(theta, g + 0) + uhat (+ A xhat or a drift)``,
   ``uhat' = copysign(pi, rho + 0)``;
4. ``xhat + dt xhat'`` and ``uhat + dt uhat'`` into the output buffers.

Every operation is the numpy path's, in its order, in float64 and without
fastmath (no reassociation, no fused multiply-add), so the two paths give the
same floats bit for bit (``tests/test_kernels.py``).  The same function runs
as plain Python (slowly: the tests use it without numba) or compiled by numba
(:func:`compiled_kernel`), which is imported only when a run chooses it
(:func:`khop.stepping.methods.kernel_choice`), so ``import khop`` and small runs never load numba.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from khop.network.pairs import InnovationTerms

__all__ = [
    "KERNEL_ENV",
    "KERNELS",
    "NUMBA_MIN_PAIRS",
    "EulerKernel",
    "PairTerms",
    "compiled_kernel",
    "fused_euler_pairs",
    "pair_terms",
]

#: The environment variable that overrides the automatic choice of kernel.
KERNEL_ENV = "KHOP_KERNEL"

#: Values of :data:`KERNEL_ENV`: ``auto`` (the default), or a path forced.
KERNELS = ("auto", "numpy", "numba")

#: ``auto`` uses numba from this many pairs on.  The fused step is faster at
#: every size, but choosing it costs about 0.5-0.9 s once per process
#: (importing numba, loading the cached kernel; 2 s more to compile it on a
#: cold cache).  From here on a step saves about 2 ms (``benchmarks/observer_step.py``),
#: so a run of a few hundred steps repays it; below, runs of thousands of steps
#: would be needed, and the small runs users time first would start slower.
NUMBA_MIN_PAIRS = 20_000


@dataclass(frozen=True, slots=True, eq=False)
class PairTerms:
    """Each pair's innovation terms, contiguous (CSR): pair ``p``'s at ``ptr[p]:ptr[p + 1]``.

    The transpose of :class:`khop.network.pairs.InnovationTerms` (terms grouped by
    rank), in the same summation order within each pair.

    Attributes
    ----------
    ptr : ndarray of int64, shape (n_pairs + 1,)
    source : ndarray of int64, shape (n_terms,)
        Indices into ``S = [E; v]`` as in ``InnovationTerms.source``: below
        ``n_pairs`` an estimate row, else the true value of agent ``source - n_pairs``.
    """

    ptr: np.ndarray
    source: np.ndarray


def pair_terms(terms: InnovationTerms) -> PairTerms:
    """Regroup the terms by pair, vectorised (no Python loop over pairs or terms).

    One pass per rank ``r`` (a few dozen): its terms belong to the first
    ``counts[r]`` pairs of ``order``, so each is placed at its pair's start
    plus ``r``.  The working memory is a pair-sized array, not a term-sized
    one (at 10^6 agents, 32 million pairs but 210 million terms).
    """
    n_pairs, n_terms = len(terms.order), len(terms.source)
    # A pair has an r-th term iff its place in `order` is below counts[r].
    per_pair = np.searchsorted(-terms.counts, -terms.position, side="left")
    ptr = np.zeros(n_pairs + 1, dtype=np.int64)
    np.cumsum(per_pair, out=ptr[1:])
    source = np.empty(n_terms, dtype=np.int64)
    for r, count in enumerate(terms.counts.tolist()):
        start = int(terms.offsets[r])
        source[ptr[terms.order[:count]] + r] = terms.source[start : start + count]
    return PairTerms(ptr, source)


def fused_euler_pairs(
    target_ptr, ptr, source, SX, SU, G, A, drift, omega, theta, pi, dt, xhat_out, uhat_out,
    xi, rho,
):  # fmt: skip
    """One forward-Euler step of both observers, every pair, in one pass.

    Plain Python that numba compiles unchanged (:func:`compiled_kernel`).

    Parameters
    ----------
    target_ptr : ndarray of int64, shape (n + 1,)
        Target ``l``'s pairs are ``target_ptr[l]:target_ptr[l + 1]``.
    ptr, source : ndarray of int
        :class:`PairTerms`.
    SX, SU : ndarray, shape (n_pairs + n, N)
        ``[xhat; x]`` and ``[uhat; u]``: stacked so that a term's source row
        is one gather, without a branch on its kind.
    G : ndarray, shape (N, N)
    A : ndarray, shape (N, N) or (0, 0)
        The linear drift ``A xhat``, computed here; ``(0, 0)`` for none.
    drift : ndarray, shape (n_pairs, N) or (0, N)
        A drift computed outside (the nonlinear models); ``(0, N)`` for none.
    omega, theta, pi : ndarray, shape (n,)
        Per-target gains.
    dt : float
    xhat_out, uhat_out : ndarray, shape (n_pairs, N)
        Written with the next estimates; must not overlap ``SX``, ``SU``.
    xi, rho : ndarray, shape (N,)
        Scratch rows, so that the step allocates nothing.

    Returns
    -------
    float
        ``0.0`` when every innovation and output is finite, else NaN: the
        caller then redoes the step with numpy, which raises or warns as
        ``np.errstate`` says (compiled code does not).
    """
    dim = SX.shape[1]
    has_a, has_drift = A.shape[0] > 0, drift.shape[0] > 0
    bad = 0.0
    for l in range(len(target_ptr) - 1):
        om, th, pg = omega[l], theta[l], pi[l]
        for p in range(target_ptr[l], target_ptr[l + 1]):
            start, stop = ptr[p], ptr[p + 1]
            # Two components per pass over the terms: four sums in registers
            # (a pass per component costs about 1.3 times as much at N = 2).
            c = 0
            while c + 1 < dim:
                x0, x1, u0, u1 = SX[p, c], SX[p, c + 1], SU[p, c], SU[p, c + 1]
                ax0, ax1, au0, au1 = 0.0, 0.0, 0.0, 0.0
                for t in range(start, stop):
                    s = source[t]
                    ax0 += SX[s, c] - x0
                    ax1 += SX[s, c + 1] - x1
                    au0 += SU[s, c] - u0
                    au1 += SU[s, c + 1] - u1
                xi[c], xi[c + 1], rho[c], rho[c + 1] = ax0, ax1, au0, au1
                c += 2
            if c < dim:  # the last of an odd number
                x0, u0 = SX[p, c], SU[p, c]
                ax0, au0 = 0.0, 0.0
                for t in range(start, stop):
                    s = source[t]
                    ax0 += SX[s, c] - x0
                    au0 += SU[s, c] - u0
                xi[c], rho[c] = ax0, au0
            for c in range(dim):
                g = xi[0] * G[c, 0]
                for k in range(1, dim):
                    g += xi[k] * G[c, k]
                rate = om * g
                rate += math.copysign(th, g + 0.0)
                rate += SU[p, c]
                if has_a:
                    lin = SX[p, 0] * A[c, 0]
                    for k in range(1, dim):
                        lin += SX[p, k] * A[c, k]
                    rate += lin
                elif has_drift:
                    rate += drift[p, c]
                new_x = SX[p, c] + dt * rate
                new_u = SU[p, c] + dt * math.copysign(pg, rho[c] + 0.0)
                xhat_out[p, c] = new_x
                uhat_out[p, c] = new_u
                # x - x is NaN exactly for inf and NaN.  rho too: copysign
                # hides an overflow in it, numpy's subtraction would not.
                bad += (new_x - new_x) + (new_u - new_u) + (rho[c] - rho[c])
    return bad


_COMPILED = None


def compiled_kernel():
    """:func:`fused_euler_pairs` compiled by numba (imported here, on first use).

    ``cache=True`` keeps the machine code on disk between processes (next to
    this file, or numba's user cache directory where that is read-only); no
    fastmath, so that the floats are numpy's.
    """
    global _COMPILED
    if _COMPILED is None:
        import numba

        try:
            _COMPILED = numba.njit(cache=True, nogil=True)(fused_euler_pairs)
        except RuntimeError:  # no writable cache directory: compile in every process
            _COMPILED = numba.njit(nogil=True)(fused_euler_pairs)
    return _COMPILED


@dataclass(frozen=True, slots=True, eq=False)
class EulerKernel:
    """What a run's fused Euler steps share: the layout, the constants and two buffers.

    Each buffer stacks estimates on true values, ``[xhat; x]`` and
    ``[uhat; u]`` (shape ``(n_pairs + n, N)``), and a step returns views of
    the first ``n_pairs`` rows.  A step reads the buffer that holds its input
    (copying ``x`` and ``u`` into its last ``n`` rows, or the whole input
    when it came from elsewhere) and writes the other, so steps alternate
    and allocate nothing per pair.  A returned estimate array is therefore
    overwritten two steps later, as the method contract says
    (:class:`khop.stepping.methods.Method`, "Buffer lifetimes";
    ``tests/test_methods.py``): the run loop (:func:`khop.engines.local.integrate`)
    copies the samples it records and keeps no older state, so that is safe
    there.

    Attributes
    ----------
    target_ptr : ndarray of int64, shape (n + 1,)
    terms : PairTerms
    G : ndarray, shape (N, N)
    A : ndarray, shape (N, N) or (0, 0)
        The model's ``A`` when the kernel computes the drift, else empty.
    omega, theta, pi : ndarray, shape (n,)
    stacks : tuple of two (SX, SU) pairs, each ndarray, shape (n_pairs + n, N)
    views : tuple of two (xhat, uhat) pairs
        ``SX[:n_pairs]`` and ``SU[:n_pairs]`` of each buffer, the arrays a step returns.
    scratch : tuple of two ndarray, shape (N,)
    no_drift : ndarray, shape (0, N)
        Passed when no drift comes from outside.
    kernel : callable
        :func:`fused_euler_pairs`, compiled or not.
    """

    target_ptr: np.ndarray
    terms: PairTerms
    G: np.ndarray
    A: np.ndarray
    omega: np.ndarray
    theta: np.ndarray
    pi: np.ndarray
    stacks: tuple
    views: tuple
    scratch: tuple
    no_drift: np.ndarray
    kernel: object

    @classmethod
    def build(cls, structure, G, A, omega, theta, pi, *, compiled: bool = True) -> EulerKernel:
        """Lay a run out for the fused step.

        Parameters
        ----------
        structure : khop.network.graph.PairStructure
        G : ndarray, shape (N, N)
        A : ndarray, shape (N, N) or None
            The linear drift to compute in the kernel, ``None`` for none.
        omega, theta, pi : ndarray, shape (n,)
            Per-target gains.
        compiled : bool
            Use numba (imports it); ``False`` runs the same code as Python.
        """
        dim, n_pairs = G.shape[0], structure.n_pairs
        blocks = structure.target_ptr
        if blocks[0] != 0 or blocks[-1] != n_pairs or np.any(np.diff(blocks) < 0):
            raise ValueError("target_ptr does not cover the pairs in blocks; the kernel needs it")
        rows = n_pairs + structure.network.n
        stacks = tuple((np.zeros((rows, dim)), np.zeros((rows, dim))) for _ in range(2))
        floats = [np.ascontiguousarray(a, dtype=np.float64) for a in (G, omega, theta, pi)]
        return cls(
            target_ptr=np.ascontiguousarray(structure.target_ptr, dtype=np.int64),
            terms=pair_terms(structure.terms),
            G=floats[0],
            A=np.zeros((0, 0)) if A is None else np.ascontiguousarray(A, dtype=np.float64),
            omega=floats[1],
            theta=floats[2],
            pi=floats[3],
            stacks=stacks,
            views=tuple((sx[:n_pairs], su[:n_pairs]) for sx, su in stacks),
            scratch=(np.empty(dim), np.empty(dim)),
            no_drift=np.zeros((0, dim)),
            kernel=compiled_kernel() if compiled else fused_euler_pairs,
        )

    def advance(self, x, u, xhat, uhat, dt: float, drift=None):
        """The next estimates ``(xhat + dt xhat', uhat + dt uhat')``, or ``None``.

        Parameters
        ----------
        x, u : ndarray, shape (n, N)
        xhat, uhat : ndarray, shape (n_pairs, N)
        dt : float
        drift : ndarray, shape (n_pairs, N), optional
            ``f(xhat) + A xhat`` computed by the caller (nonlinear models);
            leave it out when :attr:`A` covers the drift or there is none.

        Returns
        -------
        (xhat_next, uhat_next) : ndarray, shape (n_pairs, N), or None
            Views into this kernel's buffers; ``None`` when a value was not
            finite: the caller then redoes the step with numpy, whose
            floating-point errors ``np.errstate`` governs.
        """
        # Read from the buffer that holds xhat (from the previous step) and
        # write the other; copy in whatever is not already in the read one.
        v = self.views
        read = 1 if xhat is v[1][0] or (xhat is not v[0][0] and uhat is v[1][1]) else 0
        n_pairs = len(xhat)
        SX, SU = self.stacks[read]
        if xhat is not v[read][0]:
            SX[:n_pairs] = xhat
        if uhat is not v[read][1]:
            SU[:n_pairs] = uhat
        SX[n_pairs:], SU[n_pairs:] = x, u
        xo, uo = self.views[1 - read]
        bad = self.kernel(
            self.target_ptr, self.terms.ptr, self.terms.source, SX, SU, self.G, self.A,
            self.no_drift if drift is None else drift, self.omega, self.theta, self.pi,
            float(dt), xo, uo, *self.scratch,
        )  # fmt: skip
        return None if bad != 0.0 else (xo, uo)
