"""The base of khop's JSON contracts: typed, frozen structs that read as dicts.

A contract is a frozen ``msgspec`` struct whose fields carry their
description (:func:`described`), so that one definition gives the typed
object, its JSON (fields in their order) and its JSON Schema
(:func:`contract_schema`).  :class:`Contract` keeps the dict reading of the
earlier untyped results working.  The contracts are in
:mod:`khop.results.contracts` and :mod:`khop.studies.contracts`; like them,
this module imports msgspec only.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import msgspec
from msgspec import UNSET, Meta, Struct, UnsetType

__all__ = [
    "SCHEMA_DIALECT",
    "Contract",
    "Distribution",
    "Label",
    "Seconds",
    "contract_schema",
    "described",
    "from_plain",
    "maybe",
    "plain",
]

#: The JSON Schema dialect of the emitted schemas.
SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: An agent's label, as in the scenario.
Label = int | str
#: A time in seconds (the name says the unit in the field's type).
Seconds = float


def described(kind, text: str):
    """``kind`` with its description, for the schema."""
    return Annotated[kind, Meta(description=text)]


def maybe(kind, text: str):
    """A key that only some documents have (default ``UNSET``: absent from the JSON)."""
    return Annotated[kind | UnsetType, Meta(description=text)]


def _numpy_scalar(obj):
    """``enc_hook``: a numpy scalar as its Python number (msgspec encodes builtins only)."""
    item = getattr(obj, "item", None)
    if item is None:
        raise NotImplementedError(f"{type(obj).__name__} is not JSON data")
    return item()


def _encoded(value) -> bytes:
    return msgspec.json.encode(value, enc_hook=_numpy_scalar)


def plain(value):
    """``value`` as plain builtins: structs as dicts, tuples as lists, NaN or infinity as None.

    Through msgspec's JSON (C code both ways): floats round-trip exactly.
    """
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return msgspec.json.decode(_encoded(value))


def from_plain(data, kind: type):
    """``data`` (JSON-like: dicts, lists, numbers, numpy scalars) as the struct ``kind``.

    Validated: a key the struct does not know, or a value of another type,
    raises ``msgspec.ValidationError``.
    """
    return msgspec.json.decode(_encoded(data), type=kind)


class Contract(Struct, frozen=True, kw_only=True):
    """Base of the JSON contracts: typed fields, and read access as a dict of builtins.

    ``c["key"]`` and ``c.get("key")`` give the value as the JSON holds it
    (lists and dicts, not tuples and structs); ``c.key`` the typed value.
    ``keys()``, ``items()``, ``in`` and iteration go over the keys the JSON
    has (a key a document lacks, such as ``T_scenario`` of a complete run,
    is absent, not null).  :meth:`to_dict` gives the whole document.
    """

    def __getitem__(self, key: str):
        value = getattr(self, key, UNSET) if key in self.__struct_fields__ else UNSET
        if value is UNSET:
            raise KeyError(key)
        return plain(value)

    def get(self, key: str, default=None):
        """``self[key]``, or ``default`` for a key this document lacks."""
        try:
            return self[key]
        except KeyError:
            return default

    def keys(self) -> list[str]:
        """The keys of the JSON document, in order."""
        return [f for f in self.__struct_fields__ if getattr(self, f) is not UNSET]

    def items(self) -> list[tuple[str, Any]]:
        """``(key, self[key])`` for every key of the JSON document."""
        return [(k, self[k]) for k in self.keys()]

    def __contains__(self, key: object) -> bool:
        return key in self.__struct_fields__ and getattr(self, key) is not UNSET

    def __iter__(self):
        return iter(self.keys())

    def to_dict(self) -> dict:
        """The document as plain builtins (dicts, lists, numbers, strings, None).

        Raises
        ------
        msgspec.ValidationError
            Naming the key, for a NaN or infinity in a key that cannot be
            null: a bug upstream, not a value to write.
        """
        text = _encoded(self)
        msgspec.json.decode(text, type=type(self))  # JSON writes NaN as null: refuse it here
        return msgspec.json.decode(text)


class Distribution(Contract, frozen=True, kw_only=True):
    """Minimum, median and maximum over agents of the finite values (all null if none)."""

    min: described(float | None, "smallest finite value")
    median: described(float | None, "median of the finite values")
    max: described(float | None, "largest finite value")


def contract_schema(kind: type, title: str) -> dict:
    """The JSON Schema of the contract ``kind``, with its dialect and title."""
    schema = msgspec.json.schema(kind)
    return {"$schema": SCHEMA_DIALECT, "title": title, **schema}
