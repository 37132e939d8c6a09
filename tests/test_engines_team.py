"""Heterogeneous teams (``m < N``, three models) on the agents, deploy and MPI engines.

``examples/mixed-team.toml``: twelve planar double integrators (N = 4) in
three groups, pushed through their velocities (B = [0; I / m_i], m = 2),
one group with a tanh drag.  Each engine must give ``khop run``'s floats:
the agents engine and the deployed processes move every state as N floats
and every input as m, each agent stepping its own model and applying its own
gains, each observer propagating its target's model; an MPI rank renumbers
its agents, so its team must keep each one's model.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import khop
from khop.control.agent import communication_load
from khop.engines.deploy.engine import WireCount, simulate_agents
from khop.engines.deploy.parts import PartWriter, read_part, read_steps, sample_width, split_rows
from khop.engines.deploy.plan import agent_plans, read_plan, write_plan
from khop.engines.deploy.runtime import AgentRuntime
from khop.engines.deploy.wire import HEADER_BYTES, Kind
from khop.engines.local import integrate
from khop.results.trajectory import ArrayRecorder, run_length, step_times

ROOT = Path(__file__).resolve().parents[1]
MIXED = ROOT / "examples" / "mixed-team.toml"
FIELDS = ("x", "u", "xhat", "uhat")


def mixed(method: str = "euler", T: float = 0.2):
    """The mixed team, short."""
    return khop.load_scenario(MIXED).replace(simulation={"T": T, "dt": 1e-3, "method": method})


@pytest.fixture(scope="module")
def system():
    return khop.build_system(mixed())


def test_the_scenario_is_a_mixed_team_with_fewer_inputs_than_states(system):
    team = system.team
    assert len(team.models) == 3 and team.dim == 4 and team.input_dim == 2
    assert sorted(set(team.group.tolist())) == [0, 1, 2]
    assert any(m.nonlinearity == "tanh" for m in team.models)


# ------------------------------------------------------------------ plans and the wire
def test_a_plan_file_carries_each_agents_and_each_targets_model_exactly(system, tmp_path):
    team, ctrl = system.team, system.controller
    for plan in agent_plans(system):
        path = tmp_path / f"plan-{plan.index}.plan"
        write_plan(plan, path)
        back = read_plan(path)
        assert (back.dim, back.input_dim) == (4, 2)
        wanted = [team.model_of(plan.index)] + [team.model_of(int(l)) for l in plan.targets]
        got = [back.model, *back.target_models]
        assert len(got) == 1 + len(back.targets)
        for a, b in zip(got, wanted, strict=True):
            assert (a.name, a.nonlinearity) == (b.name, b.nonlinearity)
            for name in ("A", "B", "amplitude"):
                x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
                assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
        # The targets differ in model (a ring of three groups, k = 3: every group is a target).
        assert len({id(m) for m in plan.target_models}) == 3
        mine = ctrl.gains.of(plan.index)
        for name in ("feedback", "damping"):
            assert getattr(back.law.gains, name).shape == (2, 4)
            assert np.array_equal(getattr(back.law.gains, name), getattr(mine, name))
        assert back.uhat0.shape == (len(back.targets), 2)
        # An agent rebuilt from the file steps exactly as from the plan in memory.
        one, two = AgentRuntime(plan), AgentRuntime(back)
        for r in (one, two):
            r.control()
            r.advance()
        for name in ("x", "u", "xhat", "uhat"):
            assert np.array_equal(getattr(one, name), getattr(two, name)), name


def test_a_round_carries_n_floats_a_state_and_m_an_input(system):
    plans = agent_plans(system)
    N, m = system.team.dim, system.team.input_dim
    load = communication_load(system.structure, N, m)
    assert [p.round_floats() for p in plans] == load.floats_sent().tolist()
    assert sum(p.round_floats(incoming=True) for p in plans) == load.floats_total
    for plan in plans:
        for link in plan.links:
            other = plans[link.peer].links[plans[link.peer].position(plan.index)]
            relays, shared = len(link.relay_out), len(link.shared)
            assert link.floats(Kind.STATE, 0, N, m) == N
            assert link.floats(Kind.STATE, 1, N, m) == N + m * relays
            assert link.floats(Kind.INPUT, 1, N, m) == m + N * relays + (N + m) * shared
            assert link.floats(Kind.FULL, 1, N, m) == (N + m) * (1 + relays + shared)
            for kind in (Kind.STATE, Kind.INPUT, Kind.FULL):
                for r in (0, 1):
                    assert link.floats(kind, r, N, m) == other.floats(kind, r, N, m, incoming=True)


def test_an_agents_part_files_keep_n_state_and_m_input_floats(system, tmp_path):
    plan = agent_plans(system, [4])[0]
    eta = len(plan.targets)
    assert sample_width(plan) == 1 + (1 + eta) * (4 + 2)
    rng = np.random.default_rng(0)
    rows = [(rng.normal(size=4), rng.normal(size=2), rng.normal(size=(eta, 4)),
             rng.normal(size=(eta, 2))) for _ in range(3)]  # fmt: skip
    writer = PartWriter(tmp_path, plan)
    for k, row in enumerate(rows):
        writer.step(k, *row, sample=k != 1)
    writer.finish({"agent": plan.index}, [], [])
    part = read_part(tmp_path, plan)
    assert part.steps.tolist() == [0, 2]
    steps = split_rows(read_steps(tmp_path, plan, 0, 3), plan)
    for f, name in enumerate(FIELDS):
        assert np.array_equal(getattr(part, name), np.stack([rows[0][f], rows[2][f]]))
        assert np.array_equal(steps[f], np.stack([row[f] for row in rows])), name


# ------------------------------------------------------------------ the agents engine
def test_the_agents_engine_equals_the_local_engine_bit_for_bit(system):
    sim = system.scenario.simulation
    total, rec = run_length(sim.T, sim.dt, sim.record_every)
    want = integrate(system.loop, system.initial_state(), sim.T, sim.dt,
                     record_every=sim.record_every)  # fmt: skip
    n, pairs = system.network.n, system.structure.n_pairs
    wire = WireCount(n)
    recorder = ArrayRecorder(step_times(rec, sim.dt), n, pairs, 4, total, 2)
    got = simulate_agents(system, recorder, wire=wire)
    for name in FIELDS:
        a, b = getattr(want, name), getattr(got, name)
        assert a.shape == b.shape and np.array_equal(a, b), name
    assert got.u.shape[-1] == 2
    # Every round after the first carries communication_load's floats (N + m per item);
    # round 0's STATE has no relayed inputs yet, and a last STATE closes the run.
    plans = agent_plans(system)
    load = communication_load(system.structure, 4, 2)
    links = [link for p in plans for link in p.links]
    first = sum(link.floats(Kind.STATE, 0, 4, 2) + link.floats(Kind.INPUT, 0, 4, 2)
                for link in links)  # fmt: skip
    last = sum(link.floats(Kind.STATE, total, 4, 2) for link in links)
    assert load.floats_total - first == 2 * sum(len(link.relay_out) for link in links)
    floats = first + load.floats_total * (total - 1) + last
    assert int(wire.sent_floats.sum()) == floats
    messages = int(wire.sent_messages.sum())
    assert int(wire.sent_bytes.sum()) == HEADER_BYTES * messages + 8 * floats


def test_simulate_with_the_agents_engine_equals_khop_run_with_its_premises():
    scenario = mixed()
    local, agents = khop.simulate(scenario), khop.simulate(scenario, engine="agents")
    for name in FIELDS:
        assert np.array_equal(getattr(local.trajectory, name), getattr(agents.trajectory, name))
    a, b = local.summary().to_dict(), agents.summary().to_dict()
    for d in (a, b):
        d.pop("wall_time"), d.pop("engine")
    assert a == b


# ------------------------------------------------------------------ MPI
def _irregular(structure, parts):
    """Ranks that break the groups' pattern: local renumbering changes each index's group."""
    membership = np.array([0, 0, 1, 1, 1, 0, 1, 0, 0, 1, 0, 1])
    assert parts == 2 and structure.network.n == len(membership)
    return membership


@pytest.mark.parametrize("method", ["euler", "implicit"])
@pytest.mark.parametrize("split", ["metis", "irregular"])
def test_two_mpi_ranks_equal_one_process(monkeypatch, method, split):
    pytest.importorskip("pymetis")
    pytest.importorskip("mpi4py")
    from tests.test_mpi import on_threads, same_numbers

    if split == "irregular":
        monkeypatch.setattr("khop.engines.mpi.engine._partition", _irregular)
    system = khop.build_system(mixed(method))
    ref = khop.simulate(system)
    results = on_threads(system, 2)
    assert results[1] is None, results[1]
    got = results[0]
    assert isinstance(got, khop.SimulationResult), got
    for name in ("t", *FIELDS):
        a, b = getattr(got.trajectory, name), getattr(ref.trajectory, name)
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=name)
        # 48 pairs in blocks of 4: the implicit step batches each rank's blocks as one
        # process does, so both methods agree bit for bit here.
        assert np.array_equal(a, b), name
    a, b = got.summary().to_dict(), ref.summary().to_dict()
    for d in (a, b):
        d.pop("wall_time"), d.pop("engine")
    assert same_numbers(a, b, tol=0.0 if method == "euler" else 1e-9)


def test_a_ranks_team_keeps_each_local_agents_model(system):
    from khop.engines.mpi import local_part

    team, membership = system.team, _irregular(system.structure, 2)
    for rank in (0, 1):
        part = local_part(system, membership, rank, 2)
        local = part.loop.team
        assert local.n == part.n_own and local.models == team.models
        for a, i in enumerate(part.agents):
            assert local.model_of(a) is team.model_of(int(i))
            assert part.controller.gains.of(a) is system.controller.gains.of(int(i))
        st = part.loop.structure
        global_targets = system.structure.target[part.pairs]
        for p in range(st.n_pairs):
            assert local.model_of(int(st.target[p])) is team.model_of(int(global_targets[p]))


def test_khop_run_on_2_mpi_processes_equals_one_process(tmp_path):
    pytest.importorskip("pymetis")
    pytest.importorskip("mpi4py")
    import xarray as xr

    from tests.test_mpi import MPIEXEC, _mpiexec

    if not MPIEXEC.exists():
        pytest.skip("no mpiexec beside this Python")
    path = tmp_path / "mixed.toml"
    path.write_text(MIXED.read_text().replace("T = 20.0", "T = 0.2"))  # implicit, as shipped
    done = _mpiexec(2, str(path), "--engine", "mpi", "--out", "out", "--no-figures", "-q",
                    cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    want = khop.simulate(khop.load_scenario(path)).to_xarray()
    with xr.open_dataset(tmp_path / "out" / "results.nc") as got:
        assert got.attrs["engine"] == "mpi" and got["u"].shape[-1] == 2
        for name in FIELDS:
            np.testing.assert_allclose(got[name].values, want[name].values, rtol=0, atol=1e-12)
            assert np.array_equal(got[name].values, want[name].values), name


# ------------------------------------------------------------------ deploy (processes)
def _khop(*args, timeout=180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "khop", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip


def test_deploy_of_the_mixed_team_equals_khop_run(tmp_path):
    pytest.importorskip("zenoh")
    import xarray as xr

    text = MIXED.read_text().replace("T = 20.0", "T = 0.2")
    text = text.replace('method = "implicit"', 'method = "euler"')
    path = tmp_path / "mixed.toml"
    path.write_text(text)
    for mode in ("sync", "async"):
        done = _khop("deploy", path, "--out", tmp_path / mode, "--no-figures", "-q",
                     "--mode", mode)  # fmt: skip
        assert done.returncode == 0, done.stderr
    ran = _khop("run", path, "--out", tmp_path / "v", "--no-figures", "-q")
    assert ran.returncode == 0, ran.stderr
    agents = khop.simulate(khop.load_scenario(path), engine="agents").to_xarray()
    with (
        xr.open_dataset(tmp_path / "sync" / "results.nc") as d,
        xr.open_dataset(tmp_path / "async" / "results.nc") as a,
        xr.open_dataset(tmp_path / "v" / "results.nc") as v,
    ):
        assert d.attrs["engine"] == "deploy" and d.attrs["complete"] == 1
        assert a.attrs["complete"] == 1
        for name in FIELDS:
            assert d[name].shape == v[name].shape == a[name].shape
            np.testing.assert_allclose(d[name].values, v[name].values, rtol=0, atol=1e-12)
            assert np.array_equal(d[name].values, agents[name].values), name
        assert d["u"].shape[-1] == 2
    load = communication_load(khop.build_system(khop.load_scenario(path)).structure, 4, 2)
    for mode in ("sync", "async"):
        info = json.loads((tmp_path / mode / "summary.json").read_text())["engine"]
        assert info["outcome"] == "complete" and info["processes"] == 12
        wire = info["wire"]
        assert not wire["dropped"] and wire["bytes_equal_8_floats_plus_headers"]
        per = wire["per_agent_per_round"]["floats"]
        assert per["min"] == per["max"] == float(load.floats_sent().max())
    deployed, ran = (json.loads((tmp_path / f / "summary.json").read_text()) for f in ("sync", "v"))
    assert deployed["premises"] == ran["premises"]
