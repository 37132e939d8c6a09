"""Ctrl-C and SIGTERM mean the same on every engine: one line, the right status, a whole folder.

The semantics (docs/design-notes.md, "Interruptions"): interrupted before
the first recorded steps, the output folder stays as it was; after them,
the steps so far are swapped in whole, marked ``complete = 0``; after the
swap nothing changes and the message says the run is complete.  Never a
``.part`` or ``.old`` folder left, never a traceback or MPI banner.

Each case starts a real ``khop run`` process, waits on the file system
for the moment it names, sends the signal, and checks what is left.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

PYTHON = sys.executable

#: A scenario whose steps take a few seconds, on any engine.
SLOW = """
name = "slow"
seed = 3
[network]
generator = {{ type = "random_geometric", n = {n}, mean_degree = 8, component = "largest" }}
k = 3
[controller]
task = {{ type = "hops", hops = [2, 3], per_agent = 2, seed = 1 }}
[simulation]
T = {T}
dt = 2.5e-4
record_every = 20
"""


def _start(tmp_path: Path, *extra: str, n: int = 300, T: float = 30.0) -> tuple:
    scenario = tmp_path / "slow.toml"
    scenario.write_text(SLOW.format(n=n, T=T))
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [PYTHON, "-m", "khop", "run", str(scenario), "--out", str(out), "--quiet", *extra],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # the test's own signals stay the test's
    )
    return proc, out


def _wait_for(predicate, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError("the moment never came")
        time.sleep(0.02)


def _staged(out: Path, name: str = "results.nc") -> bool:
    return any((p / name).exists() for p in out.parent.glob(f".{out.name}.*.part"))


def _stop(proc, signum: int) -> tuple[int, str, float]:
    sent = time.monotonic()
    proc.send_signal(signum)
    stdout, stderr = proc.communicate(timeout=60)
    return proc.returncode, stderr, time.monotonic() - sent


def _leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _one_line(stderr: str) -> str:
    # The build's own warnings (the generator's dropped components) are not the interruption's.
    lines = [line for line in stderr.splitlines() if line.strip() and "khop: warning" not in line]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr and "BAD TERMINATION" not in stderr, stderr
    return lines[0]


ENGINES = {
    "local": (),
    "agents": ("--engine", "agents"),
    "mpi": ("--ranks", "2"),
}
#: Agents per engine for a run that is well under way after a second or two
#: (the agents engine steps every agent in Python).
TEAM = {"local": 300, "agents": 40, "mpi": 300}


def _engine_ready(name: str) -> None:
    if name == "mpi":
        pytest.importorskip("mpi4py")
        pytest.importorskip("pymetis")


@pytest.mark.parametrize("engine", list(ENGINES))
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_mid_run_keeps_the_steps_so_far(tmp_path, engine, signum):
    _engine_ready(engine)
    proc, out = _start(tmp_path, *ENGINES[engine], n=TEAM[engine])
    _wait_for(lambda: _staged(out))
    time.sleep(2.0)  # some samples recorded
    code, stderr, took = _stop(proc, signum)
    line = _one_line(stderr)
    assert code == (130 if signum == signal.SIGINT else 143)
    assert took < 5.0, took  # 2 s on an idle machine; CI shares two cores
    assert "kept" in line and "complete = 0" in line, line
    assert _leftovers(out) == []
    summary = _summary(out)
    assert summary["complete"] is False and 0 < summary["steps"] < summary["steps_total"]
    import xarray as xr

    with xr.open_dataset(out / "results.nc") as ds:
        assert ds.attrs["complete"] == 0 and ds.sizes["time"] >= 2


@pytest.mark.parametrize("engine", list(ENGINES))
def test_during_set_up_leaves_the_folder_as_it_was(tmp_path, engine):
    _engine_ready(engine)
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"old": true}')  # a previous run's
    # Importing, building (or, for the agents, making their plans): no step yet.
    proc, out = _start(tmp_path, *ENGINES[engine], n={"local": 30000}.get(engine, 3000))
    time.sleep(0.7)
    code, stderr, took = _stop(proc, signal.SIGINT)
    line = _one_line(stderr)
    assert code == 130 and took < 5.0, (code, took)
    assert "as it was before this run" in line, line
    assert _leftovers(out) == []
    assert _summary(out) == {"old": True}


@pytest.mark.parametrize("engine", list(ENGINES))
def test_while_writing_leaves_one_whole_run(tmp_path, engine):
    _engine_ready(engine)
    proc, out = _start(tmp_path, *ENGINES[engine], n=TEAM[engine], T=0.25)
    # The figures are drawn after the summary: the writing phase, rank 0 alone.
    _wait_for(lambda: _staged(out, "summary.json") or out.exists() or proc.poll() is not None)
    code, stderr, _ = _stop(proc, signal.SIGINT)
    assert _leftovers(out) == []
    if code == 0:  # it had finished
        assert _summary(out)["complete"] is True
        return
    line = _one_line(stderr)
    assert code == 130, (code, stderr)
    if out.exists():  # swapped in before the signal arrived: complete, and said so
        assert _summary(out)["complete"] is True
        assert "complete" in line, line
    else:
        assert "as it was before this run" in line, line


@pytest.mark.parametrize("engine", list(ENGINES))
def test_after_the_swap_says_the_run_is_complete(tmp_path, engine):
    _engine_ready(engine)
    proc, out = _start(tmp_path, *ENGINES[engine], n=TEAM[engine], T=0.25)
    _wait_for(lambda: out.exists() or proc.poll() is not None)
    code, stderr, _ = _stop(proc, signal.SIGINT)
    assert _leftovers(out) == []
    assert _summary(out)["complete"] is True
    if code != 0:
        line = _one_line(stderr)
        assert code == 130 and "run is complete" in line, line


def test_interrupt_note_after_the_swap_is_added_once(tmp_path):
    # The library's side of the last case: an interruption raised once the
    # folder is in place carries the note that the CLI prints.
    from khop.results.files import AFTER_SWAP
    from khop.results.folder import complete_in

    with pytest.raises(KeyboardInterrupt) as caught, complete_in(tmp_path / "x"):
        with complete_in(tmp_path / "x"):
            raise KeyboardInterrupt
    assert caught.value.__notes__ == [f"{AFTER_SWAP} {tmp_path / 'x'}"]
    with pytest.raises(ValueError) as error, complete_in(tmp_path / "x"):
        raise ValueError("a failure is not an interruption")
    assert not getattr(error.value, "__notes__", None)


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_ranks_show_progress_on_a_terminal(tmp_path):
    pytest.importorskip("mpi4py")
    import pty

    scenario = tmp_path / "slow.toml"
    scenario.write_text(SLOW.format(n=300, T=6.0))
    leader, follower = pty.openpty()
    proc = subprocess.Popen(
        [PYTHON, "-m", "khop", "run", str(scenario), "--out", str(tmp_path / "o"),
         "--ranks", "2", "--no-figures"],
        cwd=tmp_path, stdout=follower, stderr=follower, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    os.close(follower)
    seen = b""
    while True:
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the terminal closed with the process
            break
        if not chunk:
            break
        seen += chunk
    proc.wait(timeout=120)
    os.close(leader)
    assert proc.returncode == 0, seen[-2000:]
    assert b"simulating slow" in seen, seen[-2000:]
