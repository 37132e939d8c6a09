"""Ctrl-C and SIGTERM during a study keep its finished runs: one whole folder, marked incomplete.

The semantics (docs/design-notes.md, "Interruptions"): interrupted before
the first run finished, the study's folder stays as it was; after some runs,
those runs are swapped in whole as the study's folder (its JSON with
``"complete": false``, figure and report), and the one line says how many
of how many were kept; never a ``.part`` or ``.old`` folder left.

The first cases start a real ``khop study delay`` process, wait for the
moment they name (the line each run prints as it ends; the SIGTERM handler
that ``main`` installs before any work), send the signal and check what is
left.  The others interrupt the library's loop in-process, where the figure
can be read back.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import khop
from khop.errors import Terminated
from khop.studies.dt import study_dt
from khop.studies.sweeps import RobustnessStudy, study_robustness

PYTHON = sys.executable
#: Eight delays on the paper's scenario: with T = 3 a run takes about 0.8 s on a
#: 2-core machine, so a signal sent on the third run's line lands in the fourth.
VALUES = ["0", "1ms", "2ms", "3ms", "4ms", "5ms", "6ms", "7ms"]


def _start(tmp_path: Path, T: float = 3.0) -> tuple[subprocess.Popen, Path, list[str]]:
    """``khop study delay`` on the paper's scenario; its stdout lines collect in the list."""
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [PYTHON, "-m", "khop", "study", "delay", "paper", "--values", *VALUES, "--T", str(T),
         "--method", "euler", "--out", str(out)],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,  # the test's own signals stay the test's
    )  # fmt: skip
    lines: list[str] = []
    # A thread reads stdout, so that waiting for a line has a timeout (readline has none).
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")))
    reader.start()
    proc.reader = reader
    return proc, out, lines


