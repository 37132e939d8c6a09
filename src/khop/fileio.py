"""Writing results so that a folder always holds exactly one complete run.

Two levels:

* :func:`atomic_write`: one file goes to a temporary name in its final folder
  and is renamed into place (``os.replace``, atomic on POSIX) once complete.
* :func:`write_folder`: a whole output (``results.nc``, ``summary.json``,
  figures, report) is written into a fresh temporary folder beside the
  target, and swapped in only when every file is complete.  A previous run in
  that folder is replaced as a whole, never mixed with the new one; an error,
  Ctrl-C or SIGTERM part-way leaves the previous folder as it was and no
  temporary folder behind.

The swap is two renames (old folder aside, new folder in) followed by
removing the old one; only a crash of the machine between the two renames
could leave the target missing, with both folders still beside it.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

from khop.errors import KhopInputError

__all__ = ["OUTPUT_NAMES", "atomic_write", "check_output_folder", "write_folder", "write_json"]

#: What khop writes into an output folder, by any command.  A folder holding
#: anything else is not khop's to replace.
OUTPUT_NAMES = frozenset(
    {
        "results.nc",
        "summary.json",
        "report.html",
        "figures",
        "animation.gif",
        "animation.mp4",
        "compare.json",
        "study_dt.json",
        "study_dt.png",
        # The default folders of compare and study, inside a run's folder.
        "compare",
        "study",
    }
)


def _ordinary_permissions(path: Path, *, folder: bool = False) -> None:
    # mkstemp and mkdtemp create private entries (0600, 0700); results are ordinary ones.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if folder else 0o666) & ~umask)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    os.close(fd)
    _ordinary_permissions(Path(tmp))
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json(path: Path, data) -> Path:
    """Write ``data`` as indented JSON, atomically; returns ``path``."""
    # Strict JSON: a NaN or infinity here is a bug upstream, not something to write.
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
    return path


def _existing_ancestor(path: Path) -> Path:
    while not os.path.lexists(path):
        path = path.parent
    return path


def _owned(name: str) -> bool:
    return name in OUTPUT_NAMES


def _temporary(name: str) -> bool:
    """khop's own leftovers (``.name.xxxx.part`` / ``.old``), not a user's hidden files."""
    return name.startswith(".") and name.endswith((".part", ".old"))


def check_output_folder(folder: Path, *, owns: Callable[[str], bool] = _owned) -> Path:
    """Refuse, before any work, an output folder khop could not write or must not replace.

    Creates nothing: the folder (and its parents) appear only when a run's
    files are complete.  ``owns(name)`` says whether an entry of an existing
    folder is one khop writes (by default, the names in :data:`OUTPUT_NAMES`).

    Returns
    -------
    Path
        The folder as an absolute path without ``.`` or ``..``.

    Raises
    ------
    KhopInputError
        If ``folder`` is a file or a symbolic link, is (or contains) the
        current folder, holds files khop does not write (hidden ones too),
        or its parent cannot be written.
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
    return folder


def write_folder(
    folder: str | Path,
    write: Callable[[Path], dict[str, Path]],
    *,
    keep: Iterable[str] = (),
    owns: Callable[[str], bool] = _owned,
) -> dict[str, Path]:
    """Write an output into a fresh folder beside ``folder``, then swap it in.

    Parameters
    ----------
    folder : path
        The output folder; replaced as a whole if it exists.
    write : callable
        ``write(tmp) -> {name: path under tmp}`` writes every file of the output.
    keep : iterable of str
        Entries of an existing ``folder`` that belong to other outputs (a
        run's ``compare/`` and ``study/`` folders) and move over to the new one.
    owns : callable
        As in :func:`check_output_folder`.

    Returns
    -------
    dict
        ``write``'s names, with the paths they have after the swap.
    """
    folder = check_output_folder(Path(folder), owns=owns)
    created = []  # parents made for the temporary folder, removed again on failure
    parent = folder.absolute().parent
    for p in reversed([parent, *parent.parents]):
        if not p.exists():
            p.mkdir()
            created.append(p)
    tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{folder.name}.", suffix=".part"))
    aside = None  # where the previous output waits while the new one moves in
    moved: list[str] = []
    try:
        _ordinary_permissions(tmp, folder=True)
        written = write(tmp)
        if folder.exists():
            for name in keep:
                if (folder / name).exists() and not (tmp / name).exists():
                    os.replace(folder / name, tmp / name)
                    moved.append(name)
            aside = Path(tempfile.mkdtemp(dir=parent, prefix=f".{folder.name}.", suffix=".old"))
            os.replace(folder, aside / folder.name)
        os.replace(tmp, folder)
    except BaseException:
        _roll_back(folder, tmp, aside, moved, created)
        raise
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)
    return {name: folder / path.relative_to(tmp) for name, path in written.items()}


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
    for p in reversed(created):
        try:
            p.rmdir()
        except OSError:
            break
