"""Self-contained HTML reports of a run and of a comparison.

A report is one file that opens in a browser with no server and no network:
figures are embedded as base64 PNG ``data:`` URIs, the style sheet is inline,
and nothing is fetched (no scripts, fonts or images from elsewhere).  Text
from the scenario is escaped, and ``://`` in it is written as ``&#58;//``:
a URL in a scenario comment still reads the same but is never a live
reference, so "no external URL" can be checked on the raw HTML.

:func:`run_report` reports a :class:`~khop.results.result.SimulationResult`:
summary, the design table (each gain beside its bound and whether it holds,
each measured convergence time beside its bound ``T_x`` / ``T_u``), figures
and the scenario TOML.  :func:`compare_report` does the same for a
:class:`~khop.studies.compare.Comparison`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from khop.plotting.selection import telling_agents
from khop.report.html import (
    escape,
    figure_section,
    gain_verdict,
    html_page,
    html_table,
    number,
    verdict_tag,
)
from khop.results.files import atomic_write

if TYPE_CHECKING:
    from khop.results.contracts import DesignReport, RunSummary

__all__ = ["REPORT_ROWS", "compare_report", "run_report", "write_report"]

#: The design table lists every target up to this many; above, this many of
#: them (violated bounds first, then open ones, then the slowest to converge).
REPORT_ROWS = 30


def _verdict_row(title: str, observed: list[dict], side: str) -> list[str]:
    """A summary row: how many observers' bounds hold, are violated or stay open, and why."""
    counts = {
        v: sum(a[f"{side}_verdict"] == v for a in observed) for v in ("holds", "violated", "open")
    }
    shown = ", ".join(f"{n} {v}" for v, n in counts.items() if n) or "none"
    worst = "violated" if counts["violated"] else ("open" if counts["open"] else "holds")
    reasons = sorted(
        {a[f"{side}_verdict_reason"] for a in observed if a[f"{side}_verdict"] == worst} - {None}
    )
    why = "".join(f"<br><small>{escape(r)}</small>" for r in reasons)
    return [title, f"{shown} (of {len(observed)})", verdict_tag(worst if observed else None) + why]


def _rows_shown(summary: RunSummary) -> tuple[list[int], str]:
    """The agents the design table lists, and a sentence saying which, if not all.

    Up to :data:`REPORT_ROWS` agents, all; above, the :data:`REPORT_ROWS`
    most telling targets (:func:`khop.plotting.selection.telling_agents`).
    """
    agents = summary.agents
    shown = telling_agents(summary, REPORT_ROWS)
    if len(shown) == len(agents):
        return shown, ""
    live = sum(1 for a in agents if a.estimators)
    return shown, (
        f"<p>{len(shown)} of {live} targets ({len(agents)} agents): violated bounds "
        "first, then open ones, then the slowest to converge; summary.json lists all.</p>"
    )


