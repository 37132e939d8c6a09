"""A run's summary and its files are made without a dict per agent row, to the same bytes.

The summary's rows are made as columns (:func:`khop.results.run_summary.summary_and_rows`),
typed a chunk at a time (:func:`khop.results.summaries.structs_of_columns`) and
written column-wise (:func:`khop.results.files.write_columns_csv`); equal floats
share one object (:func:`~khop.results.summaries.floats`).  Each must write
exactly what the row-wise path wrote, and hold less while it does.
"""

from __future__ import annotations

import csv
import json
import math
import tracemalloc

import msgspec
import numpy as np
import pytest
from test_output_scale_csv import _per_row_reference  # the row-wise writer, as it was

import khop
from khop.network.norms import error_norms
from khop.results import files, summaries
from khop.results.contracts import AgentSummary
from khop.results.summaries import floats, number, numbers, shared_floats, structs_of_columns

NAN, INF = math.nan, math.inf


def _awkward_columns(n: int = 300, seed: int = 5) -> dict[str, list]:
    """Columns as a summary's are: labels of text and ints, floats with NaN, infinities,
    -0.0 and None, flags, verdicts and reasons with quotes, commas and newlines."""
    rng = np.random.default_rng(seed)
    texts = ["", "open", 'a, "b"', "line\nbreak", "cr\rhere", "‖ũ_3‖ ≈ √2", " lead", "x" * 300]
    pool = [NAN, INF, -INF, 0.0, -0.0, 1e-300, 0.1 + 0.2, 1e16, 2.5]
    return {
        "label": [f"a{i},{i}" if i % 3 else i for i in range(n)],
        "estimators": rng.integers(0, 40, n).tolist(),
        "error": np.asarray(pool)[rng.integers(0, len(pool), n)].tolist(),
        "at": [None if v < 0.3 else float(v) for v in rng.random(n)],
        "verdict": [[None, "holds", "open", "violated"][k] for k in rng.integers(0, 4, n)],
        "reason": [None if k == 0 else texts[k] for k in rng.integers(0, len(texts), n)],
        "rose": (rng.random(n) < 0.5).tolist(),
        "nulls": [None] * n,
        "shared": numbers(np.asarray([0.5, NAN, -0.0])[rng.integers(0, 3, n)]),
    }


def test_the_columnar_csv_is_the_row_writers_bytes(tmp_path):
    columns = _awkward_columns()
    rows = files.row_dicts(columns)
    by_columns = files.write_columns_csv(tmp_path / "columns.csv", columns).read_bytes()
    by_rows = files.write_rows_csv(tmp_path / "rows.csv", rows).read_bytes()
    assert by_columns == by_rows
    assert by_columns.decode("utf-8") == _per_row_reference(rows)
    # Every value comes back: the columns are the rows.  (A bare \r is written as it
    # is, unquoted, by either writer: a reader splits the line there.)
    columns["reason"] = [None if v == "cr\rhere" else v for v in columns["reason"]]
    files.write_columns_csv(tmp_path / "columns.csv", columns)
    with open(tmp_path / "columns.csv", newline="", encoding="utf-8") as f:
        table = list(csv.DictReader(f))
    assert [row["label"] for row in table] == [str(v) for v in columns["label"]]
    assert [row["rose"] for row in table] == [json.dumps(v) for v in columns["rose"]]


