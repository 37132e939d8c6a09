"""The JSON contract of a comparison: ``compare.json``, as :meth:`Comparison.to_dict` returns it.

Frozen ``msgspec`` structs (:class:`~khop.results.contract_base.Contract`)
whose fields carry their description: the typed object of
:meth:`khop.studies.compare.Comparison.to_dict`, the JSON it is written as
(fields in the order below) and its JSON Schema (:func:`compare_schema`,
``khop schema --output compare``).  Like :mod:`khop.results.contracts`, it
imports msgspec only; docs/results.md describes every key.  Times are in
seconds, distances in the units of the state.
"""

from __future__ import annotations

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
from khop.results.contracts import PREMISE_NAMES, VERDICT_NAMES, PremiseCounts, PremiseSummary
from khop.results.report_contracts import DesignReport
from khop.scenario.schema import CONTROLLER_NAMES, METHOD_NAMES

__all__ = [
    "CentralisedAgent",
    "DesignRound",
    "VerifiedDesign",
    "CentralisedScheme",
    "ComparisonReport",
    "FinalGap",
    "GainMax",
    "ObserverAgent",
    "ObserverScheme",
    "RunGap",
    "Schemes",
    "Send",
    "compare_schema",
    "verified_schema",
]

Verdict = Literal[VERDICT_NAMES]
Premise = Literal[PREMISE_NAMES]


class Send(Contract, frozen=True, kw_only=True):
    """What one agent sends one neighbour each step, in floats."""

    to: described(Label, "the neighbour")
    floats: described(int, "floats per step to it (own + relayed + estimates)")
    own: described(int, "its own state and input (2 N; N in the centralised run)")
    relayed: described(int, "neighbours' states and inputs it relays (2 N each)")
    estimates: described(int, "estimates it shares (2 N each)")


class ObserverAgent(Contract, frozen=True, kw_only=True):
    """One agent ``l`` of an observer-fed run: design, convergence and communication."""

    label: described(Label, "the agent's label")
    estimators: described(int, "|K_l| under this scheme")
    M_eigmin: described(float | None, "lambda_min(M_l); null when nobody estimates l")
    M_eigmax: described(float | None, "lambda_max(M_l); null as M_eigmin")
    omega: described(float, "omega_l")
    omega_min: described(float | None, "its lower bound (>=); null when nobody estimates l")
    theta: described(float, "theta_l")
    theta_min: described(float | None, "its strict lower bound (>)")
    pi: described(float, "pi_l")
    pi_min: described(float | None, "its strict lower bound (>)")
    Tx_bound: described(Seconds | None, "Theorem 1's time bound T_x,l, s; or null")
    state_converged_at: described(
        Seconds | None, "when ||x~_l|| came below the tolerance for good, s; or null"
    )
    state_verdict: described(Verdict | None, "holds, violated or open; null without a bound")
    state_verdict_reason: described(str | None, "why, for violated and open")
    state_bound: described(
        Literal["Tx", "Txu"] | None, "the bound state_verdict judges (summary.json's key)"
    )
    Txu_bound: described(Seconds | None, "the Lemma's T_u + T_x, where it is judged; or null")
    Tu_bound: described(Seconds | None, "Theorem 2's time bound T_u,l, s; or null")
    input_converged_at: described(Seconds | None, "as state_converged_at, for u~_l")
    input_verdict: described(Verdict | None, "as state_verdict, against Tu_bound")
    input_verdict_reason: described(str | None, "as state_verdict_reason")
    theorem1_premise: described(
        Premise | None, "sup ||u~_l|| <= d_utilde,l on this run (summary.json's key)"
    )
    theorem2_premise: described(
        Premise | None, "sup ||u'_l|| <= d_udot,l on this run (summary.json's key)"
    )
    state_error_final: described(float, "||x~_l(T)||")
    estimates_stored: described(int, "estimates this agent keeps (of other agents' states)")
    floats_per_step: described(int, "floats it sends per step, every neighbour together")
    sends: described(tuple[Send, ...], "per neighbour it sends to")
    final_distance_to_centralised: described(
        float, "||x_l(T) - x_l^c(T)||, against the centralised run"
    )