def _wait_for(predicate, proc, timeout: float = 180.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None or time.monotonic() > end:
            raise AssertionError(f"the moment never came (exit status {proc.poll()})")
        time.sleep(0.01)


def _stop(proc, signum: int) -> tuple[int, str]:
    proc.send_signal(signum)
    proc.wait(timeout=120)
    proc.reader.join(timeout=60)
    return proc.returncode, proc.stderr.read()


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr, stderr
    return lines[0]


def _leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def _runs_table(page: str) -> str:
    return page.split("<h2>Runs</h2>", 1)[1].split("<h2>Figure</h2>", 1)[0]


def _catches_sigterm(pid: int) -> bool:
    """Whether the process has installed a SIGTERM handler: ``khop.cli.main.main`` does
    just before it runs the command (Python itself catches only SIGINT)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = int(re.search(r"^SigCgt:\s*([0-9a-f]+)$", status, re.M)[1], 16)
    return bool(caught & (1 << (signal.SIGTERM - 1)))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_after_the_third_run_the_folder_holds_three(tmp_path, signum):
    proc, out, lines = _start(tmp_path)
    _wait_for(lambda: len(lines) >= 3, proc)
    code, stderr = _stop(proc, signum)
    line = _one_line(stderr)
    assert code == (130 if signum == signal.SIGINT else 143), (code, stderr)
    assert line == f"khop: interrupted; kept 3 of 8 points in {out}, complete = false", line
    assert [x.split(":")[0] for x in lines] == [f"run {k} of 8" for k in (1, 2, 3)], lines
    assert _leftovers(out) == []
    assert sorted(p.name for p in out.iterdir()) == [
        "report.html", "study_delay.csv", "study_delay.json", "study_delay.png",
    ]  # fmt: skip
    data = json.loads((out / "study_delay.json").read_text())
    assert data["complete"] is False
    assert (data["points"], data["points_total"]) == (3, 8)
    assert [r["value"] for r in data["runs"]] == [0.0, 0.001, 0.002]
    with open(out / "study_delay.csv", newline="") as table:
        rows = list(csv.DictReader(table))
    assert [float(r["value"]) for r in rows] == [0.0, 0.001, 0.002]
    assert [float(r["state_floor"]) for r in rows] == [r["state_floor"] for r in data["runs"]]
    assert (out / "study_delay.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (out / "report.html").read_text()
    assert "Incomplete: interrupted after 3 of 8 runs" in page
    assert _runs_table(page).count("<tr>") == 1 + 3  # the header and the three runs


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc")
def test_before_the_first_run_the_folder_stays_as_it_was(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "study_delay.json").write_text('{"old": true}')  # a previous study's
    proc, out, lines = _start(tmp_path, T=30.0)  # the first run alone takes seconds
    _wait_for(lambda: _catches_sigterm(proc.pid), proc)
    code, stderr = _stop(proc, signal.SIGINT)
    line = _one_line(stderr)
    assert code == 130, (code, stderr)
    assert "as it was before this run" in line, line
    assert lines == []
    assert _leftovers(out) == []
    assert sorted(p.name for p in out.iterdir()) == ["study_delay.json"]
    assert (out / "study_delay.json").read_text() == '{"old": true}'


# ----------------------------------------------------------------- in-process
def _interrupt_at(n: int, exc=KeyboardInterrupt):
    def progress(done, total):
        if done == n:
            raise exc

    return progress


def test_a_kept_sweep_is_drawn_and_reported_from_its_runs(tmp_path, monkeypatch):
    drawn = []
    plot = RobustnessStudy.plot
    monkeypatch.setattr(RobustnessStudy, "plot", lambda self: drawn.append(plot(self)) or drawn[0])
    folder = tmp_path / "study"
    with pytest.raises(Terminated) as caught:
        study_robustness(
            khop.builtin_scenario("paper"), "delay", [0.0, 1e-3, 2e-3, 5e-3, 1e-2],
            methods=("euler",), T=0.3, progress=_interrupt_at(3, Terminated), keep=folder,
        )  # fmt: skip
    assert caught.value.__notes__[-1] == f"kept 3 of 5 points in {folder}, complete = false"
    # The figure holds the three runs: value 0 as a dotted line, 1e-3 and 2e-3 on the log axis.
    (fig,) = drawn
    state = [ln for ln in fig.axes[0].get_lines() if ln.get_label().startswith("euler, state")]
    assert [list(ln.get_xdata()) for ln in state] == [[1e-3, 2e-3]]
    assert "interrupted: 3 of 5 runs" in fig.texts[0].get_text()
    data = json.loads((folder / "study_delay.json").read_text())
    assert (data["complete"], data["points"], data["points_total"]) == (False, 3, 5)
    assert _leftovers(folder) == []


def test_an_interrupted_dt_study_keeps_its_runs_too(tmp_path):
    folder = tmp_path / "study"
    with pytest.raises(KeyboardInterrupt) as caught:
        study_dt(khop.builtin_scenario("paper"), (1e-3, 2e-3, 5e-3), T=0.3,
                 progress=_interrupt_at(2), keep=folder)  # fmt: skip
    assert caught.value.__notes__[-1] == f"kept 2 of 6 points in {folder}, complete = false"
    data = json.loads((folder / "study_dt.json").read_text())
    assert (data["complete"], data["points"], data["points_total"]) == (False, 2, 6)
    assert [r["dt"] for r in data["runs"]] == [1e-3, 2e-3]
    page = (folder / "report.html").read_text()
    assert "Incomplete: interrupted after 2 of 6 runs" in page
    assert _runs_table(page).count("<tr>") == 1 + 2


def test_no_finished_run_or_an_interrupted_keeping_leaves_the_folder_as_it_was(
    tmp_path, monkeypatch
):
    import khop.plotting

    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "study_delay.json").write_text('{"old": true}')
    paper = khop.builtin_scenario("paper")

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch, pytest.raises(KeyboardInterrupt) as caught:
        patch.setattr("khop.studies.sweeps.timed_run", ctrl_c)  # in the first run
        study_robustness(paper, "delay", [0.0, 1e-3], methods=("euler",), T=0.3, keep=folder)
    assert not getattr(caught.value, "__notes__", None)  # nothing kept: the CLI's default line

    # A second Ctrl-C while the kept runs are drawn: nothing swapped in, nothing said kept.
    monkeypatch.setattr(khop.plotting, "figure_png", ctrl_c)
    with pytest.raises(KeyboardInterrupt) as caught:
        study_robustness(paper, "delay", [0.0, 1e-3, 2e-3], methods=("euler",), T=0.3,
                         progress=_interrupt_at(2), keep=folder)  # fmt: skip
    assert not any("kept" in n for n in getattr(caught.value, "__notes__", ()))
    assert sorted(os.listdir(folder)) == ["study_delay.json"]
    assert (folder / "study_delay.json").read_text() == '{"old": true}'
    assert _leftovers(folder) == []


def test_after_the_swap_the_line_says_the_study_is_complete(tmp_path, capsys, monkeypatch):
    import khop.cli.study
    from khop.cli.main import main

    def ctrl_c(study):
        raise KeyboardInterrupt

    monkeypatch.setattr(khop.cli.study, "print_sweep_table", ctrl_c)  # printing the table
    out = tmp_path / "out"
    code = main(["study", "delay", "--values", "0", "1ms", "--T", "0.2", "--method", "euler",
                 "--out", str(out)])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 130
    assert captured.err.strip() == f"khop: interrupted; the study is complete, in {out}"
    assert captured.out.splitlines()[0].startswith("run 1 of 2: euler, delay 0: state floor")
    data = json.loads((out / "study_delay.json").read_text())
    assert (data["complete"], data["points"], data["points_total"]) == (True, 2, 2)


def test_a_reader_that_goes_away_leaves_the_study_to_finish_and_be_saved(tmp_path):
    out = tmp_path / "dt"
    proc = subprocess.Popen(
        [PYTHON, "-m", "khop", "study", "dt", "--dt", "1e-3", "--T", "0.5", "--out", str(out)],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    first = proc.stdout.readline()  # as `| head -1` reads
    proc.stdout.close()
    _, stderr = proc.communicate(timeout=120)
    assert first.startswith("run 1 of 2"), first
    assert proc.returncode == 0 and "Traceback" not in stderr, stderr
    data = json.loads((out / "study_dt.json").read_text())
    assert data["complete"] is True and data["points"] == 2

