"""report.html (self-contained: no external URL, figures as data URIs) and the animation."""

from __future__ import annotations

import base64
import json
import re
import subprocess
import sys
from html.parser import HTMLParser

import pytest

import khop
from khop.cli.main import main
from khop.control.dynamics import make_model
from khop.errors import KhopInputError
from khop.plotting import RUN_FIGURES
from khop.plotting.animation import animate, frame_indices, position_components
from khop.report.run import compare_report, run_report
from khop.studies.compare import compare


@pytest.fixture(scope="module")
def short_run():
    return khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 1.0}))


@pytest.fixture(scope="module")
def short_compare():
    return compare(khop.builtin_scenario("paper").replace(simulation={"T": 1.0}))


class _Refs(HTMLParser):
    """Every attribute that can make a browser fetch something, and every tag."""

    def __init__(self):
        super().__init__()
        self.refs: list[tuple[str, str, str]] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for name, value in attrs:
            if name in {"src", "href", "srcset", "data", "poster", "action", "background"}:
                self.refs.append((tag, name, value or ""))


def assert_self_contained(text: str) -> _Refs:
    low = text.lower()
    for needle in ("http://", "https://", "@import", "url("):
        assert needle not in low, f"report contains {needle!r}"
    # No protocol-relative reference (src="//host/...") either.
    assert not re.search(r"""(src|href)\s*=\s*["']?//""", low)
    refs = _Refs()
    refs.feed(text)
    assert "script" not in refs.tags and "link" not in refs.tags and "iframe" not in refs.tags
    for tag, name, value in refs.refs:
        assert tag == "img" and name == "src", (tag, name, value)
        assert value.startswith("data:image/png;base64,"), value[:40]
        png = base64.b64decode(value.split(",", 1)[1])
        assert png.startswith(b"\x89PNG\r\n\x1a\n")
    return refs


def test_run_report_is_self_contained(short_run):
    text = run_report(short_run)
    refs = assert_self_contained(text)
    # graph, plane, states, errors, inputs, estimates, objective
    assert len(refs.refs) == len(RUN_FIGURES) == 7
    assert text.startswith("<!DOCTYPE html>")
    # The design table: each gain beside its bound and whether it holds.
    assert "<table" in text and "&omega;<sub>l</sub>" in text and "T<sub>x,l</sub>" in text
    omega_1 = short_run.system.design.omega[0]
    assert f"{omega_1:.4g}" in text
    assert text.count('class="ok">holds') >= 3 * 4  # omega, theta, pi for 4 agents
    # The scenario TOML, as the run stored it.
    assert "<pre>" in text and "[controller]" in text and "task_edges" in text


def test_compare_report_is_self_contained(short_compare):
    text = compare_report(short_compare)
    refs = assert_self_contained(text)
    assert len(refs.refs) == 4  # objective, spectra, communication, convergence
    assert "predecessor" in text and "centralised" in text
    assert "agreement-point shift" in text
    assert text.count("&omega;<sub>l</sub>") == 2  # a design table per observer scheme


def test_report_figures_come_from_the_plotting_layer_at_its_dpi(short_run):
    import io

    from PIL import Image

    from khop import plotting

    # One renderer: the report embeds PNGs at the plotting layer's DPI.
    figures = short_run.plot()
    refs = assert_self_contained(run_report(short_run, figures=figures))
    for (_, _, value), fig in zip(refs.refs, figures.values(), strict=True):
        with Image.open(io.BytesIO(base64.b64decode(value.split(",", 1)[1]))) as im:
            w, h = fig.get_size_inches()
            assert im.size == (round(w * plotting.DPI), round(h * plotting.DPI))


def test_a_url_in_the_scenario_is_not_a_reference(short_run):
    sc = khop.builtin_scenario("paper").replace(simulation={"T": 0.1})
    text = sc.text.replace('description = "', 'description = "see https://example.org/x?a=1&b=<2> ')
    sc = khop.parse_scenario(text)
    report = run_report(khop.simulate(sc), figures={})
    assert_self_contained(report)
    assert "https&#58;//example.org/x?a=1&amp;b=&lt;2&gt;" in report


def test_report_without_figures(short_run):
    text = run_report(short_run, figures={})
    assert "<img" not in text and "No figures" in text


def test_cli_run_writes_report(tmp_path, capsys):
    path = tmp_path / "short.toml"
    path.write_text(khop.scenario.spec.example_text("paper").replace("T = 15.0", "T = 0.5"))
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    text = (out / "report.html").read_text()
    refs = assert_self_contained(text)
    # It embeds exactly the PNGs written beside it.
    embedded = {base64.b64decode(v.split(",", 1)[1]) for _, _, v in refs.refs}
    assert embedded == {p.read_bytes() for p in (out / "figures").glob("*.png")}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["T"] == 0.5


# ----------------------------------------------------------------- animation
def test_cli_run_animate_writes_a_gif(tmp_path, capsys):
    from PIL import Image

    path = tmp_path / "short.toml"
    path.write_text(khop.scenario.spec.example_text("paper").replace("T = 15.0", "T = 0.3"))
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--quiet", "--animate"]) == 0
    gif = out / "animation.gif"
    assert gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    with Image.open(gif) as im:
        assert im.n_frames == 31  # T / (dt * record_every) + 1 samples, fewer than the cap
        assert im.size == (400, 400)
    assert not list(out.glob("*.part")) and not list(out.glob(".*"))


def test_animate_refuses_1d_positions(tmp_path, capsys):
    path = tmp_path / "line.toml"
    text = khop.scenario.spec.example_text("paper").replace("T = 15.0", "T = 0.1")
    path.write_text(text.replace("dim = 2", "dim = 1"))
    out = tmp_path / "out"
    rc = main(["run", str(path), "--out", str(out), "--animate"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("khop: error: ") and "1-D positions" in err[0]
    assert not out.exists() or not any(out.iterdir())  # refused before any work


def test_position_components():
    assert position_components(make_model("single_integrator", 2)) == (0, 1)
    assert position_components(make_model("single_integrator", 3)) == (0, 1)
    assert position_components(make_model("double_integrator", 4)) == (0, 1)
    with pytest.raises(KhopInputError, match="1-D positions"):
        position_components(make_model("double_integrator", 2))
    with pytest.raises(KhopInputError, match="1-D positions"):
        position_components(make_model("single_integrator", 1))


def test_frame_indices_subsample_evenly():
    idx = frame_indices(1501, 75)
    assert idx[0] == 0 and idx[-1] == 1500 and len(idx) == 75
    assert len(set(idx.tolist())) == len(idx)
    assert frame_indices(10, 75).tolist() == list(range(10))


def test_animate_rejects_unknown_suffix(short_run, tmp_path):
    with pytest.raises(KhopInputError, match=".gif or .mp4"):
        animate(short_run, tmp_path / "movie.avi")
    assert not list(tmp_path.iterdir())


def test_animate_mp4_needs_ffmpeg(short_run, tmp_path):
    from matplotlib.animation import FFMpegWriter

    if FFMpegWriter.isAvailable():
        path = animate(short_run, tmp_path / "movie.mp4", duration=0.5)
        assert path.stat().st_size > 0
    else:
        with pytest.raises(KhopInputError, match="ffmpeg"):
            animate(short_run, tmp_path / "movie.mp4")
        assert not list(tmp_path.iterdir())


def test_report_modules_import_without_matplotlib():
    code = (
        "import sys; sys.modules['matplotlib'] = None; "
        "import khop, khop.studies.compare, khop.report.run, khop.plotting.animation, khop.cli.main"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
