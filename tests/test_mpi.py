"""The MPI engine: the same run on several ranks as on one process, and one message on failure.

Two kinds of test.  In-process ones run the engine's ranks on threads
through :class:`ThreadTransport`, which also checks that every rank calls
the same collective each time (a mismatch would hang real MPI): the
partition's local rows against the 1-process step, and failures injected
on one rank.  The ``mpiexec`` ones run ``khop run --engine mpi`` on 2
processes (CI) and compare the files with :func:`khop.simulate` in this
process.
"""

from __future__ import annotations

import dataclasses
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
from khop.engines.mpi import RankFailure, check_ranks, local_part, partition_agents, simulate_mpi
from khop.engines.mpi.partition import block_work
from khop.stepping.methods import METHODS, Method

pytest.importorskip("pymetis")
mpi4py = pytest.importorskip("mpi4py")  # imports the package only: MPI is not started here

ROOT = Path(__file__).resolve().parents[1]
MPIEXEC = Path(sys.executable).parent / "mpiexec"
#: No mpiexec run in CI may take longer than this (seconds): a hang fails instead.
MPI_TIMEOUT = 120


def generated(n: int, *, method: str = "euler", T: float = 0.004, seed: int = 1, dt=1e-4):
    """A random geometric scenario: task partners 1, 2 and 3 hops away (both halo kinds)."""
    generator = (
        f'{{ type = "random_geometric", n = {n}, mean_degree = 10, seed = {seed}, '
        'component = "largest" }'
    )
    return khop.parse_scenario(
        f"""
name = "mpi-{n}"
[network]
generator = {generator}
k = 3
[controller]
task = {{ type = "hops", hops = [1, 2, 3], per_agent = 1, seed = 1 }}
[simulation]
T = {T}
dt = {dt}
method = "{method}"
record_every = 7
"""
    )


@pytest.fixture(scope="module")
def small():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        system = khop.build_system(generated(300))
    system.plant_dt_max()  # computed once: with_simulation copies it
    return system


# ------------------------------------------------------------------ threads as ranks
class ThreadTransport:
    """Ranks as threads: the engine's five collectives, each checked to match on all ranks."""

    def __init__(self, hub: dict, rank: int):
        self.hub, self.rank, self.size = hub, rank, hub["size"]

    def _meet(self, op: str, payload):
        hub = self.hub
        hub["slots"][self.rank] = (op, payload)
        hub["barrier"].wait()
        ops = {slot[0] for slot in hub["slots"]}
        slots = list(hub["slots"])
        hub["barrier"].wait()
        if len(ops) != 1:
            hub["mismatch"] = sorted(ops)
            raise AssertionError(f"ranks called different collectives: {sorted(ops)}")
        return [payload for _, payload in slots]

    def alltoallv(self, send, scounts, recv, rcounts):
        sent = self._meet("alltoallv", (send.copy(), np.asarray(scounts)))
        off = 0
        for buf, counts in sent:
            start = int(np.sum(counts[: self.rank]))
            seg = buf[start : start + int(counts[self.rank])]
            recv[off : off + len(seg)] = seg
            off += len(seg)
        assert off == int(np.sum(rcounts))

    def gatherv(self, send, recv, counts):
        parts = self._meet("gatherv", send.copy())
        if self.rank == 0:
            recv[:] = np.concatenate(parts)

    def allgather(self, obj):
        return self._meet("allgather", obj)

    def bcast(self, array):
        array[:] = self._meet("bcast", array.copy())[0]
        return array

    def abort(self, code):
        raise AssertionError("abort")


def ranks_as_threads(ranks: int, body) -> list:
    """``body(rank, transport)`` on ``ranks`` threads sharing a :class:`ThreadTransport` hub:
    each rank's return value, or the exception it raised.  Fails if a rank hangs or the
    ranks called different collectives."""
    hub = {"size": ranks, "slots": [None] * ranks, "barrier": threading.Barrier(ranks, timeout=60)}
    out: list = [None] * ranks

    def rank_main(r):
        try:
            out[r] = body(r, ThreadTransport(hub, r))
        except BaseException as exc:  # the test inspects it
            out[r] = exc

    threads = [threading.Thread(target=rank_main, args=(r,), name=f"rank{r}") for r in range(ranks)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not any(t.is_alive() for t in threads), "a rank hung"
    assert "mismatch" not in hub, hub.get("mismatch")
    return out


def on_threads(system, ranks: int, per_rank: dict | None = None) -> list:
    """``simulate_mpi`` on ``ranks`` threads: each rank's result, or the exception it raised."""
    return ranks_as_threads(
        ranks,
        lambda r, transport: simulate_mpi(system, transport, **(per_rank or {}).get(r, {})),
    )


def same_trajectory(a, b, *, bitwise: bool) -> None:
    for name in ("t", "x", "u", "xhat", "uhat"):
        got, want = getattr(a.trajectory, name), getattr(b.trajectory, name)
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, err_msg=name)
        if bitwise:
            assert np.array_equal(got, want), f"{name}: equal to 1e-12 but not bit for bit"


