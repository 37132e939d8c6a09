"""The report of a study: a robustness sweep (``khop study delay|loss|noise|disturbance``)
or the step-size study (``khop study dt``).

One self-contained HTML page, like a run's (:mod:`khop.report.run`), laid
out by :func:`study_page` for both: what was studied and on which scenario,
the findings per method (for a sweep, where the state and input errors stop
reaching the tolerance, or that they never do, and how the floors scale; for
dt, how the floor scales with the step), the table of every run with its
note (:meth:`~khop.studies.sweeps.RobustnessStudy.note`,
:meth:`~khop.studies.dt.DtStudy.note`), the figure, and the scenario's TOML.
An interrupted study's page says, first, that it is incomplete and how many
of its runs it holds.
"""

from __future__ import annotations

from khop.report.html import escape, figure_section, html_page, html_table, number
from khop.studies.dt import MIN_SLOPE_POINTS, TAIL_FRACTION

__all__ = ["dt_report", "study_page", "sweep_findings_text", "sweep_report"]


def sweep_findings_text(study, method: str) -> list[str]:
    """Sentences on one method's findings: where errors stop reaching the tolerance, and
    how the floors scale (a slope only from :data:`~khop.studies.dt.MIN_SLOPE_POINTS` runs).

    "Stop reaching at v" only where a smaller value reached it: where no run
    of the method reaches it, the errors *never* reach it in this study.
    """
    found = study.findings(method)
    rows = [r for r in study.rows if r["method"] == method]
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return [f"none of its {len(rows)} runs could be made (first: {rows[0]['status']})"]
    tol, out = f"{study.tolerance:g}", []
    for error in ("state", "input"):
        breaks = found[f"{error}_breaks_at"]
        reaching = [r["value"] for r in ok if r[f"{error}_reach_time"] is not None]
        if breaks is None:
            out.append(f"every {error} error reaches {tol} at every value swept")
        elif not reaching:
            best = max(ok, key=lambda r: r.get(f"{error}_reached", 0))
            most, of = best.get(f"{error}_reached", 0), best.get("agents")
            out.append(
                f"{error} errors never reach {tol} in this study"
                if most == 0
                else f"{error} errors of some agents never reach {tol} in this study (at most "
                f"{most}{f' of {of}' if of else ''} agents at any value)"
            )
        elif breaks < min(reaching):  # the smallest value misses, a larger one reaches
            out.append(
                f"{error} errors do not reach {tol} at {study.label} = {breaks:g}, the smallest "
                f"value swept, but do at {', '.join(f'{v:g}' for v in reaching)}"
            )
        else:
            out.append(f"{error} errors stop reaching {tol} at {study.label} = {breaks:g}")
        fit = found[f"{error}_slope"]
        if fit is not None:
            out.append(
                f"{error} floor grows as value^{fit['slope']:.2f} "
                f"(fitted on {fit['from']:g} to {fit['to']:g}, {fit['points']} runs)"
            )
        else:
            points = len(study.slope_points(method, error))
            out.append(
                f"{error} floor: too few runs to fit a slope ({points}; at least "
                f"{MIN_SLOPE_POINTS})"
            )
    return out


def sweep_report(study, figure_png: bytes) -> str:
    """The sweep's page: findings, table, figure and scenario, as HTML text."""
    header = [
        "method", escape(study.label), "state floor", "input floor", "state reached",
        "last state [s]", "input reached", "objective", "wall [s]", "note",
    ]  # fmt: skip
    rows = []
    for r in study.rows:
        ok = r["status"] == "ok"
        rows.append(
            [
                escape(r["method"]),
                number(r["value"]),
                number(r.get("state_floor")),
                number(r.get("input_floor")),
                f"{r['state_reached']} / {r['agents']}" if ok else number(None),
                number(r.get("state_reach_time")),
                f"{r['input_reached']} / {r['agents']}" if ok else number(None),
                number(r.get("objective_error_final")),
                number(r.get("wall_time"), 3),
                escape(study.note(r)),
            ]
        )
    meta = (
        f"{escape(study.label)} swept over {len(rows)} runs; T = "
        f"{number(study.T)} s; floor = the median floor, the median over the last "
        f"{TAIL_FRACTION:.0%} of the horizon of the "
        "worst agent's error (khop study dt's floor is the largest error over the "
        "same tail, which a single late spike sets); "
        f"reached = below {number(study.tolerance)} at the end and from some time on."
    )
    findings = {m: "; ".join(sweep_findings_text(study, m)) for m in study.methods()}
    caption = (
        "Floors against the swept value (left) and when the last agent's state error "
        "reaches the tolerance (right)."
    )
    return study_page(study, study.parameter, figure_png, meta, findings, (header, rows), caption)


def dt_report(study, figure_png: bytes) -> str:
    """``khop study dt``'s page (:class:`~khop.studies.dt.DtStudy`): how each method's
    floor scales with the step, the table of every run with its note, the figure."""
    header = [
        "method", "dt [s]", "steps", "floor", "floor / max |x|", "input floor",
        "wall [s]", "objective", "note",
    ]  # fmt: skip
    rows = [
        [
            escape(r["method"]),
            number(r["dt"]),
            number(r["steps"]),
            number(r["floor"]),
            number(r["floor_relative"]),
            number(r["input_floor"]),
            number(r["wall_time"], 3),
            number(r["objective_error_final"]),
            escape(study.note(r)),
        ]
        for r in study.rows
    ]
    meta = (
        f"{len(rows)} runs, each method at each step; T = {number(study.T)} s; floor = the "
        f"max floor, the largest error of any agent over the last {TAIL_FRACTION:.0%} of "
        "the horizon (the chattering's full amplitude); tolerance "
        f"{number(study.scenario.simulation.tolerance)}."
    )
    findings = {m: text for m in study.methods() if (text := study.slope_text(m)) is not None}
    caption = "State-error floor over max |x| (left) and wall time (right) against dt."
    return study_page(study, "dt", figure_png, meta, findings, (header, rows), caption)


def study_page(
    study, name: str, figure_png: bytes, meta: str, findings: dict, table: tuple, caption: str
) -> str:
    """One study's page: title, what it measured (``meta``, HTML), whether it is complete,
    ``findings`` (method: text), the ``(header, rows)`` table (HTML cells), the figure
    (``study_<name>.png``, with its ``caption``) and the scenario.

    An interrupted study (``study.complete`` false) says so above everything,
    with how many of its runs it holds: its findings, table and figure are
    those runs'.
    """
    sc = study.scenario
    incomplete = (
        ""
        if study.complete
        else f'<p class="warn">Incomplete: interrupted after {len(study.rows)} of '
        f"{study.points_total} runs; the findings, the table and the figure are those "
        f"{len(study.rows)} runs'.</p>"
    )
    items = "".join(f"<li><b>{escape(m)}</b>: {escape(text)}</li>" for m, text in findings.items())
    figure = f"study_{name}.png"
    body = "\n".join(
        [
            f"<h1>khop study {escape(name)}: {escape(sc.name)}</h1>",
            f'<p class="meta">{meta}</p>',
            incomplete,
            "<h2>Findings</h2>",
            f"<ul>{items}</ul>",
            "<h2>Runs</h2>",
            html_table(*table, left=1),
            "<h2>Figure</h2>",
            figure_section({figure: figure_png}, {figure: caption}),
            f"<h2>Scenario</h2><pre>{escape(sc.text)}</pre>",
        ]
    )
    return html_page(f"khop study {name}: {sc.name}", body)