@pytest.mark.parametrize("apart", [False, True], ids=["rows-inside", "rows-in-csv"])
def test_write_summary_of_columns_writes_what_its_rows_write(tmp_path, monkeypatch, apart):
    columns = _awkward_columns(120)
    for key in ("error",):  # JSON refuses NaN and infinity: the summary's rows hold None
        columns[key] = [v if v is None or math.isfinite(v) else None for v in columns[key]]
    rows = files.row_dicts(columns)
    size = len(json.dumps(rows[: files.ROWS_SAMPLE])) / files.ROWS_SAMPLE * len(rows)
    monkeypatch.setattr(files, "SUMMARY_MAX_BYTES", int(size) - 1 if apart else int(size) + 1)
    head = {"scenario": "s", "agents": [], "complete": True}
    old = files.write_summary(tmp_path / "a.json", {**head, "agents": rows}, tmp_path / "a.csv")
    new = files.write_summary(tmp_path / "b.json", head, tmp_path / "b.csv", columns=columns)
    assert ("agents" in old) is ("agents" in new) is apart
    for name in ("summary", "agents") if apart else ("summary",):
        text = new[name].read_bytes()
        assert text == old[name].read_bytes().replace(b"a.csv", b"b.csv")
    document = json.loads(new["summary"].read_text())
    assert list(document) == ["scenario", "agents", "complete"] + (["agents_file"] if apart else [])
    assert document["agents"] == ([] if apart else rows)


@pytest.fixture(scope="module")
def runs():
    """A short paper run, and one whose labels are text a CSV must quote."""
    paper = khop.builtin_scenario("paper").replace(simulation={"T": 0.5})
    labels = ["a", "b,1", 'c"', "dũ"]
    edges = [[labels[i], labels[j]] for i, j in ((0, 1), (1, 2), (2, 3))]
    tasks = [[labels[i], labels[j]] for i, j in ((0, 2), (0, 3), (1, 3))]
    text = paper.replace(network={"edges": edges}, controller={"task_edges": tasks})
    return [khop.simulate(paper), khop.simulate(text)]


@pytest.mark.parametrize("apart", [False, True], ids=["rows-inside", "rows-in-csv"])
def test_a_saved_run_writes_the_bytes_of_to_dict(runs, tmp_path, monkeypatch, apart):
    for k, run in enumerate(runs):
        result = khop.results.result.SimulationResult(run.system, run.trajectory)  # fresh cache
        document = result.summary().to_dict()
        assert any(v is None for row in document["agents"] for v in row.values())  # nulls
        if apart:
            monkeypatch.setattr(files, "SUMMARY_MAX_BYTES", 100)
        made: list = []
        original = files.row_dicts

        def counted(*args, made=made, original=original, **kwargs):
            made.append(original(*args, **kwargs))
            return made[-1]

        monkeypatch.setattr(files, "row_dicts", counted)
        written = result.save(tmp_path / f"run{k}{apart}", figures=False)
        monkeypatch.setattr(files, "row_dicts", original)
        # The CSV's rows were never made as dicts, only the sample that sizes them.
        assert sum(map(len, made)) == (min(4, files.ROWS_SAMPLE) if apart else 8)
        reference = tmp_path / f"reference{k}{apart}"
        if apart:
            rows = document["agents"]
            want = files.write_rows_csv(reference.with_suffix(".csv"), rows).read_bytes()
            assert written["agents"].read_bytes() == want
            assert want.decode("utf-8") == _per_row_reference(rows)
            document = {**document, "agents": [], "agents_file": "agents.csv"}
        want = files.write_json(reference.with_suffix(".json"), document).read_bytes()
        assert written["summary"].read_bytes() == want


def test_structs_are_made_a_chunk_at_a_time(runs, monkeypatch):
    columns = khop.results.run_summary.summary_and_rows(runs[1])[1]
    many = {key: values * 5 for key, values in columns.items()}  # 20 rows
    whole = msgspec.convert(files.row_dicts(many), tuple[AgentSummary, ...])
    monkeypatch.setattr(summaries, "STRUCT_CHUNK", 3)
    assert structs_of_columns(AgentSummary, many) == whole
    # A wrong value in a later chunk is named by its row among all of them.
    many["label"] = many["label"][:13] + [1.5] + many["label"][14:]
    with pytest.raises(msgspec.ValidationError, match=r"\$\[13\]\.label"):
        structs_of_columns(AgentSummary, many)
    with pytest.raises(ValueError, match="lengths"):
        structs_of_columns(AgentSummary, {**many, "label": many["label"][:-1]})