class GainMax(Contract, frozen=True, kw_only=True):
    """The largest gain of each kind over the targets (0 when there are none)."""

    omega: described(float, "max omega_l")
    theta: described(float, "max theta_l")
    pi: described(float, "max pi_l")


class ObserverScheme(Contract, frozen=True, kw_only=True):
    """The run with one observer scheme (``khop`` or ``predecessor``)."""

    scheme: described(Literal["khop", "predecessor"], "the observer scheme")
    controller_feed: described(Literal["observers"], "what the controllers read")
    pairs: described(int, "estimation pairs (estimator, target)")
    estimates_total: described(int, "estimates stored, every agent together")
    floats_per_step_total: described(int, "floats sent per step, every agent together")
    objective_error_initial: described(float, "the objective error at t = 0")
    objective_error_final: described(float, "at the last recorded sample")
    objective_converged_at: described(Seconds | None, "below the tolerance for good from; or null")
    state_converged_max: described(
        Seconds | None,
        "the slowest target's state_converged_at, s; null if one never converged (0 if no target)",
    )
    input_converged_max: described(Seconds | None, "the same for input_converged_at")
    gain_max: described(GainMax, "the largest gains: the price of speed")
    euler_dt_max: described(Seconds | None, "the observers' forward-Euler bound, s; or null")
    premises: described(PremiseSummary, "the theorems' premises on this run (summary.json's)")
    warnings: described(tuple[str, ...], "the design's and set-up's warnings")
    agents: described(tuple[ObserverAgent, ...], "one per agent, in the scenario's order")


class CentralisedAgent(Contract, frozen=True, kw_only=True):
    """One agent of the centralised run: no observer, true states sent along task edges."""

    label: described(Label, "the agent's label")
    estimators: described(Literal[0], "0: nobody estimates anyone")
    M_eigmin: described(None, "null")
    M_eigmax: described(None, "null")
    Tx_bound: described(None, "null")
    state_converged_at: described(None, "null")
    estimates_stored: described(Literal[0], "0")
    floats_per_step: described(int, "N per task neighbour")
    sends: described(tuple[Send, ...], "per task neighbour: its own state, N floats")


class CentralisedScheme(Contract, frozen=True, kw_only=True):
    """The reference run: the controllers fed true states everywhere."""

    scheme: described(Literal["centralised"], "the reference")
    controller_feed: described(Literal["true states (centralised)"], "what the controllers read")
    links: described(str, "what carries the states: the task edges, not the graph")
    pairs: described(Literal[0], "0")
    estimates_total: described(Literal[0], "0")
    floats_per_step_total: described(int, "N per directed task link")
    objective_error_initial: described(float, "the objective error at t = 0")
    objective_error_final: described(float, "at the last recorded sample")
    objective_converged_at: described(Seconds | None, "below the tolerance for good from; or null")
    agents: described(tuple[CentralisedAgent, ...], "one per agent, in the scenario's order")


class Schemes(Contract, frozen=True, kw_only=True):
    """The three runs, in report order."""

    khop: described(ObserverScheme, "the paper's k-hop observer")
    predecessor: described(ObserverScheme, "the earlier observer it improves on")
    centralised: described(CentralisedScheme, "the reference, fed true states")


class RunGap(Contract, frozen=True, kw_only=True):
    """How far an observer-fed run's final configuration lies from the reference's."""

    max_agent_distance: described(float, "max_i ||x_i(T) - x_i^c(T)|| over the full state")
    agent_distance: described(tuple[float, ...], "||x_i(T) - x_i^c(T)|| per agent")
    mean_distance: described(float, "the distance between the two final means")
    agreement_shift: maybe(
        float, "consensus only: how far the agreement point moved (= mean_distance)"
    ) = UNSET


