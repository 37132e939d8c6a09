"""What the CLI prints on a terminal: tables of the reports, and a progress bar.

Every function takes a report of :mod:`khop.results.summaries` or
:mod:`khop.studies.compare` (their contracts, :mod:`khop.results.contracts`
and :mod:`khop.studies.contracts`, read as dicts) or a study of
:mod:`khop.studies.dt` and prints it with rich; none computes anything.
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING

from khop.errors import raise_lost_signal

if TYPE_CHECKING:
    from khop.results.contracts import RunSummary
    from khop.results.report_contracts import AnalysisReport, DesignReport
    from khop.studies.contracts import ComparisonReport

__all__ = ["Progress", "SetupProgress", "aggregates", "print_analyze_table",
           "print_compare_tables", "print_design_table", "print_run_table",
           "print_study_table", "table"]  # fmt: skip

#: A run table lists every agent up to this many, else the most telling ones.
RUN_ROWS = 30

#: Show a progress bar only for runs that take longer than this.
PROGRESS_AFTER_S = 2.0


def print_design_table(report: DesignReport) -> None:
    """The design report: gains beside their bounds, time bounds, step bounds.

    The per-agent table lists the report's ``agents`` (all of them for a small
    network, only those asked for with ``--agents`` for a large one); the
    distributions over all agents are printed above it when the list is not complete.
    """
    aggregates(
        f"Observer design ({report['scenario']}): distributions over agents",
        report["aggregates"],
        {
            "estimators": "|K_l|",
            "omega": "omega",
            "omega_min": "omega bound",
            "theta": "theta",
            "theta_min": "theta bound",
            "pi": "pi",
            "pi_min": "pi bound",
            "Tx_bound": "Tx bound",
            "Tu_bound": "Tu bound",
        },
        shown=len(report["agents"]),
        total=report["n"],
    )
    # A mixed team: each agent's group beside its label (its own model sets its bounds).
    grouped = len({a["group"] for a in report["agents"]}) > 1
    rows = [
        [
            f"{a['label']} ({a['group']})" if grouped else a["label"],
            a["estimators"],
            a["omega"],
            a["omega_min"],
            a["input_bound"],
            a["theta"],
            a["theta_min"],
            a["input_rate_bound"],
            a["pi"],
            a["pi_min"],
            a["Tx_bound"],
            a["Tu_bound"],
        ]
        for a in report["agents"]
    ]
    header = ["agent", "|K|", "omega", ">=", "d_ũ", "theta", ">", "d_u̇", "pi", ">", "Tx bound"]
    if rows:
        title = f"Observer design ({report['scenario']}, scheme {report['scheme']})"
        table(title, [*header, "Tu bound"], rows)
    auto = [n for n in ("input_bound", "input_rate_bound") if report[f"{n}_auto"]]
    if auto:  # the premises' bounds khop derived (docs/design-notes.md, "The premises")
        print(f"{' and '.join(auto)} = 'auto': derived before the run from x(0) and the gains")
    g = report["G"]
    print(
        f"G = {g if len(g) > 1 else g[0]}; G^T A + A^T G - 2 G^T G: largest eigenvalue "
        f"{report['G_condition']:.4g} (< 0 required)"
    )
    print(
        f"explicit Euler stable for dt < {fmt(report['euler_dt_max'])} (observers) and dt < "
        f"{fmt(report['plant_dt_max'])} (plant); scenario dt = {report['dt']:g}, "
        f"method {report['method']}"
    )
    rec = report["recommended_dt"]
    print(f"recommended dt: euler {fmt(rec['euler'])}, implicit {fmt(rec['implicit'])}")


def print_analyze_table(report: AnalysisReport) -> None:
    """The analyze report: neighbourhoods, pairs and the spectra of ``M_l``.

    As :func:`print_design_table`: distributions first when the per-agent
    list is not complete.
    """
    aggregates(
        f"k-hop structure ({report['scenario']}: n = {report['n']}, k = {report['k']}, "
        f"{report['pairs']:,} pairs): distributions over agents",
        report["aggregates"],
        {
            "degree": "neighbours",
            "targets_per_agent": "estimates (|K_i|)",
            "estimators_per_target": "estimated by (|K_l|)",
            "M_eigmin": "lmin(M_l)",
            "M_eigmax": "lmax(M_l)",
        },
        shown=len(report["agents"]),
        total=report["n"],
    )
    rows = [
        [
            a["label"],
            short(a["neighbors"]),
            short(a["khop"]),
            short(a["estimated_by"]),
            a["M_eigmin"],
            a["M_eigmax"],
        ]
        for a in report["agents"]
    ]
    if rows:
        table(
            f"k-hop structure ({report['scenario']}: n = {report['n']}, k = {report['k']}, "
            f"{report['pairs']} pairs)",
            ["agent", "neighbours", "estimates (K_i)", "estimated by", "lmin(M)", "lmax(M)"],
            rows,
        )


def aggregates(title: str, values: dict, names: dict, *, shown: int, total: int) -> None:
    """A min / median / max table of a report's ``aggregates``, when not every agent is listed."""
    if shown >= total:
        return
    rows = [
        [label, values[key]["min"], values[key]["median"], values[key]["max"]]
        for key, label in names.items()
    ]
    table(title, ["over agents", "min", "median", "max"], rows)