def test_structs_hold_a_chunk_of_dicts_at_most():
    fields = [f"f{i}" for i in range(43)]
    kind = msgspec.defstruct("Wide", [(f, float) for f in fields], kw_only=True, frozen=True)
    n = 20_000
    columns = {f: (np.arange(n) + i / 64).tolist() for i, f in enumerate(fields)}
    tracemalloc.start()
    try:
        structs = structs_of_columns(kind, columns)
        kept, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(structs) == n and structs[7].f3 == columns["f3"][7]
    assert structs[7].f3 is columns["f3"][7]  # the columns' floats, not copies
    # A dict per row (some 2.3 kB each at 43 keys) would be 46 MB more at the peak.
    assert peak - kept < 8 * 2**20, (kept, peak)


def test_the_columnar_csv_holds_no_row_of_its_own(tmp_path):
    fields = [f"f{i}" for i in range(43)]
    n = 20_000
    columns = {f: (np.arange(n) + i / 64).tolist() for i, f in enumerate(fields)}
    columns["f5"] = [i % 2 == 0 for i in range(n)]  # a flag column is converted, 160 kB
    tracemalloc.start()
    try:
        files.write_columns_csv(tmp_path / "wide.csv", columns)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # The rows' tuples gathered by the row writer, and a dict per row, would be 50 MB.
    assert peak < 4 * 2**20, peak


def test_floats_share_equal_values_and_keep_each_bit():
    pool = [0.5, -0.0, 0.0, NAN, INF, 1e-300]
    rng = np.random.default_rng(2)
    values = np.asarray(pool)[rng.integers(0, len(pool), 5000)]
    listed = floats(values)
    assert [repr(v) for v in listed] == [repr(v) for v in values.tolist()]
    assert len({id(v) for v in listed}) <= len(pool)
    assert numbers(values) == [number(v) for v in values]
    assert [repr(v) for v in numbers(values)] == [repr(number(v)) for v in values]
    distinct = np.random.default_rng(3).random(5000)  # measured errors: listed as they are
    assert floats(distinct) == distinct.tolist()
    base = np.where(rng.random(5000) < 0.5, values, 2.0)
    base_list = base.tolist()
    other = np.where(rng.random(5000) < 0.5, base, 3.0)
    shared = shared_floats(other, base, base_list)
    assert [repr(v) for v in shared] == [repr(v) for v in other.tolist()]
    same_bits = other.view(np.int64) == base.view(np.int64)
    for v, b, same in zip(shared, base_list, same_bits, strict=True):
        assert (v is b) == bool(same and math.isfinite(b))
    # A list (None for null) keeps its own objects where they differ.
    nulls = [None if i % 7 == 0 else float(v) for i, v in enumerate(other)]
    got = shared_floats(nulls, base, base_list)
    assert [repr(v) for v in got] == [repr(v) for v in nulls]


def test_the_initial_norms_by_blocks_are_the_whole_ones(monkeypatch):
    scenario = khop.parse_scenario(
        """
name = "blocks"
[network]
generator = { type = "random_geometric", n = 300, mean_degree = 8, seed = 1, component = "largest" }
k = 3
[controller]
task = { type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }
[simulation]
T = 0.001
dt = 1e-4
"""
    )
    with pytest.warns(khop.KhopWarning):
        system = khop.build_system(scenario)
    st, init = system.structure, system.initial_view()
    u0 = system.loop.input(init.x, init.xhat)
    whole = khop.design_report(system)
    for pairs in (1, 7, 1000, 2**17):
        monkeypatch.setattr(summaries, "NORM_PAIRS", pairs)
        for true, estimate in ((init.x, init.xhat), (u0, init.uhat)):
            want = error_norms(st, true[None], estimate[None])[0]
            assert summaries._initial_norms(st, true, estimate).tobytes() == want.tobytes()
        assert khop.design_report(system) == whole
