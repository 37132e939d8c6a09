"""The JSON contract of a run: ``summary.json`` (the design and analysis reports:
:mod:`khop.results.report_contracts`).

Each is a frozen ``msgspec`` struct (:class:`~khop.results.contract_base.Contract`)
whose fields carry their description: one tree gives the typed objects that
:func:`khop.results.run_summary.run_summary`,
:func:`~khop.results.summaries.design_report` and
:func:`~khop.results.summaries.analyze_report` return, the JSON they are
written as (fields in the order below), and its JSON Schema
(:func:`summary_schema`, ``khop schema --output summary``).  This module
imports msgspec only, no numerics, so that emitting a schema is fast;
docs/results.md describes every key.

``summary["agents"][0]["label"]`` reads plain builtins (lists and dicts, as
the JSON has them), ``summary.agents[0].label`` the typed fields.

Floats are those of the computation.  NaN and infinity are written as null
where a field allows null (an agent nobody estimates, a bound the gains do
not give) and never appear elsewhere: ``to_dict()``, which every writer
goes through, refuses one there (a bug upstream, not a value to write), and
every engine refuses a run whose errors leave floating point.
"""

from __future__ import annotations

import html
from typing import Literal

from msgspec import UNSET

from khop.results.contract_base import (
    Contract,
    Label,
    Seconds,
    contract_schema,
    described,
    maybe,
)
from khop.results.engine_contracts import EngineInfo, Modelled
from khop.scenario.schema import CONTROLLER_NAMES, METHOD_NAMES, SCHEME_NAMES

__all__ = [
    "HTML_ROWS",
    "PREMISE_NAMES",
    "VERDICT_NAMES",
    "AgentSummary",
    "ObjectiveVerdict",
    "PremiseBreach",
    "PremiseCounts",
    "PremiseSummary",
    "RunSummary",
    "summary_schema",
]

#: What a run says of a time bound (:data:`khop.results.metrics.VERDICTS`, which
#: this numpy-free module cannot import; a test checks that the two agree).
VERDICT_NAMES = ("holds", "violated", "open")
Verdict = Literal[VERDICT_NAMES]
#: What a run says of a premise (:data:`khop.results.premises.PREMISES`; a test checks).
PREMISE_NAMES = ("met", "broken", "unknown")
Premise = Literal[PREMISE_NAMES]


