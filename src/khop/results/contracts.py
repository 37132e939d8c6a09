"""The JSON contracts of one scenario: a run's ``summary.json``, the design and analysis reports.

Each is a frozen ``msgspec`` struct (:class:`~khop.results.contract_base.Contract`)
whose fields carry their description: one tree gives the typed objects that
:func:`khop.results.summaries.run_summary`,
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
    Distribution,
    Label,
    Seconds,
    contract_schema,
    described,
    maybe,
)
from khop.scenario.schema import CONTROLLER_NAMES, METHOD_NAMES, SCHEME_NAMES

__all__ = [
    "HTML_ROWS",
    "VERDICT_NAMES",
    "AgentSummary",
    "AnalysisAgent",
    "AnalysisAggregates",
    "AnalysisReport",
    "Channel",
    "DesignAgent",
    "DesignAggregates",
    "DesignReport",
    "DisturbanceTerm",
    "EngineInfo",
    "LostAgent",
    "Modelled",
    "PerRound",
    "Quantiles",
    "RecommendedSteps",
    "RunSummary",
    "WireSummary",
    "summary_schema",
]

#: What a run says of a time bound (:data:`khop.results.metrics.VERDICTS`, which
#: this numpy-free module cannot import; a test checks that the two agree).
VERDICT_NAMES = ("holds", "violated", "open")
Verdict = Literal[VERDICT_NAMES]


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
    state_floor_estimate: described(
        float | None,
        "forward Euler's chattering floor theta_l dt sqrt(|K_l| N) (method euler); else null",
    )
    state_reached_at: described(
        Seconds | None, "first recorded time ||x~_l|| is below the tolerance, s; null if never"
    )
    state_stays_below: described(
        bool, "whether it stays below from then on (false also if it never came below)"
    )
    state_exact_at: described(
        Seconds | None,
        "first recorded time after which ||x~_l|| stays below 1e-12 times the largest state "
        "magnitude of the run (exact zero up to round-off), s; null if it does not",
    )
    state_exact_verdict: described(
        Verdict | None, "that time's verdict against Tx_bound; null without a bound or modelled"
    )
    input_error_initial: described(float, "||u~_l(0)||")
    input_error_max: described(float, "largest ||u~_l(t)|| over the recorded samples")
    input_error_final: described(float, "||u~_l(T)||")
    input_converged_at: described(Seconds | None, "as state_converged_at, for u~_l")
    Tu_bound: described(Seconds | None, "Theorem 2's bound T_u,l, s; null as Tx_bound")
    input_verdict: described(Verdict | None, "as state_verdict, against Tu_bound")
    input_verdict_reason: described(str | None, "as state_verdict_reason")
    input_floor_estimate: described(
        float | None, "Euler's floor pi_l dt sqrt(|K_l| N) (method euler); else null"
    )
    input_reached_at: described(Seconds | None, "as state_reached_at, for u~_l")
    input_stays_below: described(bool, "as state_stays_below, for u~_l")
    input_exact_at: described(
        Seconds | None, "as state_exact_at, relative to the largest input magnitude"
    )
    input_exact_verdict: described(Verdict | None, "as state_exact_verdict, against Tu_bound")


class Channel(Contract, frozen=True, kw_only=True):
    """The ``[communication]`` keys a run set (those at zero are absent), and its seed."""

    relay_delay: maybe(Seconds | tuple[Seconds, Seconds], "s, or [lo, hi] drawn per message") = (
        UNSET
    )
    estimate_delay: maybe(Seconds | tuple[Seconds, Seconds], "s, or [lo, hi]") = UNSET
    state_delay: maybe(Seconds | tuple[Seconds, Seconds], "s, or [lo, hi]") = UNSET
    loss: maybe(float, "probability that a message is lost") = UNSET
    noise: maybe(float, "std of the Gaussian noise on relayed true states") = UNSET
    seed: described(int, "seeds the delays drawn, the losses and the noise")


class DisturbanceTerm(Contract, frozen=True, kw_only=True):
    """One ``[agents] disturbance`` table."""

    type: described(str, "constant, sinusoid, noise or step")
    amplitude: described(tuple[float, ...], "a, one number per component (length N)")
    agents: described(int, "how many agents it acts on")


class Modelled(Contract, frozen=True, kw_only=True):
    """What a run models beyond the paper's world (a channel, a disturbance)."""

    communication: described(Channel | None, "the channel; null for the perfect one")
    disturbance: described(tuple[DisturbanceTerm, ...] | None, "the disturbances; null if none")


