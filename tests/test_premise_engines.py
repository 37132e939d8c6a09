"""Every engine measures the theorems' premises at every step, as the local engine does.

The agents engine (every agent's own update) and a sync ``khop deploy`` equal
the local engine's measures bit for bit; the MPI engine's per-agent measures
do too, and its per-interval ``||v||`` bound is the ranks' combination, an
upper bound of one process's.  A run stopped early keeps the steps measured.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest

import khop
from khop.engines.deploy.engine import AgentsEngine
from khop.engines.deploy.parts import (
    PartWriter,
    premises_of_steps,
    read_part,
    read_steps,
    sample_width,
)
from khop.engines.deploy.plan import agent_plans
from khop.engines.local import LocalEngine
from khop.results.premises import PremiseMeasures, monitor_for
from khop.results.trajectory import ArrayRecorder, run_length, step_times
from khop.scenario.spec import builtin_scenario

FIELDS = PremiseMeasures.PER_AGENT + ("disturbance_interval",)


def paper(T: float = 0.5):
    return builtin_scenario("paper").replace(simulation={"T": T})


@pytest.fixture(scope="module")
def system():
    return khop.build_system(paper())


@pytest.fixture(scope="module")
def local(system):
    return khop.simulate(system)


def same_measures(got: PremiseMeasures, want: PremiseMeasures, fields=FIELDS) -> None:
    assert got is not None and want is not None
    assert got.steps == want.steps
    for name in fields:
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert np.array_equal(a, b, equal_nan=True), name


def premise_fields(summary) -> dict:
    """The summary's premises: over all agents, and each agent's premise columns."""
    keys = ("premise", "_sup", "_sup_at", "box_excess", "input_box_bound", "euler_excess")
    rows = [
        {k: v for k, v in agent.items() if any(key in k for key in keys)}
        for agent in summary["agents"]
    ]
    assert all(rows), "the agents' rows carry no premise fields"
    return {"premises": summary["premises"], "agents": rows}


def recorder_for(system) -> ArrayRecorder:
    sim = system.scenario.simulation
    total, record_at = run_length(sim.T, sim.dt, sim.record_every)
    n, pairs, dim = system.network.n, system.structure.n_pairs, system.model.dim
    return ArrayRecorder(step_times(record_at, sim.dt), n, pairs, dim, total)


# ------------------------------------------------------------------ agents engine
def test_the_agents_engine_measures_the_premises_of_the_local_engine_bit_for_bit(system, local):
    got = khop.simulate(paper(), engine="agents")
    assert local.trajectory.premises.steps == round(0.5 / 1e-3)
    same_measures(got.trajectory.premises, local.trajectory.premises)
    assert premise_fields(got.summary()) == premise_fields(local.summary())
    assert got.summary()["premises"]["measured"] == "every step"


def test_an_agents_run_stopped_early_keeps_the_steps_it_measured(system):
    def progress(done, total):
        if done >= 200:
            raise KeyboardInterrupt

    measured = []
    for engine in (LocalEngine(), AgentsEngine()):
        recorder = recorder_for(system)
        with pytest.raises(KeyboardInterrupt):
            engine.run(system, recorder, progress)
        measured.append(recorder.premises)
    local, agents = measured
    assert local.steps == 199  # the step after the last one measured raised
    same_measures(agents, local)


# ------------------------------------------------------------------ MPI on threads
def on_threads(*args, **kwargs):
    """:func:`tests.test_mpi.on_threads`: ranks as threads, every collective checked."""
    pytest.importorskip("pymetis")
    pytest.importorskip("mpi4py")
    from tests.test_mpi import on_threads as run

    return run(*args, **kwargs)


def striped(structure, parts):
    return np.arange(structure.network.n) % parts


def one_idle(structure, parts):
    return np.arange(structure.network.n) % 2  # rank 2 owns nothing


@pytest.mark.parametrize("ranks, split", [(1, None), (2, None), (3, "striped"), (3, "one_idle")])
def test_mpi_ranks_combine_to_the_one_process_premises(system, local, monkeypatch, ranks, split):
    if split is not None:
        monkeypatch.setattr("khop.engines.mpi.engine._partition", globals()[split])
    results = on_threads(system, ranks)
    assert all(r is None for r in results[1:])
    got, want = results[0].trajectory.premises, local.trajectory.premises
    same_measures(got, want, PremiseMeasures.PER_AGENT)  # per agent: the same steps, rows
    v, ref = got.disturbance_interval, want.disturbance_interval
    assert v.shape == ref.shape and np.isfinite(v).all()
    assert np.all(v >= ref * (1 - 1e-12))  # the ranks' shares combined bound the whole
    if ranks == 1:
        assert np.array_equal(v, ref)
    assert premise_fields(results[0].summary()) == premise_fields(local.summary())


def test_an_mpi_run_that_fails_keeps_the_premises_measured_on_every_rank(system, monkeypatch):
    from khop.engines.mpi import RankFailure
    from khop.stepping.methods import METHODS, Method

    chosen = METHODS["euler"]
    counter = {"n": 0}

    def step(loop, aux, state, dt, u):  # rank 1's step 5 fails
        if threading.current_thread().name == "rank1":
            if counter["n"] == 5:
                raise khop.KhopInputError("injected failure")
            counter["n"] += 1
        return chosen.step(loop, aux, state, dt, u)

    monkeypatch.setitem(METHODS, "euler", Method("euler", chosen.init, step, chosen.description))
    recorder = recorder_for(system)
    # Every rank is handed it (rank 0's is used): none makes the default recorder's checkpoint.
    results = on_threads(system, 3, {r: {"recorder": recorder} for r in range(3)})
    assert all(isinstance(r, RankFailure) for r in results)
    monkeypatch.setitem(METHODS, "euler", chosen)
    # Every rank measured steps 0..5 (rank 1 failed in the step after measuring step 5).
    want = khop.simulate(system.with_simulation(T=0.005)).trajectory.premises
    same_measures(recorder.premises, want, PremiseMeasures.PER_AGENT)


def test_an_mpi_run_stopped_by_a_signal_keeps_the_premises_of_one_process_stopped_so(system):
    pytest.importorskip("pymetis")
    pytest.importorskip("mpi4py")
    from khop.engines.mpi import RankFailure
    from khop.engines.mpi.engine import prepare_rank, run_rank
    from khop.engines.mpi.loop import StopRequest
    from tests.test_mpi import ranks_as_threads

    def interrupt(done, total):
        if done >= 100:
            raise KeyboardInterrupt

    one = recorder_for(system)
    with pytest.raises(KeyboardInterrupt):
        LocalEngine().run(system, one, interrupt)
    stop, recorder = StopRequest(), recorder_for(system)

    def ask(done, total):  # what rank 0's signal handler does, at the same step
        if done >= 100:
            stop.signum = 2

    def rank_main(r, transport):
        setup = prepare_rank(system, transport)
        extra = {"recorder": recorder, "progress": ask, "stop": stop} if r == 0 else {}
        return run_rank(system, transport, setup, **extra)

    out = ranks_as_threads(3, rank_main)  # fails if a rank hangs or the collectives differ
    assert all(isinstance(e, RankFailure) and e.kind == "interrupted" for e in out)
    assert recorder.premises.steps == one.premises.steps == 99
    same_measures(recorder.premises, one.premises, PremiseMeasures.PER_AGENT)


MPIEXEC = Path(sys.executable).parent / "mpiexec"


@pytest.mark.skipif(not MPIEXEC.exists(), reason="no mpiexec beside this Python")
def test_khop_run_on_2_mpi_ranks_writes_the_local_premises(local, tmp_path):
    pytest.importorskip("pymetis")
    pytest.importorskip("mpi4py")
    path = tmp_path / "s.toml"
    path.write_text(paper().text)
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [str(MPIEXEC), "-n", "2", sys.executable, "-m", "khop", "run", str(path),
         "--engine", "mpi", "--out", "out", "--no-figures", "--json"],
        cwd=tmp_path, env=dict(os.environ, PYTHONPATH=str(root / "src")),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout)
    want = json.loads(json.dumps(local.summary().to_dict()))
    assert (got["engine"]["name"], got["engine"]["ranks"]) == ("mpi", 2)
    assert sum(got["engine"]["rank_pairs"]) == local.system.structure.n_pairs
    assert premise_fields(got) == premise_fields(want)
    assert got["premises"]["measured"] == "every step" and got["premises"]["steps"] == 500


# ------------------------------------------------------------------ deploy's merge
def write_parts(folder, system, trajectory, *, upto=None):
    """Each agent's ``.steps`` and ``.samples`` from a run recorded at every step."""
    plans = agent_plans(system)
    record = set(plans[0].record_at.tolist())
    for plan in plans:
        writer = PartWriter(folder, plan)
        last = len(trajectory.t) if upto is None else upto.get(plan.index, len(trajectory.t))
        for k in range(last):
            x, u = trajectory.x[k, plan.index], trajectory.u[k, plan.index]
            xhat, uhat = trajectory.xhat[k, plan.pair_rows], trajectory.uhat[k, plan.pair_rows]
            writer.step(k, x, u, xhat, uhat, sample=k in record)
        writer.finish({"steps": last}, [], [])
    return plans


