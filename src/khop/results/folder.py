"""Output folders: each holds exactly one complete output, and a run's holds these names.

:func:`write_folder` writes a whole output (a run's files, a comparison's,
a study's) into a fresh temporary folder beside the target, and swaps it in
only when every file is complete.  A previous output in that folder is
replaced as a whole, never mixed with the new one; an error, Ctrl-C or
SIGTERM part-way leaves the previous folder as it was and no temporary
folder behind.  The swap is two renames (old folder aside, new folder in)
followed by removing the old one; only a crash of the machine between the
two renames could leave the target missing, with both folders still beside
it.  :func:`check_output_folder` refuses, before any work, a folder that
could not be written or is not khop's to replace.

A run's folder (``khop run``, :meth:`khop.results.result.SimulationResult.save`,
:func:`khop.engines.run.run_to_folder`) holds the names below, and is written
by :func:`write_run_folder`, which keeps the folders other commands wrote
inside the previous run's folder.  Those other outputs (``khop compare``'s,
the studies') name their own files in their layer
(:mod:`khop.studies.catalogue`) and their default folders in the command
line's (:mod:`khop.cli.parser`); this layer, below both, recognises them by
one rule, :func:`names_another_output`: their names begin with ``compare``
or ``study``.  A new sweep needs no entry here.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from khop.errors import KhopInputError
from khop.results.files import AFTER_SWAP, ordinary_permissions

__all__ = [
    "complete_in",
    "ANIMATION_FILE",
    "FIGURES_FOLDER",
    "REPORT_FILE",
    "RESULTS_FILE",
    "RUN_NAMES",
    "SUMMARY_FILE",
    "AGENTS_FILE",
    "check_output_folder",
    "names_another_output",
    "written_by_khop",
    "write_folder",
    "write_run_folder",
]

#: A run's folder: its samples (NetCDF), its summary, its figures, its report, its animation.
RESULTS_FILE = "results.nc"
SUMMARY_FILE = "summary.json"
#: The per-agent rows of a summary too large to hold them (khop.results.files.write_summary).
AGENTS_FILE = "agents.csv"
FIGURES_FOLDER = "figures"
REPORT_FILE = "report.html"
ANIMATION_FILE = "animation.gif"
#: Every name of a run's folder; ``animation.mp4`` is the animation's other
#: format (:func:`khop.plotting.animation.animate`), for a folder animated from the API.
RUN_NAMES = frozenset(
    {RESULTS_FILE, SUMMARY_FILE, AGENTS_FILE, FIGURES_FOLDER, REPORT_FILE, ANIMATION_FILE,
     "animation.mp4"}  # fmt: skip
)

#: The other outputs' names: their word, then ``-what`` for a default folder
#: (``study-delay``) or ``_what`` for a file (``study_dt.json``), and a file's suffix.
_OTHER_OUTPUT = re.compile(r"(?:compare|study)(?:[-_][a-z0-9]+)?(?P<suffix>\.json|\.csv|\.png)?")


def names_another_output(name: str) -> bool:
    """Whether ``name`` is named like an output of ``khop compare`` or a study.

    Their files (``compare.json``, ``study_dt.png``, ``study_<sweep>.json``)
    and their default folders inside a run's folder (``compare``, ``study``,
    ``study-<sweep>``).
    """
    return _OTHER_OUTPUT.fullmatch(name) is not None


def written_by_khop(name: str) -> bool:
    """Whether an entry of an output folder is one that some khop output writes.

    The ``owns`` of every khop output (but ``khop plot``'s, a folder of
    PNGs): any of them may replace a folder that holds only names khop
    writes, and none a folder holding anything else.
    """
    return name in RUN_NAMES or names_another_output(name)


def _another_outputs_folder(name: str) -> bool:
    """What a run's folder keeps: an entry named like another output's folder (no suffix)."""
    match = _OTHER_OUTPUT.fullmatch(name)
    return match is not None and match["suffix"] is None


def write_run_folder(
    folder: str | Path, write: Callable[[Path], dict[str, Path]]
) -> dict[str, Path]:
    """Write a run's folder with ``write(staging) -> {name: path}``, then swap it in.

    See :func:`write_folder`; the previous folder's sub-folders named like
    another output (``compare/``, ``study/``, ``study-delay/``, ...) move over
    to the new one.
    """
    return write_folder(folder, write, keep=_another_outputs_folder)


def _existing_ancestor(path: Path) -> Path:
    while not os.path.lexists(path):
        path = path.parent
    return path


def _temporary(name: str) -> bool:
    """khop's own leftovers (``.name.xxxx.part`` / ``.old``), not a user's hidden files."""
    return name.startswith(".") and name.endswith((".part", ".old"))


def check_output_folder(folder: Path, *, owns: Callable[[str], bool] = written_by_khop) -> Path:
    """Refuse, before any work, an output folder khop could not write or must not replace.

    Leaves nothing behind: the folder (and its parents) appear only when a
    run's files are complete; a probe folder made in the nearest existing
    parent goes at once (``os.access`` says yes to root, and ``/proc``
    refuses ``mkdir`` all the same).  ``owns(name)`` says whether an entry
    of an existing folder is one khop writes (by default, any khop output's:
    :func:`written_by_khop`).

    Returns
    -------
    Path
        The folder as an absolute path without ``.`` or ``..``.

    Raises
    ------
    KhopInputError
        If ``folder`` is a file or a symbolic link, is (or contains) the
        current folder, holds files khop does not write (hidden ones too),
        or its parent cannot be written or takes no new folder.
    """
    given = folder
    folder = Path(os.path.abspath(folder))
    if folder.is_symlink():
        raise KhopInputError(
            f"output folder {given} is a symbolic link; give the folder it points to, "
            f"{os.path.realpath(folder)}"
        )
    cwd = Path.cwd()
    if folder == cwd or folder in cwd.parents:
        raise KhopInputError(
            f"output folder {given} is the current folder or contains it; khop replaces its "
            "output folder as a whole: give a new subfolder, e.g. --out results/run"
        )
    if folder.exists():
        if not folder.is_dir():
            raise KhopInputError(f"output folder {given} is a file; give a folder")
        foreign = sorted(
            p.name for p in folder.iterdir() if not owns(p.name) and not _temporary(p.name)
        )
        if foreign:
            shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
            raise KhopInputError(
                f"output folder {given} holds files khop did not write ({shown}); "
                "khop replaces its output folder as a whole: give another --out"
            )
    # The new folder is made, and the old one moved aside, in the parent.
    base = _existing_ancestor(folder.parent)
    if not base.is_dir():
        raise KhopInputError(f"output folder {given}: {base} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise KhopInputError(f"cannot write to output folder {given}: permission denied in {base}")
    try:
        os.rmdir(tempfile.mkdtemp(dir=base, prefix=f".{folder.name}.", suffix=".part"))
    except OSError as exc:
        raise _cannot_create(given, base, exc) from None
    return folder


def _cannot_create(given, where: Path, exc: OSError) -> KhopInputError:
    reason = exc.strerror or type(exc).__name__  # the OS's words: a bad --out, not a bug
    return KhopInputError(f"cannot create output folder {given}: {where} takes no new folder "
                          f"({reason})")  # fmt: skip


def write_folder(
    folder: str | Path,
    write: Callable[[Path], dict[str, Path]],
    *,
    owns: Callable[[str], bool] = written_by_khop,
    keep: Callable[[str], bool] | None = None,
) -> dict[str, Path]:
    """Write an output into a fresh folder beside ``folder``, then swap it in.

    Parameters
    ----------
    folder : path
        The output folder; replaced as a whole if it exists.
    write : callable
        ``write(tmp) -> {name: path under tmp}`` writes every file of the output.
    owns : callable
        As in :func:`check_output_folder`.
    keep : callable, optional
        ``keep(name)``: whether an entry of an existing ``folder`` belongs to
        another output (a run's ``compare/`` and ``study*/`` folders) and
        moves over to the new one.

    Returns
    -------
    dict
        ``write``'s names, with the paths they have after the swap.

    Raises
    ------
    KhopInputError
        As :func:`check_output_folder`, also if a folder cannot be made after all.
    """
    folder = check_output_folder(Path(folder), owns=owns)
    created: list[Path] = []  # parents made for the temporary folder, removed again on failure
    parent = folder.parent
    try:
        for p in reversed([parent, *parent.parents]):
            if not p.exists():
                p.mkdir()
                created.append(p)
        tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{folder.name}.", suffix=".part"))
    except BaseException as exc:
        _remove_made(created)
        if isinstance(exc, OSError):  # the check passed, the OS refused all the same
            where = Path(exc.filename).parent if exc.filename else parent
            raise _cannot_create(folder, where, exc) from None
        raise
    aside = None  # where the previous output waits while the new one moves in
    moved: list[str] = []
    try:
        ordinary_permissions(tmp, folder=True)
        written = write(tmp)
        if folder.exists():
            kept = [name for name in os.listdir(folder) if keep is not None and keep(name)]
            for name in kept:
                if not (tmp / name).exists():
                    os.replace(folder / name, tmp / name)
                    moved.append(name)
            aside = Path(tempfile.mkdtemp(dir=parent, prefix=f".{folder.name}.", suffix=".old"))
            os.replace(folder, aside / folder.name)
        os.replace(tmp, folder)
    except BaseException:
        _roll_back(folder, tmp, aside, moved, created)
        raise
    if aside is not None:
        with complete_in(folder):  # interrupted now, the new output is in place all the same
            try:
                shutil.rmtree(aside, ignore_errors=True)
            except BaseException:
                shutil.rmtree(aside, ignore_errors=True)  # still remove the previous one
                raise
    return {name: folder / path.relative_to(tmp) for name, path in written.items()}


@contextlib.contextmanager
def complete_in(folder: str | Path, *, partial: bool = False):
    """Code run once a run's folder is in place: an interruption in it says so.

    Ctrl-C or SIGTERM there changes nothing on disk; the note it carries
    (the CLI prints an interruption's last note) says that the folder holds
    the complete run, instead of the default "as it was before this run".
    """
    try:
        yield
    except BaseException as exc:
        noted = any(AFTER_SWAP in note for note in getattr(exc, "__notes__", ()))
        if not isinstance(exc, Exception) and not partial and not noted:
            exc.add_note(f"{AFTER_SWAP} {Path(folder)}")
        raise


def _roll_back(folder: Path, tmp: Path, aside: Path | None, moved: list, created: list) -> None:
    """Undo a failed :func:`write_folder`: each step on its own, so that one failing
    step does not leave the temporary folders behind."""
    steps = []
    if aside is not None and (aside / folder.name).exists() and not folder.exists():
        steps.append(lambda: os.replace(aside / folder.name, folder))  # the previous output back
    for name in moved:
        steps.append(lambda name=name: os.replace(tmp / name, folder / name))
    for leftover in (tmp, aside):
        if leftover is not None:
            steps.append(lambda leftover=leftover: shutil.rmtree(leftover, ignore_errors=True))
    for step in steps:
        try:
            step()
        except OSError:
            pass
    _remove_made(created)


def _remove_made(created: list[Path]) -> None:
    """Remove the parents :func:`write_folder` made, deepest first, while they are empty."""
    for p in reversed(created):
        try:
            p.rmdir()
        except OSError:
            break
