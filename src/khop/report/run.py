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

from khop.report.guarantees import (
    REPORT_ROWS,
    agents_home,
    design_table,
    objective_rows,
    premises_table,
    rows_shown,
    verdict_row,
)
from khop.report.html import (
    escape,
    figure_section,
    html_page,
    html_table,
    number,
    verdict_tag,
)
from khop.report.team import team_table
from khop.results.files import atomic_write
from khop.results.folder import SUMMARY_FILE

if TYPE_CHECKING:
    from khop.results.contracts import RunSummary

__all__ = ["REPORT_ROWS", "compare_report", "run_report", "write_report"]


def _scenario_section(scenario) -> str:
    return f"<h2>Scenario</h2><pre>{escape(scenario.text)}</pre>"


# ------------------------------------------------------------------ reports
#: Captions of the figures of a run and of a comparison.
_CAPTIONS = {
    "states": "Agent states, one panel per component; above 12 agents, their median, "
    "10-90 % band and range, and the 3 farthest from the median.",
    "errors": "Norms of the state and input estimation errors of each target (log axis), "
    "the first seconds (left) beside the whole run (right, the first seconds shaded); "
    "above 12 agents, their median, 10-90 % band and range, and the 3 largest at the end.",
    "graph": "The communication graph, its agents coloured by hop distance from one agent "
    "(the one named in the title): its neighbours, and the agents 2..k hops away whose "
    "states it estimates; dashed arcs are the task edges that need estimates. Above 150 "
    "agents: the degree and hop-distance histograms, and that agent's k-hop neighbourhood.",
    "plane": "Each agent's path in the plane of the first two state components (positions "
    "for double integrators), from a hollow start to a filled end, with the communication "
    "(solid) and task (dashed) edges at the final time and a formation's target shape; "
    "above 200 agents, 40 sampled paths over the density of every agent's final position.",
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
        "inputs": "True inputs (solid) and their estimates (dashed), the first seconds (left) "
        "beside the whole run (right), for "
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

    Notes
    -----
    A run of more agents than :data:`REPORT_ROWS` lists the most telling
    of them (:func:`khop.report.guarantees.rows_shown`), counts every
    agent's verdicts, gives the listed agents' reasons (at most
    :data:`khop.report.guarantees.REASON_LINES`), and names the file that
    holds every agent's row (:func:`khop.report.guarantees.agents_home`):
    a report of 10^5 agents stays a few hundred kilobytes.
    """
    from khop.results.summaries import design_report

    sc = result.scenario
    summary = result.summary() if summary is None else summary
    agents = summary.agents
    # Which agents the tables list, chosen once for all three of them.
    shown = rows_shown(summary)
    # The design's rows of the listed agents only (its distributions cover every agent).
    listing = len(shown[0]) < len(agents)
    des = design_report(result.system, rows=shown[0] if listing else None)
    team = result.system.team
    grouped = len(set(team.group.tolist())) > 1  # as the design rows of every agent say
    if figures is None:
        figures = result.plot()
    observed = [a for a in agents if a.estimators]
    listed = None
    home = SUMMARY_FILE
    if len(shown[0]) < len(agents):
        # A large run: the summary rows give the listed agents' reasons and every count.
        listed = [agents[k] for k in shown[0] if agents[k].estimators]
        home = agents_home(summary)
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
            *objective_rows(summary),
            verdict_row(
                "state observers against T<sub>x</sub>", observed, "state", listed=listed, home=home
            ),
            verdict_row(
                "input observers against T<sub>u</sub>", observed, "input", listed=listed, home=home
            ),
            ["steps (wall time)", f"{summary['steps']} ({summary['wall_time']:.2f} s)", ""],
            *_recorded_row(summary),
        ],
    )
    meta = (
        f"{escape(sc.description)}<br>scheme {escape(summary['scheme'])}, controller fed by "
        f"{escape(summary['controller_feed'])}; n = {sc.network.n}, k = {sc.k}, "
        f"model {escape(result.system.team.name)} (N = {result.system.team.dim}), "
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
            team_table(result.system),
            "<h2>Design and guarantees</h2>",
            "<p>Per target l: gains beside the lower bounds of Lemma 3 and Theorems 1 and 2, "
            "and the measured convergence times beside the bounds T<sub>x,l</sub>, "
            "T<sub>u,l</sub> computed from this run's initial errors.</p>",
            design_table(des, summary, shown=shown, grouped=grouped),
            "<h2>The theorems' premises, measured</h2>",
            "<p>Theorem 1 assumes |u&#771;<sub>l</sub>| &le; d<sub>&#361;</sub> and Theorem 2 "
            "|u&#775;<sub>l</sub>| &le; d<sub>u&#775;</sub>; this run measured both at every "
            "step.</p>",
            premises_table(summary, shown=shown),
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
    model = comparison.khop.system.team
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
            "premises broken: Theorem 1 / 2",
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
                _broken(s.get("premises")),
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
        designs.append(design_table(design_report(result.system), result.summary()))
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


def _broken(premises) -> str:
    """``"2 / 4 of 4"``: agents whose Theorem 1 / Theorem 2 premise broke; n/a without them."""
    if premises is None:
        return verdict_tag(None)
    counts = [premises[key] for key in ("theorem1", "theorem2")]
    total = sum(counts[0].values())
    text = f"{counts[0]['broken']} / {counts[1]['broken']} of {total}"
    return f"{text} {verdict_tag('broken' if any(c['broken'] for c in counts) else 'met')}"


def write_report(text: str, path: str | Path) -> Path:
    """Write a report atomically; returns the path."""
    path = Path(path)
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
    return path
