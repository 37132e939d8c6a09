"""Short reprs for a terminal and a notebook: Scenario, System, ObserverDesign, SimulationResult.

Each says its facts (name, n, k, method, pairs, complete, final errors,
verdicts) in a few lines and a small escaped HTML table, under 2,000
characters, without arrays, and without computing anything costly.
"""

from __future__ import annotations

import inspect
import time

import pytest

import khop
from khop.scenario.display import MAX_HTML, html_table, text_block

LIMIT = 2000


@pytest.fixture(scope="module")
def paper():
    scenario = khop.builtin_scenario("paper")
    system = khop.build_system(scenario)
    return scenario, system, khop.simulate(system)


def _shown(obj) -> tuple[str, str]:
    return repr(obj), obj._repr_html_()


def test_the_paper_result_repr_is_short_and_says_the_facts(paper):
    scenario, system, result = paper
    text, page = _shown(result)
    assert len(text) < LIMIT and len(page) < LIMIT
    pairs = system.structure.n_pairs
    for shown in (text, page):
        assert scenario.name in shown
        assert "euler" in shown and "complete" in shown
    assert f"pairs: {pairs}" in text
    assert f'>pairs</th><td style="text-align:left">{pairs}<' in page
    assert "n: 4" in text and "k: 3" in text and "complete: True" in text
    assert "[" not in text  # no array's rows
    final = result.state_errors()[-1].max()
    assert f"state {final:.4g}" in text
    # The summary's verdict counts, the same the CLI's table counts.
    summary = result.summary()
    open_x = sum(a.state_verdict == "open" for a in summary.agents)
    assert f"Tx verdicts: {open_x} open" in text
    assert f"objective: {summary.objective_verdict.verdict}" in text


def test_scenario_system_and_design_reprs_are_short(paper):
    scenario, system, _ = paper
    for obj, facts in (
        (scenario, ["paper-consensus", "n: 4", "k: 3", "euler", "scheme: khop"]),
        (system, ["paper-consensus", "n: 4", "k: 3", f"pairs: {system.structure.n_pairs}"]),
        (system.design, ["G: 20 I", "omega: ", "theta: ", "pi: ", "euler_dt_max: "]),
    ):
        text, page = _shown(obj)
        assert len(text) < LIMIT and len(page) < LIMIT, type(obj)
        assert page.startswith("<table>") and page.endswith("</table>")
        for fact in facts:
            assert fact in text, (type(obj).__name__, fact)
        assert "array(" not in text and "[" not in text


def test_the_design_repr_gives_the_gains_ranges(paper):
    design = paper[1].design
    text = repr(design)
    assert f"omega: {design.omega.min():.4g}..{design.omega.max():.4g}" in text
    assert f"euler_dt_max: {design.euler_dt_max:.4g}" in text


def test_names_are_escaped_and_cut_in_html():
    sc = khop.builtin_scenario("paper").replace(name="<b>bold & co")  # (a name has no slash)
    page = sc._repr_html_()
    assert "&lt;b&gt;bold &amp; co" in page and "<b>bold" not in page
    # A name of 5,000 characters that escaping lengthens fivefold still fits.
    long = sc.replace(name="<" * 5000, description='"' * 5000)
    for text in (long._repr_html_(), html_table("X", "<" * 5000, [("a" * 300, "&" * 5000)] * 40)):
        assert len(text) < MAX_HTML
        assert "<<" not in text  # every '<' of the text escaped, no entity split
    assert len(repr(long).splitlines()[0]) < 120


def test_text_block_without_a_title():
    assert text_block("ObserverDesign", None, [("G", "20 I")]) == "ObserverDesign\n  G: 20 I"


@pytest.fixture(scope="module")
def large():
    """A ring of 2,500 agents (above the repr's summary limit), run two steps."""
    sc = khop.Scenario.from_dict({
        "name": "ring",
        "network": {"k": 2, "generator": {"type": "ring", "n": 2500}},
        # Above khop.results.spectrum.DENSE_LIMIT, so that the cached summary costs no dense solve.
        "controller": {"type": "consensus", "task": {"type": "hops", "hops": [2], "per_agent": 1}},
        "simulation": {"T": 0.002, "dt": 0.001, "record_every": 1},
    })  # fmt: skip
    return khop.simulate(sc)


def test_a_large_runs_repr_is_fast_and_does_not_compute_the_summary(large, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a repr computed the summary")

    monkeypatch.setattr(type(large), "summary", refuse)
    for obj in (large.scenario, large.system, large.system.design, large):
        start = time.perf_counter()
        text, page = _shown(obj)
        assert time.perf_counter() - start < 0.25, type(obj).__name__
        assert len(text) < LIMIT and len(page) < LIMIT
    text = repr(large)
    assert "n: 2,500" in text and "pairs: 5,000" in text
    assert "verdicts: not computed yet" in text


def test_a_cached_summary_gives_the_verdicts_at_any_size(large):
    summary = large.summary()  # computed once, kept
    text = repr(large)
    counts = sum(a.state_verdict == "open" for a in summary.agents)
    assert f"Tx verdicts: {counts:,} open" in text


def test_a_repr_shows_something_when_the_summary_fails(monkeypatch):
    sc = khop.builtin_scenario("paper").replace(simulation={"T": 0.1})
    result = khop.simulate(sc)

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(type(result), "summary", broken)
    assert "verdicts: not computed yet" in repr(result)


def test_a_streamed_results_repr_reads_its_last_sample_only(tmp_path):
    sc = khop.builtin_scenario("paper").replace(simulation={"T": 0.2})
    result, _ = khop.run_to_folder(sc, tmp_path / "run", figures=False)
    assert result.trajectory.source is not None
    text = repr(result)
    assert "complete: True" in text
    assert f"state {result.state_errors()[-1].max():.4g}" in text


def test_plot_without_a_kind_gives_every_figure_and_with_one_that_figure(paper, monkeypatch):
    import khop.plotting

    calls = []

    def fake_plot_run(ds, kinds=None):
        calls.append(kinds)
        names = kinds or ("states", "errors")
        return {name: f"figure {name}" for name in names}

    monkeypatch.setattr(khop.plotting, "plot_run", fake_plot_run)
    result = paper[2]
    assert result.plot() == {"states": "figure states", "errors": "figure errors"}
    assert result.plot("errors") == "figure errors"
    assert calls == [None, ("errors",)]


@pytest.mark.skipif(
    "kinds" not in inspect.signature(khop.plotting.plot_run).parameters,
    reason="plot_run(kinds=) not there yet",
)
def test_plot_with_a_kind_draws_one_real_figure(paper):
    from matplotlib.figure import Figure

    assert isinstance(paper[2].plot("states"), Figure)