def print_study_table(result) -> None:
    """A step-size study: one row per run with its note, then how each method's floor scales."""
    rows = [
        [
            r["method"],
            r["dt"],
            r["steps"],
            r["floor"],
            r["floor_relative"],
            r["input_floor"],
            r["wall_time"],
            r["objective_error_final"],
            result.note(r),
        ]
        for r in result.rows
    ]
    table(
        f"Step-size study ({result.scenario.name}, T = {result.T:g} s; floor = largest state error "
        "over the last 20% of the run)",
        [
            "method",
            "dt",
            "steps",
            "floor",
            "floor/max|x|",
            "input floor",
            "wall [s]",
            "objective",
            "note",
        ],
        rows,
    )
    for method in ("euler", "implicit"):
        if (line := result.slope_text(method)) is not None:
            print(f"{method}: {line}")


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def short(items: list, limit: int = 10) -> str:
    text = ", ".join(str(v) for v in items[:limit])
    return text + (f", ... (+{len(items) - limit})" if len(items) > limit else "")


def table(title: str, header: list[str], rows: list[list]) -> None:
    from rich.console import Console
    from rich.table import Table

    grid = Table(title=title, title_justify="left")
    for h in header:
        grid.add_column(h, justify="right")
    for r in rows:
        grid.add_row(*(fmt(v) for v in r))
    # Off a terminal rich would wrap at 80 columns; scripts and logs read better wide.
    Console(width=None if sys.stdout.isatty() else 140).print(grid)


def print_run_table(summary: RunSummary) -> None:
    """A run's summary: each agent's errors and convergence against its bounds, with verdicts.

    Above :data:`RUN_ROWS` agents, the most telling ones
    (:func:`khop.plotting.selection.telling_agents`) and the verdict counts over all.
    """
    from khop.cli.lines import (
        judged_bound,
        objective_line,
        premise_lines,
        state_verdict_text,
        verdict_lines,
    )
    from khop.plotting.selection import telling_agents

    everyone = summary.agents
    shown = [everyone[i] for i in telling_agents(summary, RUN_ROWS)]
    rows = [
        [
            a["label"],
            a["state_error_initial"],
            a["state_error_final"],
            a["state_converged_at"],
            judged_bound(a),
            state_verdict_text(a),
            a["theorem1_premise"],
            a["input_error_final"],
            a["input_converged_at"],
            a["Tu_bound"],
            a["input_verdict"],
            a["theorem2_premise"],
        ]
        for a in shown
    ]
    table(
        f"{summary['scenario']}: {summary['method']} dt = {summary['dt']:g}, T = {summary['T']:g}, "
        f"tolerance {summary['tolerance']:g}",
        [
            "agent",
            "|x~(0)|",
            "|x~(T)|",
            "x conv. at",
            "Tx bound",
            "Tx",
            "Th. 1 premise",
            "|u~(T)|",
            "u conv. at",
            "Tu bound",
            "Tu",
            "Th. 2 premise",
        ],
        rows,
    )
    if len(shown) < len(everyone):
        from collections import Counter

        from khop.report.guarantees import agents_home

        for side, bound in (("state", "Tx"), ("input", "Tu")):
            # Attributes, not a["..."] (which converts each value): 10^5 agents here.
            counts = Counter(getattr(a, f"{side}_verdict") for a in everyone)
            listed = ", ".join(f"{n:,} {v}" for v, n in counts.items() if v is not None)
            print(f"{bound} bounds over all {len(everyone):,} agents: {listed}")
        print(
            f"(the table lists {len(shown)} of {len(everyone):,} agents: violated bounds first, "
            f"then open ones, then the slowest; {agents_home(summary)} lists all)"
        )
    # Why bounds are open or violated, over every agent, once per kind of reason.
    for line in [*verdict_lines(everyone), *premise_lines(summary["premises"])]:
        print(line)
    print(objective_line(summary))
    print(f"({summary['steps']} steps in {summary['wall_time']:.2f} s)")


