"""``khop study dt | delay | loss | noise | disturbance``: the command, its lines and tables.

The studies themselves are :func:`khop.studies.dt.study_dt` and
:func:`khop.studies.sweeps.study_robustness`, and their arguments are
:mod:`khop.cli.parser`'s; this module reads a sweep's ``--values`` (with one
clear line when a value does not parse), prints a line as each run finishes
(unless ``--quiet`` or ``--json``) and the tables at the end, and hands the
rest to the CLI's own steps (load, output folder, progress, finish).

Ctrl-C or SIGTERM part-way keeps the runs finished so far in the study's
folder, marked ``"complete": false`` (:mod:`khop.studies.interrupted`); the
interruption then reaches :func:`khop.cli.main.main`, which prints its note
in one line and exits 130 or 143.  Nothing numeric is imported until a
command runs.
"""

from __future__ import annotations

import contextlib
import re
from functools import partial

from khop.errors import KhopInputError, Terminated

__all__ = ["parse_values", "print_sweep_table", "run_line", "study_command"]

#: The units a delay sweep's ``--values`` reads, in seconds.
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}


def parse_values(words: list[str] | None, units: bool) -> list[float] | None:
    """``--values`` as numbers: words split on commas too; ``5ms`` etc. where ``units``.

    Raises
    ------
    KhopInputError
        Naming the first word that is not a number (or a negative one).
    """
    if words is None:
        return None
    values = []
    for word in (w for chunk in words for w in chunk.split(",") if w.strip()):
        text = word.strip()
        scale = 1.0
        match = re.fullmatch(r"(.*?)(ms|us|s)", text) if units else None
        if match:
            text, scale = match[1], _UNITS[match[2]]
        try:
            value = float(text) * scale
        except ValueError:
            hint = " (a scenario goes before --values)" if text.isidentifier() else ""
            raise KhopInputError(f"--values: {word!r} is not a number{hint}") from None
        if not value >= 0 or value == float("inf"):
            raise KhopInputError(f"--values: {word!r} is not a finite number >= 0")
        values.append(value)
    if not values:
        raise KhopInputError("--values: give at least one value")
    return values


def study_command(args, load, output_folder, progress_for, finish) -> int:
    """Run one study with the CLI's own steps (``load``, ``output_folder``, ...)."""
    from khop.cli.parser import study_folder
    from khop.results.folder import complete_in

    values = None if args.study == "dt" else parse_values(args.values, units=args.study == "delay")
    scenario = load(args.scenario)
    out = output_folder(args, scenario, study_folder(args.study))
    said = None if args.quiet or args.json else partial(_say_run, args.study)
    with progress_for(args, f"{scenario.name} ({args.study} study)") as progress:
        steps = {"progress": progress, "on_run": said, "keep": out}  # keep: the points so far
        if args.study == "dt":
            from khop.cli.terminal import print_study_table as print_table
            from khop.studies.dt import DEFAULT_DTS, study_dt

            result = study_dt(scenario, args.dt or DEFAULT_DTS, T=args.T, **steps)
        else:
            from khop.studies.sweeps import study_robustness

            print_table = print_sweep_table
            on = getattr(args, "on", "relay")
            result = study_robustness(
                scenario, args.study, values, args.method, on=on, T=args.T, **steps
            )
    with _said_complete(out):
        written = result.save(out)
        with complete_in(out):  # Ctrl-C from here on finds the study complete
            return finish(args, result, print_table, written, json_data=result.to_dict())


def run_line(study: str, row: dict, done: int, total: int) -> str:
    """One finished run of a study, in a line: ``run 3 of 8: euler, delay 0.002: ...``."""
    key, floor = ("dt", "floor") if study == "dt" else ("value", "state_floor")
    head = f"run {done} of {total}: {row['method']}, {study} {row[key]:g}: "
    if row["status"] != "ok":
        return head + f"not made: {row['status']}"
    return head + f"state floor {row[floor]:.3g}, input floor {row['input_floor']:.3g}"


def _say_run(study: str, row: dict, done: int, total: int) -> None:
    # Flushed: a pipe (a log, a test waiting for the third run) sees each run as it ends.
    try:
        print(run_line(study, row, done, total), flush=True)
    except BrokenPipeError:
        # The reader went away (| head -1): the study goes on and is saved; what it
        # would print from here on goes nowhere, as Python's docs advise.
        import os
        import sys

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


@contextlib.contextmanager
def _said_complete(folder):
    """Once the complete study is swapped in, an interruption says so, in a study's words.

    :func:`khop.results.folder.complete_in` (and the swap's clean-up) notes
    "the run is complete"; the line the CLI prints is then the study's.
    """
    from khop.results.files import AFTER_SWAP

    try:
        yield
    except (KeyboardInterrupt, Terminated) as exc:
        if any(AFTER_SWAP in note for note in getattr(exc, "__notes__", ())):
            exc.add_note(f"the study is complete, in {folder}")
        raise


def print_sweep_table(study) -> None:
    """The sweep's runs, one row each with its note, then each method's findings."""
    from khop.cli.terminal import table
    from khop.report.sweep import sweep_findings_text
    from khop.studies.dt import TAIL_FRACTION

    rows = []
    for r in study.rows:
        ok = r["status"] == "ok"
        rows.append(
            [
                r["method"],
                r["value"],
                r.get("state_floor"),
                r.get("input_floor"),
                f"{r['state_reached']}/{r['agents']}" if ok else None,
                r.get("state_reach_time"),
                f"{r['input_reached']}/{r['agents']}" if ok else None,
                r.get("objective_error_final"),
                r.get("wall_time"),
                study.note(r),
            ]
        )
    table(
        f"{study.parameter.capitalize()} study ({study.scenario.name}, T = {study.T:g} s; floor "
        f"= median over the last {TAIL_FRACTION:.0%} of the worst agent's error)",
        [
            "method", study.label, "state floor", "input floor", "state reached",
            "last [s]", "input reached", "objective", "wall [s]", "note",
        ],
        rows,
    )  # fmt: skip
    for method in study.methods():
        print(f"{method}: " + "; ".join(sweep_findings_text(study, method)))