# --------------------------------------------------------------- summary.json
class AgentSummary(Contract, frozen=True, kw_only=True):
    """One agent ``l`` of a run: its estimation errors and convergence beside Theorems 1 and 2.

    ``state_*`` concern ``x~_l``, every estimate of ``x_l`` minus ``x_l``
    stacked over the estimators ``K_l``; ``input_*`` the same for ``u_l``.
    Times are recorded sample times in seconds, known to within
    ``record_every * dt``.
    """

    label: described(Label, "the agent's label, as in the scenario")
    estimators: described(int, "|K_l|, the agents that estimate this one (0: none)")
    state_error_initial: described(float, "||x~_l(0)||, the norm of all errors on x_l at t = 0")
    state_error_max: described(float, "largest ||x~_l(t)|| over the recorded samples")
    state_error_final: described(float, "||x~_l(T)||, at the last recorded sample")
    state_converged_at: described(
        Seconds | None,
        "first recorded time after which ||x~_l|| stays below the tolerance, s; null if it "
        "is not below at the end",
    )
    Tx_bound: described(
        Seconds | None,
        "Theorem 1's bound T_x,l on that time, s, from this run's initial errors; null for an "
        "agent nobody estimates or where the gains give no finite bound",
    )
    state_verdict: described(
        Verdict | None,
        "holds: converged by Tx_bound; violated: after it, or not converged although T passed "
        "it; open: not converged, T before the bound (or on Euler's floor, or a modelled "
        "channel or disturbance); null: no finite bound",
    )
    state_verdict_reason: described(
        str | None, "why a verdict is violated or open, or why there is no bound; else null"
    )
    state_bound: described(
        Literal["Tx", "Txu"] | None,
        "the bound state_verdict judges: Tx (Theorem 1, its premise met or unknown) or Txu "
        "(the Lemma on combining the observers, Theorem 1's premise broken and Theorem 2's "
        "met); null without a finite bound",
    )
    Txu_bound: described(
        Seconds | None,
        "T_u,l + T_x,l(t_s): Tu_bound, then Theorem 1's time from ||x~_l(t_s)|| at the first "
        "recorded sample t_s >= Tu_bound with phi_l at u~_l = 0 (a bound a-posteriori); null "
        "unless Theorem 1's premise is broken and Theorem 2's met",
    )
    state_euler_floor: described(
        float | None,
        "forward Euler's chattering floor theta_l dt sqrt(|K_l| N), an order of magnitude "
        "(method euler); else null",
    )
    state_first_below_at: described(
        Seconds | None, "first recorded time ||x~_l|| is below the tolerance, s; null if never"
    )
    state_rose_again: described(
        bool,
        "whether ||x~_l|| rose above the tolerance again after state_first_below_at (then "
        "state_converged_at is later); false if it never came below",
    )
    state_zero_at: described(
        Seconds | None,
        "first recorded time after which ||x~_l|| stays below 1e-12 times the largest state "
        "magnitude of the run (exact zero up to round-off), s; null if it does not",
    )
    state_zero_verdict: described(
        Verdict | None,
        "that time's verdict against the state's bound; null without a bound or modelled",
    )
    state_error_sup: described(
        float | None,
        "sup over every step of ||x~_l|| (the Lemma's X for this agent); null if not measured",
    )
    input_error_initial: described(float, "||u~_l(0)||")
    input_error_max: described(float, "largest ||u~_l(t)|| over the recorded samples")
    input_error_final: described(float, "||u~_l(T)||")
    input_converged_at: described(Seconds | None, "as state_converged_at, for u~_l")
    Tu_bound: described(Seconds | None, "Theorem 2's bound T_u,l, s; null as Tx_bound")
    input_verdict: described(Verdict | None, "as state_verdict, against Tu_bound")
    input_verdict_reason: described(str | None, "as state_verdict_reason")
    input_euler_floor: described(
        float | None, "Euler's floor pi_l dt sqrt(|K_l| N) (method euler); else null"
    )
    input_first_below_at: described(Seconds | None, "as state_first_below_at, for u~_l")
    input_rose_again: described(bool, "as state_rose_again, for u~_l")
    input_zero_at: described(
        Seconds | None, "as state_zero_at, relative to the largest input magnitude"
    )
    input_zero_verdict: described(Verdict | None, "as state_zero_verdict, against Tu_bound")
    input_bound: described(
        float | None, "d_utilde,l, the design's bound on ||u~_l|| (Theorem 1's premise); null "
        "when nobody estimates l",
    )
    input_error_sup: described(
        float | None, "sup over every step of ||u~_l||; null if not measured"
    )
    input_error_sup_at: described(Seconds | None, "when that supremum was reached, s")
    theorem1_premise: described(
        Premise | None,
        "||u~_l|| <= input_bound at every step: met, broken, or unknown (not measured); null "
        "when nobody estimates l",
    )
    input_rate_bound: described(
        float | None, "d_udot,l, the design's bound on ||u'_l|| (Theorem 2's premise); null "
        "when nobody estimates l",
    )
    input_rate_sup: described(
        float | None,
        "sup over the steps of ||u_l(k) - u_l(k-1)|| / dt, the measured ||u'_l||; null if not "
        "measured",
    )
    input_rate_sup_at: described(Seconds | None, "when (the end of that step), s")
    input_rate_euler_excess: described(
        float | None,
        "method euler: what Euler's chattering may add to input_rate_sup, ||K|| sum over the "
        "estimate-fed partners j of theta_j sqrt(N); a rate above input_rate_bound but within "
        "it is unknown; null for implicit",
    )
    theorem2_premise: described(
        Premise | None,
        "input_rate_sup <= input_rate_bound: met, broken, or unknown (not measured, or within "
        "Euler's excess); null when nobody estimates l",
    )
    input_sup: described(float | None, "sup over every step of ||u_l||; null if not measured")
    input_box_bound: described(
        float,
        "||u_l|| while every state and estimate stays in the box: ||K|| (|N^T_l| d_max + "
        "||(L_T c)_l||) + ||K_d|| r_max (the case study's |N^T_l| d_max)",
    )
    box_excess: described(
        float | None,
        "sup over every step of how far x_l or an estimate of it lay outside the box (largest "
        "component), 0 if never; null if not measured",
    )
    box_excess_at: described(Seconds | None, "when, s; null if never outside")
    box_premise: described(
        Premise,
        "x_l and its estimates stay in the box (within the tolerance): met, broken or unknown; "
        "the premise of input_box_bound and of input_rate_bound = 'auto'",
    )


