"""The report of a robustness sweep (``khop study delay|loss|noise|disturbance``).

One self-contained HTML page, like a run's (:mod:`khop.report.run`): what was
swept and on which scenario, the findings per method (where the state and
input errors stop reaching the tolerance, how the floors scale), the table
of every run, the figure, and the scenario's TOML.
"""

from __future__ import annotations

from khop.report.html import escape, figure_section, html_page, html_table, number
from khop.studies.dt import TAIL_FRACTION

__all__ = ["sweep_findings_text", "sweep_report"]


def sweep_findings_text(study, method: str) -> list[str]:
    """Sentences on one method's findings: breaking points and fitted slopes."""
    found = study.findings(method)
    out = []
    for error in ("state", "input"):
        breaks = found[f"{error}_breaks_at"]
        if breaks is None:
            out.append(f"every {error} error reaches {study.tolerance:g} at every value swept")
        else:
            out.append(
                f"{error} errors stop reaching {study.tolerance:g} at {study.label} = {breaks:g}"
            )
        fit = found[f"{error}_slope"]
        if fit is not None:
            out.append(
                f"{error} floor grows as value^{fit['slope']:.2f} "
                f"(fitted on {fit['from']:g} to {fit['to']:g}, {fit['points']} runs)"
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
                "" if ok else escape(r["status"]),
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
