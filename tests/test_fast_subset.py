"""The quick loop's lists (tests/conftest.py) name modules and tests that exist.

A renamed test would otherwise drop out of the lists silently and slow
``make test-fast`` down, or a typo would mark nothing.
"""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import SLOW_MODULES, SLOW_TESTS

TESTS = Path(__file__).resolve().parent


def _functions(module: Path) -> set[str]:
    tree = ast.parse(module.read_text(encoding="utf-8"))
    return {
        node.name
        for node in ast.walk(tree)
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith("test")
    }


def test_every_slow_module_exists():
    missing = sorted(name for name in SLOW_MODULES if not (TESTS / name).is_file())
    assert not missing, missing


def test_every_slow_test_exists_outside_the_slow_modules():
    wrong = []
    for entry in sorted(SLOW_TESTS):
        module, _, function = entry.partition("::")
        path = TESTS / module
        if module in SLOW_MODULES or not path.is_file() or function not in _functions(path):
            wrong.append(entry)
    assert not wrong, wrong