class PremiseCounts(Contract, frozen=True, kw_only=True):
    """How many agents met, broke, or left unknown one premise."""

    met: described(int, "agents whose premise held at every step")
    broken: described(int, "agents whose premise failed at some step")
    unknown: described(int, "agents whose premise the run could not tell")


class PremiseBreach(Contract, frozen=True, kw_only=True):
    """The agent that broke a premise by the largest factor."""

    label: described(Label, "the agent")
    measured: described(float | None, "the measured supremum; null if it overflowed")
    bound: described(float, "the design's bound (0 for the box: the excess itself)")
    at: described(Seconds, "when, s")


class PremiseSummary(Contract, frozen=True, kw_only=True):
    """The theorems' premises over all agents (each agent's in its row)."""

    measured: described(
        Literal["every step", "not measured"], "how the premises were measured"
    )
    steps: described(int, "steps measured")
    box_lo: described(tuple[float, ...], "the box's lower corner (docs/design-notes.md)")
    box_hi: described(tuple[float, ...], "its upper corner")
    theorem1: described(PremiseCounts, "||u~_l|| <= d_utilde,l (Theorem 1)")
    theorem2: described(PremiseCounts, "||u'_l|| <= d_udot,l (Theorem 2)")
    box: described(PremiseCounts, "states and estimates in the box")
    theorem1_worst: described(PremiseBreach | None, "the largest breach of Theorem 1's")
    theorem2_worst: described(PremiseBreach | None, "the largest breach of Theorem 2's")
    box_worst: described(PremiseBreach | None, "the largest excursion from the box")


class ObjectiveVerdict(Contract, frozen=True, kw_only=True):
    """What the run says of the team objective (Theorem 3 and the set-ISS estimate)."""

    kind: described(Literal[CONTROLLER_NAMES], "the objective")
    task_lambda2: described(
        float | None, "lambda_2 of the task graph's Laplacian; null if not computed"
    )
    lambda2_method: described(
        Literal["dense", "sparse", "not computed"], "how lambda_2 was computed"
    )
    rate_predicted: described(
        float | None,
        "the decay rate the controller's derivation gives: g lambda_2 - l_f - mu(A) "
        "(consensus, formation; g the least eigenvalue of (K + K^T) / 2, the gain for K = g I, "
        "mu(A) the largest of (A + A^T) / 2, 0 without A), the slowest mode's rate (flocking: "
        "over L_T's nonzero eigenvalues, or at lambda_2 and lambda_max when solved sparsely); "
        "null if not known (lambda_2 not computed, a formation under a drift)",
    )
    rate_measured: described(
        float | None,
        "the objective error's measured exponential decay rate after the state estimates "
        "converged (a least-squares fit of log error down to tolerance / 10); null with "
        "fewer than 4 such samples",
    )
    envelope: described(
        Verdict | None,
        "the set-ISS estimate ||x(t)||_A <= e^(-r t) ||x(0)||_A + ||K|| sup||v|| (1 - "
        "e^(-r t)) / r, r = rate_predicted, on every recorded sample: holds, violated, or "
        "open (with the reason: not measured, some agents recorded, no decay rate, or an "
        "excess within the explicit plant step's margin); null where khop has no such "
        "estimate (flocking)",
    )
    envelope_reason: described(str | None, "why the envelope is violated or open; else null")
    envelope_ratio_max: described(
        float | None,
        "largest ||x(t)||_A / envelope(t) over the samples after t = 0 (1 there by "
        "construction; <= 1: holds); null where the envelope was not judged",
    )
    input_rate_premise: described(
        Premise | None,
        "bounded u' (Theorem 2's premise, which Theorem 3 assumes) over all agents: met if "
        "every agent met it, broken if one broke it, else unknown",
    )
    verdict: described(
        Verdict,
        "holds: the objective error came below the tolerance for good, the envelope is not "
        "violated, a positive decay rate is known and the premise is met (or not needed: "
        "true states, no estimate read); "
        "violated: the envelope failed, or the premise is met and the envelope (restarted at "
        "a sample, with the measured ||v||) reaches the tolerance by T but the error is not "
        "below it; open: the run cannot say",
    )
    reason: described(str | None, "why, for violated and open; else null")
    velocity_error_final: described(
        float | None, "flocking: the velocity-agreement error at T; else null"
    )
    spacing_error_final: described(
        float | None, "flocking: the spacing (formation) error at T; else null"
    )