def test_deploys_merge_replays_every_step_in_chunks(system, local, tmp_path):
    every = khop.simulate(system.with_simulation(record_every=1))  # every step's arrays
    plans = write_parts(tmp_path, system, every.trajectory)
    for plan in plans:
        rows = read_steps(tmp_path, plan, 0, 10**9)
        assert rows.shape == (501, sample_width(plan))
        assert np.array_equal(rows[:, 0], np.arange(501))
        part = read_part(tmp_path, plan)  # the samples: every 10th step of the same rows
        assert np.array_equal(rows[part.steps], np.fromfile(
            tmp_path / f"agent-{plan.index}.samples").reshape(len(part.steps), -1))  # fmt: skip
    got = premises_of_steps(system, plans, tmp_path, set(), batch=1)  # 64-step chunks
    same_measures(got, local.trajectory.premises)


def test_deploys_merge_stops_at_the_fewest_steps_and_holds_a_lost_agent(system, tmp_path):
    every = khop.simulate(system.with_simulation(record_every=1)).trajectory
    plans = write_parts(tmp_path, system, every, upto={2: 100})
    # Stopped: the steps every agent wrote.
    got = premises_of_steps(system, plans, tmp_path, set())
    want = khop.simulate(system.with_simulation(T=0.099)).trajectory.premises
    same_measures(got, want, PremiseMeasures.PER_AGENT)
    # Degraded: agent 2 lost after step 99 is held there, the others measured to the end.
    got = premises_of_steps(system, plans, tmp_path, {2})
    monitor = monitor_for(system, plans[0].record_at)
    rows = plans[2].pair_rows
    for k in range(len(every.t)):
        x, u, xhat, uhat = (a[k].copy() for a in (every.x, every.u, every.xhat, every.uhat))
        held = min(k, 99)
        x[2], u[2] = every.x[held, 2], every.u[held, 2]
        xhat[rows], uhat[rows] = every.xhat[held, rows], every.uhat[held, rows]
        monitor.update(k, x, u, xhat, uhat)
    same_measures(got, monitor.finish())
    # Nothing written by an agent: not measured.
    (tmp_path / "agent-0.steps").write_bytes(b"")
    assert premises_of_steps(system, plans, tmp_path, set()) is None


