"""Every key a khop JSON document can hold is described in docs/results.md.

The keys come from the contracts' own JSON Schemas (every property of every
object they define), so a field added to a contract without a line in the
docs fails here.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from khop.results.contracts import summary_schema
from khop.studies.contracts import compare_schema, verified_schema

DOCS = Path(__file__).resolve().parents[1] / "docs" / "results.md"


def schema_keys(schema: dict) -> set[str]:
    """Every property name of every object in a JSON Schema (``$defs`` included)."""
    keys: set[str] = set()

    def walk(node):
        if isinstance(node, dict):
            for name, sub in node.get("properties", {}).items():
                keys.add(name)
                walk(sub)
            for key, sub in node.items():
                if key != "properties":
                    walk(sub)
        elif isinstance(node, list):
            for sub in node:
                walk(sub)

    walk(schema)
    return keys


def documented(text: str) -> set[str]:
    """Every name written as code in the docs: `` `name` ``, or listed in `` `{a, b, c}` ``."""
    names = set(re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", text))
    for listed in re.findall(r"`\{([^`}]*)\}`", text):
        names.update(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", listed))
    return names


@pytest.mark.parametrize(
    "schema", [summary_schema, compare_schema, verified_schema], ids=lambda f: f.__name__
)
def test_every_key_is_documented(schema):
    missing = schema_keys(schema()) - documented(DOCS.read_text())
    assert not missing, f"keys not described in docs/results.md: {sorted(missing)}"


def test_the_check_sees_a_missing_key():
    # The oracle can fail: a schema with a key the docs never name.
    fake = {"properties": {"scenario": {}, "no_such_key_anywhere": {"properties": {"dt": {}}}}}
    assert schema_keys(fake) == {"scenario", "no_such_key_anywhere", "dt"}
    assert "no_such_key_anywhere" not in documented(DOCS.read_text())
