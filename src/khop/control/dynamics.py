"""Agent models ``x' = f(x) + A x + u`` (the paper's equation (1)).

One model serves the plant and the observers: the state observer propagates
each estimate through the same ``f(xhat) + A xhat``.  ``f`` is Lipschitz with
constant ``l_f``, which feeds the design bound on ``omega``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.errors import KhopInputError, closest

__all__ = ["FEW_ROWS", "MODELS", "AgentModel", "apply_rows", "make_model"]

#: Below this many rows numpy's per-call overhead dominates (measured crossover,
#: ``benchmarks/observer_step.py``); the branches it selects compute the same floats.
FEW_ROWS = 256

#: Named models and a one-line description each.
MODELS = {
    "single_integrator": "x' = u",
    "double_integrator": "x = [position, velocity], x' = [[0, I], [0, 0]] x + u",
    "linear": "x' = A x + u, A given",
    "sinusoidal": "x' = a sin(x) + A x + u, componentwise, l_f = |a|",
    "saturated": "x' = a tanh(x) + A x + u, componentwise, l_f = |a|",
}


@dataclass(frozen=True, slots=True, eq=False)
class AgentModel:
    """Identical agent dynamics ``x' = f(x) + A x + u``.

    Attributes
    ----------
    name : str
        One of :data:`MODELS`.
    A : ndarray, shape (dim, dim)
        The linear part.
    nonlinearity : {None, "sin", "tanh"}
        The drift ``f``: ``a * sin(x)`` or ``a * tanh(x)`` componentwise.
    amplitude : float
        ``a`` in the drift.
    """

    name: str
    A: np.ndarray
    nonlinearity: str | None = None
    amplitude: float = 0.0

    @property
    def dim(self) -> int:
        """State dimension ``N``."""
        return self.A.shape[0]

    @property
    def lipschitz(self) -> float:
        """Lipschitz constant ``l_f`` of ``f`` (0 for a linear model)."""
        return abs(self.amplitude) if self.nonlinearity else 0.0

    @property
    def is_zero(self) -> bool:
        """True when ``f + A`` vanishes (single integrators): drift terms can be skipped."""
        return self.nonlinearity is None and not np.any(self.A)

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


def make_model(name: str, dim: int, A=None, amplitude: float | None = None) -> AgentModel:
    """Build a named model.

    Parameters
    ----------
    name : str
        A key of :data:`MODELS`.
    dim : int
        State dimension ``N`` (even for ``double_integrator``: positions then velocities).
    A : array_like, shape (dim, dim), optional
        Required for ``"linear"``; optional linear part for the nonlinear models.
    amplitude : float, optional
        Drift amplitude ``a`` of the nonlinear models (default 1).
    """
    if name not in MODELS:
        raise KhopInputError(
            f"unknown agent model {name!r}{closest(name, MODELS)}; valid: {', '.join(MODELS)}"
        )
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
        raise KhopInputError(f"agents.dim = {dim!r} is not a positive integer")
    if A is not None:
        A = np.asarray(A, dtype=float)
        if A.shape != (dim, dim):
            raise KhopInputError(
                f"agents.A has shape {A.shape}, expected ({dim}, {dim}) for dim = {dim}"
            )
        if not np.all(np.isfinite(A)):
            raise KhopInputError("agents.A contains NaN or infinity")
    zero = np.zeros((dim, dim))
    if amplitude is not None and name not in ("sinusoidal", "saturated"):
        raise KhopInputError(
            f"agents.amplitude is set for model {name!r}; it is the drift amplitude of "
            "'sinusoidal' and 'saturated'"
        )
    if name == "single_integrator":
        if A is not None and np.any(A):
            raise KhopInputError("agents.A is set for a single_integrator; use model = 'linear'")
        return AgentModel(name, zero)
    if name == "double_integrator":
        if dim % 2:
            raise KhopInputError(
                f"agents.dim = {dim} is odd; a double integrator has positions then velocities"
            )
        half = dim // 2
        a = zero.copy()
        a[:half, half:] = np.eye(half)
        if A is not None and not np.array_equal(A, a):
            raise KhopInputError(
                "agents.A is set for a double_integrator, whose A is fixed; use model = 'linear'"
            )
        return AgentModel(name, a)
    if name == "linear":
        if A is None:
            raise KhopInputError("agents.A is required for model = 'linear'")
        return AgentModel(name, A)
    amp = 1.0 if amplitude is None else float(amplitude)
    if not np.isfinite(amp):
        raise KhopInputError("agents.amplitude is NaN or infinity")
    kind = "sin" if name == "sinusoidal" else "tanh"
    return AgentModel(name, zero if A is None else A, kind, amp)


def apply_rows(B: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``B v_p`` for every row ``v_p`` of ``v``, summed over ``k`` in ascending order.

    The same floats as ``v @ B.T`` up to rounding, but each row's rounding
    is fixed, whatever the number of rows.

    Parameters
    ----------
    B : ndarray, shape (N, N)
    v : ndarray, shape (m, N)

    Returns
    -------
    ndarray, shape (m, N)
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