class Quantiles(Contract, frozen=True, kw_only=True):
    """Median, 99th percentile and maximum of measured seconds (null each when none)."""

    median: described(Seconds | None, "s")
    p99: described(Seconds | None, "s")
    max: described(Seconds | None, "s")
    count: described(int, "how many were measured")


class PerRound(Contract, frozen=True, kw_only=True):
    """What each agent sent per round, over agents."""

    messages: described(Distribution, "data messages per agent per round")
    bytes: described(Distribution, "bytes per agent per round")
    floats: described(Distribution, "floats each agent's plan sends per round")


class WireSummary(Contract, frozen=True, kw_only=True):
    """What went on the wire (the agents and deploy engines)."""

    header_bytes: described(int, "bytes of each message's header")
    messages_sent: described(int, "data messages sent, every agent together")
    bytes_sent: described(int, "bytes sent")
    floats_sent: described(int, "floats sent")
    bytes_equal_8_floats_plus_headers: described(
        bool, "whether every byte is a header or an 8-byte float"
    )
    heartbeats: described(int, "heartbeat messages (deploy's liveness checks)")
    per_agent_per_round: described(PerRound, "per agent per round, over agents")
    dropped: described(dict[str, int], "messages the receivers dropped, by reason")


class LostAgent(Contract, frozen=True, kw_only=True):
    """An agent a deploy run lost."""

    agent: described(Label, "its label")
    round: described(int, "the round at which it fell silent")
    noticed_by: described(tuple[Label, ...], "the neighbours that noticed")
    after: described(Seconds, "how long it had been silent when noticed, s")


