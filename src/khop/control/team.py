"""A team of agents, each with its own model: ``x_i' = f_i(x_i) + A_i x_i + B_i u_i``.

Agents are grouped by model: :class:`Team` holds the distinct models and
each agent's group.  Every agent has the same state dimension ``N`` and the
same input dimension ``m <= N`` (the observers' estimates of different
agents share one layout).  A homogeneous team, the paper's case, has one
group; every computation then takes that model's path unchanged, so its
floats are the ones of a team-free code.

Row views
---------
The observers hold one estimate per pair ``(i, l)``, propagated through the
*target's* model, and the plants one state per agent, through the agent's.
:meth:`Team.rows` gives the models of a sequence of rows (the pairs'
targets, the agents, one agent's pairs) as a :class:`RowModels`, which
computes each group's rows with that group's model.  Every row's floats
depend on that row and its model alone (:func:`khop.control.dynamics.apply_rows`),
so a per-agent update and the vectorised one agree bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from khop.control.dynamics import AgentModel
from khop.errors import KhopInputError

__all__ = ["RowModels", "Team", "by_rows", "group_rows"]


def by_rows(parts, width: int, apply, *arrays: np.ndarray) -> np.ndarray:
    """``apply(key, *those rows of arrays)`` for each ``(key, rows)`` of ``parts``, assembled.

    The one way a team's per-group computations (models, gains) are laid
    back into one array: each row's floats come from its own group's
    ``apply`` alone.

    Returns
    -------
    ndarray, shape (len(arrays[0]), width)
    """
    out = np.empty((len(arrays[0]), width))
    for key, rows in parts:
        if rows.size:
            out[rows] = apply(key, *(np.take(a, rows, axis=0) for a in arrays))
    return out


def group_rows(owned: np.ndarray, groups: int) -> tuple[np.ndarray, ...]:
    """The rows of each group ``0..groups-1``, ascending, from each row's group ``owned``."""
    return tuple(np.flatnonzero(owned == g) for g in range(groups))


