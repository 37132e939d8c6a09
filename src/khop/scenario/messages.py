"""The scenario schema's messages: unknown keys, non-finite values and type errors in
khop's words (``[network] k = 2.5 is not an integer (the hop radius, an integer >= 2)``).

Each message names the table and key (:func:`_where`), the value, and what is
valid, taken from the field's description in :mod:`khop.scenario.schema`.  Like the
schema, it imports no numerics.
"""

from __future__ import annotations

import math
import re
import types
import typing
from collections.abc import Mapping
from typing import Annotated, Any

import msgspec
from msgspec import Meta, Struct

from khop.errors import KhopInputError, closest
from khop.scenario.schema import TABLES, ScenarioSpec

__all__ = ["check_finite", "check_keys", "check_shape", "validation_message"]


def _where(tokens: list) -> str:
    """Where a value sits, as messages name it: ``seed``, ``[network] k``, ``[agents] x0[0][1]``.

    ``None`` tokens stand for "some value of a table" (msgspec's ``[...]``).
    """
    if not tokens:
        return "the scenario"
    head, rest = tokens[0], tokens[1:]
    where = f"[{head}]" if head in TABLES else str(head)
    for i, token in enumerate(rest):
        if isinstance(token, str):
            where += f" {token}" if i == 0 and head in TABLES else f".{token}"
        else:
            where += f"[{'...' if token is None else token}]"
    return where


def check_finite(obj, tokens: list) -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise KhopInputError(f"{_where(tokens)} is {obj}; NaN and infinity are not allowed")
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            check_finite(v, tokens + [k])
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            check_finite(v, tokens + [i])


def _options(kind) -> tuple:
    """The alternatives of a field's type, through ``Annotated`` and unions."""
    origin = typing.get_origin(kind)
    if origin is Annotated:
        return _options(typing.get_args(kind)[0])
    if origin in (typing.Union, types.UnionType):
        return tuple(o for arg in typing.get_args(kind) for o in _options(arg))
    return (kind,)


def _struct_fields(kind) -> dict[str, Any] | None:
    """Field name -> annotation of the struct among ``kind``'s alternatives, if any."""
    for option in _options(kind):
        if isinstance(option, type) and issubclass(option, Struct):
            return {f.name: f.type for f in msgspec.structs.fields(option)}
    return None


def check_keys(data: Mapping, kind, tokens: list) -> None:
    """Refuse unknown keys with the closest valid name, table by table."""
    fields = _struct_fields(kind)
    if fields is None:
        return
    for key, value in data.items():
        if key not in fields:
            table = f"{_where(tokens)} " if tokens else ""
            raise KhopInputError(
                f"unknown key {table}{key!r}{closest(key, fields)}; valid keys: "
                f"{', '.join(sorted(fields))}"
            )
        if isinstance(value, Mapping):
            check_keys(value, fields[key], tokens + [key])


_TYPE_WORDS = {
    "int": "an integer",
    "float": "a number",
    "str": "a string",
    "bool": "true or false",
    "array": "a list",
    "object": "a table",
    "null": "nothing",
}
# msgspec's messages (``Expected `int`, got `str` - at `$.network.k```) have a
# fixed form; anything else is passed on as it is.
_EXPECTED = re.compile(r"^Expected `(?P<want>[^`]+)`(?P<rest>[^,]*)(?:, got `(?P<got>[^`]+)`)?$")
_LENGTH = re.compile(r"^Expected `array` of length (?P<n>\d+), got (?P<got>\d+)$")
_MISSING = re.compile(r"^Object missing required field `(?P<field>[^`]+)`$")


def _words(types: str) -> str:
    parts = list(dict.fromkeys(_TYPE_WORDS.get(t.strip(), t.strip()) for t in types.split("|")))
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " or " + parts[-1]


def _path_tokens(path: str) -> list:
    """``$.agents.x0[0][1]`` -> ``["agents", "x0", 0, 1]``; ``[...]`` -> ``None``."""
    return [
        name if name else (int(index) if index.isdigit() else None)
        for name, index in re.findall(r"\.([^.\[]+)|\[([^\]]*)\]", path)
    ]


def _at(data, tokens: list):
    for token in tokens:
        try:
            data = data[token]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def _description(tokens: list) -> str | None:
    """The schema's description of the field at ``tokens`` (None inside lists)."""
    kind: Any = ScenarioSpec
    for token in tokens:
        fields = _struct_fields(kind)
        if not isinstance(token, str) or fields is None or token not in fields:
            return None
        kind = fields[token]
    for meta in typing.get_args(kind)[1:] if typing.get_origin(kind) is Annotated else ():
        if isinstance(meta, Meta) and meta.description:
            return meta.description
    return None


def validation_message(exc: msgspec.ValidationError, data: Mapping) -> str:
    """msgspec's message in khop's words: the table and key, the value, what is valid."""
    text, _, path = str(exc).partition(" - at `")
    tokens = _path_tokens(path.rstrip("`").removeprefix("$"))
    where, value = _where(tokens), _at(data, tokens)
    if None in tokens:  # a value somewhere in a {label = value} table
        tokens = tokens[: tokens.index(None)]
        m = _EXPECTED.match(text)
        want = _words(m["want"]) if m else "valid"
        message = f"{_where(tokens)} has an entry that is not {want}"
    elif m := _MISSING.match(text):
        tokens = tokens + [m["field"]]
        message = f"{_where(tokens)} is missing"
    elif m := _LENGTH.match(text):
        message = f"{where} = {value!r} has {m['got']} entries, expected {m['n']}"
    elif (m := _EXPECTED.match(text)) and m["got"] is None and m["rest"].strip():
        message = f"{where} = {value!r} must be {m['rest'].strip()}"
    elif m:
        message = f"{where} = {value!r} is not {_words(m['want'])}"
    else:
        message = f"{where}: {text}"
    about = _description(tokens)
    return f"{message} ({about})" if about else message


def check_shape(rows, shape: tuple[int, int], where: str, what: str) -> None:
    """A matrix given as rows: ``shape`` (rows, columns), or one line saying what was meant."""
    got_rows = len(rows)
    widths = {len(r) for r in rows}
    if len(widths) > 1:
        raise KhopInputError(f"{where} is ragged (rows of {sorted(widths)} numbers): {what}")
    got = (got_rows, widths.pop() if widths else 0)
    if got != shape:
        raise KhopInputError(f"{where} has shape {got}, expected {shape}: {what}")