class EngineInfo(Contract, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The engine that made the run and its own measures (keys present for that engine only)."""

    name: described(Literal["local", "agents", "mpi", "deploy"], "the engine")
    ranks: maybe(int, "mpi: MPI processes") = UNSET
    mode: maybe(Literal["sync", "async"], "deploy: rounds in lock-step, or not") = UNSET
    agents: maybe(int, "deploy: agents run") = UNSET
    processes: maybe(int, "deploy: processes launched") = UNSET
    outcome: maybe(
        Literal["complete", "degraded", "lost", "interrupted", "failed"], "deploy: how it ended"
    ) = UNSET
    degraded: maybe(bool, "deploy: agents were lost and the others went on") = UNSET
    lost: maybe(tuple[LostAgent, ...], "deploy: the agents lost") = UNSET
    failure: maybe(str | None, "deploy: why an agent failed; null if none did") = UNSET
    timeout: maybe(Seconds, "deploy: silence after which a neighbour counts as lost, s") = UNSET
    on_loss: maybe(str, "deploy: what the others do on a loss (stop or continue)") = UNSET
    rounds_per_second: maybe(float, "deploy: rounds per wall-clock second") = UNSET
    slowest_agent: maybe(Label, "deploy: the agent that stepped slowest") = UNSET
    wire: maybe(WireSummary, "agents, deploy: what went on the wire") = UNSET
    link_delay_s: maybe(Quantiles, "deploy: measured delay of a message on a link") = UNSET
    message_age_s: maybe(
        Quantiles | None, "deploy: age of the values used (async); null in sync mode"
    ) = UNSET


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
    warnings: described(tuple[str, ...], "the design's and set-up's warnings")
    modelled: described(
        Modelled | None,
        "what the run models beyond the paper's world; null for the paper's (then the "
        "verdicts are open, the bounds no guarantee)",
    )
    khop_version: described(str, "the khop that wrote it")
    agents: described(tuple[AgentSummary, ...], "one row per agent, in the scenario's order")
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


# ------------------------------------------------------- design and analysis
class DesignAgent(Contract, frozen=True, kw_only=True):
    """One agent ``l`` of the design: its gains beside their lower bounds, its time bounds.

    Bounds are null for an agent nobody estimates (its gains are 0).
    """

    label: described(Label, "the agent's label")
    estimators: described(int, "|K_l|")
    M_eigmin: described(float | None, "lambda_min(M_l); null when nobody estimates l")
    M_eigmax: described(float | None, "lambda_max(M_l); null as M_eigmin")
    omega: described(float, "omega_l, the observer's coupling gain")
    omega_min: described(float | None, "Lemma 3's lower bound on omega_l (>=)")
    theta: described(float, "theta_l, the state observer's sign gain")
    theta_min: described(float | None, "Theorem 1's strict lower bound on theta_l (>)")
    pi: described(float, "pi_l, the input observer's sign gain")
    pi_min: described(float | None, "Theorem 2's strict lower bound on pi_l (>)")
    phi: described(float | None, "phi_l, the rate of Theorem 1's time bound (> 0 for one)")
    psi: described(float | None, "psi_l, the rate of Theorem 2's time bound")
    Tx_bound: described(Seconds | None, "T_x,l from the scenario's initial errors, s; or null")
    Tu_bound: described(Seconds | None, "T_u,l from the initial errors, s; or null")


class RecommendedSteps(Contract, frozen=True, kw_only=True):
    """The step each method is recommended to run with, two significant digits, rounded down."""

    euler: described(Seconds | None, "s; null if no positive step")
    implicit: described(Seconds | None, "s; null if the plant gives no bound")


class DesignAggregates(Contract, frozen=True, kw_only=True):
    """Each per-agent column of the design, over every agent."""

    estimators: described(Distribution, "|K_l|")
    M_eigmin: described(Distribution, "lambda_min(M_l)")
    M_eigmax: described(Distribution, "lambda_max(M_l)")
    omega: described(Distribution, "omega_l")
    omega_min: described(Distribution, "its bound")
    theta: described(Distribution, "theta_l")
    theta_min: described(Distribution, "its bound")
    pi: described(Distribution, "pi_l")
    pi_min: described(Distribution, "its bound")
    phi: described(Distribution, "phi_l")
    psi: described(Distribution, "psi_l")
    Tx_bound: described(Distribution, "T_x,l")
    Tu_bound: described(Distribution, "T_u,l")


class DesignReport(Contract, frozen=True, kw_only=True):
    """``khop design --json``: ``G``, each gain beside its bound, the time and step bounds."""

    scenario: described(str, "the scenario's name")
    scheme: described(Literal[SCHEME_NAMES], "the observer scheme")
    n: described(int, "agents")
    G: described(tuple[tuple[float, ...], ...], "the N x N matrix G of the observers")
    G_condition: described(float, "largest eigenvalue of G^T A + A^T G - 2 G^T G (< 0 needed)")
    lipschitz: described(float, "l_f, the drift's Lipschitz constant")
    input_bound: described(float, "d_utilde, the bound on the input estimation error")
    input_rate_bound: described(float, "d_udot, the bound on the input's rate")
    euler_dt_max: described(Seconds | None, "the observers' forward-Euler bound, s; or null")
    plant_dt_max: described(
        Seconds | None, "the plant's explicit-step bound, s; null when it gives none"
    )
    recommended_dt: described(RecommendedSteps, "the recommended step of each method")
    dt: described(Seconds, "the scenario's step, s")
    method: described(Literal[METHOD_NAMES], "the scenario's method")
    warnings: described(tuple[str, ...], "the design's and set-up's warnings")
    aggregates: described(DesignAggregates, "every agent's columns, over agents")
    agents: described(tuple[DesignAgent, ...], "the agents asked for (default: all)")


class AnalysisAgent(Contract, frozen=True, kw_only=True):
    """One agent ``i`` of the k-hop structure."""

    label: described(Label, "the agent's label")
    neighbors: described(tuple[Label, ...], "its 1-hop neighbours")
    khop: described(tuple[Label, ...], "K_i: the agents it estimates (2..k hops away)")
    estimated_by: described(tuple[Label, ...], "K_l for l = this agent: those estimating it")
    M_eigmin: described(float | None, "lambda_min(M_l); null when nobody estimates it")
    M_eigmax: described(float | None, "lambda_max(M_l); null as M_eigmin")


class AnalysisAggregates(Contract, frozen=True, kw_only=True):
    """The structure's per-agent counts and spectra, over every agent."""

    degree: described(Distribution, "neighbours per agent")
    targets_per_agent: described(Distribution, "|K_i|, the agents each one estimates")
    estimators_per_target: described(Distribution, "|K_l|, of the agents estimated")
    M_eigmin: described(Distribution, "lambda_min(M_l)")
    M_eigmax: described(Distribution, "lambda_max(M_l)")


class AnalysisReport(Contract, frozen=True, kw_only=True):
    """``khop analyze --json``: neighbourhoods, estimation pairs and the spectra of ``M_l``."""

    scenario: described(str, "the scenario's name")
    n: described(int, "agents")
    k: described(int, "the hop radius")
    scheme: described(Literal[SCHEME_NAMES], "the observer scheme")
    edges: described(int, "edges of the communication graph")
    pairs: described(int, "estimation pairs (estimator, target)")
    aggregates: described(AnalysisAggregates, "over every agent")
    agents: described(tuple[AnalysisAgent, ...], "the agents asked for (default: all)")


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
