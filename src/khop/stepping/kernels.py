"""The fused forward-Euler observer step: one pass over each target's block.

The numpy observer (:mod:`khop.control.observer`) makes about ten passes over the
pairs per step (gathers, rank-by-rank sums, ``G xi``, the sign terms, the
update), each allocating a temporary.  :func:`fused_euler_pairs` does it all
in one pass over each target's contiguous block, for every pair ``p`` of
target ``l``, with ``l``'s model (``A_l``, ``B_l``: the model index
``block_model[l]``, a team's ``group``, :class:`khop.control.team.Team`):

1. ``xi_p`` (``N`` components, from ``[xhat; x]``) and ``rho_p`` (``m <= N``
   components, from ``[uhat; u]``): start at ``+0.0``, add
   ``(S[source] - E_p)`` for each of the pair's terms in rank order
   (:class:`PairTerms`), the order :func:`khop.control.observer.innovation`
   adds them;
2. ``g = G xi_p``, each entry ``xi[0] G[c, 0] + xi[1] G[c, 1] + ...`` as
   :func:`khop.control.dynamics.apply_rows` sums it;
3. ``xhat' = omega_l g + copysign(theta_l, g + 0) + B_l uhat (+ A_l xhat or a
   drift)``, added in that order, ``B_l uhat`` summed as ``apply_rows`` does
   (``uhat`` itself without input matrices, ``m = N``), and
   ``uhat' = copysign(pi_l, rho + 0)``;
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

from khop.network.jit import compiled
from khop.stepping.pair_terms import PairTerms, pair_terms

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


def fused_euler_pairs(
    target_ptr, block_model, ptr, source, SX, SU, G, A, B, drift, omega, theta, pi, dt,
    xhat_out, uhat_out, xi, rho, bu,
):  # fmt: skip
    """One forward-Euler step of both observers, every pair, in one pass.

    Plain Python that numba compiles unchanged (:func:`compiled_kernel`).

    Parameters
    ----------
    target_ptr : ndarray of int64, shape (n + 1,)
        Target ``l``'s pairs are ``target_ptr[l]:target_ptr[l + 1]``.
    block_model : ndarray of int64, shape (n,)
        Target ``l``'s model index into ``A`` and ``B`` (read only where one is given).
    ptr, source : ndarray of int
        :class:`PairTerms`.
    SX : ndarray, shape (n_pairs + n, N)
    SU : ndarray, shape (n_pairs + n, m)
        ``[xhat; x]`` and ``[uhat; u]``: stacked so that a term's source row
        is one gather, without a branch on its kind.  ``m <= N``.
    G : ndarray, shape (N, N)
    A : ndarray, shape (n_models, N, N) or (0, N, N)
        The linear drift ``A_l xhat``, computed here with ``A[block_model[l]]``;
        ``(0, N, N)`` for none.
    B : ndarray, shape (n_models, N, m) or (0, N, m)
        The input term ``B_l uhat``, computed here with ``B[block_model[l]]``;
        ``(0, N, m)`` for ``B = I`` (then ``m = N`` and ``uhat`` is added as it is).
    drift : ndarray, shape (n_pairs, N) or (0, N)
        A drift computed outside (the nonlinear models); ``(0, N)`` for none.
        Ignored when ``A`` is given.
    omega, theta, pi : ndarray, shape (n,)
        Per-target gains.
    dt : float
    xhat_out : ndarray, shape (n_pairs, N)
    uhat_out : ndarray, shape (n_pairs, m)
        Written with the next estimates; must not overlap ``SX``, ``SU``.
    xi : ndarray, shape (N,)
    rho : ndarray, shape (m,)
    bu : ndarray, shape (N,)
        Scratch rows (``xi_p``, ``rho_p``, ``B_l uhat_p``), so that the step
        allocates nothing.

    Returns
    -------
    float
        ``0.0`` when every innovation and output is finite, else NaN: the
        caller then redoes the step with numpy, which raises or warns as
        ``np.errstate`` says (compiled code does not).
    """
    dim, idim = SX.shape[1], SU.shape[1]
    has_a, has_b, has_drift = A.shape[0] > 0, B.shape[0] > 0, drift.shape[0] > 0
    bad = 0.0
    for l in range(len(target_ptr) - 1):
        om, th, pg, mdl = omega[l], theta[l], pi[l], block_model[l]
        for p in range(target_ptr[l], target_ptr[l + 1]):
            start, stop = ptr[p], ptr[p + 1]
            # Two state and two input components per pass over the terms: four
            # sums in registers (a pass per component costs about 1.3 times as
            # much at N = 2).  Components c < m carry both, the rest (m < N)
            # only the state's, two per pass again.
            c = 0
            while c + 1 < idim:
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
            if c < idim:  # the last of an odd number of inputs
                if c + 1 < dim:  # with two state components
                    x0, x1, u0 = SX[p, c], SX[p, c + 1], SU[p, c]
                    ax0, ax1, au0 = 0.0, 0.0, 0.0
                    for t in range(start, stop):
                        s = source[t]
                        ax0 += SX[s, c] - x0
                        ax1 += SX[s, c + 1] - x1
                        au0 += SU[s, c] - u0
                    xi[c], xi[c + 1], rho[c] = ax0, ax1, au0
                    c += 2
                else:  # with the last state component (m = N, odd)
                    x0, u0 = SX[p, c], SU[p, c]
                    ax0, au0 = 0.0, 0.0
                    for t in range(start, stop):
                        s = source[t]
                        ax0 += SX[s, c] - x0
                        au0 += SU[s, c] - u0
                    xi[c], rho[c] = ax0, au0
                    c += 1
            while c + 1 < dim:  # state components beyond the inputs (m < N)
                x0, x1 = SX[p, c], SX[p, c + 1]
                ax0, ax1 = 0.0, 0.0
                for t in range(start, stop):
                    s = source[t]
                    ax0 += SX[s, c] - x0
                    ax1 += SX[s, c + 1] - x1
                xi[c], xi[c + 1] = ax0, ax1
                c += 2
            if c < dim:  # the last of an odd number of them
                x0 = SX[p, c]
                ax0 = 0.0
                for t in range(start, stop):
                    ax0 += SX[source[t], c] - x0
                xi[c] = ax0
            # B_l uhat_p before the loop below: a product inside it slows the
            # step by about 8% at N = 2, even without a B.
            if has_b:
                for c in range(dim):
                    push = SU[p, 0] * B[mdl, c, 0]
                    for k in range(1, idim):
                        push += SU[p, k] * B[mdl, c, k]
                    bu[c] = push
            for c in range(dim):
                g = xi[0] * G[c, 0]
                for k in range(1, dim):
                    g += xi[k] * G[c, k]
                rate = om * g
                rate += math.copysign(th, g + 0.0)
                # Without input matrices uhat itself (m = N): no copy through bu.
                rate += bu[c] if has_b else SU[p, c]
                if has_a:
                    lin = SX[p, 0] * A[mdl, c, 0]
                    for k in range(1, dim):
                        lin += SX[p, k] * A[mdl, c, k]
                    rate += lin
                elif has_drift:
                    rate += drift[p, c]
                new_x = SX[p, c] + dt * rate
                xhat_out[p, c] = new_x
                # x - x is NaN exactly for inf and NaN.  rho too: copysign
                # hides an overflow in it, numpy's subtraction would not.
                if c < idim:
                    new_u = SU[p, c] + dt * math.copysign(pg, rho[c] + 0.0)
                    uhat_out[p, c] = new_u
                    bad += (new_x - new_x) + (new_u - new_u) + (rho[c] - rho[c])
                else:
                    bad += new_x - new_x
    return bad


def compiled_kernel():
    """:func:`fused_euler_pairs` compiled by numba (:func:`khop.network.jit.compiled`), on
    first use: no fastmath, so that the floats are numpy's."""
    return compiled(fused_euler_pairs)


