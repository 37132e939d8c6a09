"""The task graph's Laplacian spectrum: ``lambda_2``, ``lambda_max``, the flock's slowest mode.

``lambda_2(L_T)`` sets the consensus and formation laws' decay rate (the
paper's (57)); the flock's modes are ``s^2 + (k_v lambda + k_d) s + k_p
lambda`` over ``L_T``'s nonzero eigenvalues.  :func:`task_spectrum` solves
densely up to :data:`DENSE_LIMIT` agents and above with a sparse route held to
a time budget (:func:`task_lambda2`; docs/design-notes.md, "The objective's
verdict").
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, reverse_cuthill_mckee

__all__ = [
    "DENSE_LIMIT",
    "LAMBDA2_BUDGET",
    "TaskSpectrum",
    "flocking_rate",
    "task_lambda2",
    "task_spectrum",
]

#: Up to this many agents the task Laplacian's spectrum is computed densely
#: (``numpy.linalg.eigvalsh``, about 0.5 s at 2000).
DENSE_LIMIT = 2000
#: Seconds the sparse eigensolver may take by default (:func:`task_lambda2`).
LAMBDA2_BUDGET = 2.0
#: The banded factorisation is tried if its cost (after reverse Cuthill-McKee,
#: bandwidth ``b``) ``n b^2`` and fill ``n b`` stay below these, and its predicted time
#: ``n b^2 / BAND_RATE`` s (measured: 6 s for ``n b^2 = 5e8``) fits what is left of the
#: budget: SuperLU cannot be interrupted, so its time is predicted, not timed.
FACTOR_WORK = 5e8
FACTOR_FILL = 2e7
BAND_RATE = 8e7
#: A graph whose bandwidth is at most this many ``sqrt(n)`` is 2-D-like: a
#: minimum-degree factorisation costs about ``nnz sqrt(n) / FACTOR_RATE`` s
#: (measured: grids, random geometric graphs), tried only if that fits the budget.
#: At 6 a 40^3 grid passed as 2-D and took 9 s to factor against a 0.4 s prediction.
PLANAR_BAND = 3.0
FACTOR_RATE = 3e8
#: Relative tolerance of the Lanczos solves through a factorisation (``1 / lambda_2``).
SPARSE_TOL = 1e-10
#: Relative tolerance of the Lanczos solves on ``L`` itself (then a Rayleigh quotient).
LANCZOS_TOL = 1e-7


@dataclass(frozen=True, slots=True, eq=False)
class TaskSpectrum:
    """What :func:`task_spectrum` found of the task Laplacian ``L_T = diag(degree) - adjacency``.

    Attributes
    ----------
    lambda2 : float or None
        ``lambda_2(L_T)``; 0 for a disconnected task graph; None if not computed.
    method : {"dense", "sparse", "not computed"}
    lambda_max : float
        The largest eigenvalue (dense, or a sparse solve asked for and
        converged), else the upper bound ``max_{(i, j) in E_T} d_i + d_j``
        (Anderson and Morley).
    lambda_max_exact : bool
        False when ``lambda_max`` is that bound.
    nonzero : ndarray or None, shape (n - components,)
        Dense: the eigenvalues on the disagreement subspace of each component
        (all but the ``components`` zeros); None above :data:`DENSE_LIMIT`.
    components : int
        Connected components of the task graph.
    """

    lambda2: float | None
    method: str
    lambda_max: float
    lambda_max_exact: bool
    nonzero: np.ndarray | None
    components: int


class _OutOfBudget(Exception):
    """Raised from inside an eigensolver's operator when its time is up."""


def _laplacian(controller) -> sp.csr_array:
    degree = np.asarray(controller.degree, dtype=float).ravel()
    return sp.csr_array(sp.diags_array(degree) - sp.csr_array(controller.adjacency, dtype=float))


def _edge_degree_bound(laplacian: sp.csr_array) -> float:
    """``max_{(i, j) in E} d_i + d_j >= lambda_max(L)`` (Anderson and Morley, 1985)."""
    coo = sp.coo_array(laplacian)
    off = coo.row != coo.col
    degree = laplacian.diagonal()
    if not off.any():
        return 0.0
    return float((degree[coo.row[off]] + degree[coo.col[off]]).max())


def _start_vector(n: int, deflate: bool) -> np.ndarray:
    # A fixed start: ARPACK's own is random, and a summary must not change run to run.
    v = np.random.default_rng(0).standard_normal(n)
    return v - v.mean() if deflate else v


def _timed(matvec, n: int, deadline: float):
    """``matvec`` as a LinearOperator that raises :class:`_OutOfBudget` past ``deadline``."""
    from scipy.sparse.linalg import LinearOperator

    def apply(v):
        if time.perf_counter() > deadline:
            raise _OutOfBudget
        return matvec(np.asarray(v, dtype=float).ravel())

    return LinearOperator((n, n), matvec=apply, dtype=float)


