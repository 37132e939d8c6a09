"""Each agent's feedback matrices ``K_i, D_i`` (``m x N``): the law through its own ``B_i``.

A task-graph law is written in state-derivative coordinates, ``w_i = K e_i -
K_d x_i`` with ``K, K_d`` of shape ``N x N`` (:mod:`khop.control.controllers`).
An agent pushes ``B_i u_i`` into its state, so it applies ``u_i = K_i e_i -
D_i x_i`` with

    ``K_i = B_i^+ K``,  ``D_i = B_i^+ K_d``,

``B_i^+ = (B_i^T B_i)^{-1} B_i^T`` the pseudo-inverse (``B_i`` has full column
rank).  Then ``B_i u_i = w_i`` exactly when ``K`` and ``K_d`` map into the range
of ``B_i`` (``B_i B_i^+ K = K``), which :func:`realised_gains` checks: a double
integrator pushed through its velocity, ``B_i = [0; I / m_i]``, realises the
second-order law ``K = [[0, 0], [k_p I, k_v I]]`` as ``K_i = m_i [k_p I, k_v
I]``, and cannot realise ``K = k I``, which would move its positions.  Without
an input matrix (``B_i = I``) ``K_i = K``, the paper's law, floats unchanged.

A generic linear-feedback controller (``type = "linear"``) gives ``K_i, D_i``
per group directly.  Either way every agent's input is computed row by row in
a fixed order (:class:`~khop.control.task_terms.FeedbackGains`), never through
BLAS, so one agent's input is the same floats alone as among all.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from khop.control.task_terms import FeedbackGains
from khop.control.team import by_rows, group_rows
from khop.errors import KhopInputError
from khop.scenario.team_checks import REST, check_group_names

__all__ = ["RANGE_RTOL", "TeamGains", "group_matrices", "realised_gains"]

#: ``B B^+ K`` must equal ``K`` to this relative tolerance (of ``||K||``).
RANGE_RTOL = 1e-9


@dataclass(frozen=True, slots=True, eq=False)
class TeamGains:
    """``u_i = K_i e_i - D_i x_i`` for every agent, one :class:`FeedbackGains` per group.

    Attributes
    ----------
    groups : tuple of FeedbackGains
        ``K_g, D_g``, shape (m, N) each.
    group : ndarray of int, shape (n,)
        Agent ``i`` applies ``groups[group[i]]``.
    """

    groups: tuple[FeedbackGains, ...]
    group: np.ndarray
    _parts: tuple = field(init=False, repr=False)  # (gains, the agents applying them)

    def __post_init__(self):
        rows = group_rows(np.asarray(self.group), len(self.groups))
        object.__setattr__(self, "_parts", tuple(zip(self.groups, rows, strict=True)))

    @property
    def input_dim(self) -> int:
        """``m``, the rows of every ``K_i``."""
        return self.groups[0].feedback.shape[0]

    def of(self, i: int) -> FeedbackGains:
        """Agent ``i``'s gains (what :func:`~khop.control.task_terms.agent_input` takes)."""
        return self.groups[int(self.group[i])]

    def __call__(self, e: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``e_i K_i^T - x_i D_i^T`` for every agent ``i``, shape (n, m).

        One group: its gains on all rows at once, the floats of a team-free law.
        """
        if len(self.groups) == 1:
            return self.groups[0](e, x)
        return by_rows(self._parts, self.input_dim, lambda gains, e, x: gains(e, x), e, x)

    def norms(self) -> tuple[np.ndarray, np.ndarray]:
        """``||K_i||_2`` and ``||D_i||_2`` per agent, shape (n,) each."""
        k = np.array([np.linalg.norm(g.feedback, 2) for g in self.groups])
        d = np.array([np.linalg.norm(g.damping, 2) for g in self.groups])
        return k[self.group], d[self.group]


def realised_gains(team, feedback: np.ndarray, damping: np.ndarray) -> TeamGains:
    """``K_i = B_i^+ K``, ``D_i = B_i^+ K_d`` for every group of ``team``.

    Parameters
    ----------
    team : khop.control.team.Team
    feedback, damping : ndarray, shape (N, N)
        The law in state-derivative coordinates.

    Raises
    ------
    KhopInputError
        When ``K`` or ``K_d`` reaches outside some group's ``range(B)``.
    """
    groups = []
    for name, model in zip(team.names, team.models, strict=True):
        if model.B is None:
            groups.append(FeedbackGains(feedback, damping))
            continue
        pinv = np.linalg.pinv(model.B)
        realised = []
        for what, law in (("feedback", feedback), ("damping", damping)):
            K_i = pinv @ law
            miss = np.linalg.norm(model.B @ K_i - law)
            if miss > RANGE_RTOL * max(np.linalg.norm(law), 1e-300):
                raise KhopInputError(
                    f"[controller] the law's {what} acts on state components that group "
                    f"{name!r}'s B does not reach (||B B^+ K - K|| = {miss:.3g}); a double "
                    "integrator pushed through its velocity needs a second-order law, "
                    "gain = {position = ..., velocity = ...}, or give type = 'linear' with "
                    "feedback per group"
                )
            realised.append(K_i)
        groups.append(FeedbackGains(realised[0], realised[1]))
    return TeamGains(tuple(groups), team.group)


def group_matrices(where: str, spec, team, shape: tuple[int, int], *, required: bool):
    """One ``m x N`` matrix per group from a matrix for all, or a table ``{group = matrix}``.

    Returns
    -------
    list of ndarray, shape (m, N) each (zeros for a group the table omits
    when not ``required``).
    """
    names = team.names
    if spec is None:
        if required:
            raise KhopInputError(f"[controller] {where} is required for type = 'linear'")
        return [np.zeros(shape) for _ in names]
    if isinstance(spec, Mapping):
        check_group_names(where, spec, names)
        missing = [name for name in names if name not in spec]
        if missing and required:
            rest = " (the agents in no [[agents.group]])" if missing[0] == REST else ""
            raise KhopInputError(
                f"[controller] {where} gives no matrix for group {missing[0]!r}{rest}"
            )
        return [
            _matrix(f"{where}.{name}", spec[name], shape) if name in spec else np.zeros(shape)
            for name in names
        ]
    return [_matrix(where, spec, shape)] * len(names)


def _matrix(where: str, value, shape: tuple[int, int]) -> np.ndarray:
    try:
        matrix = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise KhopInputError(f"[controller] {where} is not a numeric matrix") from None
    if matrix.shape != shape:
        raise KhopInputError(
            f"[controller] {where} has shape {matrix.shape}, expected {shape} (m x N)"
        )
    if not np.all(np.isfinite(matrix)):
        raise KhopInputError(f"[controller] {where} contains NaN or infinity")
    return matrix