def _design_table(design: DesignReport, summary: RunSummary) -> str:
    """Per target: spectrum, each gain beside its bound, each time beside its bound."""

    def pair(value, relation: str, bound, *, strict: bool) -> str:
        verdict = gain_verdict(value, bound, strict=strict)
        return f"{number(value)} {relation} {number(bound)} {verdict_tag(verdict)}"

    def timed(measured, bound, verdict, reason) -> str:
        return f"{number(measured)} &le; {number(bound)} {verdict_tag(verdict, reason)}"

    rows = []
    shown, which = _rows_shown(summary)
    for k in shown:
        d, s = design.agents[k], summary.agents[k]
        rows.append(
            [
                number(d["label"]),
                number(d["estimators"]),
                number(d["M_eigmin"]),
                number(d["M_eigmax"]),
                pair(d["omega"], "&ge;", d["omega_min"], strict=False),
                pair(d["theta"], "&gt;", d["theta_min"], strict=True),
                pair(d["pi"], "&gt;", d["pi_min"], strict=True),
                timed(
                    s["state_converged_at"],
                    s["Tx_bound"],
                    s["state_verdict"],
                    s["state_verdict_reason"],
                ),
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
    unreached = any(
        a[bound] is not None and a[f"{side}_converged_at"] is None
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


def _is_scalar_identity(g) -> bool:
    return all(
        (v == g[0][0]) if r == c else (v == 0) for r, row in enumerate(g) for c, v in enumerate(row)
    )


def _scenario_section(scenario) -> str:
    return f"<h2>Scenario</h2><pre>{escape(scenario.text)}</pre>"


# ------------------------------------------------------------------ reports
#: Captions of the figures of a run and of a comparison.
_CAPTIONS = {
    "states": "Agent states, one panel per component; above 12 agents, their median, "
    "10-90 % band and range, and the 3 farthest from the median.",
    "errors": "Norms of the state and input estimation errors of each target (log axis); "
    "above 12 agents, their median, 10-90 % band and range, and the 3 largest at the end.",
    "objective": "Objective error over time (log axis).",
    "spectra": "Extreme eigenvalues of each target's M_l, k-hop beside predecessor.",
    "communication": "Estimates stored and floats sent per step, per agent.",
    "convergence": "Measured state-observer convergence time beside Theorem 1's bound.",
}


def _run_captions(n: int) -> dict[str, str]:
    """A run's captions; a figure of one panel per target says which targets it shows."""
    from khop.plotting import TARGET_PANELS as k

    some = f"{k} of {n} targets, those with the largest"
    return _CAPTIONS | {
        "inputs": "True inputs (solid) and their estimates (dashed), for "
        + (f"all {n} targets." if n <= k else f"{some} final input error."),
        "estimates": "What the observers do: each target's first state component (thick) and "
        "each estimate of it (thin, by estimator) until they converge, for "
        + (f"all {n} targets." if n <= k else f"{some} initial state error."),
    }


def run_report(result, figures: Mapping | None = None, *, summary: RunSummary | None = None) -> str:
    """The HTML report of one run.

    Parameters
    ----------
    result : SimulationResult
    figures : mapping of name to Figure, PNG bytes or PNG path, optional
        Figures to embed; by default ``result.plot()``.  Pass ``{}`` for none.
    summary : RunSummary, optional
        ``result.summary()``, if the caller has it already.

    Returns
    -------
    str
        A complete HTML document that references nothing outside itself.
    """
    from khop.results.summaries import design_report

    sc = result.scenario
    summary = result.summary() if summary is None else summary
    des = design_report(result.system)
    if figures is None:
        figures = result.plot()
    agents = summary.agents
    observed = [a for a in agents if a.estimators]
    obj_ok = summary["objective_error_final"] < summary["tolerance"]
    facts = html_table(
        ["", "value", ""],
        [
            [
                f"{escape(summary['objective'])} error",
                f"{number(summary['objective_error_initial'])} &rarr; "
                f"{number(summary['objective_error_final'])}",
                f"below tolerance: {verdict_tag(obj_ok)}",
            ],
            [
                "objective converged at [s]",
                number(summary["objective_converged_at"]),
                "",
            ],
            _verdict_row("state observers against T<sub>x</sub>", observed, "state"),
            _verdict_row("input observers against T<sub>u</sub>", observed, "input"),
            ["steps (wall time)", f"{summary['steps']} ({summary['wall_time']:.2f} s)", ""],
            *_recorded_row(summary),
        ],
    )
    meta = (
        f"{escape(sc.description)}<br>scheme {escape(summary['scheme'])}, controller fed by "
        f"{escape(summary['controller_feed'])}; n = {sc.network.n}, k = {sc.k}, "
        f"model {escape(result.system.model.name)} (N = {result.system.model.dim}), "
        f"{escape(summary['method'])} "
        f"dt = {number(summary['dt'])}, T = {number(summary['T'])}"
    )
    body = "\n".join(
        [
            f"<h1>khop run: {escape(sc.name)}</h1>",
            f'<p class="meta">{meta}</p>',
            _incomplete_banner(summary),
            "<h2>Summary</h2>",
            facts,
            "<h2>Design and guarantees</h2>",
            "<p>Per target l: gains beside the lower bounds of Lemma 3 and Theorems 1 and 2, "
            "and the measured convergence times beside the bounds T<sub>x,l</sub>, "
            "T<sub>u,l</sub> computed from this run's initial errors.</p>",
            _design_table(des, summary),
            "<h2>Figures</h2>",
            figure_section(figures, _run_captions(len(observed))),
            _scenario_section(sc),
        ]
    )
    return html_page(f"khop run: {sc.name}", body)


def _recorded_row(summary: RunSummary) -> list[list[str]]:
    """A summary row saying whose full arrays ``results.nc`` holds, when not everyone's."""
    n, m = len(summary.agents), summary.recorded_agents
    if m >= n:
        return []
    return [
        [
            "recorded in full",
            f"{m} of {n} agents",
            "x, u and their estimates; every agent's error norms ([output] max_bytes)",
        ]
    ]


def _incomplete_banner(summary: RunSummary) -> str:
    """What an interrupted run's report says first; and what a run models beyond the paper."""
    modelled = summary["modelled"]
    outside = (
        ""
        if not modelled
        else '<p class="warn"><strong>Beyond the theorems:</strong> this run models '
        f"{escape(_modelled_words(modelled))}; the bounds below are no guarantee here, so "
        "every verdict is open (docs/robustness.md).</p>"
    )
    if summary.complete:
        return outside
    return outside + (
        '<p class="warn"><strong>Incomplete run:</strong> interrupted after '
        f"{summary['steps']} of {summary['steps_total']} steps, at t = {number(summary['T'])} s "
        f"of {number(summary.get('T_scenario'))} s. The bounds are judged by the time reached; "
        "results.nc holds the samples computed (complete = 0), and "
        "<code>khop plot results.nc</code> draws their figures.</p>"
    )


def _modelled_words(modelled: dict) -> str:
    parts = []
    if modelled.get("communication"):
        keys = {k: v for k, v in modelled["communication"].items() if k != "seed"}
        parts.append("a channel (" + ", ".join(f"{k} = {v}" for k, v in keys.items()) + ")")
    if modelled.get("disturbance"):
        kinds = ", ".join(t["type"] for t in modelled["disturbance"])
        parts.append(f"a disturbance on the plants ({kinds})")
    return " and ".join(parts)


def compare_report(comparison, figures: Mapping | None = None) -> str:
    """The HTML report of a comparison of the two schemes and the centralised reference.

    Parameters
    ----------
    comparison : Comparison
    figures : mapping of name to Figure, PNG bytes or PNG path, optional
        By default ``comparison.plot()``; ``{}`` for none.

    Returns
    -------
    str
    """
    from khop.results.summaries import design_report

    sc = comparison.scenario
    model = comparison.khop.system.model
    data = comparison.to_dict()
    if figures is None:
        figures = comparison.plot()
    schemes = data["schemes"]
    overview = html_table(
        [
            "run",
            "controller fed by",
            "estimates stored",
            "floats sent per step",
            "max &omega; / &theta; / &pi;",
            "slowest state observer [s]",
            "slowest input observer [s]",
            "objective error (T)",
            "objective conv. at [s]",
        ],
        [
            [
                escape(name),
                escape(s["controller_feed"]),
                number(s["estimates_total"]),
                number(s["floats_per_step_total"]),
                " / ".join(number(s["gain_max"][g]) for g in ("omega", "theta", "pi"))
                if "gain_max" in s
                else number(None),
                number(s.get("state_converged_max")),
                number(s.get("input_converged_max")),
                number(s["objective_error_final"]),
                number(s["objective_converged_at"]),
            ]
            for name, s in schemes.items()
        ],
        left=2,
    )
    gap = data["final_configuration_gap"]
    gap_rows = [
        [
            escape(name),
            number(gap[name]["max_agent_distance"]),
            number(gap[name]["mean_distance"]),
        ]
        for name in ("khop", "predecessor")
    ]
    gap_table = html_table(
        [
            "run",
            "max<sub>i</sub> &#8214;x<sub>i</sub>(T) &minus; x<sub>i</sub><sup>c</sup>(T)&#8214;",
            "distance between final means"
            + (" (agreement-point shift)" if sc.controller.type == "consensus" else ""),
        ],
        gap_rows,
    )
    comm_rows = []
    for k, label in enumerate(a["label"] for a in schemes["khop"]["agents"]):
        row = [number(label)]
        for name in ("khop", "predecessor", "centralised"):
            a = schemes[name]["agents"][k]
            sends = ", ".join(f"{escape(s['to'])}: {s['floats']}" for s in a["sends"])
            row += [number(a["estimates_stored"]), number(a["floats_per_step"]), sends or "&ndash;"]
        comm_rows.append(row)
    comm_table = html_table(
        ["agent"]
        + [
            f"{name} {col}"
            for name in ("khop", "predecessor", "centralised")
            for col in ("estimates", "floats/step", "to neighbour: floats")
        ],
        comm_rows,
    )
    designs = []
    for name in ("khop", "predecessor"):
        result = getattr(comparison, name)
        designs.append(f"<h3>{escape(name)}</h3>")
        designs.append(_design_table(design_report(result.system), result.summary()))
    meta = (
        f"{escape(sc.description)}<br>n = {sc.network.n}, k = {sc.k}, model "
        f"{escape(model.name)} (N = {model.dim}), {escape(sc.controller.type)}, "
        f"{escape(sc.simulation.method)} dt = {number(sc.simulation.dt)}, "
        f"T = {number(sc.simulation.T)}; all three runs start from the same initial conditions"
    )
    body = "\n".join(
        [
            f"<h1>khop compare: {escape(sc.name)}</h1>",
            f'<p class="meta">{meta}</p>',
            "<h2>Overview</h2>",
            overview,
            "<h2>Final configuration against the centralised reference</h2>",
            gap_table,
            "<h2>Memory and communication</h2>",
            f"<p>{escape(data['communication_rule'])}</p>",
            comm_table,
            "<h2>Design and guarantees, per scheme</h2>",
            *designs,
            "<h2>Figures</h2>",
            figure_section(figures, _CAPTIONS),
            _scenario_section(sc),
        ]
    )
    return html_page(f"khop compare: {sc.name}", body)


def write_report(text: str, path: str | Path) -> Path:
    """Write a report atomically; returns the path."""
    path = Path(path)
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
    return path
