"""A ready-made progress bar for ``khop.simulate(..., progress=True)``, in a terminal or a notebook.

The engines report ``progress(done, total)`` a couple of hundred times a
run; :class:`ProgressBar` is such a callable that draws it.  In a terminal
(or any file) it is a :class:`rich.progress.Progress` bar on stderr.  In a
Jupyter notebook rich's live display needs ipywidgets (without it, it only
warns), so there the bar is an HTML ``<progress>`` element in one output,
updated in place through IPython's display handles: nothing to install, and
the finished bar stays in the notebook's output.

:func:`progress_of` turns the ``progress`` argument of :func:`khop.simulate`
and :func:`khop.run_to_folder` (a callable, ``True``, or nothing) into the
callable the engines call, closing a bar it made however the run ends.
"""

from __future__ import annotations

import html
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from khop.errors import KhopInputError

__all__ = ["NOTEBOOK_REFRESH_S", "ProgressBar", "in_notebook", "progress_of"]

#: A notebook's bar is redrawn at most this often (each redraw is a message to the front end).
NOTEBOOK_REFRESH_S = 0.25


def in_notebook() -> bool:
    """Whether this process is a Jupyter kernel (where a display handle shows HTML)."""
    ipython = sys.modules.get("IPython")  # never imported here: a terminal's run stays light
    shell = ipython.get_ipython() if ipython is not None else None
    if shell is None:
        return False
    name = type(shell).__name__
    return name == "ZMQInteractiveShell" or "google.colab" in str(type(shell))


class ProgressBar:
    """``progress(done, total)`` drawn as a bar: rich's in a terminal, HTML in a notebook.

    The bar starts at the first call and finishes when ``done`` reaches
    ``total``; :meth:`close` finishes it early (a run stopped part-way).

    Parameters
    ----------
    label : str
        What the bar says it does, e.g. ``"simulating paper-consensus"``.
    console : rich.console.Console, optional
        Where a rich bar goes (default: stderr); giving one forces the rich
        bar, also in a notebook (a ``Console(file=StringIO())`` captures it).
    notebook : bool, optional
        Draw the notebook's HTML bar (default: :func:`in_notebook`, unless
        ``console`` is given).
    after_s : float
        Show the bar only once the run has taken this long (the command
        line's: a short run prints nothing); 0: at once.
    transient : bool
        Remove rich's bar when it finishes (the command line's: its table follows).
    started : float, optional
        When the work began (``time.perf_counter()``), for ``after_s``; default:
        the first call.

    A call after the bar finished that starts again (``done < total``) is a
    new run reported to the same bar: it is drawn afresh.

    Examples
    --------
    >>> import io, khop
    >>> from rich.console import Console
    >>> out = io.StringIO()
    >>> bar = ProgressBar("simulating", console=Console(file=out, width=80))
    >>> sc = khop.builtin_scenario("paper").replace(simulation={"T": 0.5})
    >>> _ = khop.simulate(sc, progress=bar)
    >>> "100%" in out.getvalue()
    True
    """

    def __init__(
        self,
        label: str,
        *,
        console=None,
        notebook: bool | None = None,
        after_s: float = 0.0,
        transient: bool = False,
        started: float | None = None,
    ):
        self.label = label
        self.after_s, self.transient = float(after_s), transient
        self.console = console
        self.notebook = (console is None and in_notebook()) if notebook is None else notebook
        self.done = self.total = 0
        self.finished = False
        self._start: float | None = started
        self._drawn = 0.0  # when the notebook's bar was last redrawn
        self._bar: Any = None  # rich's Progress, or IPython's display handle
        self._task = None

    def __call__(self, done: int, total: int) -> None:
        if self.finished:
            if done >= total:
                return
            # Another run (a study's next): a fresh bar, shown at once if the first's was.
            self.finished, self._bar = False, None
        self.done, self.total = int(done), int(total)
        now = time.perf_counter()
        if self._start is None:
            self._start = now
        if self._bar is None:
            # A bar that waits is not opened for a run already over by then.
            if self.after_s and (now - self._start < self.after_s or done >= total):
                return
            self._open()
        if self.notebook:
            now = time.perf_counter()
            if done >= total or now - self._drawn >= NOTEBOOK_REFRESH_S:
                self._drawn = now
                self._bar.update(self._mimebundle(), raw=True)
        else:
            self._bar.update(self._task, completed=done, total=total)
        if done >= total:
            self.close()

    def _open(self) -> None:
        if self.notebook:
            from IPython.display import display

            self._bar = display(self._mimebundle(), raw=True, display_id=True)
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console or Console(stderr=True),
            transient=self.transient,
            # What the run prints meanwhile (a study's line per run) goes above the bar only
            # when stdout is the bar's terminal; into a file or a pipe it goes as printed.
            redirect_stdout=self.console is None and sys.stdout.isatty(),
        )
        self._bar.start()
        self._task = self._bar.add_task(self.label, total=self.total)

    def _mimebundle(self) -> dict[str, str]:
        """The notebook's bar: an HTML ``<progress>`` with its numbers, and a text fallback."""
        share = self.done / self.total if self.total else 1.0
        elapsed = time.perf_counter() - (self._start or time.perf_counter())
        state = "" if self.finished or self.done >= self.total else " …"
        if self.finished and self.done < self.total:
            state = " (stopped)"
        text = (
            f"{self.label}: {share:4.0%} ({self.done:,} / {self.total:,} steps, "
            f"{elapsed:.1f} s){state}"
        )
        bar = f'<progress value="{self.done}" max="{max(self.total, 1)}" style="width:30em">'
        return {
            "text/html": f"{bar}</progress> <code>{html.escape(text)}</code>",
            "text/plain": text,
        }

    def close(self) -> None:
        """Finish the bar where it stands (at ``total`` after a whole run)."""
        if self.finished or self._bar is None:
            self.finished = True
            return
        self.finished = True
        if self.notebook:
            self._bar.update(self._mimebundle(), raw=True)
        else:
            self._bar.stop()


@contextmanager
def progress_of(progress, label: str) -> Iterator[Callable[[int, int], None] | None]:
    """The callable the engines call for ``progress``: itself, a new bar, or None.

    Parameters
    ----------
    progress : callable, bool or None
        ``progress(done, total)`` as it is; ``True``: a :class:`ProgressBar`
        labelled ``label``, closed when the block ends however it ends (an
        interrupted run's bar stops where the run did); ``False`` or None: none.

    Raises
    ------
    KhopInputError
        For anything else (a number, a string), before the run starts.
    """
    if progress is None or progress is False:
        yield None
    elif progress is True:
        bar = ProgressBar(label)
        try:
            yield bar
        finally:
            bar.close()
    elif callable(progress):
        yield progress
    else:
        raise KhopInputError(
            f"progress = {progress!r}: give a callable progress(done, total), True for a "
            "ready-made bar, or None"
        )
