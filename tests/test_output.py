"""Output folders hold exactly one complete run: written fresh, swapped in whole."""

from __future__ import annotations

import json
import os
import signal

import pytest

import khop
from khop.cli.main import main
from khop.errors import KhopInputError
from khop.results.folder import SUMMARY_FILE, check_output_folder, write_folder, write_run_folder
from khop.scenario.spec import example_text


def leftovers(root):
    """Temporary files and folders khop would leave if it failed to clean up."""
    return sorted(str(p) for p in root.rglob("*") if p.name.endswith((".part", ".old")))


@pytest.fixture(scope="module")
def short_paper(tmp_path_factory):
    path = tmp_path_factory.mktemp("sc") / "paper.toml"
    path.write_text(example_text("paper").replace("T = 15.0", "T = 0.2"))
    return path


@pytest.fixture(scope="module")
def short_ring(tmp_path_factory):
    path = tmp_path_factory.mktemp("sc") / "ring.toml"
    text = example_text("formation").replace("T = 10.0", "T = 0.2")
    path.write_text(text)
    return path


def test_a_second_run_replaces_the_first_whole(short_paper, short_ring, tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(short_paper), "--out", str(out), "--quiet"]) == 0
    assert (out / "figures" / "states.png").exists()
    assert main(["run", str(short_ring), "--out", str(out), "--quiet", "--no-figures"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == khop.builtin_scenario("formation").name
    # --no-figures on a reused folder leaves no figure of the previous run behind.
    assert not (out / "figures").exists()
    assert "formation" in (out / "report.html").read_text()
    assert leftovers(tmp_path) == []


def test_an_interrupted_run_leaves_the_previous_folder_as_it_was(
    short_paper, short_ring, tmp_path, monkeypatch
):
    out = tmp_path / "out"
    assert main(["run", str(short_paper), "--out", str(out), "--quiet"]) == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("khop.plotting.save_figures", interrupt)
    assert main(["run", str(short_ring), "--out", str(out), "--quiet"]) == 130
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert leftovers(tmp_path) == []


def test_sigterm_while_writing_cleans_up(short_paper, tmp_path, monkeypatch):
    out = tmp_path / "deep" / "out"

    def terminate(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not unwind")

    monkeypatch.setattr("khop.plotting.save_figures", terminate)
    assert main(["run", str(short_paper), "--out", str(out), "--quiet"]) == 143
    assert not (tmp_path / "deep").exists()  # parents made for the run are gone too
    assert list(tmp_path.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


@pytest.mark.parametrize(
    "edit",
    [
        ("dt = 1e-3", "dt = 0.02"),  # above the Euler bound: refused after the folder check
        ("k = 3", "k = 2"),  # a task edge beyond k hops: refused while building
    ],
)
def test_a_refused_run_leaves_no_folder(short_paper, tmp_path, edit, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(short_paper.read_text().replace(*edit))
    out = tmp_path / "a" / "b"
    assert main(["run", str(bad), "--out", str(out), "--quiet"]) == 2
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def test_a_folder_with_other_files_is_not_replaced(short_paper, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    assert main(["run", str(short_paper), "--out", str(out), "--quiet"]) == 2
    assert "thesis.tex" in capsys.readouterr().err
    assert (out / "thesis.tex").read_text() == "precious"
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


def test_a_runs_compare_and_study_folders_survive_a_new_run(short_paper, tmp_path):
    out = tmp_path / "run"
    assert main(["run", str(short_paper), "--out", str(out), "--quiet", "--no-figures"]) == 0
    (out / "compare").mkdir()
    (out / "compare" / "compare.json").write_text("{}")
    assert main(["run", str(short_paper), "--out", str(out), "--quiet", "--no-figures"]) == 0
    assert (out / "compare" / "compare.json").read_text() == "{}"


def test_write_folder_returns_final_paths_and_restores_on_error(tmp_path):
    target = tmp_path / "t"
    written = write_folder(target, lambda d: {"a": _touch(d / "a.json")}, owns=lambda n: True)
    assert written == {"a": target / "a.json"} and written["a"].exists()

    def fail(d):
        _touch(d / "b.json")
        raise KhopInputError("refused half-way")

    with pytest.raises(KhopInputError):
        write_folder(target, fail, owns=lambda n: True)
    assert sorted(p.name for p in target.iterdir()) == ["a.json"]
    assert leftovers(tmp_path) == []


def _touch(path):
    path.write_text("{}")
    return path


def _other_outputs() -> tuple[list[str], list[str]]:
    """The default folders and the files of compare and every study, as their layers name them."""
    from khop.cli.parser import COMPARE_FOLDER, study_folder
    from khop.studies.catalogue import COMPARE_JSON, SWEEPS, study_stem

    studies = ["dt", *SWEEPS]
    folders = [COMPARE_FOLDER, *(study_folder(s) for s in studies)]
    files = [COMPARE_JSON, *(f"{study_stem(s)}.{ext}" for s in studies for ext in ("json", "png"))]
    return folders, files


def test_a_run_keeps_every_other_outputs_folder_and_replaces_their_files(tmp_path):
    folders, files = _other_outputs()
    assert len(set(folders)) == len(folders) == 6  # compare, study, and four sweeps
    out = tmp_path / "run"
    out.mkdir()
    for name in folders:
        (out / name).mkdir()
        (out / name / "inside.json").write_text(name)
    for name in files:
        (out / name).write_text("a file of another output, at the top of the folder")
    written = write_run_folder(out, lambda d: {"summary": _touch(d / SUMMARY_FILE)})
    assert written == {"summary": out / SUMMARY_FILE}
    assert sorted(p.name for p in out.iterdir()) == sorted([*folders, SUMMARY_FILE])
    assert all((out / name / "inside.json").read_text() == name for name in folders)
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize(
    "name", ["notes", "compared", "studies", "study_dt.txt", "Study", "results.nc.bak"]
)
def test_a_name_no_khop_output_writes_is_refused_however_close(tmp_path, name):
    out = tmp_path / "out"
    out.mkdir()
    (out / name).write_text("precious")
    with pytest.raises(KhopInputError, match=f"holds files khop did not write \\({name}\\)"):
        check_output_folder(out)
    with pytest.raises(KhopInputError):
        write_run_folder(out, lambda d: {"summary": _touch(d / SUMMARY_FILE)})
    assert [p.name for p in out.iterdir()] == [name]


def test_a_folder_the_os_refuses_after_the_check_is_bad_input_and_leaves_nothing(
    tmp_path, monkeypatch
):
    import errno
    import tempfile

    from khop.results import folder as folders

    # The check passed (its probe too); then the disk fills before the staging folder is made.
    monkeypatch.setattr(folders, "check_output_folder", lambda f, owns: f.absolute())

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(tempfile, "mkdtemp", full)
    target = tmp_path / "a" / "b" / "out"
    with pytest.raises(KhopInputError) as refused:
        write_folder(target, lambda d: {"a": _touch(d / "a.json")})
    assert str(refused.value) == (
        f"cannot create output folder {target}: {target.parent} takes no new folder "
        f"({os.strerror(errno.ENOSPC)})"
    )
    assert list(tmp_path.iterdir()) == []  # the parents made for it are gone again


def test_save_writes_the_report_like_the_cli(tmp_path):
    result = khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.1}))
    written = result.save(tmp_path / "api", figures=False)
    assert written["report"] == tmp_path / "api" / "report.html"
    assert "<html" in written["report"].read_text().lower()


@pytest.mark.parametrize(
    ("edit", "says"),
    [
        (("G = 20.0", "G = 1e200"), "design's arithmetic leaves floating point"),
        (("x0 = { uniform = [-5.0, 5.0] }", "x0 = { uniform = [-1e300, 1e300] }"), "too large"),
        (('theta = "auto"', "theta = 1e308"), "design's arithmetic leaves floating point"),
    ],
)
def test_non_finite_intermediates_are_refused_with_nothing_written(
    short_paper, tmp_path, capsys, edit, says
):
    text = short_paper.read_text()
    assert edit[0] in text
    bad = tmp_path / "huge.toml"
    bad.write_text(text.replace(*edit))
    out = tmp_path / "out"
    assert main(["run", str(bad), "--out", str(out), "--quiet"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(err) == 1 and says in err[0], err
    assert not out.exists()


def test_an_unstable_nominal_loop_is_named_in_design_run_and_summary(short_paper, tmp_path, capsys):
    bad = tmp_path / "unstable.toml"
    bad.write_text(
        short_paper.read_text().replace(
            'model = "single_integrator"', 'model = "linear"\nA = [[2.0, 0.0], [0.0, 2.0]]'
        )
    )
    assert main(["design", str(bad)]) == 0
    assert "nominal closed loop (the controller on true states) is unstable" in (
        capsys.readouterr().err
    )
    out = tmp_path / "out"
    assert main(["run", str(bad), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert any("nominal closed loop" in w and "largest 2" in w for w in summary["warnings"])
    capsys.readouterr()
    assert main(["design", str(short_paper)]) == 0
    assert "nominal" not in capsys.readouterr().err


@pytest.mark.parametrize("case", ["cwd", "parent-of-cwd", "hidden", "symlink", "dangling", "file"])
def test_folders_khop_must_not_replace_are_refused(
    short_paper, tmp_path, monkeypatch, capsys, case
):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    out = {"cwd": ".", "parent-of-cwd": ".."}.get(case, str(tmp_path / "out"))
    if case == "hidden":
        (tmp_path / "out" / ".git").mkdir(parents=True)
    elif case == "symlink":
        (tmp_path / "real").mkdir()
        (tmp_path / "out").symlink_to(tmp_path / "real")
    elif case == "dangling":
        (tmp_path / "out").symlink_to(tmp_path / "nowhere")
    elif case == "file":
        (tmp_path / "afile").write_text("x")
        out = str(tmp_path / "afile" / "out")
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    assert main(["run", str(short_paper), "--out", out, "--quiet", "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("khop: error: output folder") and err.count("\n") == 1, err
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing made, nothing lost


def test_main_restores_the_warning_printer(short_paper, tmp_path):
    import warnings

    before = warnings.showwarning
    assert main(["design", str(short_paper)]) == 0
    assert warnings.showwarning is before


def test_a_failure_during_the_swap_puts_the_previous_output_back(tmp_path, monkeypatch):
    target = tmp_path / "t"
    write_folder(target, lambda d: {"a": _touch(d / "a.json")}, owns=lambda n: True)
    real_replace = os.replace

    def failing(src, dst):
        if str(dst) == str(target) and str(src).endswith(".part"):  # the new one moving in
            raise OSError("disk went away")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", failing)
    with pytest.raises(OSError, match="disk went away"):
        write_folder(target, lambda d: {"b": _touch(d / "b.json")}, owns=lambda n: True)
    monkeypatch.setattr(os, "replace", real_replace)
    assert sorted(p.name for p in target.iterdir()) == ["a.json"]
    assert leftovers(tmp_path) == []