def test_a_buffered_steps_stream_reaches_as_far_as_the_samples(system, tmp_path):
    plan = agent_plans(system)[0]
    writer = PartWriter(tmp_path, plan)
    z, est = np.zeros(plan.dim), np.zeros((len(plan.targets), plan.dim))
    for k in range(25):
        writer.step(k, z + k, z, est, est, sample=k % 10 == 0)
    # Not closed (as if killed): the stream holds at least every step up to the last sample.
    width = 8 * sample_width(plan)
    written = (tmp_path / "agent-0.steps").stat().st_size
    assert written % width == 0 and written // width >= 21
    writer.finish({}, [], [])
    assert read_steps(tmp_path, plan, 0, 100).shape[0] == 25


# ------------------------------------------------------------------ deploy processes
def test_a_sync_deploy_measures_the_premises_of_the_agents_engine(tmp_path):
    pytest.importorskip("zenoh")
    from khop.engines.deploy.launcher import DeployEngine, DeployOptions

    scenario = paper(0.3)
    path = tmp_path / "s.toml"
    path.write_text(scenario.text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        system = khop.build_system(khop.load_scenario(path))
    got = khop.simulate(system, engine=DeployEngine(str(path), DeployOptions()))
    want = khop.simulate(system, engine="agents")
    assert got.trajectory.engine["outcome"] == "complete"
    same_measures(got.trajectory.premises, want.trajectory.premises)
    assert premise_fields(got.summary()) == premise_fields(want.summary())


def test_a_signal_after_the_last_step_is_held_until_every_rank_left_the_collectives(system):
    """Rank 0 asked to stop once the loop has ended (in settle or the premise gather): the
    others are not left waiting in a collective; rank 0 then unwinds, its record incomplete."""
    pytest.importorskip("pymetis")
    pytest.importorskip("mpi4py")
    from khop.engines.mpi import RankFailure
    from khop.engines.mpi.engine import prepare_rank, run_rank
    from khop.engines.mpi.loop import StopRequest
    from tests.test_mpi import ranks_as_threads

    stop, recorder = StopRequest(), recorder_for(system)

    def ask(done, total):  # the progress call after the very last step
        if done == total:
            stop.signum = 15

    def rank_main(r, transport):
        setup = prepare_rank(system, transport)
        extra = {"recorder": recorder, "progress": ask, "stop": stop} if r == 0 else {}
        return run_rank(system, transport, setup, **extra)

    out = ranks_as_threads(3, rank_main)  # fails if a rank hangs or the collectives differ
    assert isinstance(out[0], RankFailure) and out[0].kind == "interrupted"
    assert out[0].message == "15" and out[1] is None and out[2] is None
    total = int(round(system.scenario.simulation.T / system.scenario.simulation.dt))
    assert recorder.premises is not None and recorder.premises.steps == total