@dataclass(frozen=True, slots=True, eq=False)
class RowModels:
    """The models of a set of rows, grouped: what a vectorised step applies.

    Attributes
    ----------
    parts : tuple of (AgentModel, ndarray of int or None)
        Each model with the rows it owns; ``None`` for all rows (one model).
    """

    parts: tuple[tuple[AgentModel, np.ndarray | None], ...]

    @property
    def is_zero(self) -> bool:
        """True when every row's ``f + A`` vanishes."""
        return all(model.is_zero for model, _ in self.parts)

    @property
    def identity_input(self) -> bool:
        """True when every row's ``B`` is the identity (no input matrix)."""
        return all(model.B is None for model, _ in self.parts)

    @property
    def single(self) -> AgentModel | None:
        """The one model of every row, or None when rows differ."""
        return self.parts[0][0] if len(self.parts) == 1 and self.parts[0][1] is None else None

    def _per_rows(self, method: str, width: int, *arrays: np.ndarray) -> np.ndarray:
        """``getattr(model, method)(*rows)`` for each group's rows, assembled, (rows, width)."""
        one = self.single
        if one is not None:
            return getattr(one, method)(*arrays)
        return by_rows(
            self.parts, width, lambda model, *rows: getattr(model, method)(*rows), *arrays
        )

    def drift(self, x: np.ndarray) -> np.ndarray:
        """``f_r(x_r) + A_r x_r`` for every row ``r``, shape (rows, N)."""
        return self._per_rows("drift", x.shape[1], x)

    def input(self, u: np.ndarray, dim: int) -> np.ndarray:
        """``B_r u_r`` for every row, shape (rows, dim); ``u`` itself when every ``B = I``."""
        if self.identity_input:
            return u
        return self._per_rows("input", dim, u)

    def rate(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``f_r(x_r) + A_r x_r + B_r u_r`` for every row, shape (rows, N): a plant's rate,
        and the explicit part of an estimate's (:func:`khop.stepping.methods.implicit_step`)."""
        return self._per_rows("rate", x.shape[1], x, u)


@dataclass(frozen=True, slots=True, eq=False)
class Team:
    """The agents' models: distinct models and each agent's group.

    Attributes
    ----------
    models : tuple of AgentModel
        One per group, all with the same ``dim`` and ``input_dim``.
    group : ndarray of int, shape (n,)
        Agent ``i``'s model is ``models[group[i]]``.
    names : tuple of str
        The groups' names (``"all"`` for a homogeneous team).
    """

    models: tuple[AgentModel, ...]
    group: np.ndarray
    names: tuple[str, ...] = ("all",)
    _agents: RowModels = field(init=False, repr=False)

    def __post_init__(self):
        dims = {(m.dim, m.input_dim) for m in self.models}
        if len(dims) != 1:
            listed = ", ".join(
                f"{name!r} N = {m.dim}, m = {m.input_dim}"
                for name, m in zip(self.names, self.models, strict=True)
            )
            raise KhopInputError(
                f"[agents] groups differ in dimensions ({listed}); every agent needs the "
                "same N (state) and m (input)"
            )
        group = np.asarray(self.group, dtype=np.int64)
        group.setflags(write=False)
        object.__setattr__(self, "group", group)
        object.__setattr__(self, "_agents", self.rows(np.arange(len(group))))

    @classmethod
    def homogeneous(cls, model: AgentModel, n: int) -> Team:
        """Every one of ``n`` agents with ``model``: the paper's team."""
        return cls((model,), np.zeros(n, dtype=np.int64))

    @classmethod
    def of(cls, models: Sequence[AgentModel], names: Sequence[str] | None = None) -> Team:
        """A team from one model per agent, grouped by identity of the model objects."""
        distinct: dict[int, int] = {}
        kept: list[AgentModel] = []
        group = np.empty(len(models), dtype=np.int64)
        for i, model in enumerate(models):
            if id(model) not in distinct:
                distinct[id(model)] = len(kept)
                kept.append(model)
            group[i] = distinct[id(model)]
        if names is None:
            names = tuple(model.name for model in kept) if len(kept) > 1 else ("all",)
            if len(set(names)) < len(names):
                names = tuple(f"group {g}" for g in range(len(kept)))
        return cls(tuple(kept), group, tuple(names))

    @property
    def n(self) -> int:
        """Number of agents."""
        return len(self.group)

    @property
    def dim(self) -> int:
        """State dimension ``N``, the same for every agent."""
        return self.models[0].dim

    @property
    def input_dim(self) -> int:
        """Input dimension ``m``, the same for every agent."""
        return self.models[0].input_dim

    @property
    def is_homogeneous(self) -> bool:
        """One model for every agent."""
        return len(self.models) == 1

    @property
    def model(self) -> AgentModel:
        """The model of a homogeneous team.

        Raises
        ------
        KhopInputError
            For a team of several models (use :meth:`model_of`).
        """
        if not self.is_homogeneous:
            raise KhopInputError(
                f"this team has {len(self.models)} models ({', '.join(self.names)}); "
                "ask for one agent's with model_of(i)"
            )
        return self.models[0]

    @property
    def name(self) -> str:
        """The model's name, or ``"mixed: a, b, c"`` with the groups' models."""
        if self.is_homogeneous:
            return self.models[0].name
        return "mixed: " + ", ".join(
            f"{name} {m.name}" for name, m in zip(self.names, self.models, strict=True)
        )

    @property
    def positions(self) -> int:
        """Position components: ``N / 2`` when every model is second order (``x = [p, v]``,
        :attr:`~khop.control.dynamics.AgentModel.second_order`), else ``N``."""
        return min(m.positions for m in self.models)

    @property
    def has_input_matrix(self) -> bool:
        """Some agent has a ``B`` other than the identity."""
        return any(m.B is not None for m in self.models)

    @property
    def agents(self) -> RowModels:
        """The models of the agents' rows, in agent order (the plants)."""
        return self._agents

    def model_of(self, i: int) -> AgentModel:
        """Agent ``i``'s model."""
        return self.models[int(self.group[i])]

    def members(self, g: int) -> np.ndarray:
        """The agents of group ``g``, ascending."""
        return np.flatnonzero(self.group == g)

    def per_agent(self, value) -> np.ndarray:
        """``value(model)`` for every agent, shape (n,) (e.g. ``lambda m: m.lipschitz``)."""
        return np.array([value(m) for m in self.models], dtype=float)[self.group]

    def rows(self, owner: np.ndarray) -> RowModels:
        """The models of rows owned by agents ``owner`` (shape (rows,)): a :class:`RowModels`."""
        if self.is_homogeneous:
            return RowModels(((self.models[0], None),))
        rows = group_rows(self.group[np.asarray(owner, dtype=np.int64)], len(self.models))
        return RowModels(tuple(zip(self.models, rows, strict=True)))