def _rayleigh(laplacian, v: np.ndarray) -> float:
    """``v^T L v / v^T v``, ``v`` off the constant vector: exact to the square of ``v``'s error."""
    v = v - v.mean()
    return float(v @ (laplacian @ v) / (v @ v))


def _largest(operator, n: int, *, deflate: bool, tol: float, ncv: int) -> tuple[float, np.ndarray]:
    from scipy.sparse.linalg import eigsh

    values, vectors = eigsh(
        operator, k=1, which="LA", tol=tol, v0=_start_vector(n, deflate), ncv=min(n - 1, ncv)
    )
    return float(values[0]), vectors[:, 0]


def _band(laplacian) -> tuple[sp.csr_array, int]:
    """``L`` in reverse Cuthill-McKee order and its bandwidth."""
    perm = reverse_cuthill_mckee(sp.csr_matrix(laplacian), symmetric_mode=True)
    ordered = sp.csr_array(laplacian[perm][:, perm])
    coo = ordered.tocoo()
    return ordered, int(np.abs(coo.row - coo.col).max(initial=0))


def _lambda2_factored(laplacian, deadline: float, ordering: str) -> float:
    """``lambda_2 = 1 / lambda_max(L^+)``, ``L^+`` applied through a grounded factorisation.

    For a connected graph, ``L`` without its last row and column is positive
    definite; solving with it and projecting off the constant vector applies
    ``L^+``, whose largest eigenvalue ``1 / lambda_2`` is well separated
    exactly where ``lambda_2`` is near 0 (long paths, rings, grids).  The
    Ritz value is ``L^+``'s Rayleigh quotient, so ``1 / theta`` is accurate
    to the relative tolerance however small ``lambda_2`` is.  ``ordering``:
    ``"NATURAL"`` for a matrix already in a narrow band (the fill stays in
    it), ``"MMD_AT_PLUS_A"`` (minimum degree) for a 2-D-like graph.
    """
    from scipy.sparse.linalg import splu

    n = laplacian.shape[0]
    lu = splu(
        sp.csc_matrix(laplacian[:-1, :-1]),
        permc_spec=ordering,
        diag_pivot_thresh=0.0,
        options={"SymmetricMode": True},
    )

    def pinv(b):
        b = b - b.mean()
        y = np.zeros(n)
        y[:-1] = lu.solve(b[:-1])
        return y - y.mean()

    # L^+'s top eigenvalue stands well apart: a short Krylov basis is enough.
    theta, _ = _largest(_timed(pinv, n, deadline), n, deflate=True, tol=SPARSE_TOL, ncv=12)
    return 1.0 / theta


def _lambda2_lanczos(laplacian, deadline: float) -> float:
    """``lambda_2`` as ``c - lambda_max(Pi (c I - L) Pi)``, ``c`` above ``lambda_max(L)``.

    ``Pi`` projects off the constant vector (``L``'s null vector for a
    connected graph), so the largest eigenvalue is ``c - lambda_2``; the
    Ritz vector's Rayleigh quotient on ``L`` itself gives ``lambda_2``
    without the cancellation of ``c - theta``.  Lanczos converges fast when
    ``lambda_2`` is not small against ``lambda_max`` (well-connected graphs).
    """
    n = laplacian.shape[0]
    c = _edge_degree_bound(laplacian)

    def shifted(v):
        v = v - v.mean()
        w = c * v - laplacian @ v
        return w - w.mean()

    operator = _timed(shifted, n, deadline)
    _, vector = _largest(operator, n, deflate=True, tol=LANCZOS_TOL, ncv=24)
    return _rayleigh(laplacian, vector)


def _lambda_max_sparse(laplacian, deadline: float) -> tuple[float, bool]:
    """The largest eigenvalue within the budget, else the Anderson-Morley bound (exact: False)."""
    from scipy.sparse.linalg import ArpackError, ArpackNoConvergence

    n = laplacian.shape[0]
    operator = _timed(lambda v: laplacian @ v, n, deadline)
    try:
        value, _ = _largest(operator, n, deflate=False, tol=LANCZOS_TOL, ncv=24)
    except (_OutOfBudget, ArpackNoConvergence, ArpackError):
        return _edge_degree_bound(laplacian), False
    return value, True


