"""The JSON contracts of ``khop design --json`` and ``khop analyze --json``.

Frozen ``msgspec`` structs (:class:`~khop.results.contract_base.Contract`)
whose fields carry their description, like :mod:`khop.results.contracts`
(a run's ``summary.json``): the typed objects that
:func:`khop.results.summaries.design_report` and
:func:`~khop.results.summaries.analyze_report` return, the JSON they are
written as, and its JSON Schema.  msgspec only, no numerics;
docs/results.md describes every key.
"""

from __future__ import annotations

from typing import Literal

from khop.results.contract_base import Contract, Distribution, Label, Seconds, described
from khop.scenario.schema import METHOD_NAMES, SCHEME_NAMES

__all__ = [
    "AnalysisAgent",
    "AnalysisAggregates",
    "AnalysisReport",
    "DesignAgent",
    "DesignAggregates",
    "DesignReport",
    "RecommendedSteps",
]


class DesignAgent(Contract, frozen=True, kw_only=True):
    """One agent ``l`` of the design: its gains beside their lower bounds, its time bounds.

    Bounds are null for an agent nobody estimates (its gains are 0).
    """

    label: described(Label, "the agent's label")
    group: described(str, "the group of agents sharing l's model ('all' for one model)")
    lipschitz: described(float, "l_f,l, the Lipschitz constant of l's own drift")
    input_gain: described(float, "sigma_max(B_l), 1 without an input matrix")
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
    input_bound: described(float | None, "d_utilde,l (theta_l's bound); null as M_eigmin")
    input_rate_bound: described(float | None, "d_udot,l (pi_l's bound); null as M_eigmin")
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
    lipschitz: described(float, "l_f, the drift's Lipschitz constant (the largest over groups)")
    input_bound: described(
        float | None,
        "d_utilde, the bound on the input estimation error: the largest over agents (each "
        "agent's in its row); null when nobody estimates anyone",
    )
    input_rate_bound: described(float | None, "d_udot, the bound on the input's rate, likewise")
    input_bound_auto: described(bool, "whether input_bound was derived ('auto')")
    input_rate_bound_auto: described(bool, "whether input_rate_bound was derived ('auto')")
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