@dataclass(frozen=True, slots=True, eq=False)
class EulerKernel:
    """What a run's fused Euler steps share: the layout, the constants and two buffers.

    Each buffer stacks estimates on true values, ``[xhat; x]`` (shape
    ``(n_pairs + n, N)``) and ``[uhat; u]`` (shape ``(n_pairs + n, m)``), and
    a step returns views of the first ``n_pairs`` rows.  A step reads the
    buffer that holds its input (copying ``x`` and ``u`` into its last ``n``
    rows, or the whole input when it came from elsewhere) and writes the
    other, so steps alternate and allocate nothing per pair.  A returned
    estimate array is therefore overwritten two steps later, as the method
    contract says (:class:`khop.stepping.methods.Method`, "Buffer lifetimes";
    ``tests/test_methods.py``): the run loop (:func:`khop.engines.local.integrate`)
    copies the samples it records and keeps no older state, so that is safe
    there.

    Attributes
    ----------
    target_ptr : ndarray of int64, shape (n + 1,)
    block_model : ndarray of int64, shape (n,)
        Each target's model index into :attr:`A` and :attr:`B` (zeros for one model).
    terms : PairTerms
    G : ndarray, shape (N, N)
    A : ndarray, shape (n_models, N, N) or (0, N, N)
        The models' ``A`` when the kernel computes the drift, else empty.
    B : ndarray, shape (n_models, N, m) or (0, N, m)
        The models' input matrices, else empty (``B = I``, ``m = N``).
    omega, theta, pi : ndarray, shape (n,)
    stacks : tuple of two (SX, SU) pairs
        Each ``SX`` an ndarray of shape (n_pairs + n, N), each ``SU`` of shape (n_pairs + n, m).
    views : tuple of two (xhat, uhat) pairs
        ``SX[:n_pairs]`` and ``SU[:n_pairs]`` of each buffer, the arrays a step returns.
    scratch : tuple of three ndarray, shapes (N,), (m,) and (N,)
        The kernel's ``xi``, ``rho`` and ``bu``.
    no_drift : ndarray, shape (0, N)
        Passed when no drift comes from outside.
    kernel : callable
        :func:`fused_euler_pairs`, compiled or not.
    """

    target_ptr: np.ndarray
    block_model: np.ndarray
    terms: PairTerms
    G: np.ndarray
    A: np.ndarray
    B: np.ndarray
    omega: np.ndarray
    theta: np.ndarray
    pi: np.ndarray
    stacks: tuple
    views: tuple
    scratch: tuple
    no_drift: np.ndarray
    kernel: object

    @property
    def dim(self) -> int:
        """State dimension ``N``."""
        return self.G.shape[0]

    @property
    def input_dim(self) -> int:
        """Input dimension ``m``."""
        return self.stacks[0][1].shape[1]

    @classmethod
    def build(
        cls, structure, G, A, omega, theta, pi, *, B=None, block_model=None,
        compiled: bool = True,
    ) -> EulerKernel:  # fmt: skip
        """Lay a run out for the fused step.

        Parameters
        ----------
        structure : khop.network.graph.PairStructure
        G : ndarray, shape (N, N)
        A : ndarray, shape (N, N) or (n_models, N, N), or None
            The linear drift to compute in the kernel: one ``A`` for every
            target, or one per model (target ``l`` uses ``A[block_model[l]]``);
            ``None`` for none (a drift computed outside goes to :meth:`advance`).
        omega, theta, pi : ndarray, shape (n,)
            Per-target gains.
        B : ndarray, shape (n_models, N, m), optional
            Each model's input matrix, ``m <= N``; ``None`` for ``B = I``
            (``m = N``; ``uhat`` is added as it is, without a product).
        block_model : ndarray of int, shape (n,), optional
            Each target's model index (a team's ``group``); ``None``: model 0
            for every target.
        compiled : bool
            Use numba (imports it); ``False`` runs the same code as Python.

        Raises
        ------
        ValueError
            When ``target_ptr`` does not lay the pairs out in target blocks, or
            the shapes or model indices do not fit.
        """
        dim, n_pairs, n = G.shape[0], structure.n_pairs, structure.network.n
        blocks = structure.target_ptr
        if blocks[0] != 0 or blocks[-1] != n_pairs or np.any(np.diff(blocks) < 0):
            raise ValueError("target_ptr does not cover the pairs in blocks; the kernel needs it")
        if block_model is None:
            block_model = np.zeros(n, dtype=np.int64)
        block_model = np.ascontiguousarray(block_model, dtype=np.int64)
        if block_model.shape != (n,) or (n and block_model.min() < 0):
            raise ValueError(f"block_model has shape {block_model.shape}, expected ({n},), >= 0")
        n_models = int(block_model.max()) + 1 if n else 1
        if A is None:
            A = np.zeros((0, dim, dim))
        else:
            A = np.asarray(A, dtype=np.float64)
            if A.ndim == 2:  # one model for every target
                A = np.broadcast_to(A, (n_models, *A.shape))
            if A.shape[1:] != (dim, dim) or len(A) < n_models:
                raise ValueError(f"A has shape {A.shape}, expected ({n_models}, {dim}, {dim})")
            A = np.ascontiguousarray(A)
        if B is None:
            input_dim, B = dim, np.zeros((0, dim, dim))
        else:
            B = np.ascontiguousarray(B, dtype=np.float64)
            input_dim = B.shape[-1]
            if B.ndim != 3 or B.shape[1] != dim or not 1 <= input_dim <= dim or len(B) < n_models:
                raise ValueError(
                    f"B has shape {B.shape}, expected ({n_models}, {dim}, m), 1 <= m <= {dim}"
                )
        rows = n_pairs + n
        stacks = tuple((np.zeros((rows, dim)), np.zeros((rows, input_dim))) for _ in range(2))
        floats = [np.ascontiguousarray(a, dtype=np.float64) for a in (G, omega, theta, pi)]
        return cls(
            target_ptr=np.ascontiguousarray(structure.target_ptr, dtype=np.int64),
            block_model=block_model,
            terms=pair_terms(structure.terms),
            G=floats[0],
            A=A,
            B=B,
            omega=floats[1],
            theta=floats[2],
            pi=floats[3],
            stacks=stacks,
            views=tuple((sx[:n_pairs], su[:n_pairs]) for sx, su in stacks),
            scratch=(np.empty(dim), np.empty(input_dim), np.empty(dim)),
            no_drift=np.zeros((0, dim)),
            kernel=compiled_kernel() if compiled else fused_euler_pairs,
        )

    def advance(self, x, u, xhat, uhat, dt: float, drift=None):
        """The next estimates ``(xhat + dt xhat', uhat + dt uhat')``, or ``None``.

        Parameters
        ----------
        x : ndarray, shape (n, N)
        u : ndarray, shape (n, m)
        xhat : ndarray, shape (n_pairs, N)
        uhat : ndarray, shape (n_pairs, m)
        dt : float
        drift : ndarray, shape (n_pairs, N), optional
            ``f_l(xhat) + A_l xhat`` computed by the caller (nonlinear models);
            leave it out when :attr:`A` covers the drift or there is none.

        Returns
        -------
        (xhat_next, uhat_next) : ndarrays of shapes (n_pairs, N) and (n_pairs, m), or None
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
            self.target_ptr, self.block_model, self.terms.ptr, self.terms.source, SX, SU,
            self.G, self.A, self.B, self.no_drift if drift is None else drift, self.omega,
            self.theta, self.pi, float(dt), xo, uo, *self.scratch,
        )  # fmt: skip
        return None if bad != 0.0 else (xo, uo)