class FinalGap(Contract, frozen=True, kw_only=True):
    """The observer-fed runs' final configurations against the centralised one."""

    reference: described(Literal["centralised"], "the run measured against")
    khop: described(RunGap, "the k-hop run")
    predecessor: described(RunGap, "the predecessor's run")


class ComparisonReport(Contract, frozen=True, kw_only=True):
    """``compare.json``: the k-hop observer beside its predecessor and the centralised run."""

    scenario: described(str, "the scenario's name")
    objective: described(Literal[CONTROLLER_NAMES], "the controller's task")
    n: described(int, "agents")
    k: described(int, "the hop radius")
    dim: described(int, "N, the state dimension")
    input_dim: described(int, "m, the input dimension (N without input matrices)")
    model: described(str, "the agent model ('mixed: ...' with each group's for a mixed team)")
    method: described(Literal[METHOD_NAMES], "the time-stepping method of all three runs")
    scenario_method: described(
        Literal[METHOD_NAMES], "the scenario's own method (compare runs implicit unless asked)"
    )
    dt: described(Seconds, "the step, s")
    T: described(Seconds, "the horizon, s")
    tolerance: described(float, "the tolerance the errors are measured against")
    communication_rule: described(str, "what an agent sends each step, in words")
    gains: described(str, "whose gains the predecessor ran with")
    schemes: described(Schemes, "the three runs")
    final_configuration_gap: described(FinalGap, "the final states against the reference's")
    khop_version: described(str, "the khop that wrote it")


def compare_schema() -> dict:
    """The JSON Schema of ``compare.json`` (``khop schema --output compare``)."""
    return contract_schema(ComparisonReport, "khop compare.json")


# ------------------------------------------------------- khop design --from-run
class DesignRound(Contract, frozen=True, kw_only=True):
    """One round of ``khop design --from-run``: the design used, and what its run measured."""

    round: described(int, "1, 2, ...")
    input_bound_max: described(float | None, "the largest d_utilde,l designed with")
    input_rate_bound_max: described(float | None, "the largest d_udot,l designed with")
    theta_max: described(float, "the largest theta_l")
    pi_max: described(float, "the largest pi_l")
    input_error_sup_max: described(float | None, "the run's largest sup ||u~_l||")
    input_rate_sup_max: described(float | None, "the run's largest sup ||u'_l||")
    theorem1: described(PremiseCounts, "Theorem 1's premise over the agents")
    theorem2: described(PremiseCounts, "Theorem 2's premise over the agents")
    box: described(PremiseCounts, "the box premise over the agents")
    state_euler_floor_max: described(float | None, "method euler: the largest state floor")
    input_euler_floor_max: described(float | None, "method euler: the largest input floor")
    objective_error_final: described(float, "the run's objective error at T")
    wall_time: described(Seconds, "the run's stepping time, s")


class VerifiedDesign(Contract, frozen=True, kw_only=True):
    """``khop design --from-run --json``: design, run, measure, until the premises hold."""

    scenario: described(str, "the scenario's name")
    method: described(Literal[METHOD_NAMES], "the method every round ran")
    margin: described(float, "a broken bound is raised to (1 + margin) x the measured sup")
    outcome: described(
        Literal["met", "not met", "unknown"],
        "met: the last round met every premise of both theorems; not met: some broke "
        "(see reason); unknown: none broke, but the run could not tell some (within Euler's "
        "chattering excess)",
    )
    reason: described(str | None, "why not, when not met; else null")
    rounds: described(tuple[DesignRound, ...], "every round, in order")
    input_bound: described(
        dict[str, float], "the last round's d_utilde,l per agent label (agents estimated)"
    )
    input_rate_bound: described(dict[str, float], "the last round's d_udot,l per agent label")
    observer_toml: described(
        str, "the [observer] lines that give this design (paste into the scenario)"
    )
    design: described(DesignReport, "the last round's design report (khop design --json)")


def verified_schema() -> dict:
    """The JSON Schema of ``khop design --from-run --json``."""
    return contract_schema(VerifiedDesign, "khop design --from-run")
