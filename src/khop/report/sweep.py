"""The report of a robustness sweep (``khop study delay|loss|noise|disturbance``).

One self-contained HTML page, like a run's (:mod:`khop.report.run`): what was
swept and on which scenario, the findings per method (where the state and
input errors stop reaching the tolerance, or that they never do, how the
floors scale), the table of every run with its note
(:meth:`~khop.studies.sweeps.RobustnessStudy.note`), the figure, and the
scenario's TOML.
"""

from __future__ import annotations

from khop.report.html import escape, figure_section, html_page, html_table, number
from khop.studies.dt import MIN_SLOPE_POINTS, TAIL_FRACTION

__all__ = ["sweep_findings_text", "sweep_report"]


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
    sc = study.scenario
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
    findings = "".join(
        f"<li><b>{escape(m)}</b>: {escape('; '.join(sweep_findings_text(study, m)))}</li>"
        for m in study.methods()
    )
    body = "\n".join(
        [
            f"<h1>khop study {escape(study.parameter)}: {escape(sc.name)}</h1>",
            f'<p class="meta">{escape(study.label)} swept over {len(rows)} runs; T = '
            f"{number(study.T)} s; floor = the median floor, the median over the last "
            f"{TAIL_FRACTION:.0%} of the horizon of the "
            "worst agent's error (khop study dt's floor is the largest error over the "
            "same tail, which a single late spike sets); "
            f"reached = below {number(study.tolerance)} at the end and from some time on.</p>",
            "<h2>Findings</h2>",
            f"<ul>{findings}</ul>",
            "<h2>Runs</h2>",
            html_table(header, rows, left=1),
            "<h2>Figure</h2>",
            figure_section(
                {f"study_{study.parameter}.png": figure_png},
                {
                    f"study_{study.parameter}.png": "Floors against the swept value (left) and "
                    "when the last agent's state error reaches the tolerance (right)."
                },
            ),  # fmt: skip
            f"<h2>Scenario</h2><pre>{escape(sc.text)}</pre>",
        ]
    )
    return html_page(f"khop study {study.parameter}: {sc.name}", body)
