"""The run folder's one writer: ``results.nc``, ``summary.json``, ``figures/``, ``report.html``.

:meth:`khop.results.result.SimulationResult.save` and
:func:`khop.engines.run.run_to_folder` (``khop run``) both write a run's
folder through :func:`write_run_folder`: fresh beside the target, swapped in
whole (:func:`khop.results.files.write_folder`), keeping the folders that
other commands wrote inside the previous run's folder.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from khop.results.files import STUDY_FOLDERS, write_folder

__all__ = ["KEPT_FOLDERS", "write_run_folder"]

#: The folders of other commands inside a run's folder (``khop compare``'s,
#: the studies'), carried over when the run is written again.
KEPT_FOLDERS = ("compare", *STUDY_FOLDERS)


def write_run_folder(
    folder: str | Path, write: Callable[[Path], dict[str, Path]]
) -> dict[str, Path]:
    """Write a run's folder with ``write(staging) -> {name: path}``, then swap it in.

    See :func:`khop.results.files.write_folder`; the previous folder's
    :data:`KEPT_FOLDERS` move over to the new one.
    """
    return write_folder(folder, write, keep=KEPT_FOLDERS)
