"""What a plan read from a file must satisfy before an agent runs on it.

A plan file's arrays are only bytes until checked: an index beyond the
team, a neighbour that is the agent itself, a matrix of the wrong shape or
integers where floats belong would fail mid-run, or worse, run.
:func:`check_plan` refuses such a plan with one line (a ``ValueError``,
which :func:`khop.engines.deploy.plan_file.decode_plan` reports as an
invalid plan).
"""

from __future__ import annotations

import os
import stat

import numpy as np

from khop.errors import KhopInputError

__all__ = ["check_plan", "check_private"]

#: Agent indices travel as uint32 in the wire's header.
MAX_AGENTS = 2**32


def _shape(name: str, array: np.ndarray, shape: tuple, kind: str = "f") -> None:
    if array.dtype.kind != kind:
        want = "floats" if kind == "f" else "integers"
        raise ValueError(f"{name} holds {array.dtype} values, not {want}")
    if array.shape != shape:
        raise ValueError(f"{name} has shape {array.shape}, expected {shape}")


def check_plan(plan) -> None:
    """Refuse a plan whose sizes, indices or shapes do not fit together.

    Raises
    ------
    ValueError
        Naming the first field that does not fit.
    """
    n, N, m = plan.n, plan.dim, plan.input_dim
    if not 1 <= n < MAX_AGENTS or not 0 <= plan.index < n:
        raise ValueError(f"agent index {plan.index} of a team of {n}")
    if not 1 <= N or not 1 <= m <= N:
        raise ValueError(f"dimensions N = {N}, m = {m} (1 <= m <= N)")
    if not plan.dt > 0 or plan.steps_total < 1:
        raise ValueError(f"dt = {plan.dt}, steps_total = {plan.steps_total}")
    at = plan.record_at
    if at.ndim != 1 or at.size < 1 or at.min() < 0 or at.max() > plan.steps_total:
        raise ValueError(f"record_at lies outside steps 0..{plan.steps_total}")
    nb = plan.neighbours
    if nb.ndim != 1 or np.any(nb < 0) or np.any(nb >= n) or np.any(nb == plan.index):
        raise ValueError(f"neighbours {nb.tolist()[:8]} are not other agents of 0..{n - 1}")
    if np.any(np.diff(nb) <= 0):
        raise ValueError("neighbours are not ascending")
    eta = len(plan.observer.targets)
    if np.any(plan.observer.targets < 0) or np.any(plan.observer.targets >= n):
        raise ValueError("a target is not an agent of the team")
    _shape("G", plan.observer.G, (N, N))
    for name in ("omega", "theta", "pi"):
        _shape(name, getattr(plan.observer, name), (eta, 1))
    for k, model in enumerate((plan.model, *plan.target_models)):
        where = "its model" if k == 0 else f"target {k - 1}'s model"
        _shape(f"{where}'s A", model.A, (N, N))
        if model.B is not None:
            _shape(f"{where}'s B", model.B, (N, m))
    _shape("x0", plan.x0, (N,))
    _shape("xhat0", plan.xhat0, (eta, N))
    _shape("uhat0", plan.uhat0, (eta, m))
    _shape("bias", plan.law.bias, (N,))
    _shape("K_i", plan.law.gains.feedback, (m, N))
    _shape("D_i", plan.law.gains.damping, (m, N))


def check_private(path) -> None:
    """Refuse a plan file that others may read: it holds its plan set's secret key (as ssh
    refuses a private key readable by others).

    Raises
    ------
    KhopInputError
        Naming the file's mode and the fix.
    """
    if os.name != "posix":
        return
    mode = stat.S_IMODE(os.stat(path).st_mode)
    if mode & 0o077:
        raise KhopInputError(
            f"plan {path} is readable by others (mode {mode:04o}) and holds its plan set's "
            f"secret key; chmod 600 {path}"
        )
