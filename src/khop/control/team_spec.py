"""The team a scenario's ``[agents]`` table describes: its groups' models, agent by agent."""

from __future__ import annotations

import numpy as np

from khop.control.dynamics import AgentModel, make_model
from khop.control.team import Team
from khop.errors import KhopInputError
from khop.scenario.schema import AgentsSpec
from khop.scenario.team_checks import REST, group_names

__all__ = ["team_from_spec"]


def _model(name: str, dim: int, A, amplitude, B, where: str) -> AgentModel:
    try:
        return make_model(
            name,
            dim,
            A=None if A is None else np.asarray(A, dtype=float),
            amplitude=amplitude,
            B=B,
        )
    except KhopInputError as exc:
        # The model's checks name the top-level table; a group's key is the group's.
        message, top = str(exc), "[agents] "
        if where == top.strip():
            raise
        if message.startswith(top):
            raise KhopInputError(f"{where} {message[len(top):]}") from None
        raise KhopInputError(f"{where}: {message}") from None


def team_from_spec(agents: AgentsSpec, labels) -> Team:
    """Every agent's model: its group's, else the top level's.

    A group's missing key takes the top level's (its ``A`` only when the
    group keeps the top-level model, since an ``A`` belongs to a model).

    Parameters
    ----------
    agents : AgentsSpec
    labels : sequence
        The agents in order.

    Raises
    ------
    KhopInputError
        An agent in no group without a top-level model, an agent the graph
        does not have, or a model its own checks refuse (naming the group).
    """
    dim = agents.dim
    n = len(labels)
    if not agents.group:
        model = _model(agents.model_name, dim, agents.A, agents.amplitude, agents.B, "[agents]")
        return Team.homogeneous(model, n)
    index = {lab: i for i, lab in enumerate(labels)}
    text = {str(lab): i for i, lab in enumerate(labels)}
    group = np.full(n, -1, dtype=np.int64)
    models, names = [], list(group_names(agents))
    for g, (name, spec) in enumerate(zip(names, agents.group, strict=True)):
        own = spec.model is not None
        models.append(
            _model(
                spec.model if own else agents.model_name,
                dim,
                spec.A if spec.A is not None or own else agents.A,
                spec.amplitude if spec.amplitude is not None or own else agents.amplitude,
                spec.B if spec.B is not None else agents.B,
                f"[[agents.group]] {name!r}",
            )
        )
        for lab in spec.agents:
            i = index.get(lab, text.get(str(lab)))
            if i is None:
                raise KhopInputError(
                    f"[[agents.group]] {name!r}: {lab!r} is not an agent of the graph"
                )
            if group[i] >= 0:
                raise KhopInputError(
                    f"agent {labels[i]!r} is in two groups, {names[group[i]]!r} and {name!r}; "
                    "an agent has one model"
                )
            group[i] = g
    rest = np.flatnonzero(group < 0)
    if rest.size:
        if agents.model is None:
            raise KhopInputError(
                f"agent {labels[rest[0]]!r} is in no [[agents.group]] and [agents] gives no "
                "model for the rest; add it to a group or set [agents] model"
            )
        models.append(
            _model(agents.model, dim, agents.A, agents.amplitude, agents.B, "[agents]")
        )
        names.append(REST)
        group[rest] = len(models) - 1
    return Team(tuple(models), group, tuple(names))
