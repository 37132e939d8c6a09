"""``khop.simulate(..., progress=True)``: a ready bar, rich's in a terminal, HTML in a notebook.

A callable is still called as before; ``False`` and None draw nothing; any
other value is refused before the run.
"""

from __future__ import annotations

import io

import pytest
from rich.console import Console

import khop
from khop.engines import progress_bar
from khop.engines.progress_bar import ProgressBar, in_notebook, progress_of
from khop.errors import KhopInputError


@pytest.fixture(scope="module")
def short():
    return khop.builtin_scenario("paper").replace(simulation={"T": 0.5})


def test_a_callable_is_still_called_up_to_the_total(short):
    calls = []
    khop.simulate(short, progress=lambda done, total: calls.append((done, total)))
    assert calls and calls[-1] == (500, 500)
    assert all(total == 500 for _, total in calls)


def test_a_rich_bar_on_a_console_reaches_the_total(short):
    out = io.StringIO()
    bar = ProgressBar("simulating demo", console=Console(file=out, width=100))
    khop.simulate(short, progress=bar)
    text = out.getvalue()
    assert "simulating demo" in text and "100%" in text and "500/500" in text
    assert bar.finished and bar.done == bar.total == 500


def test_progress_true_draws_a_bar_on_stderr(short, capsys):
    khop.simulate(short, progress=True)
    err = capsys.readouterr().err
    assert "simulating paper-consensus" in err and "100%" in err


@pytest.mark.parametrize("value", [False, None])
def test_no_bar_without_progress(short, capsys, value):
    khop.simulate(short, progress=value)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("value", [1, "yes"])
def test_anything_else_is_refused(short, value):
    with pytest.raises(KhopInputError, match="progress = "):
        khop.simulate(short, progress=value)


def test_run_to_folder_takes_progress_true(short, tmp_path, capsys):
    result, _ = khop.run_to_folder(short, tmp_path / "run", figures=False, progress=True)
    assert result.complete
    assert "100%" in capsys.readouterr().err


def test_a_bar_is_closed_however_the_block_ends(monkeypatch):
    out = io.StringIO()
    made = []

    def bar(label):
        made.append(ProgressBar(label, console=Console(file=out, width=80)))
        return made[-1]

    monkeypatch.setattr(progress_bar, "ProgressBar", bar)
    with pytest.raises(KeyboardInterrupt), progress_of(True, "stopped run") as report:
        report(3, 10)
        raise KeyboardInterrupt
    assert made[0].finished and made[0].done == 3
    assert "stopped run" in out.getvalue()


class _Handle:
    """IPython's DisplayHandle, as far as the bar uses it."""

    def __init__(self, shown: list):
        self.shown = shown

    def update(self, data, raw=False):
        assert raw
        self.shown.append(data)


def test_the_notebook_bar_is_one_html_output_updated_in_place(short, monkeypatch):
    import IPython.display

    shown: list = []

    def display(data, raw=False, display_id=False):
        assert raw and display_id  # one output, updated in place
        shown.append(data)
        return _Handle(shown)

    monkeypatch.setattr(IPython.display, "display", display)
    bar = ProgressBar("simulating paper", notebook=True)
    khop.simulate(short, progress=bar)
    last = shown[-1]
    assert '<progress value="500" max="500"' in last["text/html"]
    assert "100%" in last["text/plain"] and "500 / 500 steps" in last["text/plain"]
    # Redrawn now and then, not at each of the engine's ~200 calls.
    assert len(shown) < 20


def test_a_stopped_notebook_bar_says_so(monkeypatch):
    import IPython.display

    shown: list = []
    monkeypatch.setattr(IPython.display, "display", lambda data, **kw: _Handle(shown))
    bar = ProgressBar("<run>", notebook=True)
    bar(2, 10)
    bar.close()
    assert "(stopped)" in shown[-1]["text/plain"]
    assert "&lt;run&gt;" in shown[-1]["text/html"]  # the label escaped


def test_no_notebook_here():
    assert not in_notebook()


def test_a_finished_bar_draws_the_next_run_afresh():
    import io

    from rich.console import Console

    from khop.engines.progress_bar import ProgressBar

    out = io.StringIO()
    bar = ProgressBar("sweep point", console=Console(file=out, width=100))
    for total in (10, 20):  # two runs, as a study reports them
        for done in range(0, total + 1, 5):
            bar(done, total)
        assert bar.finished and (bar.done, bar.total) == (total, total)
    text = out.getvalue()
    assert "10/10" in text and "20/20" in text, text


def test_a_waiting_bar_is_not_drawn_for_a_run_over_before_it():
    import io

    from rich.console import Console

    from khop.engines.progress_bar import ProgressBar

    out = io.StringIO()
    bar = ProgressBar("quick", console=Console(file=out, width=100), after_s=60.0)
    for done in (0, 5, 10):
        bar(done, 10)
    bar.close()
    assert out.getvalue() == "" and bar.finished


def test_a_bar_started_long_ago_shows_at_its_first_call():
    import io
    import time

    from rich.console import Console

    from khop.engines.progress_bar import ProgressBar

    out = io.StringIO()
    # A study's bar: the clock runs from the study's start, the first call comes a run later.
    bar = ProgressBar(
        "study", console=Console(file=out, width=100), after_s=2.0, started=time.perf_counter() - 5
    )
    bar(1, 4)
    bar.close()
    assert "1/4" in out.getvalue(), out.getvalue()
