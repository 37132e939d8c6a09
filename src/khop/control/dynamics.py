"""Agent models ``x' = f(x) + A x + B u`` (the paper's equation (1), with an input matrix).

A model serves its agent's plant and every observer of that agent: the
state observer propagates an estimate of agent ``l`` through ``l``'s own
``f_l(xhat) + A_l xhat + B_l uhat``.  ``f`` is Lipschitz with constant
``l_f``, which feeds the design bound on ``omega``.  ``B`` is ``N x m`` with
full column rank; ``B = None`` is the paper's ``B = I`` (``m = N``), which
the arithmetic skips, so a team without input matrices computes exactly the
floats of the paper's model.  A team of possibly different models is a
:class:`khop.control.team.Team`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.errors import KhopInputError, closest

__all__ = ["FEW_ROWS", "MODELS", "AgentModel", "apply_rows", "make_model"]

#: ``B`` is refused below this reciprocal condition number (``sigma_min / sigma_max``):
#: numerically it has no full column rank.
RANK_RTOL = 1e-10

#: Below this many rows numpy's per-call overhead dominates (measured crossover,
#: ``benchmarks/observer_step.py``); the branches it selects compute the same floats.
FEW_ROWS = 256

#: Named models and a one-line description each.
MODELS = {
    "single_integrator": "x' = u",
    "double_integrator": "x = [position, velocity], x' = [[0, I], [0, 0]] x + u",
    "linear": "x' = A x + u, A given",
    "sinusoidal": "x' = a sin(x) + A x + u, componentwise (a one number or one per "
    "component), l_f = max |a|",
    "saturated": "x' = a tanh(x) + A x + u, componentwise (a one number or one per "
    "component), l_f = max |a|",
}


@dataclass(frozen=True, slots=True, eq=False)
class AgentModel:
    """One agent's dynamics ``x' = f(x) + A x + B u``.

    Attributes
    ----------
    name : str
        One of :data:`MODELS`.
    A : ndarray, shape (dim, dim)
        The linear part.
    nonlinearity : {None, "sin", "tanh"}
        The drift ``f``: ``a * sin(x)`` or ``a * tanh(x)`` componentwise.
    amplitude : float or ndarray, shape (dim,)
        ``a`` in the drift: one number, or one per component (0 where ``f``
        does not act, e.g. a drag on the velocities only).
    B : ndarray, shape (dim, input_dim), or None
        The input matrix, full column rank; ``None`` is ``B = I``.
    """

    name: str
    A: np.ndarray
    nonlinearity: str | None = None
    amplitude: float | np.ndarray = 0.0
    B: np.ndarray | None = None

    @property
    def dim(self) -> int:
        """State dimension ``N``."""
        return self.A.shape[0]

    @property
    def input_dim(self) -> int:
        """Input dimension ``m`` (``N`` without an input matrix)."""
        return self.dim if self.B is None else self.B.shape[1]

    @property
    def input_matrix(self) -> np.ndarray:
        """``B``, shape (N, m): the identity when the model has none."""
        return np.eye(self.dim) if self.B is None else self.B

    @property
    def input_gain(self) -> float:
        """``sigma_max(B)``, the spectral norm of the input matrix (1 for ``B = I``)."""
        return 1.0 if self.B is None else float(np.linalg.norm(self.B, 2))

    @property
    def lipschitz(self) -> float:
        """Lipschitz constant ``l_f = max_c |a_c|`` of ``f`` (0 for a linear model)."""
        return float(np.max(np.abs(self.amplitude))) if self.nonlinearity else 0.0

    @property
    def is_zero(self) -> bool:
        """True when ``f + A`` vanishes (single integrators): drift terms can be skipped."""
        return self.nonlinearity is None and not np.any(self.A)

    @property
    def positions(self) -> int:
        """Position components: ``N / 2`` for a second-order model (:attr:`second_order`), else
        ``N``."""
        return self.dim // 2 if self.second_order else self.dim

    @property
    def second_order(self) -> bool:
        """True when ``x = [p, v]`` with ``p' = v``: ``A``'s top rows ``[0, I]``, no drift on
        ``p`` and (with an input matrix) no input on ``p``."""
        if self.dim % 2:
            return False
        half = self.dim // 2
        top = np.zeros((half, self.dim))
        top[:, half:] = np.eye(half)
        if not np.array_equal(self.A[:half], top):
            return False
        if self.nonlinearity and np.any(np.broadcast_to(self.amplitude, (self.dim,))[:half]):
            return False
        pushed_on_velocities = self.B is not None and not np.any(self.B[:half])
        return self.name == "double_integrator" or pushed_on_velocities

    def input(self, u: np.ndarray) -> np.ndarray:
        """``B u`` for every row, shape (rows, N); ``u`` itself when ``B = I``.

        Parameters
        ----------
        u : ndarray, shape (rows, input_dim)
        """
        return u if self.B is None else apply_rows(self.B, u)

    def rate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f(x) + A x + B u`` for every row, shape (rows, N) (fresh unless ``f + A = 0``
        and ``B = I``, when it is ``u`` itself)."""
        pushed = self.input(u)
        return pushed if self.is_zero else self.drift(x) + pushed

    def drift(self, x: np.ndarray) -> np.ndarray:
        """``f(x) + A x`` for every row.

        Parameters
        ----------
        x : ndarray, shape (m, dim)

        Returns
        -------
        ndarray, shape (m, dim)
        """
        # Not x @ A.T: BLAS rounds a row differently with the number of rows,
        # and the per-agent and vectorised observers must agree bit for bit.
        out = apply_rows(self.A, x)
        if self.nonlinearity == "sin":
            out += self.amplitude * np.sin(x)
        elif self.nonlinearity == "tanh":
            out += self.amplitude * np.tanh(x)
        return out


