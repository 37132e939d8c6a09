"""Plan files (``khop plan``, ``khop agent PLAN``, ``khop merge``): the format and the commands.

A plan file is one agent's :class:`~khop.engines.deploy.plan.AgentPlan` with
its run's settings and endpoints: a preamble, a JSON header, raw float64 and
int64 arrays (:mod:`khop.engines.deploy.plan_file`).  Read back, every field
equals the original, every float bit for bit; a file that is not a plan, is
truncated or is of another version is refused with one line.  Four agents
started from their plan files alone (one in an empty folder) and merged with
``khop merge`` give the agents engine's floats bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import khop
from khop.cli.main import main
from khop.engines.deploy.launcher import INDEX_FILE, plan_file_names
from khop.engines.deploy.plan import agent_plans, read_plan, scenario_keys, write_plan
from khop.engines.deploy.plan_file import (
    MAGIC,
    PREAMBLE,
    RunParams,
    decode_plan,
    encode_plan,
    read_plan_file,
)
from khop.errors import KhopInputError

ROOT = Path(__file__).resolve().parents[1]
MIXED = ROOT / "examples" / "mixed-team.toml"
FIELDS = ("x", "u", "xhat", "uhat")


def same(a, b, where: str = "plan") -> None:
    """``a`` and ``b`` equal field by field: same types, arrays of the same dtype, shape and
    bytes (every float bit for bit, signs of zero included)."""
    assert type(a) is type(b), (where, type(a), type(b))
    if isinstance(a, np.ndarray):
        assert (a.dtype, a.shape) == (b.dtype, b.shape), where
        assert a.tobytes() == b.tobytes(), where
    elif dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):  # the derived ones too (FeedbackGains' RowGain)
            same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            same(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert np.float64(a).tobytes() == np.float64(b).tobytes(), where
    else:
        assert a == b, (where, a, b)


@pytest.fixture(scope="module")
def paper_system():
    return khop.build_system(khop.builtin_scenario("paper"))


@pytest.fixture(scope="module")
def mixed_system():
    scenario = khop.load_scenario(MIXED).replace(simulation={"method": "euler", "T": 0.2})
    return khop.build_system(scenario)


# ------------------------------------------------------------------ the format
@pytest.mark.parametrize("which", ["paper_system", "mixed_system"])
def test_a_plan_read_back_equals_the_original_field_by_field(which, request, tmp_path):
    system = request.getfixturevalue(which)
    labels = list(system.network.labels)
    run = RunParams(0x1234ABCD, "async", 0.75, "continue", system.scenario.name)
    for plan in agent_plans(system):
        ends = [f"tcp/10.0.0.{j}:7447" for j in plan.neighbours]
        path = write_plan(plan, tmp_path / f"{plan.index}.plan", labels=labels, run=run,
                          listen=f"tcp/0.0.0.0:{7000 + plan.index}", connect=ends[:1],
                          endpoints=ends)  # fmt: skip
        assert os.stat(path).st_mode & 0o777 == 0o600  # it holds the secret
        back = read_plan_file(path)
        same(plan, back.plan)
        same(plan, read_plan(path))
        assert back.run == run
        assert (back.listen, back.connect) == (f"tcp/0.0.0.0:{7000 + plan.index}", (ends[0],))
        assert back.neighbour_endpoints == tuple(ends)
        assert back.neighbour_labels == tuple(labels[j] for j in plan.neighbours)
        assert len(plan.secret) == 32 and len(plan.plan_set) == 16
    assert not list(tmp_path.glob(".*"))  # no temporary file left beside


def test_the_mixed_teams_models_keep_their_groups_and_floats(mixed_system, tmp_path):
    for plan in agent_plans(mixed_system):
        back = read_plan(write_plan(plan, tmp_path / "p.plan"))
        # Three target models, as distinct objects; the agent's own is one of the table's.
        assert len({id(m) for m in back.target_models}) == 3
        for a, b in zip(plan.target_models, back.target_models, strict=True):
            same(a, b)
        assert back.model.B is not None and back.model.B.shape == (4, 2)


def test_the_header_is_json_naming_every_array_by_offset_dtype_and_shape(paper_system):
    plan = agent_plans(paper_system, [1])[0]
    data = encode_plan(plan, labels=paper_system.network.labels)
    magic, version, _, h, d = PREAMBLE.unpack_from(data)
    assert (magic, version, len(data)) == (MAGIC, 1, PREAMBLE.size + h + d)
    assert (PREAMBLE.size + h) % 8 == 0  # the binary part starts 8-aligned
    head = json.loads(data[PREAMBLE.size : PREAMBLE.size + h])
    assert head["format"] == "khop agent plan" and head["label"] == 2 and head["n"] == 4
    assert head["neighbours"] == [{"index": 0, "label": 1, "endpoint": None},
                                  {"index": 2, "label": 3, "endpoint": None}]  # fmt: skip
    assert head["secret"] == plan.secret.hex() and head["listen"] is None
    x0 = head["x0"]
    assert x0["dtype"] == "<f8" and x0["shape"] == [2]
    body = data[PREAMBLE.size + h :]
    got = np.frombuffer(body, "<f8", 2, x0["offset"])
    assert got.tobytes() == plan.x0.tobytes()


def _cases(good: bytes) -> dict[str, tuple[bytes, str]]:
    other = bytearray(good)
    other[8:12] = (2).to_bytes(4, "little")
    flipped = bytearray(good)
    flipped[-3] ^= 0x40
    return {
        "magic": (b"# a scenario\nname = 'x'\n" + good[40:], "is not a khop agent plan"),
        "empty": (b"", "is not a khop agent plan"),
        "version": (bytes(other), "format version 2; this khop reads version 1"),
        "truncated-preamble": (good[:20], "truncated"),
        "truncated-header": (good[:200], "truncated"),
        "truncated-data": (good[:-1], "truncated"),
        "trailing": (good + b"\0" * 8, "corrupt"),
        "flipped": (bytes(flipped), "corrupt"),
    }


@pytest.mark.parametrize("case", list(_cases(b"\0" * 64)))
def test_a_bad_plan_is_refused_with_one_line(case, paper_system, tmp_path, capsys):
    pytest.importorskip("zenoh")  # khop agent asks for it first
    good = encode_plan(agent_plans(paper_system, [0])[0])
    data, says = _cases(good)[case]
    with pytest.raises(KhopInputError, match=says) as caught:
        decode_plan(data, "bad.plan")
    assert "\n" not in str(caught.value)
    path = tmp_path / "bad.plan"
    path.write_bytes(data)
    assert main(["agent", str(path), "--listen", "tcp/127.0.0.1:0"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and says in err and "Traceback" not in err


def test_reading_a_plan_builds_nothing_of_the_team(paper_system, tmp_path):
    """O(the file): no system, no engine, no graph library is imported to read one."""
    path = write_plan(agent_plans(paper_system, [2])[0], tmp_path / "p.plan")
    code = (
        "import sys; from khop.engines.deploy.plan_file import read_plan_file; "
        f"p = read_plan_file({str(path)!r}).plan; assert p.index == 2; "
        "bad = sorted({'khop.system', 'khop.engines.run', 'networkx', 'xarray', 'matplotlib'}"
        " & set(sys.modules)); assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_an_agent_from_a_scenario_derives_its_plan_set_from_the_text():
    text = khop.builtin_scenario("paper").text
    assert scenario_keys(text) == scenario_keys(text)
    assert scenario_keys(text) != scenario_keys(text + "\n")
    assert [len(v) for v in scenario_keys(text)] == [16, 32]


# ------------------------------------------------------------------ khop plan
def test_file_names_keep_to_safe_characters_and_never_meet():
    names = plan_file_names([1, "a b", "a_b", "A_B", "../x", "é"])
    assert names[:2] == ["agent-1.plan", "agent-a_b.plan"]
    assert len({n.lower() for n in names}) == 6
    assert all("/" not in n and not n.startswith(".") for n in names)


def test_khop_plan_writes_one_file_per_agent_and_an_index(tmp_path, capsys):
    text = """