class RunSummary(Contract, frozen=True, kw_only=True):
    """A run's ``summary.json``: the measured convergence per agent beside the theorems' bounds."""

    scenario: described(str, "the scenario's name")
    scheme: described(Literal[SCHEME_NAMES], "the observer scheme")
    controller_feed: described(
        Literal["observers", "true states (centralised)"], "what the controllers read"
    )
    method: described(Literal[METHOD_NAMES], "the time-stepping method")
    dt: described(Seconds, "the step, s")
    T: described(
        Seconds,
        "the horizon the verdicts judge, s: the scenario's T, or an incomplete run's last "
        "recorded time",
    )
    steps: described(int, "steps taken")
    wall_time: described(Seconds, "wall-clock time of the stepping, s")
    tolerance: described(float, "the tolerance the errors are measured against")
    objective: described(Literal[CONTROLLER_NAMES], "the controller's task")
    objective_error_initial: described(float, "the objective error at t = 0 (design-notes)")
    objective_error_final: described(float, "the objective error at the last recorded sample")
    objective_converged_at: described(
        Seconds | None, "first recorded time after which it stays below the tolerance; or null"
    )
    objective_verdict: described(ObjectiveVerdict, "what the run says of the objective")
    premises: described(PremiseSummary, "the theorems' premises, measured on the run")
    warnings: described(tuple[str, ...], "the design's and set-up's warnings")
    modelled: described(
        Modelled | None,
        "what the run models beyond the paper's world; null for the paper's (then the "
        "verdicts are open, the bounds no guarantee)",
    )
    khop_version: described(str, "the khop that wrote it")
    agents: described(
        tuple[AgentSummary, ...],
        "one row per agent, in the scenario's order (empty in a summary.json whose rows are "
        "in agents_file)",
    )
    agents_file: maybe(
        str,
        "only where the rows would make summary.json larger than 1 MB: the CSV file beside it "
        "that holds them, one line per agent (agents is then empty)",
    ) = UNSET
    complete: described(bool, "whether the run reached the scenario's T")
    steps_total: described(int, "steps the scenario plans")
    recorded_agents: described(int, "agents whose full x, u and estimates results.nc holds")
    T_scenario: maybe(Seconds, "an incomplete run only: the scenario's T, s") = UNSET
    engine: described(EngineInfo, "the engine that made the run")

    def __repr__(self) -> str:
        # Short: a large run's default repr would print every agent's row.
        return (
            f"RunSummary(scenario={self.scenario!r}, {self.method} dt={self.dt:g}, "
            f"T={self.T:g}, objective_error_final={self.objective_error_final:.4g}, "
            f"agents=<{len(self.agents)} rows>, complete={self.complete})"
        )

    def _repr_html_(self) -> str:
        """A small table for notebooks: the run's facts, then its first agents."""
        return _summary_html(self)


#: The agents a notebook's table of a summary lists.
HTML_ROWS = 20


def _summary_html(summary: RunSummary) -> str:
    """:meth:`RunSummary._repr_html_`: the run's facts, then its first :data:`HTML_ROWS` agents."""

    def cell(v) -> str:
        if v is None:
            return "<td>&ndash;</td>"
        return f"<td>{html.escape(f'{v:.4g}' if isinstance(v, float) else str(v))}</td>"

    columns = (
        "label",
        "estimators",
        "state_error_final",
        "state_converged_at",
        "Tx_bound",
        "state_verdict",
        "input_error_final",
        "input_converged_at",
        "Tu_bound",
        "input_verdict",
    )
    head = "".join(f"<th>{c}</th>" for c in columns)
    rows = "".join(
        "<tr>" + "".join(cell(getattr(a, c)) for c in columns) + "</tr>"
        for a in summary.agents[:HTML_ROWS]
    )
    more = len(summary.agents) - HTML_ROWS
    facts = (
        f"<b>{html.escape(summary.scenario)}</b>: {summary.method} dt = {summary.dt:g} s, "
        f"T = {summary.T:g} s{'' if summary.complete else ' (incomplete)'}, "
        f"{summary.steps} steps; {summary.objective} error "
        f"{summary.objective_error_initial:.4g} &rarr; {summary.objective_error_final:.4g} "
        f"(tolerance {summary.tolerance:g})"
    )
    tail = f"<p>&hellip; and {more} more agents</p>" if more > 0 else ""
    return f"<p>{facts}</p><table><tr>{head}</tr>{rows}</table>{tail}"


# ------------------------------------------------------------------ schemas
def summary_schema() -> dict:
    """The JSON Schema of a run's ``summary.json`` (``khop schema --output summary``)."""
    return contract_schema(RunSummary, "khop summary.json")
