"""Bad input on the command line: one clear line on stderr, exit status 2, nothing written.

Every case edits the built-in paper scenario (``khop example paper``) in one
place, writes it to ``tmp_path`` and runs ``khop run`` in-process.  The
contract checked for each bad input (README, "Bad input"; ``khop.cli.main``):

* exit status 2 and no traceback;
* exactly one line on stderr, ``khop: error: ...``, naming the scenario file,
  the offending key or value and what would be valid;
* no ``results.nc`` or ``summary.json`` under the ``--out`` folder.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import pytest
import tomli_w

import khop
from khop.cli.main import main
from khop.control.controllers import CONTROLLERS
from khop.control.dynamics import MODELS
from khop.network.graph import SCHEMES
from khop.stepping.methods import METHODS

PAPER_TEXT = (
    resources.files("khop.scenario.examples").joinpath("paper.toml").read_text(encoding="utf-8")
)
PAPER = tomllib.loads(PAPER_TEXT)
RESULT_FILES = ("results.nc", "summary.json")


# ----------------------------------------------------------------- helpers
def paper() -> dict:
    """A fresh, editable copy of the paper scenario as a dict."""
    return copy.deepcopy(PAPER)


def short(data: dict) -> dict:
    """Shorten a run so that a case that wrongly succeeds stays cheap."""
    data["simulation"]["T"] = 0.5
    return data


def write_scenario(path: Path, data: dict) -> Path:
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return path


def call(argv: list[str], capsys) -> tuple[int, str, str]:
    """Run the CLI in-process; an escaping exception is reported as a traceback failure."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    except BaseException as exc:  # noqa: BLE001 - any escape is the bug under test
        cap = capsys.readouterr()
        pytest.fail(
            f"khop {' '.join(argv)} raised {type(exc).__name__}: {exc} (a traceback) "
            f"instead of exiting 2; stderr so far: {cap.err!r}"
        )
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def error_line(rc: int, err: str) -> str:
    """Check the bad-input contract on (rc, stderr) and return the one error line."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected exactly one stderr line, got {len(lines)}: {err!r}"
    line = lines[0]
    assert line.startswith("khop: error: "), line
    assert rc == 2, f"exit status {rc}, expected 2; stderr: {line}"
    return line


def assert_mentions(line: str, fragments: tuple[str, ...]) -> None:
    low = line.lower()
    missing = [f for f in fragments if f.lower() not in low]
    assert not missing, f"message lacks {missing}: {line}"


def assert_nothing_written(out: Path) -> None:
    found = [p for name in RESULT_FILES for p in out.rglob(name)] if out.is_dir() else []
    assert not found, f"results written despite the error: {found}"


def run_bad(scenario: Path, out: Path, capsys) -> str:
    rc, _, err = call(["run", str(scenario), "--out", str(out), "--quiet"], capsys)
    line = error_line(rc, err)
    assert_nothing_written(out)
    return line


# ----------------------------------------------------------------- edits
def setter(table: str | None, key: str, value) -> Callable[[dict], None]:
    def edit(data: dict) -> None:
        (data if table is None else data.setdefault(table, {}))[key] = value

    return edit


def linear(A) -> Callable[[dict], None]:
    def edit(data: dict) -> None:
        data["agents"]["model"] = "linear"
        data["agents"]["A"] = A

    return edit


def both(*edits: Callable[[dict], None]) -> Callable[[dict], None]:
    def edit(data: dict) -> None:
        for e in edits:
            e(data)

    return edit


def replace(old: str, new: str) -> Callable[[str], str]:
    def edit(text: str) -> str:
        assert old in text, f"{old!r} not in the paper scenario"
        return text.replace(old, new, 1)

    return edit


@dataclass(frozen=True)
class Case:
    fragments: tuple[str, ...]  # all must appear (case-insensitive)
    data: Callable[[dict], None] | None = None  # edit of the parsed dict
    text: Callable[[str], str] | None = None  # edit of the literal TOML text
    one_of: tuple[str, ...] = ()  # at least one must appear, where the wording may vary


NAN = float("nan")
INF = float("inf")

CASES = {
    # --- the communication graph
    "disconnected": Case(
        ("disconnected", "2 components", "{1, 2}", "{3, 4}", "connected"),
        setter("network", "edges", [[1, 2], [3, 4]]),
    ),
    "self-loop": Case(
        ("[network] edge", "[2, 2]", "self-loop", "not its own neighbour"),
        setter("network", "edges", [[1, 2], [2, 2], [2, 3], [3, 4]]),
    ),
    # --- k
    "k-1": Case(("k = 1", ">= 2"), setter("network", "k", 1)),
    "k-0": Case(("k = 0", ">= 2"), setter("network", "k", 0)),
    "k-negative": Case(("k = -3", ">= 2"), setter("network", "k", -3)),
    "k-2.5": Case(("k = 2.5", "integer", ">= 2"), setter("network", "k", 2.5)),
    "k-three": Case(("k = 'three'", "integer", ">= 2"), setter("network", "k", "three")),
    # --- task edges
    "task-edge-beyond-k": Case(
        # paper path 1-2-3-4 with k = 2: task edge [1, 4] is 3 hops apart
        ("[1, 4]", "3 hops", "k = 2"),
        setter("network", "k", 2),
    ),
    "task-edge-unknown-label": Case(
        ("[controller] task edge", "[1, 9]", "unknown", "9", "agents are 1, 2, 3, 4"),
        setter("controller", "task_edges", [[1, 3], [1, 9]]),
    ),
    # --- x0
    "x0-too-few-rows": Case(
        ("x0", "(3, 2)", "(4, 2)"), setter("agents", "x0", [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    ),
    "x0-too-many-columns": Case(
        ("x0", "(4, 3)", "(4, 2)"), setter("agents", "x0", [[0.0, 0.0, 0.0]] * 4)
    ),
    "x0-ragged": Case(
        ("x0", "one row of 2"), setter("agents", "x0", [[0.0, 0.0], [1.0], [2.0, 2.0], [3.0, 3.0]])
    ),
    # --- NaN and infinity
    "nan-x0": Case(
        ("x0", "nan", "not allowed"), setter("agents", "x0", [[NAN, 0.0]] + [[1.0, 1.0]] * 3)
    ),
    "inf-x0-uniform": Case(
        ("x0", "inf", "not allowed"), setter("agents", "x0", {"uniform": [-INF, 5.0]})
    ),
    "nan-G": Case(("G", "nan", "not allowed"), setter("observer", "G", NAN)),
    "inf-G-matrix": Case(
        ("G", "inf", "not allowed"), setter("observer", "G", [[20.0, 0.0], [0.0, INF]])
    ),
    "inf-dt": Case(("dt", "inf", "not allowed"), setter("simulation", "dt", INF)),
    "nan-T": Case(("T", "nan", "not allowed"), setter("simulation", "T", NAN)),
    "nan-omega": Case(("omega", "nan", "not allowed"), setter("observer", "omega", NAN)),
    "inf-theta-table": Case(
        ("theta", "inf", "not allowed"), setter("observer", "theta", {"2": INF})
    ),
    "nan-margin": Case(("margin", "nan", "not allowed"), setter("observer", "margin", NAN)),
    "inf-A": Case(("A", "inf", "not allowed"), linear([[0.0, INF], [0.0, 0.0]])),
    "nan-literal-toml": Case(
        ("x0", "nan", "not allowed"),
        text=replace("x0 = { uniform = [-5.0, 5.0] }", "x0 = { uniform = [nan, 5.0] }"),
    ),
    "inf-literal-toml": Case(("dt", "inf", "not allowed"), text=replace("dt = 1e-3", "dt = +inf")),
    # --- A
    "A-3x3-for-dim-2": Case(
        ("A", "(3, 3)", "(2, 2)"), linear([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    ),
    "A-row": Case(("A", "(1, 2)", "(2, 2)"), linear([[1.0, 0.0]])),
    "A-missing-for-linear": Case(("A", "required", "linear"), setter("agents", "model", "linear")),
    # --- G
    "G-not-symmetric": Case(
        ("G", "symmetric"), setter("observer", "G", [[20.0, 1.0], [0.0, 20.0]])
    ),
    "G-not-positive-definite": Case(
        ("G", "positive definite"), setter("observer", "G", [[20.0, 0.0], [0.0, -1.0]])
    ),
    "G-negative-scalar": Case(("G", "-1", "g > 0"), setter("observer", "G", -1.0)),
    "G-wrong-shape": Case(("G", "(3, 3)", "(2, 2)"), setter("observer", "G", [[1.0] * 3] * 3)),
    "G-fails-condition": Case(
        ("G", "G^T A + A^T G - 2 G^T G < 0", "g > 5"),
        both(linear([[5.0, 0.0], [0.0, 5.0]]), setter("observer", "G", 1.0)),
    ),
    # --- gains
    "omega-negative": Case(("omega", "-1", ">= 0"), setter("observer", "omega", -1.0)),
    "theta-table-negative": Case(
        ("theta", "-2", ">= 0"),
        setter("observer", "theta", {"1": 10.0, "3": -2.0}),
        # the entry at fault: agent 3
        one_of=("agent 3", "theta.3", "theta[3]", "'3'", "3 = -2"),
    ),
    "pi-negative": Case(("pi", "-0.5", ">= 0"), setter("observer", "pi", -0.5)),
    "theta-table-unknown-agent": Case(
        ("[observer] theta", "'7'", "agents are 1, 2, 3, 4"),
        setter("observer", "theta", {"7": 10.0}),
    ),
    "controller-gain-zero": Case(("gain", "0", "> 0"), setter("controller", "gain", 0.0)),
    # --- simulation numbers
    "dt-zero": Case(("dt = 0", "> 0"), setter("simulation", "dt", 0.0)),
    "dt-negative": Case(("dt = -0.001", "> 0"), setter("simulation", "dt", -1e-3)),
    "T-zero": Case(("T = 0", "> 0"), setter("simulation", "T", 0.0)),
    "T-negative": Case(("T = -1", "> 0"), setter("simulation", "T", -1.0)),
    "record_every-zero": Case(
        ("record_every = 0", ">= 1", "positive integer"), setter("simulation", "record_every", 0)
    ),
    "record_every-negative": Case(
        ("record_every = -5", ">= 1", "positive integer"), setter("simulation", "record_every", -5)
    ),
    "record_every-2.5": Case(
        ("record_every = 2.5", "positive integer"), setter("simulation", "record_every", 2.5)
    ),
    "tolerance-negative": Case(
        ("tolerance = -0.01", ">= 1e-300"), setter("simulation", "tolerance", -0.01)
    ),
    "dt-longer-than-T": Case(
        ("dt = 2", "T = 1"), both(setter("simulation", "T", 1.0), setter("simulation", "dt", 2.0))
    ),
    # --- unknown keys, with the closest valid one
    "unknown-table-simulaton": Case(
        ("simulaton", "did you mean 'simulation'"),
        text=replace("[simulation]", "[simulaton]"),
    ),
    "unknown-key-dtt": Case(
        ("dtt", "[simulation]", "did you mean 'dt'"), text=replace("dt = 1e-3", "dtt = 0.1")
    ),
    "unknown-key-omgea": Case(
        ("omgea", "[observer]", "did you mean 'omega'"), setter("observer", "omgea", 30.0)
    ),
    "unknown-top-key-sed": Case(("sed", "did you mean 'seed'"), setter(None, "sed", 3)),
    # --- unknown names, with the closest valid one
    "unknown-controller-type": Case(
        ("type", "consensu", "did you mean 'consensus'", *CONTROLLERS),
        setter("controller", "type", "consensu"),
    ),
    "unknown-model": Case(
        ("model", "single_integrater", "did you mean 'single_integrator'", *MODELS),
        setter("agents", "model", "single_integrater"),
    ),
    "unknown-method": Case(
        ("method", "eulr", "did you mean 'euler'", *METHODS),
        setter("simulation", "method", "eulr"),
    ),
    "unknown-scheme": Case(
        ("scheme", "khopp", "did you mean 'khop'", *SCHEMES),
        setter("observer", "scheme", "khopp"),
    ),
    # --- values of the wrong type where a name or a matrix belongs
    "controller-type-not-a-string": Case(
        ("type", *CONTROLLERS), setter("controller", "type", ["consensus"])
    ),
    "model-not-a-string": Case(("model", *MODELS), setter("agents", "model", 3)),
    "G-ragged": Case(
        ("G",), setter("observer", "G", [[20.0, 0.0], [20.0]]), one_of=("(2, 2)", "2 x 2")
    ),
    "G-strings": Case(
        ("G[0][0] = 'a'", "not a number"), setter("observer", "G", [["a", "b"], ["c", "d"]])
    ),
    "G-boolean": Case(("G", "true", "number"), setter("observer", "G", True)),
    # --- a horizon no step count can hold
    "T-astronomical": Case(("T", "1e+300", "dt"), setter("simulation", "T", 1e300)),
    "dt-astronomically-small": Case(("dt", "1e-300"), setter("simulation", "dt", 1e-300)),
}


@pytest.mark.parametrize("case_id", list(CASES))
def test_bad_scenario(case_id, tmp_path, capsys):
    case = CASES[case_id]
    scenario = tmp_path / f"bad-{case_id}.toml"
    if case.text is not None:
        text = case.text(PAPER_TEXT.replace("T = 15.0", "T = 0.5"))
        scenario.write_text(text, encoding="utf-8")
    else:
        data = short(paper())
        case.data(data)
        write_scenario(scenario, data)
    line = run_bad(scenario, tmp_path / "out", capsys)
    assert scenario.name in line, f"message does not name the file: {line}"
    message = line.replace(str(scenario), "<file>")
    assert_mentions(message, case.fragments)
    if case.one_of:
        assert any(f.lower() in message.lower() for f in case.one_of), (
            f"message names none of {case.one_of}: {line}"
        )


# ----------------------------------------------------------------- the step-size bound
def test_dt_above_euler_bound(tmp_path, capsys):
    from khop.results.summaries import design_report as design
    from khop.scenario.spec import builtin_scenario

    bound = design(builtin_scenario("paper"))["euler_dt_max"]
    assert 0.001 < bound < 0.05
    data = paper()
    data["simulation"]["dt"] = 0.05
    scenario = write_scenario(tmp_path / "coarse.toml", data)
    line = run_bad(scenario, tmp_path / "out", capsys)
    assert_mentions(line, ("dt = 0.05", "euler", "bound", f"{bound:.4g}"))
    m = re.search(r"dt <= ([0-9.eE+-]+)", line)
    assert m, f"message does not say what step would work: {line}"
    suggested = float(m.group(1))
    assert 0 < suggested < bound

    # ... and the suggested step does work.
    data["simulation"]["dt"] = suggested
    data["simulation"]["T"] = 20 * suggested  # a whole number of steps
    fixed = write_scenario(tmp_path / "fixed.toml", data)
    out = tmp_path / "ok"
    rc, _, err = call(["run", str(fixed), "--out", str(out), "--quiet", "--no-figures"], capsys)
    assert rc == 0, err
    assert (out / "results.nc").is_file()

    # Like every other scenario error, the message names the file.
    assert scenario.name in line, f"message does not name the file: {line}"


# ----------------------------------------------------------------- malformed TOML
MALFORMED = {
    "double-equals": ("\nk = 3\n", "\nk = = 3\n"),
    "unclosed-array": ("edges = [[1, 2], [2, 3], [3, 4]]", "edges = [[1, 2], [2, 3], [3, 4]"),
    "unclosed-string": ('type = "consensus"', 'type = "consensus'),
    "unclosed-table-header": ("[observer]", "[observer"),
}


@pytest.mark.parametrize("case_id", list(MALFORMED))
def test_malformed_toml(case_id, tmp_path, capsys):
    old, new = MALFORMED[case_id]
    assert old in PAPER_TEXT
    text = PAPER_TEXT.replace(old, new, 1)
    lineno = text[: text.index(new.lstrip("\n"))].count("\n") + 1
    scenario = tmp_path / "broken.toml"
    scenario.write_text(text, encoding="utf-8")
    line = run_bad(scenario, tmp_path / "out", capsys)
    assert_mentions(line, ("broken.toml", "toml"))
    m = re.search(r"line (\d+)", line)
    assert m, f"message has no line number: {line}"
    # tomllib may report the error on the line after an unclosed construct.
    assert int(m.group(1)) in (lineno, lineno + 1), f"expected line {lineno}: {line}"


# ----------------------------------------------------------------- files and folders
def test_missing_scenario_file(tmp_path, capsys):
    missing = tmp_path / "nosuch.toml"
    line = run_bad(missing, tmp_path / "out", capsys)
    assert_mentions(line, (str(missing), "not found"))
    assert not (tmp_path / "out").exists()


def test_scenario_path_is_a_folder(tmp_path, capsys):
    folder = tmp_path / "scenario.toml"
    folder.mkdir()
    line = run_bad(folder, tmp_path / "out", capsys)
    assert_mentions(line, ("scenario.toml", "folder"))


def test_scenario_not_utf8(tmp_path, capsys):
    scenario = tmp_path / "latin1.toml"
    scenario.write_bytes(PAPER_TEXT.replace("paper-consensus", "caf\xe9").encode("latin-1"))
    line = run_bad(scenario, tmp_path / "out", capsys)
    assert_mentions(line, ("latin1.toml", "cannot read"))


def test_output_folder_not_writable(tmp_path, capsys):
    scenario = write_scenario(tmp_path / "ok.toml", short(paper()))
    blocker = tmp_path / "somefile.txt"
    blocker.write_text("a regular file, not a folder\n", encoding="utf-8")
    out = blocker / "sub"
    rc, _, err = call(["run", str(scenario), "--out", str(out), "--quiet"], capsys)
    line = error_line(rc, err)
    assert_mentions(line, ("output folder", str(out), "is a file, not a folder"))
    assert blocker.read_text(encoding="utf-8") == "a regular file, not a folder\n"
    assert not list(tmp_path.rglob("results.nc"))
    assert not list(tmp_path.rglob("summary.json"))


#: Output folders whose parent refuses a new folder though ``os.access`` may say yes (to
#: root it does, everywhere): the OS's reason for each; ``/proc/self`` refuses even root.
UNCREATABLE = {
    "/proc/x": "no such file or directory",  # /proc takes no entries; mkdir says ENOENT
    "/sys/x": "not permitted",
    "/proc/self/x/y": "permission denied",
}


@pytest.mark.parametrize("command", ["run", "compare", "study dt"])
@pytest.mark.parametrize("out", list(UNCREATABLE))
def test_an_output_folder_that_cannot_be_created(out, command, tmp_path, capsys):
    first = "/" + Path(out).parts[1]
    if not os.path.isdir(first) or os.path.lexists(out):
        pytest.skip(f"{first} is not a pseudo file system here")
    scenario = write_scenario(tmp_path / "ok.toml", short(paper()))
    argv = [*command.split(), str(scenario), "--out", out, "--quiet"]
    rc, stdout, err = call(argv, capsys)
    line = error_line(rc, err)  # one line, exit 2: not "internal error", exit 1
    assert_mentions(line, ("output folder", out, UNCREATABLE[out]))
    assert stdout == ""
    assert not os.path.lexists(out)
    assert [p.name for p in Path(out).parent.glob(".*.part")] == []  # no probe left behind


# ----------------------------------------------------------------- a gain below its bound
def test_gain_below_bound_warns_and_runs(tmp_path, capsys):
    data = short(paper())
    data["observer"]["omega"] = 0.5
    scenario = write_scenario(tmp_path / "weak.toml", data)
    out = tmp_path / "out"
    rc, _, err = call(["run", str(scenario), "--out", str(out), "--quiet", "--no-figures"], capsys)
    assert "Traceback" not in err, err
    assert rc == 0, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines, "no warning for omega below its bound"
    assert all(line.startswith("khop: warning: ") for line in lines), err
    assert any("omega" in line and "omega >= " in line for line in lines), err
    assert any("0.5" in line and "bound" in line for line in lines), err
    bound = re.search(r"omega >= ([0-9.eE+-]+)", err)
    assert bound and float(bound.group(1)) > 0.5, err
    assert len(lines) == len(set(lines)), f"a warning is repeated: {err!r}"
    for name in RESULT_FILES:
        assert (out / name).is_file(), f"{name} not written"


# ----------------------------------------------------------------- khop plot
def test_plot_missing_file(tmp_path, capsys):
    missing = tmp_path / "nosuch.nc"
    rc, _, err = call(["plot", str(missing), "--out", str(tmp_path / "figs")], capsys)
    line = error_line(rc, err)
    assert_mentions(line, (str(missing), "not found"))
    assert not (tmp_path / "figs").exists() or not any((tmp_path / "figs").iterdir())


NOT_NETCDF = {
    "text": b"this is not a NetCDF file\n",
    "empty": b"",
    "fake-hdf5-header": b"\x89HDF\r\n\x1a\n" + bytes(100),
}


@pytest.mark.parametrize("kind", list(NOT_NETCDF))
def test_plot_not_netcdf(kind, tmp_path, capsys):
    bogus = tmp_path / "results.nc"
    bogus.write_bytes(NOT_NETCDF[kind])
    figs = tmp_path / "figs"
    rc, _, err = call(["plot", str(bogus), "--out", str(figs)], capsys)
    line = error_line(rc, err)
    assert_mentions(line, (str(bogus), "netcdf"))
    assert not figs.exists() or not list(figs.glob("*.png"))


def test_plot_netcdf_that_is_not_a_khop_run(tmp_path, capsys):
    import numpy as np
    import xarray as xr

    other = tmp_path / "other.nc"
    xr.Dataset({"a": ("t", np.arange(3.0))}).to_netcdf(other)
    figs = tmp_path / "figs"
    rc, _, err = call(["plot", str(other), "--out", str(figs)], capsys)
    line = error_line(rc, err)
    assert_mentions(line, (str(other), "not a khop results file", "x", "xhat"))
    assert not figs.exists() or not list(figs.glob("*.png"))


def test_plot_a_results_file_without_samples(tmp_path, capsys):
    run = khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.1}))
    empty = tmp_path / "results.nc"
    run.to_xarray().isel(time=slice(0, 0)).to_netcdf(empty)  # as a run stopped at once
    figs = tmp_path / "figs"
    rc, _, err = call(["plot", str(empty), "--out", str(figs)], capsys)
    line = error_line(rc, err)
    assert_mentions(line, (str(empty), "no samples"))
    assert not figs.exists()


def test_plot_an_agent_the_run_has_not(tmp_path, capsys):
    run = khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.1}))
    path = tmp_path / "results.nc"
    # Without the edges, as a file of an earlier khop: no graph is drawn, the label still checked.
    run.to_xarray().drop_vars(["comm_edge_source", "comm_edge_target"]).to_netcdf(path)
    figs = tmp_path / "figs"
    rc, _, err = call(["plot", str(path), "--out", str(figs), "--agent", "9"], capsys)
    line = error_line(rc, err)
    assert_mentions(line, (str(path), "--agent '9'", "not an agent"))
    assert not figs.exists()


# ----------------------------------------------------------------- khop example
def test_example_unknown_lists_valid(capsys):
    rc, out, err = call(["example", "nosuch"], capsys)
    line = error_line(rc, err)
    assert_mentions(line, ("'nosuch'", "khop example --list", "paper"))
    assert out == ""


def test_example_misspelt_suggests(capsys):
    rc, out, err = call(["example", "papr"], capsys)
    line = error_line(rc, err)
    assert_mentions(line, ("'papr'", "did you mean 'paper'"))
    assert out == ""


def test_example_list(capsys):
    rc, out, err = call(["example", "--list"], capsys)
    assert rc == 0, err
    assert err == ""
    names = [line.split()[0] for line in out.splitlines() if line.strip()]
    assert names[0] == "paper", out


def test_example_paper_is_the_builtin(capsys):
    rc, out, err = call(["example", "paper"], capsys)
    assert rc == 0, err
    assert tomllib.loads(out) == PAPER


# ----------------------------------------------------------------- khop schema
def test_schema_prints_the_scenarios_or_an_outputs_schema(capsys):
    from khop.results.contracts import summary_schema
    from khop.scenario.schema import json_schema
    from khop.studies.contracts import compare_schema, verified_schema

    for argv, want in [
        (["schema"], json_schema()),
        (["schema", "--output", "summary"], summary_schema()),
        (["schema", "--output", "compare"], compare_schema()),
        (["schema", "--output", "design-from-run"], verified_schema()),
    ]:
        rc, out, err = call(argv, capsys)
        assert rc == 0 and err == "", err
        assert json.loads(out) == want, argv
    assert summary_schema() != compare_schema() != json_schema()  # three different answers


def test_schema_output_of_another_word_names_the_choices(capsys):
    rc, out, err = call(["schema", "--output", "results"], capsys)
    assert rc == 2 and out == "" and "Traceback" not in err
    line = err.strip().splitlines()[-1]  # argparse's error line, after its usage line
    assert line.startswith("khop schema: error:"), err
    assert_mentions(line, ("--output", "'results'", "summary", "compare"))


# ----------------------------------------------------------------- the installed command
def console_script_error(scenario, out) -> str:
    """``khop run scenario --out out`` through the console script: its one error line.

    Checks what every bad input gets: exit status 2, one line on stderr
    starting ``khop: error:``, no traceback, nothing on stdout.
    """
    exe = shutil.which("khop", path=os.path.dirname(sys.executable))
    assert exe, "the khop console script is not installed beside the interpreter"
    proc = subprocess.run(
        [exe, "run", str(scenario), "--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("khop: error: "), lines[0]
    assert proc.stdout == ""
    return lines[0]


def test_console_script_bad_file(tmp_path):
    data = short(paper())
    data["network"]["k"] = 1
    scenario = write_scenario(tmp_path / "k1.toml", data)
    out = tmp_path / "out"
    line = console_script_error(scenario, out)
    assert_mentions(line, ("k1.toml", "k = 1", ">= 2"))
    assert_nothing_written(out)


def _floats(obj) -> list[float]:
    if isinstance(obj, dict):
        return [f for v in obj.values() for f in _floats(v)]
    if isinstance(obj, list):
        return [f for v in obj for f in _floats(v)]
    return [obj] if isinstance(obj, float) else []


def test_nonfinite_cases_really_hold_a_nonfinite_value():
    """Sanity check of the table above: each NaN/inf dict edit puts a non-finite value in."""
    for case_id, case in CASES.items():
        if not case_id.startswith(("nan-", "inf-")) or case.data is None:
            continue
        data = paper()
        case.data(data)
        assert any(not math.isfinite(v) for v in _floats(data)), case_id