def make_model(name: str, dim: int, A=None, amplitude=None, B=None) -> AgentModel:
    """Build a named model.

    Parameters
    ----------
    name : str
        A key of :data:`MODELS`.
    dim : int
        State dimension ``N`` (even for ``double_integrator``: positions then velocities).
    A : array_like, shape (dim, dim), optional
        Required for ``"linear"``; optional linear part for the nonlinear models.
    amplitude : float or array_like of shape (dim,), optional
        Drift amplitude ``a`` of the nonlinear models (default 1), one number
        or one per component.
    B : array_like, shape (dim, m), optional
        The input matrix, ``m <= dim``, full column rank (default ``I``).
    """
    model = _named_model(name, dim, A, amplitude)
    if B is None:
        return model
    B = input_matrix(B, dim)
    return AgentModel(model.name, model.A, model.nonlinearity, model.amplitude, B)


def input_matrix(B, dim: int, where: str = "[agents] B") -> np.ndarray:
    """Check an input matrix: ``dim x m``, ``1 <= m <= dim``, finite, full column rank.

    Returns
    -------
    ndarray, shape (dim, m)
    """
    try:
        B = np.array(B, dtype=float)
    except (TypeError, ValueError):
        raise KhopInputError(f"{where} is not a numeric matrix") from None
    if B.ndim != 2 or B.shape[0] != dim or not 1 <= B.shape[1] <= dim:
        raise KhopInputError(
            f"{where} has shape {B.shape}, expected ({dim}, m) with 1 <= m <= {dim} "
            f"for dim = {dim}"
        )
    if not np.all(np.isfinite(B)):
        raise KhopInputError(f"{where} contains NaN or infinity")
    sv = np.linalg.svd(B, compute_uv=False)
    if not sv[-1] > RANK_RTOL * sv[0]:
        rank = int(np.sum(sv > RANK_RTOL * sv[0])) if sv[0] > 0 else 0
        raise KhopInputError(
            f"{where} ({dim} x {B.shape[1]}) has rank {rank}, not full column rank "
            f"{B.shape[1]}: some input direction moves nothing"
        )
    B.setflags(write=False)
    return B


