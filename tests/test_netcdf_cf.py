"""``results.nc`` describes itself (CF) and holds ``x_final`` and both graphs' edges.

Every NetCDF file khop writes is checked the same way (:func:`check_file`):
it opens in xarray with warnings as errors, declares CF-1.10 or newer,
cf-xarray finds its time axis, every variable (data and coordinates) has a
``long_name``, ``units`` and ``description``, and the global attributes give
the scenario, the khop version and the paper.  The files: ``khop run``
streamed (the local engine, as ``make demo`` runs it), ``result.save`` of
an in-memory run (``to_xarray``), ``khop run --ranks 2`` (MPI) and
``khop deploy`` (every agent its own process), with every agent recorded
and with ``[output] agents`` limiting the full arrays.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import khop
from khop.cli.main import main
from khop.engines.run import run_to_folder
from khop.results import cf, recording
from khop.results.recording import SampleRecorder
from khop.results.trajectory import plan_recording

pytest.importorskip("cf_xarray")

ROOT = Path(__file__).resolve().parents[1]
MIXED = ROOT / "examples" / "mixed-team.toml"
#: The contract the figures read: these names, dims and dtypes.
EDGES = ("comm_edge_source", "comm_edge_target", "task_edge_source", "task_edge_target")


def paper(T: float = 0.3, **output):
    sc = khop.builtin_scenario("paper").replace(simulation={"T": T})
    return sc.replace(output=output) if output else sc


def opened(path) -> xr.Dataset:
    """The file, read whole with every warning an error (decoding, cf-xarray's accessor)."""
    import cf_xarray  # noqa: F401  (registers ds.cf)

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = xr.load_dataset(path)
        assert ds.cf.axes["T"] == ["time"]
        assert ds.cf["T"].name == "time"
    return ds


def check_described(ds: xr.Dataset) -> None:
    """CF conventions, every variable described, the scenario, version and paper."""
    version = re.fullmatch(r"CF-(\d+)\.(\d+)", ds.attrs["Conventions"])
    assert version and (int(version[1]), int(version[2])) >= (1, 10), ds.attrs["Conventions"]
    assert ds.variables, "no variables"
    for name, var in ds.variables.items():
        for key in ("long_name", "units", "description"):
            assert isinstance(var.attrs.get(key), str) and var.attrs[key], (name, key)
        assert var.attrs == {**var.attrs, **cf.variable_attrs(name)}, name
    assert ds["time"].attrs["units"] == "s" and ds["time"].attrs["axis"] == "T"
    assert ds.attrs["khop_version"] == khop.__version__
    assert "k-hop Distributed Observers" in ds.attrs["references"]
    assert "Zaccherini" in ds.attrs["references"]
    assert khop.__version__ in ds.attrs["source"] and ds.attrs["history"]
    khop.parse_scenario(ds.attrs["scenario"])  # the scenario's text, a scenario again


def check_file(path) -> xr.Dataset:
    ds = opened(path)
    check_described(ds)
    return ds


def edges(ds: xr.Dataset, kind: str) -> list[tuple[int, int]]:
    """The file's ``comm`` or ``task`` edges as (source, target) index pairs."""
    source, target = ds[f"{kind}_edge_source"].values, ds[f"{kind}_edge_target"].values
    return list(zip(source.tolist(), target.tolist(), strict=True))


def check_contract(ds: xr.Dataset, system) -> None:
    """``x_final``'s and the edges' dims and dtypes; the edges equal the graphs' own."""
    n, dim = system.network.n, system.team.dim
    assert ds["x_final"].dims == ("agent", "component") and ds["x_final"].shape == (n, dim)
    assert ds["x_final"].dtype == np.float64
    for name in EDGES:
        assert ds[name].dtype == np.int64, name
        assert ds[name].dims == (name.split("_")[0] + "_edge",), name
    # The communication graph as networkx sees it, by position along agent.
    graph = system.network.to_networkx()
    at = {label: i for i, label in enumerate(ds["agent"].values.tolist())}
    want = sorted(tuple(sorted((at[a], at[b]))) for a, b in graph.edges)
    got = edges(ds, "comm")
    assert got == want
    # The task edges: the controller's, and those of the law's task adjacency.
    task = edges(ds, "task")
    assert task == [tuple(e) for e in system.controller.task_edges.tolist()]
    rows, cols = system.controller.adjacency.nonzero()
    assert task == sorted({(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if i < j})
    assert all(s < t for s, t in got + task)


@pytest.fixture(scope="module")
def full_run():
    """The paper's run with every agent recorded: the oracle of ``x_final``."""
    return khop.simulate(paper())


# ------------------------------------------------------------------ the local engine
def test_khop_run_writes_a_described_file(tmp_path, full_run):
    """``khop run`` as ``make demo`` runs it (streamed, local engine), short."""
    path = tmp_path / "s.toml"
    path.write_text(paper().text)
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--no-figures", "-q"]) == 0
    ds = check_file(tmp_path / "out" / "results.nc")
    check_contract(ds, full_run.system)
    x = full_run.trajectory.x
    assert np.array_equal(ds["x_final"].values, x[-1]) and np.array_equal(ds["x"].values, x)
    assert ds["x_final"].attrs["time"] == ds["time"].values[-1] == full_run.trajectory.t[-1]


def test_an_in_memory_run_describes_its_dataset_and_its_saved_file(tmp_path, full_run):
    ds = full_run.to_xarray()
    check_described(ds)
    check_contract(ds, full_run.system)
    assert np.array_equal(ds["x_final"].values, full_run.trajectory.x[-1])
    written = full_run.save(tmp_path / "a", figures=False)
    streamed, _ = run_to_folder(paper(), tmp_path / "b", figures=False)
    saved = check_file(written["results"])
    # The two writing paths give the same file, attributes and all.
    assert saved.identical(check_file(streamed.trajectory.source))


@pytest.mark.parametrize("streamed", [False, True], ids=["memory", "streamed"])
def test_x_final_is_every_agents_whatever_output_records(tmp_path, full_run, streamed):
    sc = paper(agents=[2], max_bytes=0)  # only agent 2's x along recorded_agent
    if streamed:
        result, written = run_to_folder(sc, tmp_path / "out", figures=False)
        ds = check_file(written["results"])
    else:
        result = khop.simulate(sc)
        ds = result.to_xarray()
        check_described(ds)
        check_file(result.save(tmp_path / "out", figures=False)["results"])
    assert ds["x"].dims == ("time", "recorded_agent", "component")
    assert ds.sizes["recorded_agent"] == 1
    check_contract(ds, result.system)
    # Bit for bit the all-agents run's last state (the same seed), at its time.
    assert np.array_equal(ds["x_final"].values, full_run.trajectory.x[-1])
    assert ds["x_final"].attrs["time"] == full_run.trajectory.t[-1]


def test_a_mixed_team_describes_its_group_and_input_components(tmp_path):
    sc = khop.load_scenario(MIXED).replace(simulation={"T": 0.1, "dt": 1e-3})
    _, written = run_to_folder(sc, tmp_path / "out", figures=False)
    ds = check_file(written["results"])
    assert ds["u"].dims == ("time", "agent", "input_component") and ds["group"].dims == ("agent",)
    system = khop.build_system(sc)
    check_contract(ds, system)
    # Labels 1..12, positions 0..11: the ring's closing edge is (0, 11).
    assert (0, 11) in edges(ds, "comm")
    assert np.array_equal(ds["x_final"].values, ds["x"].values[-1])


# ------------------------------------------------------------------ interrupted runs
class Interrupt:
    """A progress callback that presses Ctrl-C once ``after`` steps are done."""

    def __init__(self, after: int):
        self.after = after

    def __call__(self, done, total):
        if self.after <= done < total:
            raise KeyboardInterrupt


def test_an_interrupted_run_has_the_state_of_its_last_recorded_sample(tmp_path):
    sc = paper(T=1.0, agents=[2], max_bytes=0)
    with pytest.raises(KeyboardInterrupt):
        run_to_folder(sc, tmp_path / "out", progress=Interrupt(400), figures=False)
    ds = check_file(tmp_path / "out" / "results.nc")
    assert ds.attrs["complete"] == 0 and ds.sizes["time"] == 40
    whole = khop.simulate(paper(T=1.0)).trajectory  # every agent, the same seed
    assert np.array_equal(ds["x_final"].values, whole.x[39])
    assert ds["x_final"].attrs["time"] == ds["time"].values[-1] == whole.t[39]


def test_a_killed_runs_file_has_the_state_of_its_last_written_sample(tmp_path, monkeypatch):
    """What a SIGKILL leaves: x_final is that of the file's last sample, never a later one."""
    monkeypatch.setattr(recording, "CHUNK_BYTES", 3000)
    system = khop.build_system(paper(T=0.5))
    path = tmp_path / "results.nc"
    rec = SampleRecorder(system, plan_recording(system), path)
    before = opened(path)  # no sample yet: NaN, at no time
    assert np.isnan(before["x_final"].values).all() and np.isnan(before["x_final"].attrs["time"])
    check_described(before)
    full = khop.simulate(system).trajectory
    for k in range(2 * rec.chunk + 1):  # two chunks written, one sample in the buffer
        rec.record(k, full.t[k], full.x[k], full.u[k], full.xhat[k], full.uhat[k])
    ds = opened(path)
    last = 2 * rec.chunk - 1
    assert ds.sizes["time"] == last + 1 and ds["x_final"].attrs["time"] == full.t[last]
    assert np.array_equal(ds["x_final"].values, full.x[last])
    rec.close(0, 0.0, False)
    ds = opened(path)
    assert np.array_equal(ds["x_final"].values, full.x[last + 1])


# ------------------------------------------------------------------ MPI and deploy
MPIEXEC = Path(sys.executable).parent / "mpiexec"


def _khop(*args, cwd: Path, timeout: int = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "TMPDIR": str(cwd)}
    return subprocess.run(
        [sys.executable, "-m", "khop", *map(str, args)],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


@pytest.mark.skipif(not MPIEXEC.exists(), reason="no mpiexec beside this Python")
def test_khop_run_on_2_ranks_writes_a_described_file(tmp_path, full_run):
    pytest.importorskip("mpi4py")
    pytest.importorskip("pymetis")
    for name, sc in (("all", paper()), ("some", paper(agents=[2], max_bytes=0))):
        (tmp_path / f"{name}.toml").write_text(sc.text)
        done = _khop("run", f"{name}.toml", "--ranks", "2", "--out", name, "--no-figures", "-q",
                     cwd=tmp_path)  # fmt: skip
        assert done.returncode == 0, done.stderr
        ds = check_file(tmp_path / name / "results.nc")
        assert ds.attrs["engine"] == "mpi"
        check_contract(ds, full_run.system)
        assert np.array_equal(ds["x_final"].values, full_run.trajectory.x[-1]), name
        assert ds["x_final"].attrs["time"] == full_run.trajectory.t[-1]


def test_khop_deploy_writes_a_described_file(tmp_path):
    """Every agent its own process; only agent 2's x recorded, x_final still every agent's."""
    pytest.importorskip("zenoh")
    (tmp_path / "s.toml").write_text(paper(agents=[2], max_bytes=0).text)
    done = _khop("deploy", "s.toml", "--out", "d", "--no-figures", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    ds = check_file(tmp_path / "d" / "results.nc")
    assert ds.attrs["engine"] == "deploy" and ds.sizes["recorded_agent"] == 1
    ref = khop.simulate(paper(), engine="agents")  # the deployed floats are the agents engine's
    check_contract(ds, ref.system)
    assert np.array_equal(ds["x_final"].values, ref.trajectory.x[-1])
    assert ds["x_final"].attrs["time"] == ref.trajectory.t[-1]


# ------------------------------------------------------------------ the docs
def test_every_variable_is_documented_in_the_results_nc_section():
    text = (ROOT / "docs" / "results.md").read_text()
    section = text.split("## `results.nc`", 1)[1].split("\n## ", 1)[0]
    named = set(re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)`", section))
    assert not set(cf.VARIABLES) - named, sorted(set(cf.VARIABLES) - named)
    assert cf.CONVENTIONS in section
