"""The columnar agents.csv writer writes what per-row, per-cell formatting writes, byte for byte."""

from __future__ import annotations

import csv
import enum
import io
import json
import math

import numpy as np
import pytest

from khop.results import files


class Kind(enum.IntEnum):
    ONE = 1


class Sub(float):
    def __repr__(self) -> str:
        return "Sub!"


def _per_row_reference(rows: list[dict]) -> str:
    """The writer as it was: each row's cells formatted one by one, one ``writerow`` per row."""

    def cell(value):
        if value is None:
            return ""
        if isinstance(value, (bool, dict, list, tuple)):
            return json.dumps(value, allow_nan=False)
        return value

    columns = list(rows[0]) if rows else []
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([cell(row.get(key)) for key in columns])
    return buffer.getvalue()


def _written(tmp_path, rows) -> str:
    path = files.write_rows_csv(tmp_path / "agents.csv", rows)
    return path.read_bytes().decode("utf-8")


TABLES = {
    "mixed": [
        {
            "label": 1,
            "error": 0.1 + 0.2,
            "at": None,
            "verdict": "open",
            "reason": 'converged at 2.31 s, "late", after\nthe bound',
            "rose": True,
            "bound": float("nan"),
            "sends": [{"to": 2, "floats": 4}],
            "box": (1, 2),
            "groups": {"a": 1},
            "tiny": 1e-300,
            "huge": 1e16,
        },
        {
            "label": "b,2",
            "error": float("inf"),
            "at": 0.5,
            "verdict": None,
            "reason": "",
            "rose": False,
            "bound": -0.0,
            "sends": [],
            "box": None,
            "groups": None,
            "tiny": np.float64(2.5e-7),
            "huge": np.int64(7),
        },
        # A row lacking keys: empty cells, as row.get gives None.
        {"label": 3, "error": 5},
    ],
    "awkward text": [
        {"a": s, "b": s, "c": 1}
        for s in [
            "",
            " ",
            " lead",
            'q"',
            '"',
            "tab\there",
            "cr\rhere",
            "crlf\r\n",
            "nel\x85",
            "ls\u2028",
            "\x7f",
            "\x1b[0m",
            "√ũ_3 ‖x‖ ≈ 1",
            "a,b",
            ',"',
            "x" * 1000,
        ]
    ],  # fmt: skip
    "numbers of other kinds": [
        {
            "a": np.float64(0.1),
            "b": np.int64(3),
            "c": np.float32(0.1),
            "d": Kind.ONE,
            "e": Sub(2.5),
        },
        {"a": 0.1, "b": 3, "c": True, "d": -0.0, "e": float("-inf")},
    ],  # fmt: skip
    "only nulls in a column": [{"a": None, "b": 1.5}, {"a": None, "b": 2}],
    "one column of nulls and text": [{"a": None}, {"a": ""}, {"a": "x"}, {"a": 'a,"b'}],
    "a header that needs quotes": [{"a,b": 1, 'q"': "x", "": None}],
    "booleans and nulls": [{"a": True, "b": 1}, {"a": None, "b": 2}, {"a": False, "b": 3}],
    "numbers only": [{"a": i, "b": i / 7, "c": -i * 1e-9} for i in range(50)],
    "no rows": [],
    "rows of no keys": [{}, {}],
}


@pytest.mark.parametrize("name", list(TABLES))
def test_the_columnar_writer_equals_the_per_row_one(tmp_path, name):
    rows = TABLES[name]
    assert _written(tmp_path, rows) == _per_row_reference(rows)


def test_a_large_random_table_too(tmp_path):
    rng = np.random.default_rng(3)
    kinds = [
        lambda: float(rng.normal() * 10.0 ** rng.integers(-20, 20)),
        lambda: None,
        lambda: "open" if rng.random() < 0.5 else 'a, "b"',
        lambda: bool(rng.random() < 0.5),
        lambda: int(rng.integers(-5, 5)),
        lambda: "".join(rng.choice(list('ab ,"\n\r\tũ\x85\u2028'), size=int(rng.integers(0, 6)))),
    ]
    rows = [
        {f"c{j}": kinds[(j + (i % 3 == 0) * int(rng.integers(6))) % 6]() for j in range(12)}
        for i in range(2000)
    ]
    assert _written(tmp_path, rows) == _per_row_reference(rows)


def test_nan_cells_are_written_as_the_csv_module_writes_them(tmp_path):
    text = _written(tmp_path, [{"a": float("nan"), "b": None}])
    assert text.splitlines()[1] == "nan,"
    assert math.isnan(float(text.splitlines()[1].split(",")[0]))


def test_rows_apart_is_the_choice_write_summary_makes(tmp_path, monkeypatch):
    rows = [{"label": i, "reason": "x" * 50} for i in range(100)]
    size = len(json.dumps(rows[: files.ROWS_SAMPLE])) / files.ROWS_SAMPLE * len(rows)
    for budget, apart in ((int(size) + 1, False), (int(size) - 1, True)):
        monkeypatch.setattr(files, "SUMMARY_MAX_BYTES", budget)
        assert files.rows_apart(rows[: files.ROWS_SAMPLE], len(rows)) is apart
        written = files.write_summary(
            tmp_path / f"{budget}.json", {"agents": rows}, tmp_path / f"{budget}.csv"
        )
        assert ("agents" in written) is apart
