"""Large-run output: norms always, full arrays within [output], streamed and interruptible files."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import xarray as xr

import khop
from khop.cli.main import main
from khop.engines.run import run_to_folder
from khop.errors import KhopInputError, KhopWarning
from khop.results import recording
from khop.results.recording import SampleRecorder, measure
from khop.results.trajectory import (
    PRIORITY_AGENTS,
    agent_sample_bytes,
    check_recording,
    measures_sample_bytes,
    plan_recording,
)
from khop.stepping import budget


def paper(T: float = 0.5, **output):
    sc = khop.builtin_scenario("paper").replace(simulation={"T": T})
    return sc.replace(output=output) if output else sc


def ring(n: int = 24, T: float = 0.2, **output):
    """A ring of ``n`` agents whose states are drawn from the seed: many targets."""
    sc = khop.parse_scenario(
        f"""
name = "ring"
[network]
generator = {{ type = "ring", n = {n} }}
k = 3
[controller]
task = {{ type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }}
[simulation]
T = {T}
dt = 1e-3
record_every = 5
"""
    )
    return sc.replace(output=output) if output else sc


def literal_norms(structure, true, estimate):
    """``||x~_l||`` from its definition, one agent and one estimate at a time."""
    out = np.zeros(true.shape[:2])
    for p, (l, i) in enumerate(zip(structure.target, structure.estimator, strict=True)):
        assert l != i
        out[:, l] += ((true[:, l] - estimate[:, p]) ** 2).sum(axis=-1)
    return np.sqrt(out)


def without(summary: dict, *keys) -> dict:
    """The summary but its wall-clock times (``wall_time``, the engine's ``setup_s``)."""
    out = {k: v for k, v in summary.items() if k not in ("wall_time", *keys)}
    if isinstance(out.get("engine"), dict):
        out["engine"] = {k: v for k, v in out["engine"].items() if k != "setup_s"}
    return out


# ----------------------------------------------------------------- equality
@pytest.mark.parametrize(
    ("chunk_bytes", "output"),
    [(None, {}), (3000, {}), (None, {"agents": [2], "max_bytes": 0})],
    ids=["whole", "chunks", "some-agents"],
)
def test_a_streamed_run_records_exactly_what_the_in_memory_run_does(
    tmp_path, monkeypatch, chunk_bytes, output
):
    """Whole, in chunks of a few samples each (3000 bytes: a dozen flushes), one agent's."""
    if chunk_bytes is not None:
        monkeypatch.setattr(recording, "CHUNK_BYTES", chunk_bytes)
    sc = paper(T=0.5, **output)
    memory = khop.simulate(sc)
    memory.save(tmp_path / "a", figures=False)
    streamed, written = run_to_folder(sc, tmp_path / "b", figures=False)
    a = xr.load_dataset(tmp_path / "a" / "results.nc")
    b = xr.load_dataset(written["results"])
    assert a.identical(b)
    assert without(memory.summary()) == without(streamed.summary())
    # The measures equal their literal definition, and the streamed result reads its file.
    st = memory.system.structure
    tr = khop.simulate(paper(T=0.5)).trajectory  # every array
    np.testing.assert_allclose(b["state_error"].values, literal_norms(st, tr.x, tr.xhat), 1e-14)
    np.testing.assert_array_equal(streamed.state_errors(), memory.state_errors())
    np.testing.assert_array_equal(streamed.trajectory.x[-1], memory.trajectory.x[-1])
    assert streamed.trajectory.source == tmp_path / "b" / "results.nc"


def test_measures_of_a_batch_are_those_of_its_samples_one_by_one():
    """Chunked, per-sample and whole-run measures agree bit for bit (dims 1 and 2)."""
    for dim in (1, 2):
        system = khop.build_system(ring(12).replace(agents={"dim": dim}))
        rng = np.random.default_rng(dim)
        s, n, p = 7, system.network.n, system.structure.n_pairs
        x, u = rng.normal(size=(s, n, dim)), rng.normal(size=(s, n, dim))
        xhat, uhat = rng.normal(size=(s, p, dim)), rng.normal(size=(s, p, dim))
        whole = measure(system, x, u, xhat, uhat)
        for k in range(s):
            one = measure(system, x[k : k + 1], u[k : k + 1], xhat[k : k + 1], uhat[k : k + 1])
            for name, values in whole.items():
                np.testing.assert_array_equal(one[name][0], values[k])


# ----------------------------------------------------------------- [output]
def test_output_agents_record_full_arrays_for_those_only(tmp_path):
    full = khop.simulate(ring())
    st = full.system.structure
    named = [3, 17]
    sc = ring(agents=named, max_bytes=0)  # no budget: the named agents and nobody else
    result, written = run_to_folder(sc, tmp_path / "out", figures=True)
    ds = xr.load_dataset(written["results"])
    assert list(ds["recorded_agent"].values) == named
    assert ds["x"].dims == ("time", "recorded_agent", "component")
    assert ds["xhat"].dims == ("time", "recorded_pair", "component")
    pairs = np.flatnonzero(np.isin(st.target, named))
    assert list(ds["recorded_pair"].values) == list(pairs)
    assert list(ds["target"].values) == list(st.target[pairs])  # labels are 0..n-1 here
    tr = full.trajectory
    np.testing.assert_array_equal(ds["x"].values, tr.x[:, named])
    np.testing.assert_array_equal(ds["uhat"].values, tr.uhat[:, pairs])
    # The norms are every agent's, whatever was recorded in full.
    np.testing.assert_array_equal(ds["state_error"].values, full.state_errors())
    np.testing.assert_array_equal(ds["input_error"].values, full.input_errors())
    np.testing.assert_array_equal(ds["objective_error"].values, full.objective_errors())
    summary = json.loads(written["summary"].read_text())
    assert summary["recorded_agents"] == 2 and summary["complete"] is True
    assert without(summary, "recorded_agents") == without(full.summary(), "recorded_agents")
    assert (tmp_path / "out" / "figures" / "estimates.png").stat().st_size > 1000
    assert "2 of 24 agents" in written["report"].read_text()


def test_the_budget_keeps_the_worst_initial_targets_and_stays_under_max_bytes():
    system = khop.build_system(ring(40))
    plan = plan_recording(system)
    assert plan.full  # a small run: everything
    st = system.structure
    samples = plan.samples
    # Every sample's measures; once each agent's label, six design values and final state
    # (x_final); and two indices per communication and task edge.
    n, dim = system.network.n, system.model.dim
    edges = len(system.network.edges) + len(system.controller.task_edges)
    base = samples * measures_sample_bytes(n) + n * (7 + dim) * 8 + 2 * edges * 8
    # Each agent's samples, and once its label and its pairs' index, estimator and target.
    sizes = st.block_sizes()
    per_agent = samples * agent_sample_bytes(sizes, system.model.dim) + (1 + 3 * sizes) * 8
    # The file's own overhead kept out of max_bytes: 3% for chunk indices, a 64 KiB header,
    # and each series' last chunk, stored whole (a tenth of a small file, 24 MiB at most).
    def values_budget(max_bytes: int) -> int:
        return int(max_bytes * 0.97) - 64 * 1024 - min(24 * 2**20, max_bytes // 10)

    max_bytes = base + int(per_agent[:10].sum())  # room for ten agents' values, no more
    while values_budget(max_bytes) < base + int(per_agent[:10].sum()):
        max_bytes += 64
    small = khop.build_system(ring(40, max_bytes=max_bytes))
    plan = plan_recording(small)
    budget = values_budget(max_bytes)
    assert not plan.full and plan.bytes <= budget
    assert plan.bytes == base + int(per_agent[plan.agents].sum())
    init = small.initial_state()
    err0 = literal_norms(st, init.x[None], init.xhat[None])[0]
    worst = np.argsort(-err0, kind="stable")[:PRIORITY_AGENTS]
    assert set(worst) <= set(plan.agents.tolist())
    # On a ring every agent costs the same: none left out would still have fitted.
    assert len(set(per_agent.tolist())) == 1
    assert plan.bytes + per_agent[0] > budget


@pytest.mark.filterwarnings("ignore::khop.KhopWarning")
def test_a_results_file_stays_under_max_bytes(tmp_path):
    scenario = khop.parse_scenario("""
name = "budget"
[network]
generator = { type = "random_geometric", n = 600, mean_degree = 8, seed = 3, component = "largest" }
k = 3
[controller]
task = { type = "hops", hops = [2, 3], per_agent = 1, seed = 1 }
[simulation]
T = 0.003
dt = 1e-4
[output]
max_bytes = 1500000
""")
    _, written = run_to_folder(scenario, tmp_path / "out", figures=False)
    size = (tmp_path / "out" / "results.nc").stat().st_size
    assert 1_000_000 < size <= 1_500_000


@pytest.mark.parametrize(
    ("output", "says"),
    [
        ({"agents": [99]}, "not an agent of the generated graph"),
        ({"agents": [1, 1]}, "names 1 twice"),
        ({"max_bytes": -1}, "[output] max_bytes = -1"),
        ({"max_byte": 10}, "did you mean 'max_bytes'"),
    ],
)
def test_bad_output_tables_are_refused_in_one_line(output, says):
    with pytest.raises(KhopInputError) as err:
        ring().replace(output=output)
    assert says in str(err.value) and "\n" not in str(err.value)


def test_output_agents_of_an_edge_list_must_be_agents():
    with pytest.raises(KhopInputError, match=r"agents: 7 is not an agent of \[network\]"):
        paper(agents=[7])


# ----------------------------------------------------------------- interrupts
class Interrupt:
    """A progress callback that presses Ctrl-C once ``after`` steps are done."""

    def __init__(self, after: int, exc=KeyboardInterrupt):
        self.after, self.exc = after, exc

    def __call__(self, done, total):
        if done >= self.after and done < total:
            raise self.exc


def test_an_interrupted_run_leaves_a_valid_file_of_the_steps_so_far(tmp_path, capsys):
    sc = paper(T=1.0)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt) as err:
        run_to_folder(sc, out, progress=Interrupt(400))
    assert any("to t = 0.39 s (400 of 1000 steps" in note for note in err.value.__notes__)
    ds = xr.load_dataset(out / "results.nc")
    assert ds.attrs["complete"] == 0 and ds.attrs["steps"] == 400
    assert ds.attrs["steps_total"] == 1000
    # Every tenth step before the 400th (recorded as the next step starts): 40 samples,
    # equal to the complete run's first 40.
    full = khop.simulate(sc).to_xarray()
    assert ds.sizes["time"] == 40
    for name in ("x", "xhat", "uhat", "state_error", "objective_error"):
        np.testing.assert_array_equal(ds[name].values, full[name].values[:40])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["T"] == 0.39 and summary["T_scenario"] == 1.0
    assert summary["steps"] == 400 and summary["steps_total"] == 1000
    # No verdict claims a bound violated "by T = 1": the run reached 0.4 s.
    assert all("T = 1 s" not in (a["state_verdict_reason"] or "") for a in summary["agents"])
    assert "Incomplete run" in (out / "report.html").read_text()
    assert not (out / "figures").exists()
    # The figures are drawn from the partial file, and say so.
    with pytest.warns(KhopWarning, match="interrupted run"):
        figures = khop.plotting.plot_run(ds)
    assert all("incomplete run: 400 of 1000 steps" in f.get_suptitle() for f in figures.values())
    with warnings.catch_warnings():
        warnings.simplefilter("always", KhopWarning)
        assert main(["plot", str(out / "results.nc")]) == 0
    assert "interrupted run" in capsys.readouterr().err
    assert (out / "figures" / "errors.png").exists()


def test_an_interrupt_replaces_the_previous_run_and_a_sigterm_too(tmp_path):
    out = tmp_path / "out"
    run_to_folder(paper(T=0.2), out, figures=False)

    class Terminated(BaseException):  # the CLI's SIGTERM exception, as the library sees it
        pass

    with pytest.raises(Terminated):
        run_to_folder(paper(T=1.0), out, figures=False, progress=Interrupt(300, Terminated))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 300 and summary["T_scenario"] == 1.0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_an_interrupt_before_the_second_sample_leaves_the_folder_as_it_was(tmp_path):
    out = tmp_path / "out"
    run_to_folder(paper(T=0.2), out, figures=False)
    before = (out / "results.nc").read_bytes()
    sc = paper(T=1.0).replace(simulation={"record_every": 500})
    with pytest.raises(KeyboardInterrupt) as err:
        run_to_folder(sc, out, figures=False, progress=Interrupt(100))
    assert not getattr(err.value, "__notes__", None)
    assert (out / "results.nc").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_run_killed_mid_way_leaves_a_file_marked_incomplete(tmp_path, monkeypatch):
    """What a SIGKILL leaves: the chunks written so far, synced, and complete = 0."""
    monkeypatch.setattr(recording, "CHUNK_BYTES", 3000)
    system = khop.build_system(paper(T=0.5))
    path = tmp_path / "results.nc"
    rec = SampleRecorder(system, plan_recording(system), path)
    full = khop.simulate(system).trajectory
    for k in range(3 * rec.chunk + 1):  # three chunks flushed, one sample in the buffer
        rec.record(k, full.t[k], full.x[k], full.u[k], full.xhat[k], full.uhat[k])
    ds = xr.load_dataset(path)  # read while the writer still holds it: what a kill leaves
    assert ds.attrs["complete"] == 0 and ds.sizes["time"] == 3 * rec.chunk
    np.testing.assert_array_equal(ds["x"].values, full.x[: 3 * rec.chunk])
    rec.close(0, 0.0, False)


# ----------------------------------------------------------------- memory
def test_a_run_beyond_the_machines_memory_is_refused_and_writes_nothing(
    tmp_path, monkeypatch, capsys
):
    scenario = tmp_path / "paper.toml"
    scenario.write_text(khop.scenario.spec.example_text("paper"))
    st = khop.build_system(khop.builtin_scenario("paper")).structure
    estimate = budget.scenario_estimate(
        khop.builtin_scenario("paper"), st.network.n, st.n_pairs, 2, 2
    ).memory
    # Room for the loop and a tenth of the samples: the recorded samples are what is too much.
    machine = estimate.loop + estimate.recorded // 10
    monkeypatch.setattr(budget, "machine_memory", lambda: machine)
    out = tmp_path / "out"
    assert main(["run", str(scenario), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "of memory" in err and "record_every to at least" in err
    assert "when it started" in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["paper.toml"]
    with pytest.raises(KhopInputError, match="for khop when it started; raise"):
        run_to_folder(khop.builtin_scenario("paper"), out)
    assert not out.exists()
    # The suggested record_every fits.
    every = int(err.rsplit("record_every to at least ", 1)[1].split()[0].rstrip(",;"))
    sc = khop.builtin_scenario("paper").replace(simulation={"record_every": every})
    check_recording(khop.build_system(sc))


def test_a_network_too_large_is_refused_once_its_pairs_are_counted(monkeypatch):
    """The early check: after the k-hop sets, before the innovation terms and the spectra."""
    monkeypatch.setattr(budget, "machine_memory", lambda: budget.BASE_BYTES // 2)
    phases, estimates = [], []
    with pytest.raises(KhopInputError, match="too large for this machine") as caught:
        khop.build_system(paper(), phase=phases.append, estimate=estimates.append)
    assert str(caught.value).count("\n") == 0
    assert phases == ["network", "k-hop sets"]
    assert estimates == []  # the refusal says the numbers, in its one line
    monkeypatch.setattr(budget, "machine_memory", lambda: None)
    khop.build_system(paper(), estimate=estimates.append)
    (estimate,) = estimates
    n, n_pairs = 4, 6  # the paper's path of four agents, k = 3
    assert (estimate.n, estimate.n_pairs) == (n, n_pairs)
    expected = (
        budget.BASE_BYTES
        + budget.AGENT_BYTES * n
        + n_pairs * (budget.PAIR_BYTES + 4 * budget.PAIR_COMPONENT_BYTES)
    )
    assert estimate.memory.loop == expected


def test_memory_unknown_refuses_nothing(monkeypatch):
    monkeypatch.setattr(budget, "machine_memory", lambda: None)
    check_recording(khop.build_system(paper()))


def test_animate_refuses_a_partial_recording_before_running(tmp_path):
    with pytest.raises(KhopInputError, match="--animate draws every agent"):
        run_to_folder(ring(max_bytes=0), tmp_path / "out", animation=True)
    assert not (tmp_path / "out").exists()


def test_an_interrupt_while_drawing_leaves_the_previous_folder_as_it_was(tmp_path, monkeypatch):
    out = tmp_path / "out"
    run_to_folder(paper(T=0.2), out, figures=False)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("khop.plotting.save_figures", interrupt)
    with pytest.raises(KeyboardInterrupt) as err:
        run_to_folder(paper(T=0.5), out)
    assert not getattr(err.value, "__notes__", None)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_partial_recording_is_plotted_and_reported_from_its_file(tmp_path):
    sc = ring(40, agents=[5], max_bytes=130_000)  # 64 KiB of it the file's own header
    result, written = run_to_folder(sc, tmp_path / "out", figures=False)
    assert 1 < result.summary()["recorded_agents"] < 40
    assert main(["plot", str(written["results"])]) == 0
    assert (tmp_path / "out" / "figures" / "states.png").stat().st_size > 1000
    report = written["report"].read_text()
    # Above REPORT_ROWS agents the design table lists the telling ones, and says so.
    assert f"{khop.report.run.REPORT_ROWS} of 40 targets" in report
    # Two per-target tables (the design, the premises), each cut to REPORT_ROWS of 40.
    rows = khop.report.run.REPORT_ROWS
    assert report.count("<tr>") < 2 * 40 and report.count("<tr>") <= 2 * (rows + 1) + 20


def test_where_no_record_every_fits_the_hint_is_to_keep_less_a_sample(monkeypatch):
    """The loop fits; even two samples do not: lower max_bytes, not a smaller network."""
    estimate = budget.MemoryEstimate(loop=1000, recorded=5000)
    monkeypatch.setattr(budget, "machine_memory", lambda: 2000)
    with pytest.raises(KhopInputError) as caught:
        budget.check_memory(
            "s.toml", estimate, n=10, steps=100, record_every=1,
            recorded_for=lambda samples: 5000, max_bytes=5000,
        )  # fmt: skip
    message = str(caught.value)
    assert "lower [output] max_bytes below" in message and "too large" not in message
    monkeypatch.setattr(budget, "machine_memory", lambda: 900)  # not even the loop
    with pytest.raises(KhopInputError, match="too large for this machine"):
        budget.check_memory(
            "s.toml", estimate, n=10, steps=100, record_every=1,
            recorded_for=lambda samples: 5000, max_bytes=5000,
        )  # fmt: skip
