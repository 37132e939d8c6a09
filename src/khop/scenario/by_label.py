"""Per-agent rows given by label: ``x0 = { a = [1, 2], b = [3, 4] }``.

A scenario may give ``[agents] x0`` and ``[controller] offsets`` one row per
agent in the order of the agents (``nodes``, else first appearance in
``edges``), or as a table from each agent's label to its row.  The table
form cannot be read before the graph's labels are known, so :func:`split`
takes it out of the scenario's dict before the schema reads the rest, and
:func:`resolve` turns it into the rows, in agent order, once they are.

The keywords of the generated forms (``uniform`` for ``x0``, ``shape``,
``spacing`` and ``seed`` for ``offsets``) stay keywords: a table holding any
of them is the generated form, never labels.  TOML keys are text, so an
integer agent ``1`` is given as ``"1" = [...]`` (or ``1 = [...]``, which TOML
reads as the key ``"1"``): a key names the agent whose label, written as
text, it is.  Like the rest of the scenario layer this imports no numerics.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import msgspec

from khop.errors import KhopInputError, closest, listed
from khop.scenario.schema import OffsetsSpec, ScenarioSpec, Uniform

__all__ = ["resolve", "split"]

#: The per-agent fields that take a table by label: (table, key) -> the generated form.
BY_LABEL = {("agents", "x0"): Uniform, ("controller", "offsets"): OffsetsSpec}


def _keywords(kind) -> tuple[str, ...]:
    return tuple(f.encode_name for f in msgspec.structs.fields(kind))


def split(data: dict) -> tuple[dict, dict]:
    """Take the tables by label out of a scenario's dict.

    Parameters
    ----------
    data : dict
        The scenario as nested dicts (the TOML's structure); not changed.

    Returns
    -------
    rest : dict
        ``data`` without the tables by label, for the schema.
    by_label : dict
        ``(table, key) -> {label text: row}`` for each one taken out.

    Raises
    ------
    KhopInputError
        For a table that mixes a keyword of the generated form with labels.
    """
    found = {}
    for (table, key), kind in BY_LABEL.items():
        value = data.get(table, {}).get(key) if isinstance(data.get(table), Mapping) else None
        if not isinstance(value, Mapping) or not value:
            continue
        keywords = [name for name in _keywords(kind) if name in value]
        if keywords and len(keywords) < len(value):
            others = [name for name in value if name not in keywords]
            raise KhopInputError(
                f"[{table}] {key} mixes {keywords[0]!r}, a keyword of the generated form, with "
                f"agent labels ({', '.join(map(repr, others[:3]))}); give either "
                f"{_generated(table, key)} or one row per label"
            )
        if not keywords:
            found[(table, key)] = dict(value)
    if not found:
        return data, {}
    rest = dict(data)
    for table, key in found:
        rest[table] = {name: value for name, value in data[table].items() if name != key}
    return rest, found


def _generated(table: str, key: str) -> str:
    return "x0 = { uniform = [lo, hi] }" if key == "x0" else "offsets = { shape = ... }"


def resolve(spec: ScenarioSpec, by_label: dict) -> ScenarioSpec:
    """``spec`` with each table by label turned into rows in agent order.

    Parameters
    ----------
    spec : ScenarioSpec
        Read by the schema, its network's labels known (edges read).
    by_label : dict
        From :func:`split`.

    Raises
    ------
    KhopInputError
        One line for a label that is no agent, an agent left out, or a row that
        is not a list of numbers.
    """
    for (table, key), rows_of in by_label.items():
        where = f"[{table}] {key}"
        gen = spec.network.generator
        if gen is not None and gen.component == "largest":
            raise KhopInputError(
                f"{where} is given by label, but with generator component = 'largest' the "
                "agents are renumbered once the graph is generated; give "
                f"{_generated(table, key)}"
            )
        labels = spec.network.labels
        index: dict[str, Any] = {}
        for lab in labels:
            index.setdefault(str(lab), lab)  # two labels alike as text are refused later
        unknown = [name for name in rows_of if name not in index]
        if unknown:
            hint = closest(unknown[0], [*index, *_keywords(BY_LABEL[table, key])])
            raise KhopInputError(
                f"{where} names {unknown[0]!r}, which is not an agent of [network]{hint}; "
                f"agents: {listed(labels)}"
            )
        missing = [lab for lab in labels if str(lab) not in rows_of]
        if missing:
            raise KhopInputError(
                f"{where} gives no row for agent{'s' if len(missing) > 1 else ''} "
                f"{listed(missing)}; give one per agent (or {_generated(table, key)})"
            )
        rows = tuple(_row(f"{where}.{lab}", rows_of[str(lab)]) for lab in labels)
        part = msgspec.structs.replace(getattr(spec, table), **{key: rows})
        spec = msgspec.structs.replace(spec, **{table: part})
    return spec


def _row(where: str, value) -> tuple[float, ...]:
    numbers = isinstance(value, list) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
    )
    if not numbers or not value:
        raise KhopInputError(f"{where} = {value!r} is not a list of numbers (one row)")
    return tuple(float(v) for v in value)