def print_compare_tables(report: ComparisonReport) -> None:
    """A comparison: the method it ran, the three runs side by side, then per target."""
    from khop.cli.lines import compare_method, judged_bound, premise_lines

    print(compare_method(report))
    schemes = report["schemes"]
    table(
        f"{report['scenario']}: {report['objective']}, {report['method']} dt = {report['dt']:g}, "
        f"T = {report['T']:g}",
        [
            "run",
            "estimates",
            "floats/step",
            "max omega",
            "max theta",
            "max pi",
            "slowest x~ conv.",
            "slowest u~ conv.",
            "objective error (T)",
        ],
        [
            [
                name,
                s["estimates_total"],
                s["floats_per_step_total"],
                *(s.get("gain_max", {}).get(g) for g in ("omega", "theta", "pi")),
                s.get("state_converged_max"),
                s.get("input_converged_max"),
                s["objective_error_final"],
            ]
            for name, s in schemes.items()
        ],
    )
    rows = []
    for a, b in zip(schemes["khop"]["agents"], schemes["predecessor"]["agents"], strict=True):
        rows.append(
            [
                a["label"],
                a["M_eigmin"],
                a["M_eigmax"],
                b["M_eigmin"],
                b["M_eigmax"],
                a["state_converged_at"],
                judged_bound(a),
                b["state_converged_at"],
                judged_bound(b),
            ]
        )
    table(
        "Per target: k-hop | predecessor",
        [
            "agent",
            "lmin",
            "lmax",
            "pre lmin",
            "pre lmax",
            "x conv. at",
            "Tx bound",
            "pre x conv. at",
            "pre Tx bound",
        ],
        rows,
    )
    for name in ("khop", "predecessor"):
        for line in premise_lines(schemes[name]["premises"]):
            print(f"{name}: {line}")
    for name in ("khop", "predecessor"):
        g = report["final_configuration_gap"][name]
        shift = (
            f", agreement point shifted by {g['agreement_shift']:.4g}"
            if "agreement_shift" in g
            else f", means {g['mean_distance']:.4g} apart"
        )
        print(
            f"final configuration, {name} vs centralised: largest agent distance "
            f"{g['max_agent_distance']:.4g}{shift}"
        )


class Progress:
    """The command line's ``progress(done, total)``: a
    :class:`khop.engines.progress_bar.ProgressBar` that appears once a run has taken
    :data:`PROGRESS_AFTER_S` seconds and goes when it ends, where one is shown.

    Given to every run, bar or not: each call first raises a Ctrl-C that was
    lost on its way up (:func:`khop.errors.raise_lost_signal`).
    """

    def __init__(self, *, enabled: bool, label: str):
        self.enabled = enabled
        self.label = label
        self.bar = None

    def __enter__(self):
        if self.enabled:
            from khop.engines.progress_bar import ProgressBar

            # The clock starts now: a study reports once per finished run.
            self.bar = ProgressBar(
                f"simulating {self.label}", notebook=False, after_s=PROGRESS_AFTER_S,
                transient=True, started=time.perf_counter(),
            )  # fmt: skip
        return self

    def __call__(self, done: int, total: int) -> None:
        raise_lost_signal()
        if self.bar is not None:
            self.bar(done, total)

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.close()


class SetupProgress:
    """The set-up phase being worked on, on stderr, once set-up has taken a moment.

    Use as a context manager around :func:`khop.build_system` and pass the
    instance as its ``phase`` callback.  A timer shows a rich status line
    after :data:`PROGRESS_AFTER_S` seconds (so a small scenario's set-up,
    a few milliseconds, prints nothing); each phase then replaces the text.
    """

    def __init__(self, *, enabled: bool, label: str):
        import threading

        self.enabled = enabled
        self.label = label
        self.phase = "starting"
        self.status = None
        self.lock = threading.Lock()
        self.timer = threading.Timer(PROGRESS_AFTER_S, self._show)
        self.timer.daemon = True

    def _text(self) -> str:
        return f"setting up {self.label}: {self.phase}"

    def _show(self) -> None:
        from rich.console import Console

        with self.lock:
            if self.status is None and self.enabled:
                self.status = Console(stderr=True).status(self._text())
                self.status.start()

    def __enter__(self):
        if self.enabled:
            self.timer.start()
        return self

    def __call__(self, phase: str) -> None:
        raise_lost_signal()  # a Ctrl-C lost on its way up, raised again between phases
        with self.lock:
            self.phase = phase
            if self.status is not None:
                self.status.update(self._text())

    def __exit__(self, *exc) -> None:
        self.timer.cancel()
        with self.lock:
            self.enabled = False
            if self.status is not None:
                self.status.stop()