def striped(structure, parts):
    """Agent ``i`` on rank ``i % parts``: most task edges cross ranks (a heavy halo)."""
    return np.arange(structure.network.n) % parts


def one_idle(structure, parts):
    """Every agent on ranks 0 and 1: the other ranks own nothing and must still keep step."""
    return np.arange(structure.network.n) % 2


@pytest.mark.parametrize("method", ["euler", "implicit"])
@pytest.mark.parametrize(
    "ranks, split", [(1, "metis"), (3, "metis"), (4, "striped"), (3, "one_idle")]
)
def test_ranks_on_threads_equal_one_process(small, monkeypatch, method, ranks, split):
    if split != "metis":
        monkeypatch.setattr("khop.engines.mpi.engine._partition", globals()[split])
    system = small.with_simulation(method=method, T=0.004 if method == "euler" else 0.005)
    ref = khop.simulate(system)
    results = on_threads(system, ranks)
    assert all(r is None for r in results[1:])
    # Euler's rows do not depend on which rows are computed with them: bit for bit.  The
    # implicit method solves its per-target problems in padded batches of similar size,
    # and which blocks share a batch changes the last bits (docs/mpi.md).
    same_trajectory(results[0], ref, bitwise=method == "euler" or ranks == 1)
    got, want = results[0].summary().to_dict(), ref.summary().to_dict()
    got.pop("wall_time"), want.pop("wall_time")
    assert got.pop("engine") == {"name": "mpi", "ranks": ranks}
    assert want.pop("engine")["name"] == "local"
    assert same_numbers(got, want, tol=0.0 if method == "euler" else 1e-9)