name = "odd-labels"
[network]
edges = [["a/b", "a_b"], ["a_b", "c d"], ["c d", "e"]]
k = 2
[agents]
dim = 1
x0 = [[0.0], [1.0], [2.0], [3.0]]
[controller]
type = "consensus"
task_edges = [["a/b", "c d"], ["a_b", "e"]]
[simulation]
T = 0.05
dt = 1e-3
"""
    scenario = tmp_path / "s.toml"
    scenario.write_text(text)
    out = tmp_path / "plans"
    assert main(["plan", str(scenario), "--out", str(out), "--timeout", "3"]) == 0
    index = json.loads((out / INDEX_FILE).read_text())
    assert [a["label"] for a in index["agents"]] == ["a/b", "a_b", "c d", "e"]
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [INDEX_FILE, *(a["file"] for a in index["agents"])]
    )
    assert index["agents"][1]["neighbours"] == ["a/b", "c d"]
    assert index["agents"][1]["connect"] == ["a/b"] and index["timeout"] == 3.0
    sets = set()
    for entry in index["agents"]:
        got = read_plan_file(out / entry["file"])
        assert got.plan.label == entry["label"] and got.run.timeout == 3.0
        assert got.run.run == int(index["run"], 16) and got.listen is None
        sets.add(got.plan.plan_set.hex())
    assert sets == {index["plan_set"]}  # one plan set, one key
    # A previous plan set is replaced; a folder holding anything else is refused.
    assert main(["plan", str(scenario), "--out", str(out), "-q"]) == 0
    assert json.loads((out / INDEX_FILE).read_text())["plan_set"] != index["plan_set"]
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["plan", str(scenario), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "notes.txt" in err
    assert main(["plan", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "p2")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# ------------------------------------------------------------------ agents and khop merge
def _khop(*args, cwd=None, timeout=180) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "khop", *map(str, args)], cwd=cwd,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _free_ports(count: int) -> list[int]:
    held = [socket.socket() for _ in range(count)]
    try:
        for s in held:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in held]
    finally:
        for s in held:
            s.close()


def test_agents_started_from_their_plans_merge_into_the_agents_engines_run(tmp_path):
    pytest.importorskip("zenoh")
    import xarray as xr

    paper = khop.builtin_scenario("paper").text.replace("T = 15.0", "T = 0.5")
    scenario = tmp_path / "paper.toml"
    scenario.write_text(paper)
    plans, parts, alone = tmp_path / "plans", tmp_path / "parts", tmp_path / "alone"
    assert main(["plan", str(scenario), "--out", str(plans), "-q"]) == 0
    index = json.loads((plans / INDEX_FILE).read_text())
    alone.mkdir()
    shutil.copy(plans / index["agents"][0]["file"], alone / "mine.plan")
    ports = _free_ports(4)
    ends = {a["label"]: f"tcp/127.0.0.1:{p}" for a, p in zip(index["agents"], ports, strict=True)}
    procs = []
    for entry in index["agents"]:
        wiring = ["--listen", ends[entry["label"]]]
        if entry["connect"]:
            wiring += ["--connect", *(ends[label] for label in entry["connect"])]
        if entry["index"] == 0:  # its plan alone, in an empty folder: no scenario, no --parts
            procs.append(_khop("agent", "mine.plan", *wiring, cwd=alone))
        else:
            procs.append(_khop("agent", plans / entry["file"], *wiring, "--parts", parts))
    try:
        for proc in procs:
            out, err = proc.communicate(timeout=180)
            assert proc.returncode == 0, err
            assert json.loads(out.splitlines()[-1])["event"] == "done"
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    # The lone agent's parts went to results/<scenario name>/agents under its folder.
    made = alone / "results" / "paper-consensus" / "agents"
    assert sorted(p.name for p in made.iterdir()) == [
        f"agent-0.{s}" for s in ("delays", "json", "meta", "samples", "steps")
    ]
    for path in made.iterdir():  # collected from anywhere into one folder
        shutil.copy(path, parts)
    merged = _khop("merge", parts, "--plans", plans, "--out", tmp_path / "m", "--no-figures")
    out, err = merged.communicate(timeout=180)
    assert merged.returncode == 0, err
    assert "rounds/s" in out
    ref = _khop("run", scenario, "--engine", "agents", "--out", tmp_path / "a", "--no-figures",
                "-q")  # fmt: skip
    assert ref.wait(timeout=180) == 0
    with (
        xr.open_dataset(tmp_path / "m" / "results.nc") as m,
        xr.open_dataset(tmp_path / "a" / "results.nc") as a,
    ):
        assert m.attrs["engine"] == "deploy" and m.attrs["complete"] == 1
        for name in FIELDS:
            assert np.array_equal(m[name].values, a[name].values), name
    summary = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert summary["engine"]["outcome"] == "complete" and summary["engine"]["agents"] == 4
    assert (tmp_path / "m" / "report.html").exists()
    # Parts of another plan set (or a part missing) are refused, one line, exit 2.
    other = tmp_path / "other"
    assert main(["plan", str(scenario), "--out", str(other), "-q"]) == 0
    wrong = _khop("merge", parts, "--plans", other, "--out", tmp_path / "w")
    _, err = wrong.communicate(timeout=180)
    assert wrong.returncode == 2 and "plan sets" in err and len(err.strip().splitlines()) == 1
    (parts / "agent-3.samples").unlink()
    short = _khop("merge", parts, "--scenario", scenario, "--out", tmp_path / "w")
    _, err = short.communicate(timeout=180)
    assert short.returncode == 2 and "no part of agent 4" in err
    assert not (tmp_path / "w").exists()


def test_a_plan_starts_without_the_scenario_stack(paper_system, tmp_path):
    """``khop agent PLAN`` imports no system, engine or graph code (its start-up does not
    grow with the team): here it stops at an endpoint Zenoh refuses, after reading."""
    pytest.importorskip("zenoh")
    path = write_plan(agent_plans(paper_system, [0])[0], tmp_path / "p.plan")
    began = time.time()
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "khop", "agent", str(path),
         "--listen", "tcp/127.0.0.1:notaport", "--parts", str(tmp_path / "parts")],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert time.time() - began < 120
    lines = proc.stderr.splitlines()
    said = [line for line in lines if not line.startswith("import time:")]
    assert proc.returncode == 2 and len(said) == 1 and "cannot open its endpoints" in said[0]
    imported = {line.rsplit("|", 1)[-1].strip() for line in lines if line.startswith("import")}
    assert "khop.engines.deploy.plan_file" in imported
    assert not imported & {"khop.system", "khop.engines.run", "networkx", "xarray"}


def test_merge_tells_how_the_run_ended_from_what_the_agents_wrote(paper_system):
    from khop.engines.deploy.parts import AgentPart, facts_of_parts

    plans = agent_plans(paper_system)

    def part(info, steps=5):
        s = np.arange(steps)
        return AgentPart(s, *(np.zeros(0),) * 4, info, np.zeros(0), np.zeros(0))

    def done(status, lost=None):
        return {"status": status, "steps": 40, "mode": "sync", "wall_time": 1.5,
                "lost": lost or {}}  # fmt: skip

    ok = [part(done(0)) for _ in plans]
    facts = facts_of_parts(plans, ok, "sync", 2.0, "stop")
    assert (facts.outcome, facts.failure, facts.wall, facts.processes) == ("complete", None, 1.5, 4)
    # Agent 3 (index 2) killed: its neighbours 2 and 4 noticed it at rounds 41 and 40.
    killed = [part(done(3, {"2": 41})), part(done(3, {"2": 41})), part(None, 3),
              part(done(3, {"2": 40}))]  # fmt: skip
    facts = facts_of_parts(plans, killed, "sync", 0.5, "stop")
    assert facts.outcome == "lost" and facts.rounds.tolist() == [40, 40, 2, 40]
    assert facts.lost == [{"index": 2, "agent": 3, "round": 40, "noticed_by": [1, 2, 4],
                           "after": 0.5}]  # fmt: skip
    held = [part(done(0, {"2": 41})), part(done(0)), part(None, 3), part(done(0, {"2": 40}))]
    assert facts_of_parts(plans, held, "sync", 0.5, "continue").outcome == "degraded"
    dead = [part(done(0)), part(None), part(done(0)), part(done(143))]
    facts = facts_of_parts(plans, dead, "sync", 0.5, "stop")
    assert facts.outcome == "failed" and facts.failure == "agent 2 left no measures"
    stopped = [part(done(0)), part(done(143)), part(done(0)), part(done(0))]
    assert facts_of_parts(plans, stopped, "sync", 0.5, "stop").outcome == "interrupted"


@pytest.mark.parametrize(
    "change, says",
    [
        ({"index": 7}, "agent index 7 of a team of 4"),
        ({"neighbours": np.array([0, 0])}, "neighbour"),
        ({"x0": np.zeros(3)}, "x0"),
        ({"steps_total": 0}, "steps_total = 0"),
        ({"dt": -1.0}, "dt = -1.0"),
    ],
)
def test_a_plan_whose_parts_do_not_fit_is_refused(change, says, paper_system):
    """A well-formed file with an index beyond the team, a neighbour that is itself, a
    state of the wrong size or no steps: one line, before any agent runs on it."""
    plan = dataclasses.replace(agent_plans(paper_system, [0])[0], **change)
    with pytest.raises(KhopInputError, match=re.escape(says)) as caught:
        decode_plan(encode_plan(plan), "bad.plan")
    assert "\n" not in str(caught.value)


@pytest.mark.skipif(os.name != "posix", reason="file modes are POSIX")
def test_a_plan_others_may_read_is_refused(paper_system, tmp_path):
    """It holds the plan set's secret: group- or world-readable, it is refused (as ssh
    refuses such a key), in one line that says how to fix it."""
    path = write_plan(agent_plans(paper_system, [0])[0], tmp_path / "agent.plan")
    read_plan(path)  # 0600, as written
    path.chmod(0o644)
    with pytest.raises(KhopInputError, match=r"readable by others \(mode 0644\).*chmod 600"):
        read_plan(path)
