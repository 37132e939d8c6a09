"""A study's folder: its JSON, its table as CSV, its figure and its report, swapped in whole.

Every study (:class:`khop.studies.dt.DtStudy`, :class:`khop.studies.sweeps.RobustnessStudy`)
writes the same four files, named by :func:`khop.studies.catalogue.study_stem`:
``study_<what>.json`` (the findings and every run), ``study_<what>.csv`` (one
line per run, the JSON's ``runs``), ``study_<what>.png`` and ``report.html``.
An interrupted study writes the same files of the runs it finished
(:mod:`khop.studies.interrupted`).
"""

from __future__ import annotations

from pathlib import Path

from khop.results.files import atomic_write, write_json, write_rows_csv
from khop.results.folder import write_folder
from khop.studies.catalogue import study_stem

__all__ = ["save_study"]


def save_study(folder: str | Path, what: str, data: dict, png: bytes, page: str) -> dict[str, Path]:
    """Write a study's files into ``folder``, swapped in whole.

    Parameters
    ----------
    folder : path
    what : str
        ``"dt"`` or the sweep's parameter: the files' stem is ``study_<what>``.
    data : dict
        The study's JSON (``to_dict()``); its ``runs`` are the CSV's lines.
    png : bytes
        The figure.
    page : str
        The report's HTML.

    Returns
    -------
    dict
        ``{"json", "table", "figure", "report"}`` -> path.
    """
    stem = study_stem(what)

    def write(out: Path) -> dict[str, Path]:
        figure, report = out / f"{stem}.png", out / "report.html"
        atomic_write(figure, lambda p: p.write_bytes(png))
        atomic_write(report, lambda p: p.write_text(page, encoding="utf-8"))
        return {
            "json": write_json(out / f"{stem}.json", data),
            "table": write_rows_csv(out / f"{stem}.csv", _same_keys(data["runs"])),
            "figure": figure,
            "report": report,
        }

    return write_folder(folder, write)


def _same_keys(runs: list[dict]) -> list[dict]:
    """Every run with every run's keys, in the order they first appear.

    A run that was skipped or failed has fewer keys (its method, value and
    status); the CSV's columns are the first row's, so a first run skipped
    would otherwise drop every measured column.
    """
    keys = list(dict.fromkeys(key for run in runs for key in run))
    return [{key: run.get(key) for key in keys} for run in runs]
