"""Agents' models given in Python: python-control ``StateSpace`` systems or khop models.

:meth:`khop.scenario.spec.Scenario.from_graph` takes ``models`` (a mapping of
label to model, or one model per agent) and writes them as
``[[agents.group]]`` tables, so a team built in Python is the team its TOML
describes, float for float (TOML keeps a float's shortest repr, which reads
back to the same double).  Anything with ``.A`` and ``.B`` is a linear model
``x' = A x + B u``; its ``.C`` and ``.D`` are ignored, since the observers
estimate the state, not an output.  Its ``.dt`` must say continuous time:
``0`` (python-control's continuous), or ``None`` (unspecified, taken as
continuous with a warning); a discrete-time system is refused.  No numerics
are imported here: the matrices are read through ``tolist()``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

from khop.errors import KhopInputError, KhopWarning

__all__ = ["model_dim", "model_groups"]


def model_dim(models) -> int | None:
    """``N`` read off the first model's ``A`` (its number of rows), or None without one."""
    first = next(iter(models.values() if isinstance(models, Mapping) else models), None)
    A = getattr(first, "A", None)
    return None if A is None else len(A)


def model_groups(models, nodes: list, key: dict) -> list[dict[str, Any]]:
    """``[[agents.group]]`` tables, one per distinct model object, in first-use order.

    Parameters
    ----------
    models : mapping of label to model, or sequence of models (one per node)
    nodes : list
        The graph's nodes, in order.
    key : dict
        Each node -> the label the scenario stores.
    """
    if isinstance(models, Mapping):
        pairs = list(models.items())
        unknown = [lab for lab, _ in pairs if lab not in key]
        if unknown:
            raise KhopInputError(
                f"Scenario.from_graph: models names {unknown[0]!r}, which is not a node of the "
                "graph"
            )
    elif isinstance(models, Sequence) and not isinstance(models, str):
        if len(models) != len(nodes):
            raise KhopInputError(
                f"Scenario.from_graph: models lists {len(models)} models for {len(nodes)} "
                "agents; give one per node, or a mapping {label: model}"
            )
        pairs = list(zip(nodes, models, strict=True))
    else:
        raise KhopInputError(
            "Scenario.from_graph: models is a mapping {label: model} or one model per node"
        )
    groups: dict[int, dict[str, Any]] = {}
    for label, model in pairs:
        table = groups.get(id(model))
        if table is None:
            table = groups[id(model)] = {"name": f"group {len(groups) + 1}", "agents": []}
            table.update(_model_table(model, label))
        table["agents"].append(key[label])
    return list(groups.values())


def _model_table(model, label) -> dict[str, Any]:
    """A group's model keys: a khop AgentModel's own, or a state-space system's A and B."""
    if hasattr(model, "nonlinearity"):  # khop.control.dynamics.AgentModel
        table: dict[str, Any] = {"model": model.name, "A": model.A.tolist()}
        if model.nonlinearity:
            amp = model.amplitude
            table["amplitude"] = amp.tolist() if hasattr(amp, "tolist") else amp
        if model.B is not None:
            table["B"] = model.B.tolist()
        if model.name in ("single_integrator", "double_integrator"):
            del table["A"]  # fixed by the name
        return table
    if not (hasattr(model, "A") and hasattr(model, "B")):
        raise KhopInputError(
            f"Scenario.from_graph: the model of agent {label!r} ({type(model).__name__}) has no "
            "A and B; give a control.StateSpace, anything with .A and .B, or a khop model"
        )
    dt = getattr(model, "dt", 0)
    if dt is None:
        warnings.warn(
            f"the model of agent {label!r} has dt = None (unspecified); khop takes it as "
            "continuous time, x' = A x + B u",
            KhopWarning,
            stacklevel=4,
        )
    elif dt is True or dt != 0:
        raise KhopInputError(
            f"Scenario.from_graph: the model of agent {label!r} is discrete-time (dt = {dt!r}); "
            "khop's agents are continuous, x' = A x + B u: convert it (e.g. d2c) or give dt = 0"
        )
    return {"model": "linear", "A": _rows(model.A), "B": _rows(model.B)}


def _rows(matrix) -> list[list[float]]:
    rows = matrix.tolist() if hasattr(matrix, "tolist") else [list(r) for r in matrix]
    return [[float(v) for v in row] for row in rows]
