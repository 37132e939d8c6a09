"""An interrupted study keeps its finished runs, as a folder of its own, marked incomplete.

A study (:func:`khop.studies.dt.study_dt`, :func:`khop.studies.sweeps.study_robustness`)
is many runs, each a point of its table.  Ctrl-C or SIGTERM part-way
(``KeyboardInterrupt``, :class:`khop.errors.Terminated`) must not throw away
the points already measured: :func:`keeping_finished` writes the study so
far (``"complete": false``, its table, figure and report) into its folder,
swapped in whole as a complete study is (:func:`khop.results.folder.write_folder`),
and lets the interruption continue up with a note saying what it kept, the
note the CLI prints (``khop: interrupted; kept 3 of 8 points in ...``).
Interrupted before the first point, nothing is written: the folder stays as
it was.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path

from khop.errors import KhopInputError, Terminated
from khop.results.files import AFTER_SWAP, NOT_WRITTEN

__all__ = ["INTERRUPTIONS", "PlannedRuns", "kept_note", "keeping_finished"]

#: What stops a study part-way and keeps its points: Ctrl-C and SIGTERM, not an error.
INTERRUPTIONS = (KeyboardInterrupt, Terminated)


class PlannedRuns:
    """What a study's ``rows`` and ``planned`` say of it: how many runs, whether all, which
    methods.  A base of the studies' dataclasses (their fields ``rows``, ``planned``)."""

    __slots__ = ()

    @property
    def points_total(self) -> int:
        """How many runs the study was to make."""
        return len(self.rows) if self.planned is None else self.planned

    @property
    def complete(self) -> bool:
        """Whether every planned run was made (False: interrupted part-way)."""
        return len(self.rows) >= self.points_total

    def methods(self) -> list[str]:
        """The methods of the rows, in order."""
        return list(dict.fromkeys(r["method"] for r in self.rows))


def kept_note(points: int, total: int, folder: str | Path) -> str:
    """The line an interruption carries once the finished points are in ``folder``."""
    return f"kept {points} of {total} points in {folder}, complete = false"


@contextlib.contextmanager
def keeping_finished(rows: list, so_far: Callable[[tuple], object], folder: str | Path | None):
    """Run a study's loop; on an interruption, save the points finished so far.

    Parameters
    ----------
    rows : list
        The loop's rows, appended to as each point finishes.
    so_far : callable
        ``so_far(rows) -> study``: the study of the rows given, marked incomplete
        (it has a ``save(folder)`` and ``points_total``).
    folder : path or None
        Where the study is written; None: nothing is kept (the API's default,
        where the caller has no folder).

    Raises
    ------
    KeyboardInterrupt, Terminated
        Always the interruption, once the points are kept, with :func:`kept_note`
        as its last note.  An interruption during the saving (a second Ctrl-C)
        leaves the folder as it was, or, when it lands after the swap, the
        kept points, and says which.
    """
    try:
        yield
    except INTERRUPTIONS as exc:
        if folder is None or not rows:
            raise
        study = so_far(tuple(rows))
        note = kept_note(len(rows), study.points_total, folder)
        try:
            study.save(folder)
        except INTERRUPTIONS as again:
            # After the swap write_folder says "the run is complete": here it is the
            # points kept that are in place, so the line says that instead.
            if any(AFTER_SWAP in n for n in getattr(again, "__notes__", ())):
                again.add_note(note)
            raise
        except (KhopInputError, OSError) as failed:  # a full disk, say: still an interruption
            why = failed.detail if isinstance(failed, KhopInputError) else failed.strerror
            why = why or str(failed)  # an OSError("...") has no strerror
            exc.add_note(f"{NOT_WRITTEN} (the finished points could not be kept: {why})")
            raise exc from None
        exc.add_note(note)
        raise