def _named_model(name: str, dim: int, A, amplitude) -> AgentModel:
    """:func:`make_model` without the input matrix."""
    if name not in MODELS:
        raise KhopInputError(
            f"unknown agent model {name!r}{closest(name, MODELS)}; valid: {', '.join(MODELS)}"
        )
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
        raise KhopInputError(f"[agents] dim = {dim!r} is not a positive integer")
    if A is not None:
        A = np.asarray(A, dtype=float)
        if A.shape != (dim, dim):
            raise KhopInputError(
                f"[agents] A has shape {A.shape}, expected ({dim}, {dim}) for dim = {dim}"
            )
        if not np.all(np.isfinite(A)):
            raise KhopInputError("[agents] A contains NaN or infinity")
    zero = np.zeros((dim, dim))
    if amplitude is not None and name not in ("sinusoidal", "saturated"):
        raise KhopInputError(
            f"[agents] amplitude is set for model {name!r}; it is the drift amplitude of "
            "'sinusoidal' and 'saturated'"
        )
    if name == "single_integrator":
        if A is not None and np.any(A):
            raise KhopInputError("[agents] A is set for a single_integrator; use model = 'linear'")
        return AgentModel(name, zero)
    if name == "double_integrator":
        if dim % 2:
            raise KhopInputError(
                f"[agents] dim = {dim} is odd; a double integrator has positions then velocities"
            )
        half = dim // 2
        a = zero.copy()
        a[:half, half:] = np.eye(half)
        if A is not None and not np.array_equal(A, a):
            raise KhopInputError(
                "[agents] A is set for a double_integrator, whose A is fixed; use model = 'linear'"
            )
        return AgentModel(name, a)
    if name == "linear":
        if A is None:
            raise KhopInputError("[agents] A is required for model = 'linear'")
        return AgentModel(name, A)
    amp = _amplitude(amplitude, dim)
    if not np.all(np.isfinite(amp)):
        raise KhopInputError("[agents] amplitude is NaN or infinity")
    kind = "sin" if name == "sinusoidal" else "tanh"
    return AgentModel(name, zero if A is None else A, kind, amp)


def _amplitude(amplitude, dim: int):
    """``a``: a float (one for every component, the paper's case) or an (dim,) array."""
    if amplitude is None:
        return 1.0
    if np.ndim(amplitude) == 0:
        return float(amplitude)
    amp = np.array(amplitude, dtype=float)
    if amp.shape != (dim,):
        raise KhopInputError(
            f"[agents] amplitude lists {amp.size} values for dim = {dim}; give one number "
            f"or one per component"
        )
    amp.setflags(write=False)
    return amp


def apply_rows(B: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``B v_p`` for every row ``v_p`` of ``v``, summed over ``k`` in ascending order.

    The same floats as ``v @ B.T`` up to rounding, but each row's rounding
    is fixed, whatever the number of rows.

    Parameters
    ----------
    B : ndarray, shape (R, C)
    v : ndarray, shape (m, C)

    Returns
    -------
    ndarray, shape (m, R)
    """
    m, dim = v.shape
    if m < FEW_ROWS:
        out = v[:, :1] * B[:, 0]
        for k in range(1, dim):
            out += v[:, k : k + 1] * B[:, k]
        return out
    # Many rows: column by column, long 1-d loops; broadcasting (m, 1) * (N,)
    # runs an inner loop of length N and is three times slower there.  Each
    # entry is v[p, 0] B[c, 0] + v[p, 1] B[c, 1] + ... in both branches.
    out = np.empty((m, B.shape[0]))
    term = np.empty(m)
    for c in range(B.shape[0]):
        col = out[:, c]
        np.multiply(v[:, 0], B[c, 0], out=col)
        for k in range(1, dim):
            np.multiply(v[:, k], B[c, k], out=term)
            col += term
    return out
