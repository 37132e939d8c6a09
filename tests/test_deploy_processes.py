"""``khop deploy`` and ``khop agent``: real processes over Zenoh on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from khop.scenario.spec import builtin_scenario

pytest.importorskip("zenoh")

PAPER = builtin_scenario("paper").text


def _khop(*args, timeout=120, cwd=None, tmp=None) -> subprocess.CompletedProcess:
    """``khop *args``; with ``tmp``, the launcher's private folder (and so its agents' plan
    files, on their command lines) goes under ``tmp``."""
    env = None if tmp is None else {**os.environ, "TMPDIR": str(tmp)}
    return subprocess.run(
        [sys.executable, "-m", "khop", *map(str, args)],
        capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env,
    )  # fmt: skip


def _agents_of(marker: str) -> list[int]:
    """Pids of ``khop agent`` processes whose command line mentions ``marker``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [w.decode(errors="replace") for w in cmd]
        if "agent" in words and any(marker in w for w in words) and "khop" in words:
            found.append(int(entry.name))
    return found


def _scenario(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_sync_deploy_of_the_paper_scenario_equals_the_agents_engine_bit_for_bit(tmp_path):
    import xarray as xr

    path = _scenario(tmp_path, PAPER.replace("T = 15.0", "T = 2.0"))
    done = _khop("deploy", path, "--out", tmp_path / "d", "--no-figures", tmp=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "rounds/s" in done.stdout and "link delay" in done.stdout
    ref = _khop("run", path, "--out", tmp_path / "a", "--no-figures", "-q", "--engine", "agents")
    vec = _khop("run", path, "--out", tmp_path / "v", "--no-figures", "-q")
    assert ref.returncode == 0 and vec.returncode == 0
    with (
        xr.open_dataset(tmp_path / "d" / "results.nc") as d,
        xr.open_dataset(tmp_path / "a" / "results.nc") as a,
        xr.open_dataset(tmp_path / "v" / "results.nc") as v,
    ):
        assert d.attrs["engine"] == "deploy" and d.attrs["complete"] == 1
        for name in ("x", "u", "xhat", "uhat"):
            assert np.array_equal(d[name].values, a[name].values), name
            np.testing.assert_allclose(d[name].values, v[name].values, rtol=0, atol=1e-9)
    info = json.loads((tmp_path / "d" / "summary.json").read_text())["engine"]
    assert info["outcome"] == "complete" and info["processes"] == 4
    wire = info["wire"]
    assert wire["bytes_equal_8_floats_plus_headers"] and not wire["dropped"]
    assert wire["per_agent_per_round"]["messages"]["median"] == pytest.approx(3, abs=0.01)
    assert info["link_delay_s"]["median"] > 0 and info["link_delay_s"]["p99"] >= 0
    assert not _agents_of(str(tmp_path))


def test_killing_one_agent_is_reported_by_its_neighbours_and_ends_the_run(tmp_path):
    """Six agents on a ring; agent 3 is killed mid-run: its neighbours notice within the
    timeout, the run stops with exit 1 naming agent and round, and no agent is left."""
    text = """
name = "ring"
[network]
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 1]]
k = 3
[agents]
dim = 1
x0 = { uniform = [-1.0, 1.0] }
[controller]
type = "consensus"
task_edges = [[1, 3], [2, 5], [4, 6]]
[simulation]
T = 60.0
dt = 1e-3
record_every = 10
"""
    path = _scenario(tmp_path, text)
    launcher = subprocess.Popen(
        [sys.executable, "-m", "khop", "deploy", str(path), "--out", str(tmp_path / "d"),
         "--timeout", "0.5", "--no-figures"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "TMPDIR": str(tmp_path)},  # the agents' plans: under tmp_path
    )  # fmt: skip
    try:
        deadline = time.time() + 60
        victim = None
        while time.time() < deadline and victim is None:
            time.sleep(0.5)
            for pid in _agents_of(str(tmp_path)):
                words = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                if any(w.endswith(b"/agent-3.plan") for w in words):  # khop agent PLAN
                    victim = pid
        assert victim is not None, "agent 3 never started"
        time.sleep(4.0)  # well into the run
        os.kill(victim, signal.SIGKILL)
        out, err = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 1, err
    noticed = [line for line in err.splitlines() if "is silent" in line]
    assert noticed and "agent 3" in noticed[0]
    assert "agent 3 fell silent at round" in err
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    info = summary["engine"]
    assert info["outcome"] == "lost" and summary["complete"] is False
    lost = info["lost"][0]
    assert lost["agent"] == 3 and set(lost["noticed_by"]) <= {2, 4} and lost["round"] > 0
    assert lost["after"] < 1.0  # silence measured by the neighbour that noticed
    assert not _agents_of(str(tmp_path))


def test_async_deploy_of_the_paper_scenario_converges_as_the_simulator_does(tmp_path):
    path = _scenario(tmp_path, PAPER)
    done = _khop("deploy", path, "--out", tmp_path / "d", "--mode", "async", "--no-figures")
    assert done.returncode == 0, done.stderr
    ref = _khop("run", path, "--out", tmp_path / "v", "--no-figures", "-q")
    assert ref.returncode == 0
    got = json.loads((tmp_path / "d" / "summary.json").read_text())
    want = json.loads((tmp_path / "v" / "summary.json").read_text())
    for a, b in zip(got["agents"], want["agents"], strict=True):
        if b["estimators"] and b["state_first_below_at"] is not None:  # below 1e-2 in simulation
            # Reached, as in the simulator; where it then sits on the floor moves with
            # the real delays (the machine's load), so the final value is not held to it.
            assert a["state_first_below_at"] is not None, a["label"]
    info = got["engine"]
    assert info["mode"] == "async" and info["message_age_s"]["count"] > 0
    assert info["link_delay_s"]["median"] > 0 and info["link_delay_s"]["p99"] > 0


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    path = _scenario(tmp_path, PAPER.replace("T = 15.0", "T = 0.1"))
    unknown = _khop("agent", path, "--id", "9", "--parts", tmp_path / "p")
    assert unknown.returncode == 2 and "--id '9' is not an agent" in unknown.stderr
    assert len(unknown.stderr.strip().splitlines()) == 1
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        taken = _khop("agent", path, "--id", "1", "--listen", f"tcp/127.0.0.1:{port}",
                      "--parts", tmp_path / "p")  # fmt: skip
    assert taken.returncode == 2 and "cannot open its endpoints" in taken.stderr
    assert len(taken.stderr.strip().splitlines()) == 1
    implicit = _scenario(
        tmp_path, PAPER.replace('method = "euler"', 'method = "implicit"'), "i.toml"
    )
    refused = _khop("deploy", implicit, "--out", tmp_path / "i")
    assert refused.returncode == 2 and "implicit" in refused.stderr
    assert not (tmp_path / "i").exists()