def _lambda2_sparse(laplacian, start: float, budget: float) -> float | None:
    """A connected graph's ``lambda_2`` by the first route that fits (:func:`task_lambda2`)."""
    from scipy.sparse.linalg import ArpackError, ArpackNoConvergence

    failures = (_OutOfBudget, ArpackNoConvergence, ArpackError, RuntimeError, MemoryError)
    n = laplacian.shape[0]
    deadline = start + budget
    ordered, band = _band(laplacian)
    left = deadline - time.perf_counter()
    work = n * band * band
    if work <= FACTOR_WORK and n * band <= FACTOR_FILL and work <= BAND_RATE * left:
        try:
            return _lambda2_factored(ordered, deadline, "NATURAL")
        except failures:
            return None
    # A 2-D-like graph (band of order sqrt(n)): minimum degree keeps the fill near
    # n log n; tried only if its predicted time fits in what is left.
    left = deadline - time.perf_counter()
    if band <= PLANAR_BAND * math.sqrt(n) and laplacian.nnz * math.sqrt(n) <= FACTOR_RATE * left:
        try:
            return _lambda2_factored(laplacian, deadline, "MMD_AT_PLUS_A")
        except failures:
            return None
    # Otherwise (expander-like: the fill would be dense) Lanczos on L, which
    # converges fast where lambda_2 is not small against lambda_max.
    try:
        return _lambda2_lanczos(laplacian, deadline)
    except failures:
        return None


def task_spectrum(
    controller,
    *,
    dense_limit: int = DENSE_LIMIT,
    budget_seconds: float = LAMBDA2_BUDGET,
    need_max: bool = False,
) -> TaskSpectrum:
    """``lambda_2`` (and on request ``lambda_max``) of the controller's task Laplacian.

    Parameters
    ----------
    controller : TaskController
        Its ``adjacency`` (scipy.sparse, shape (n, n)) and ``degree`` (shape (n, 1)).
    dense_limit : int
        Up to this many agents, ``numpy.linalg.eigvalsh`` of the dense Laplacian.
    budget_seconds : float
        Above, the sparse solves together stop after about this long (checked
        at every operator application; the factorisation itself is tried only
        when its banded cost is small, :data:`FACTOR_WORK`).
    need_max : bool
        Sparse: solve for the largest eigenvalue too, within what is left of
        the budget; otherwise (or if that does not converge) ``lambda_max``
        is the Anderson-Morley bound.

    Returns
    -------
    TaskSpectrum
    """
    start = time.perf_counter()
    laplacian = _laplacian(controller)
    n = laplacian.shape[0]
    count, _ = connected_components(sp.csr_matrix(controller.adjacency), directed=False)
    if n <= dense_limit:
        w = np.linalg.eigvalsh(laplacian.toarray())
        # A disconnected graph's zeros are exact: not round-off of order eps lambda_max.
        lambda2 = 0.0 if count > 1 else float(w[1]) if n > 1 else 0.0
        return TaskSpectrum(lambda2, "dense", float(w[-1]), True, w[count:], int(count))
    lambda2 = 0.0 if count > 1 else _lambda2_sparse(laplacian, start, budget_seconds)
    method = "sparse" if lambda2 is not None else "not computed"
    top, exact = _edge_degree_bound(laplacian), False
    if need_max:
        top, exact = _lambda_max_sparse(laplacian, start + budget_seconds)
    return TaskSpectrum(lambda2, method, top, exact, None, int(count))


def task_lambda2(
    controller, *, dense_limit: int = DENSE_LIMIT, budget_seconds: float = LAMBDA2_BUDGET
) -> tuple[float | None, str]:
    """``lambda_2`` of the task graph's Laplacian ``diag(degree) - adjacency``.

    Parameters
    ----------
    controller : TaskController
    dense_limit : int
        Up to this many agents the dense ``numpy.linalg.eigvalsh``.
    budget_seconds : float
        The sparse solver's time budget above ``dense_limit``.

    Returns
    -------
    value : float or None
        0 for a disconnected task graph; None if the sparse solver did not
        converge within its budget.
    method : {"dense", "sparse", "not computed"}

    Notes
    -----
    Above ``dense_limit`` a connected graph is solved one of two ways
    (:func:`task_spectrum`): where reverse Cuthill-McKee leaves a narrow band
    (paths, rings, grids: ``lambda_2`` near 0) Lanczos on ``L^+`` through a
    grounded banded factorisation, where ``1 / lambda_2`` is well separated;
    otherwise (expander-like graphs, ``lambda_2`` not small) Lanczos on ``L``
    with the constant vector deflated.  Either is refined by a Rayleigh
    quotient.
    """
    spec = task_spectrum(controller, dense_limit=dense_limit, budget_seconds=budget_seconds)
    return spec.lambda2, spec.method


def flocking_rate(lambdas, k_p: float, k_v: float, k_d: float) -> float:
    """The slowest decay rate of ``s^2 + (k_v lambda + k_d) s + k_p lambda`` over ``lambdas``.

    Parameters
    ----------
    lambdas : array_like, shape (m,)
        Nonzero eigenvalues of ``L_T``.
    k_p, k_v, k_d : float

    Returns
    -------
    float
        ``min over lambda, roots s of -Re s`` (0 if ``lambdas`` holds a 0).
    """
    lam = np.asarray(lambdas, dtype=float)
    b, c = k_v * lam + k_d, k_p * lam
    disc = np.sqrt((b * b - 4.0 * c).astype(complex))
    slow = (-b + disc) / 2.0  # the root of larger real part
    return float(np.min(-slow.real))