def same_numbers(a, b, tol: float) -> bool:
    """``a == b`` for nested dicts and lists, floats to ``tol``."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_numbers(a[k], b[k], tol) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(same_numbers(x, y, tol) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or abs(a - b) <= tol
    return a == b


def test_partition_covers_every_agent_and_balances_work(small):
    st = small.structure
    membership = partition_agents(st, 4)
    assert membership.shape == (st.network.n,)
    assert set(np.unique(membership)) == {0, 1, 2, 3}
    work = np.bincount(membership, weights=block_work(st))
    assert work.max() <= 1.2 * work.mean()  # METIS' default imbalance is 3 %
    # Work: 1 per agent plus each block's pairs and terms, counted independently here.
    terms_per_pair = np.array([len(st.terms.sources_of(p)) for p in range(st.n_pairs)])
    expected = 1 + np.bincount(st.target, weights=1 + terms_per_pair, minlength=st.network.n)
    np.testing.assert_array_equal(block_work(st), expected)


def test_local_parts_split_pairs_and_halo_consistently(small):
    st, ctrl = small.structure, small.controller
    membership = striped(st, 3)
    parts = [local_part(small, membership, r, 3) for r in range(3)]
    # Whole target blocks, every pair exactly once.
    assert np.array_equal(np.sort(np.concatenate([p.pairs for p in parts])), np.arange(st.n_pairs))
    for p in parts:
        assert np.all(membership[st.target[p.pairs]] == p.rank)
        # What a rank receives is exactly what its controllers read from elsewhere.
        reads_x = set()
        reads_e = set()
        for i in p.agents:
            row = slice(ctrl.true_part.indptr[i], ctrl.true_part.indptr[i + 1])
            reads_x |= {j for j in ctrl.true_part.indices[row] if membership[j] != p.rank}
            row = slice(ctrl.estimate_part.indptr[i], ctrl.estimate_part.indptr[i + 1])
            reads_e |= {
                q for q in ctrl.estimate_part.indices[row] if membership[st.target[q]] != p.rank
            }
        assert set(np.concatenate(p.recv_agents).tolist()) == reads_x
        assert set(np.concatenate(p.recv_pairs).tolist()) == reads_e
        for s, q in enumerate(parts):  # and what the others send it
            assert np.array_equal(q.agents[q.send_agents[p.rank]], p.recv_agents[s])
            assert np.array_equal(q.pairs[q.send_pairs[p.rank]], p.recv_pairs[s])
    assert sum(len(a) for p in parts for a in p.recv_agents) > 0  # 1-hop task edges cross
    assert sum(len(a) for p in parts for a in p.recv_pairs) > 0  # and far ones


def test_more_ranks_than_agents_is_refused():
    with pytest.raises(khop.KhopInputError, match="at most 4 ranks"):
        check_ranks(5, 4)
    with pytest.raises(khop.KhopInputError, match="at least 1 rank"):
        check_ranks(0, 4)


# ------------------------------------------------------------------ failures
def _failing(method: str, rank: int, at_step: int):
    """METHODS[method] with a step that raises on thread ``rank{rank}`` at its step ``at_step``."""
    chosen = METHODS[method]
    counter = {"n": 0}

    def step(loop, aux, state, dt, u):
        if threading.current_thread().name == f"rank{rank}":
            if counter["n"] == at_step:
                raise khop.KhopInputError("injected failure")
            counter["n"] += 1
        return chosen.step(loop, aux, state, dt, u)

    return Method(method, chosen.init, step, chosen.description)


@pytest.mark.parametrize("method", ["euler", "implicit"])
@pytest.mark.parametrize("at_step", [0, 5, 39])  # the first, a middle and the last step
@pytest.mark.parametrize("rank", [0, 2])
def test_a_failure_on_one_rank_ends_all_with_its_message(small, monkeypatch, method, at_step, rank):
    monkeypatch.setitem(METHODS, method, _failing(method, rank, at_step))
    system = small.with_simulation(method=method, T=0.004)  # 40 steps
    results = on_threads(system, 3)
    for r, exc in enumerate(results):
        assert isinstance(exc, RankFailure), (r, exc)
        assert exc.rank == rank and exc.kind == "input"
        assert exc.message.endswith("injected failure")
        suffix = "" if rank == 0 else f" (MPI rank {rank})"
        assert str(exc.as_error()).endswith("injected failure" + suffix)


def test_a_failure_in_rank_0s_progress_reaches_every_rank(small):
    def progress(done, total):
        if done >= 20:
            raise OSError("disk full")

    results = on_threads(small.with_simulation(T=0.004), 3, {0: {"progress": progress}})
    assert all(isinstance(r, RankFailure) and r.kind == "internal" for r in results)
    assert all("OSError: disk full" in r.message for r in results)


def test_rank_0_failing_before_the_steps_releases_the_others(small):
    from khop.engines.mpi.engine import abandon, prepare_rank, run_rank

    def rank_main(r, transport):
        setup = prepare_rank(small, transport)
        if r == 0:  # e.g. its output folder cannot be written
            abandon(transport, setup, khop.KhopInputError("cannot write there"))
        else:
            run_rank(small, transport, setup)

    out = ranks_as_threads(3, rank_main)
    assert all(isinstance(e, RankFailure) and e.message.endswith("cannot write there") for e in out)


def test_a_divergence_is_reported_like_one_process(small):
    # Huge states on the agents of one rank only: that rank overflows first.
    membership = partition_agents(small.structure, 2)
    x0 = small.x0.copy()
    x0[membership == 1] = 1e306
    system = dataclasses.replace(small, x0=x0)
    system._cache.update(small._cache)
    with pytest.raises(khop.KhopInputError, match="diverged") as one:
        khop.simulate(system)
    results = on_threads(system, 2)
    assert all(isinstance(r, RankFailure) and r.kind == "input" for r in results)
    assert {r.message for r in results} == {results[0].message}
    assert results[0].rank in (0, 1)  # rank 0 may meet rank 1's huge states in the halo
    assert "the run diverged (overflow" in results[0].message
    assert str(one.value).split(" in step ")[1] == results[0].message.split(" in step ")[1]


# ------------------------------------------------------------------ the command line
def test_missing_mpi4py_is_refused_with_the_fix(monkeypatch, tmp_path, capsys):
    from khop.cli.main import main

    monkeypatch.setitem(sys.modules, "mpi4py", None)
    out = tmp_path / "out"
    assert main(["run", "paper", "--ranks", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "khop: error: the MPI engine needs mpi4py, which is not installed; pip install 'khop[mpi]'"
    ]
    assert not out.exists()


@pytest.mark.parametrize("ranks", ["0", "5"])
def test_bad_rank_counts_are_refused_before_any_work(tmp_path, capsys, ranks):
    from khop.cli.main import main

    out = tmp_path / "out"
    assert main(["run", "paper", "--ranks", ranks, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("khop: error: --ranks")
    assert not out.exists()


needs_mpiexec = pytest.mark.skipif(not MPIEXEC.exists(), reason="no mpiexec beside this Python")


def _mpiexec(ranks: int, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    command = [str(MPIEXEC), "-n", str(ranks), sys.executable, "-m", "khop", "run", *args]
    return subprocess.run(
        command, cwd=cwd, env=env, capture_output=True, text=True, timeout=MPI_TIMEOUT
    )


@needs_mpiexec
def test_2000_agents_on_2_ranks_equal_one_process(tmp_path):
    import xarray as xr

    scenario = generated(2000, T=0.02)
    path = tmp_path / "s.toml"
    path.write_text(scenario.text)
    done = _mpiexec(
        2, str(path), "--engine", "mpi", "--out", "out", "--no-figures", "--json", cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        ref = khop.simulate(khop.load_scenario(path))
    assert ref.system.network.n > 1900 and ref.trajectory.t.size > 3
    ds, want = xr.load_dataset(tmp_path / "out" / "results.nc"), ref.to_xarray()
    # Each rank built only its share (Euler): every recorded array bit for bit.
    for name in ("time", "x", "u", "xhat", "uhat", "state_error", "input_error"):
        assert np.array_equal(ds[name].values, want[name].values), name
    summary = json.loads(done.stdout)
    expected = ref.summary()
    for key in ("objective_error_final", "steps", "agents", "warnings"):
        assert summary[key] == expected[key]
    assert ds.attrs["engine"] == "mpi" and want.attrs["engine"] == "local"
    engine = summary["engine"]
    assert (engine["name"], engine["ranks"]) == ("mpi", 2)
    assert sum(engine["rank_pairs"]) == ref.system.structure.n_pairs  # each pair on one rank
    assert len(engine["rank_setup_s"]) == 2 and min(engine["rank_setup_s"]) > 0


@needs_mpiexec
def test_a_refused_scenario_under_mpi_prints_one_line_and_writes_nothing(tmp_path):
    scenario = khop.builtin_scenario("paper").replace(simulation={"dt": 0.5})
    path = tmp_path / "s.toml"
    path.write_text(scenario.text)
    done = _mpiexec(2, str(path), "--engine", "mpi", "--out", "out", cwd=tmp_path)
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("khop: error: ") and "dt" in lines[0], lines
    assert not (tmp_path / "out").exists()


@needs_mpiexec
def test_a_divergence_on_one_rank_ends_both_with_one_line(tmp_path):
    x0 = [[1.7e308, 1.7e308], [0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]  # overflows in step 0
    scenario = khop.builtin_scenario("paper").replace(agents={"x0": x0})
    path = tmp_path / "s.toml"
    path.write_text(scenario.text)
    done = _mpiexec(2, str(path), "--engine", "mpi", "--out", "out", cwd=tmp_path)
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    # Before the steps, rank 0 warns once that four agents are too few for ranks to pay.
    warned, lines = lines[:1], lines[1:]
    assert len(warned) == 1 and "ranks do not pay" in warned[0], warned
    assert len(lines) == 1 and lines[0].startswith("khop: error: "), lines
    assert "the run diverged (overflow" in lines[0] and "in step 0" in lines[0]
    assert not (tmp_path / "out").exists()


@needs_mpiexec
def test_ranks_launches_mpiexec(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "khop",
            "run",
            "paper",
            "--ranks",
            "2",
            "--out",
            "out",
            "--json",
            "--no-figures",
        ],
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=str(ROOT / "src")),
        capture_output=True,
        text=True,
        timeout=MPI_TIMEOUT,
    )
    assert done.returncode == 0, done.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        ref = khop.simulate(khop.builtin_scenario("paper"))
    got = json.loads(done.stdout)
    assert got["agents"] == ref.summary()["agents"]
    assert (tmp_path / "out" / "results.nc").exists()


def test_ranks_warn_below_the_pairs_where_they_pay():
    from khop.cli import mpi as cli_mpi

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cli_mpi._warn_small(cli_mpi.RANKS_MIN_PAIRS, 2)  # enough pairs: silent
        cli_mpi._warn_small(10, 1)  # one process: nothing to warn of
    with pytest.warns(khop.KhopWarning, match=r"2 MPI ranks for 999 pairs.*do not pay"):
        cli_mpi._warn_small(999, 2)
