"""``khop study delay | loss | noise | disturbance``: the robustness sweeps' values and table.

The sweeps themselves are :func:`khop.studies.sweeps.study_robustness`, and
their arguments are :mod:`khop.cli.parser`'s; this module reads their
``--values`` (with one clear line when a value does not parse), prints their
table and hands the rest to the CLI's own steps, so that they load, show
progress and write as ``khop study dt`` does.  Nothing numeric is imported
until a command runs.
"""

from __future__ import annotations

import re

from khop.errors import KhopInputError

__all__ = ["parse_values", "print_sweep_table", "sweep_command"]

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


def sweep_command(args, load, output_folder, progress_for, finish) -> int:
    """Run one sweep with the CLI's own steps (``load``, ``output_folder``, ...)."""
    from khop.cli.parser import study_folder
    from khop.studies.sweeps import study_robustness

    values = parse_values(args.values, units=args.study == "delay")
    scenario = load(args.scenario)
    out = output_folder(args, scenario, study_folder(args.study))
    on = getattr(args, "on", "relay")
    with progress_for(args, f"{scenario.name} ({args.study} study)") as progress:
        result = study_robustness(
            scenario, args.study, values, args.method, on=on, T=args.T, progress=progress
        )
    written = result.save(out)
    return finish(args, result, print_sweep_table, written, json_data=result.to_dict())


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
