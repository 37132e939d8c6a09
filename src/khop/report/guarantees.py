"""The report's guarantees: each gain and time beside its bound, each premise as measured.

:func:`design_table` (per target: the spectrum, each gain beside its bound,
each measured convergence time beside its bound), :func:`premises_table`
(each theorem's premise, the bound beside the supremum measured at every
step) and :func:`objective_rows` (the objective's verdict, lambda_2, the
set-ISS envelope) for :func:`khop.report.run.run_report`.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from operator import attrgetter
from typing import TYPE_CHECKING

from khop.plotting.selection import telling_agents
from khop.report.html import escape, gain_verdict, html_table, number, verdict_tag
from khop.results.files import ROWS_SAMPLE, rows_apart
from khop.results.folder import AGENTS_FILE
from khop.results.folder import SUMMARY_FILE as SUMMARY
from khop.results.premise_verdicts import judge_premise

if TYPE_CHECKING:
    from khop.results.contracts import RunSummary
    from khop.results.report_contracts import DesignReport

__all__ = [
    "REASON_LINES",
    "REPORT_ROWS",
    "agents_home",
    "design_table",
    "objective_rows",
    "premises_table",
    "rows_shown",
    "verdict_row",
]


#: The design table lists every target up to this many; above, this many of
#: them (violated bounds first, then open ones, then the slowest to converge).
REPORT_ROWS = 30


#: A summary row of a large run gives at most this many of the reasons for its verdict.
REASON_LINES = 5


def verdict_row(
    title: str, observed: list, side: str, *, listed: list | None = None, home: str = SUMMARY
) -> list[str]:
    """A summary row: how many observers' bounds hold, are violated or stay open, and why.

    Parameters
    ----------
    title : str
        The row's first cell (HTML).
    observed : list of AgentSummary, length m
        Every agent someone estimates: the counts are over all of them.
    side : {"state", "input"}
        Which bound: ``<side>_verdict`` and ``<side>_verdict_reason``.
    listed : list of AgentSummary, optional
        The agents the report's tables list, when they are not all of
        ``observed`` (a large run): the reasons given are theirs first, at
        most :data:`REASON_LINES`, and the row says how many more there are
        and where (``home``).  None: every distinct reason of the worst verdict.
    home : str
        Where every agent's row is (:func:`agents_home`).

    Returns
    -------
    list of str, length 3
        The title, the counts ("3 holds, 1 open (of 4)") and the worst
        verdict with its reasons.
    """
    # Attributes, not a["..."]: the dict view converts each value, 10^5 times here.
    verdict_of = attrgetter(f"{side}_verdict")
    reason_of = attrgetter(f"{side}_verdict_reason")
    tally = Counter(map(verdict_of, observed))
    counts = {v: tally.get(v, 0) for v in ("holds", "violated", "open")}
    shown = ", ".join(f"{n} {v}" for v, n in counts.items() if n) or "none"
    worst = "violated" if counts["violated"] else ("open" if counts["open"] else "holds")

    def reasons_of(agents) -> set:
        """The distinct reasons of ``agents`` whose verdict is the worst."""
        pairs = zip(map(verdict_of, agents), map(reason_of, agents), strict=True)
        return {reason for verdict, reason in pairs if verdict == worst} - {None}

    everyone = reasons_of(observed)
    more = ""
    if listed is None:
        reasons = sorted(everyone)
    else:
        # A large run: every agent's reason is its own text (its numbers, its label), so
        # the listed agents' stand for the rest, and the file beside holds all.  Not
        # sorted all: 10^5 long texts took most of a second.
        reasons = sorted(reasons_of(listed))[:REASON_LINES] or heapq.nsmallest(
            REASON_LINES, everyone
        )
        if len(everyone) > len(reasons):
            more = (
                f"<br><small>and {len(everyone) - len(reasons):,} more reasons: "
                f"{escape(home)} lists every agent&#x27;s</small>"
            )
    why = "".join(f"<br><small>{escape(r)}</small>" for r in reasons) + more
    return [title, f"{shown} (of {len(observed)})", verdict_tag(worst if observed else None) + why]


def agents_home(summary: RunSummary) -> str:
    """Where a run folder keeps every agent's row: ``summary.json``, or the CSV file beside it.

    As :func:`khop.results.files.write_summary` will decide, from the size
    of the first rows (:func:`khop.results.files.rows_apart`): the report
    is written before or after the summary, and names the same file.
    """
    agents = summary.agents
    sample = [a.to_dict() for a in agents[:ROWS_SAMPLE]]
    if rows_apart(sample, len(agents)):
        return f"{AGENTS_FILE} beside {SUMMARY}"
    return SUMMARY


def rows_shown(summary: RunSummary) -> tuple[list[int], str]:
    """The agents the design and premises tables list, and a sentence saying which, if not all.

    Up to :data:`REPORT_ROWS` agents, all; above, the :data:`REPORT_ROWS`
    most telling targets (:func:`khop.plotting.selection.telling_agents`).

    Returns
    -------
    shown : list of int
        Indices into ``summary.agents``, ascending.
    which : str
        ``""`` when every agent is listed, else a paragraph (HTML) that says
        which are and where the rest are (:func:`agents_home`).
    """
    agents = summary.agents
    shown = telling_agents(summary, REPORT_ROWS)
    if len(shown) == len(agents):
        return shown, ""
    live = sum(1 for a in agents if a.estimators)
    return shown, (
        f"<p>{len(shown)} of {live} targets ({len(agents)} agents): violated bounds "
        f"first, then open ones, then the slowest to converge; {escape(agents_home(summary))} "
        "lists all.</p>"
    )


def design_table(
    design: DesignReport,
    summary: RunSummary,
    *,
    shown: tuple[list[int], str] | None = None,
    grouped: bool | None = None,
) -> str:
    """Per target: spectrum, each gain beside its bound, each time beside its bound.

    Parameters
    ----------
    design : DesignReport
    summary : RunSummary
    shown : tuple, optional
        :func:`rows_shown` of ``summary``, if the caller has it already.  A
        ``design`` of fewer agents than the summary holds those agents' rows
        alone, in that order (``design_report(..., rows=shown[0])``).
    grouped : bool, optional
        Whether the team has several groups (a column of each agent's group);
        by default, whether ``design``'s agents do.

    Returns
    -------
    str
        HTML: which agents are listed (if not all), the table and its notes.
    """

    def pair(value, relation: str, bound, *, strict: bool) -> str:
        verdict = gain_verdict(value, bound, strict=strict)
        return f"{number(value)} {relation} {number(bound)} {verdict_tag(verdict)}"

    def timed(measured, bound, verdict, reason) -> str:
        return f"{number(measured)} &le; {number(bound)} {verdict_tag(verdict, reason)}"

    rows = []
    shown, which = rows_shown(summary) if shown is None else shown
    # A mixed team: each agent's group beside its label (its own model sets its bounds).
    if grouped is None:
        grouped = len({a.group for a in design.agents}) > 1
    partial = len(design.agents) < len(summary.agents)  # the shown agents' rows alone
    by_row = dict(zip(shown, design.agents, strict=True)) if partial else design.agents
    for k in shown:
        d, s = by_row[k], summary.agents[k]
        group = [escape(d["group"])] if grouped else []
        rows.append(
            [
                number(d["label"]),
                *group,
                number(d["estimators"]),
                number(d["M_eigmin"]),
                number(d["M_eigmax"]),
                pair(d["omega"], "&ge;", d["omega_min"], strict=False),
                pair(d["theta"], "&gt;", d["theta_min"], strict=True),
                pair(d["pi"], "&gt;", d["pi_min"], strict=True),
                timed(
                    s["state_converged_at"],
                    s["Txu_bound"] if s["state_bound"] == "Txu" else s["Tx_bound"],
                    s["state_verdict"],
                    s["state_verdict_reason"],
                )
                + (" (T<sub>u</sub> + T<sub>x</sub>)" if s["state_bound"] == "Txu" else ""),
                timed(
                    s["input_converged_at"],
                    s["Tu_bound"],
                    s["input_verdict"],
                    s["input_verdict_reason"],
                ),
            ]
        )
    header = [
        "agent l",
        *(["group"] if grouped else []),
        "|K<sub>l</sub>|",
        "&lambda;<sub>min</sub>(M<sub>l</sub>)",
        "&lambda;<sub>max</sub>(M<sub>l</sub>)",
        "&omega;<sub>l</sub> vs bound",
        "&theta;<sub>l</sub> vs bound",
        "&pi;<sub>l</sub> vs bound",
        "x&#771; converged at [s] vs T<sub>x,l</sub>",
        "u&#771; converged at [s] vs T<sub>u,l</sub>",
    ]
    g = design["G"]
    g_text = number(g[0][0]) + " I" if _is_scalar_identity(g) else escape(g)
    # The explicit-Euler bound concerns only the explicit method.
    dt_ok = (
        (design["euler_dt_max"] is None or design["dt"] < design["euler_dt_max"])
        if design["method"] == "euler"
        else None
    )
    notes = (
        f"<p>G = {g_text}; largest eigenvalue of G<sup>T</sup>A + A<sup>T</sup>G &minus; "
        f"2G<sup>T</sup>G: {number(design['G_condition'])} (&lt; 0 required: "
        f"{verdict_tag(design['G_condition'] < 0)}). "
        f"l<sub>f</sub> = {number(design['lipschitz'])}, "
        f"d<sub>&#361;</sub> = {number(design['input_bound'])}, "
        f"d<sub>u&#775;</sub> = {number(design['input_rate_bound'])}. "
        f"Step: dt = {number(design['dt'])} ({escape(design['method'])}), explicit-Euler bound "
        f"{number(design['euler_dt_max'])}: {verdict_tag(dt_ok)}. Convergence is measured to the "
        f"tolerance {number(summary['tolerance'])}; &ndash; means not converged by the end "
        "(or no bound).</p>"
    )
    floor_note = ""
    # Attributes, not a["..."] (which converts each value): 10^5 agents here.
    unreached = any(
        _known(getattr(a, bound)) and not _known(getattr(a, f"{side}_converged_at"))
        for a in summary.agents
        for side, bound in (("input", "Tu_bound"), ("state", "Tx_bound"))
    )
    if unreached and design["method"] == "euler":
        floor_note = (
            "<p>Forward Euler on the sign terms leaves a chattering floor of order "
            "&theta; dt (state) and &pi; dt (input): an error that stays above the tolerance "
            "here may be that floor rather than a failed theorem. The implicit method "
            '(method = "implicit") removes it; the recommended Euler step is '
            f"{number(design['recommended_dt']['euler'])}.</p>"
        )
    warnings = ""
    if design.get("warnings"):
        items = "".join(f"<li>{escape(w)}</li>" for w in design["warnings"])
        warnings = f'<ul class="warn">{items}</ul>'
    return which + html_table(header, rows) + notes + floor_note + warnings


def premises_table(summary: RunSummary, *, shown: tuple[list[int], str] | None = None) -> str:
    """Per target: each theorem's premise, the bound beside the supremum measured at every step.

    Parameters
    ----------
    summary : RunSummary
    shown : tuple, optional
        :func:`rows_shown` of ``summary``, if the caller has it already.

    Returns
    -------
    str
        HTML: which agents are listed (if not all), the table and its note.
    """
    euler = summary["method"] == "euler"

    def measured(value, bound, at, premise, excess=None) -> str:
        if premise is None:
            return '<span class="na">n/a</span>'
        allowance = "" if excess is None else f" + {number(excess)} (Euler)"
        when = "" if at is None else f" at t = {number(at)}"
        return f"{number(value)} &le; {number(bound)}{allowance}{when} {verdict_tag(premise)}"

    rows = []
    shown, which = rows_shown(summary) if shown is None else shown
    for k in shown:
        a = summary.agents[k]
        row = [
            number(a["label"]),
            measured(a["input_error_sup"], a["input_bound"], a["input_error_sup_at"],
                     a["theorem1_premise"]),
            measured(a["input_rate_sup"], a["input_rate_bound"], a["input_rate_sup_at"],
                     a["theorem2_premise"], a["input_rate_euler_excess"]),
            f"{number(a['box_excess'])} {verdict_tag(a['box_premise'])}",
            f"{number(a['input_sup'])} vs {number(a['input_box_bound'])} "
            + verdict_tag(_within(a["input_sup"], a["input_box_bound"])),
            escape(a["state_bound"] or "-"),
        ]  # fmt: skip
        if euler:
            row.append(f"{number(a['state_euler_floor'])} / {number(a['input_euler_floor'])}")
        rows.append(row)
    header = [
        "agent l",
        "sup |u&#771;<sub>l</sub>| vs d<sub>&#361;</sub> (Theorem 1)",
        "sup |u&#775;<sub>l</sub>| vs d<sub>u&#775;</sub> (Theorem 2)",
        "outside the box",
        "sup |u<sub>l</sub>| vs box bound",
        "state judged against",
    ] + (["Euler floor x&#771; / u&#771;"] if euler else [])
    p = summary["premises"]
    lo, hi = (", ".join(number(v) for v in p[key]) for key in ("box_lo", "box_hi"))
    note = (
        f"<p>Measured at {escape(p['measured'])} ({p['steps']} steps). A bound whose premise "
        "is broken is no guarantee: its verdict is open. Where Theorem 1's premise breaks "
        "and Theorem 2's holds, the state is judged against the Lemma's "
        "T<sub>u</sub> + T<sub>x</sub> (Txu). The box is [" + lo + "] to [" + hi + "] "
        "(x(0) and the initial estimates)."
        + (
            " Under Euler the measured rate carries the sign terms' chattering: above "
            "d<sub>u&#775;</sub> but within the stated excess it is unknown; a larger "
            "&pi; lifts the input error's floor &pi; dt &radic;(N|K<sub>l</sub>|)."
            if euler
            else ""
        )
        + "</p>"
    )
    return which + html_table(header, rows) + note


def objective_rows(summary: RunSummary) -> list[list[str]]:
    """The summary's rows on the objective: lambda_2, the rates, the set-ISS envelope."""
    o = summary["objective_verdict"]
    rows = [
        [
            "objective verdict",
            escape(o["kind"]),
            verdict_tag(o["verdict"], o["reason"])
            + (f"<br><small>{escape(o['reason'])}</small>" if o["reason"] else ""),
        ],
        [
            "&lambda;<sub>2</sub> of the task graph",
            number(o["task_lambda2"]),
            escape(o["lambda2_method"]),
        ],
        [
            "decay rate: predicted, measured",
            f"{number(o['rate_predicted'])}, {number(o['rate_measured'])}",
            "",
        ],
    ]
    if o["envelope"] is not None:
        rows.append(
            [
                "set-ISS envelope",
                f"max ratio {number(o['envelope_ratio_max'])}",
                verdict_tag(o["envelope"], o["envelope_reason"])
                + (
                    f"<br><small>{escape(o['envelope_reason'])}</small>"
                    if o["envelope_reason"]
                    else ""
                ),
            ]
        )
    p = summary["premises"]
    for key, title in (("theorem1", "Theorem 1's premise"), ("theorem2", "Theorem 2's premise")):
        c = p[key]
        worst = p[f"{key}_worst"]
        why = (
            ""
            if worst is None
            else f"<br><small>worst: agent {escape(worst['label'])}, {number(worst['measured'])}"
            f" &gt; {number(worst['bound'])} at t = {number(worst['at'])}</small>"
        )
        if not any(c.values()):  # no agent has this premise (nobody is estimated)
            tag = None
        else:
            tag = "broken" if c["broken"] else ("unknown" if c["unknown"] else "met")
        rows.append(
            [
                title,
                f"{c['met']} met, {c['broken']} broken, {c['unknown']} unknown",
                verdict_tag(tag) + why,
            ]
        )
    return rows


def _is_scalar_identity(g) -> bool:
    return all(
        (v == g[0][0]) if r == c else (v == 0) for r, row in enumerate(g) for c, v in enumerate(row)
    )


def _known(value) -> bool:
    """Whether a summary value is given: not null (nor a NaN or infinity, which JSON nulls)."""
    return value is not None and math.isfinite(value)


def _within(value, bound) -> str | None:
    """Whether a measured supremum stayed within a bound: ``met``, ``broken`` or n/a."""
    return None if value is None or bound is None else judge_premise(value, bound)
