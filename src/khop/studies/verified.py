"""``khop design --from-run``: design, run, measure the premises, raise what broke, again.

Theorem 1's bound rests on ``||u~_l|| <= d_utilde,l`` and Theorem 2's on
``||u'_l|| <= d_udot,l``; a run measures both at every step
(:mod:`khop.results.premises`).  :func:`verified_design` starts from the
scenario's bounds (numbers or ``"auto"``), runs the scenario, and where a
premise is not met raises that agent's bound to ``(1 + margin)`` times the
measured supremum; the design follows (``theta_l`` from ``d_utilde,l``,
``pi_l`` from ``d_udot,l``), so the next run differs, and the loop repeats
until every premise is met or :data:`MAX_ROUNDS` have passed.

It need not converge: a larger ``theta`` moves the estimates faster, so
``u'`` grows with it; under forward Euler a larger ``pi`` lifts the input
error's chattering floor (``pi dt sqrt(|K_l| N)``), which a larger
``d_utilde`` then has to cover.  The outcome says which premise kept
breaking, and the rounds show the bounds growing.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from khop.engines.run import simulate
from khop.results.contracts import AgentSummary
from khop.results.metrics import FLOOR_FACTOR
from khop.results.summaries import design_report, label, largest
from khop.scenario.spec import Scenario
from khop.studies.contracts import DesignRound, VerifiedDesign
from khop.system import System, build_system

__all__ = ["MARGIN", "MAX_ROUNDS", "RUNAWAY", "verified_design"]

#: A broken bound is raised to ``(1 + MARGIN)`` times what the run measured.
MARGIN = 0.1
#: Rounds before :func:`verified_design` gives up.
MAX_ROUNDS = 6
#: A round that raises a bound more than this many times while the premises break as often
#: has run away (the suprema grow with the gains): :func:`verified_design` stops.
RUNAWAY = 10.0


def verified_design(
    scenario: Scenario,
    *,
    rounds: int = MAX_ROUNDS,
    margin: float = MARGIN,
    on_round: Callable[[DesignRound], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
    system: System | None = None,
) -> VerifiedDesign:
    """Iterate design -> run -> measured premises until both theorems' premises hold.

    Parameters
    ----------
    scenario : Scenario
        Run as it is (its method, step and horizon) in every round.
    rounds : int
        At most this many runs.
    margin : float
        A bound that broke is raised to ``(1 + margin) x`` the measured supremum.
    on_round : callable, optional
        Called with each :class:`~khop.studies.contracts.DesignRound` as it ends.
    progress : callable, optional
        Each run's ``progress(done, total)``.
    system : System, optional
        ``scenario`` built already (the first round's design), not built again.

    Returns
    -------
    VerifiedDesign
        ``outcome = "met"`` when the last round met every premise, else
        ``"not met"`` with the reason (the rounds ran out, or Euler's floor
        on the input error exceeds the bound it must meet: each raise would
        lift it), or ``"unknown"`` when nothing is broken but some premise
        could not be told (a rate within Euler's chattering excess).
    """
    system = build_system(scenario) if system is None else system
    labels = [label(v) for v in system.network.labels]
    history: list[DesignRound] = []
    chattered: list[bool] = []
    outcome, reason = "not met", None
    for index in range(1, rounds + 1):
        summary = simulate(system, progress=progress).summary()
        latest = _round(index, system, summary)
        history.append(latest)
        chattered.append(_chattering(summary, scenario, margin))
        if on_round is not None:
            on_round(latest)
        broken = [a for a in summary.agents if "broken" in _premises(a)]
        unsure = [a for a in summary.agents if "unknown" in _premises(a)]
        if not broken:
            outcome = "unknown" if unsure else "met"
            reason = _why_unknown(unsure, summary) if unsure else None
            break
        if chattered[-2:] == [True, True]:  # raising did not outgrow Euler's floor
            reason = _why_chattering(latest, scenario)
            break
        if len(history) > 1 and _runaway(history[-2], latest):
            reason = _why_runaway(latest, scenario)
            break
        if index == rounds:
            reason = _why_not(broken, rounds)
            break
        system = build_system(_raised(scenario, system, summary, labels, margin))
    final = system.design
    bounds = {
        str(lab): float(v) for lab, v in zip(labels, final.input_bound, strict=True)
        if np.isfinite(v)
    }  # fmt: skip
    rates = {
        str(lab): float(v) for lab, v in zip(labels, final.input_rate_bound, strict=True)
        if np.isfinite(v)
    }  # fmt: skip
    return VerifiedDesign(
        scenario=scenario.name,
        method=scenario.simulation.method,
        margin=margin,
        outcome=outcome,
        reason=reason,
        rounds=tuple(history),
        input_bound=bounds,
        input_rate_bound=rates,
        observer_toml=_observer_toml(bounds, rates),
        design=design_report(system),
    )


def _premises(agent: AgentSummary) -> tuple:
    return agent.theorem1_premise, agent.theorem2_premise


def _chattering(summary, scenario: Scenario, margin: float) -> bool:
    """Whether Euler's floor on some agent's input error reaches the bound it must meet.

    The floor, ``FLOOR_FACTOR["input"] pi_l dt sqrt(|K_l| N)`` (what the
    measured floors reach), at or above ``d_utilde,l / (1 + margin)`` for an
    agent whose Theorem 1 premise broke: raising ``d_utilde,l`` raises
    ``theta``, hence ``u'``, hence ``pi`` and the floor with it.  Two rounds in
    a row, the second after a raise, stop the iteration.
    """
    if scenario.simulation.method != "euler":
        return False
    factor = FLOOR_FACTOR["input"]
    return any(
        a.theorem1_premise == "broken"
        and a.input_euler_floor is not None
        and factor * a.input_euler_floor >= a.input_bound / (1.0 + margin)
        for a in summary.agents
    )


def _runaway(before: DesignRound, after: DesignRound) -> bool:
    """A round that raised a bound more than :data:`RUNAWAY` times without fewer breaks."""

    def growth(name):
        a, b = getattr(before, name), getattr(after, name)
        return b / a if a and b else 1.0

    raised = max(growth("input_bound_max"), growth("input_rate_bound_max"))
    breaks = before.theorem1.broken + before.theorem2.broken
    return raised > RUNAWAY and after.theorem1.broken + after.theorem2.broken >= breaks


def _raised(scenario, system: System, summary, labels, margin: float) -> Scenario:
    """The scenario with every broken bound raised to ``(1 + margin)`` times its measure.

    A premise that is *unknown* (a rate within Euler's chattering excess) is
    left: raising a bound to the chattering would feed it.  Where the scenario
    derives ``input_rate_bound = "auto"``, the rate is derived again from the
    raised ``d_utilde`` (a larger ``theta``, the design's order), and a broken
    one is raised above that.
    """
    d = system.design
    bound = d.input_bound.copy()
    for i, a in enumerate(summary.agents):
        # A supremum that overflowed (None) cannot be raised to: that agent's bound stays.
        if a.theorem1_premise == "broken" and a.input_error_sup is not None:
            bound[i] = max(bound[i], (1.0 + margin) * a.input_error_sup)

    def table(values):
        return {str(lab): float(v) for lab, v in zip(labels, values, strict=True) if np.isfinite(v)}

    rate = d.input_rate_bound.copy()
    if scenario.observer.input_rate_bound == "auto":
        derived = build_system(scenario.replace(observer={"input_bound": table(bound)}))
        rate = np.fmax(rate, derived.design.input_rate_bound)
    for i, a in enumerate(summary.agents):
        if a.theorem2_premise == "broken" and a.input_rate_sup is not None:
            rate[i] = max(rate[i], (1.0 + margin) * a.input_rate_sup)
    return scenario.replace(
        observer={"input_bound": table(bound), "input_rate_bound": table(rate)}
    )


def _round(index: int, system: System, summary) -> DesignRound:
    d, rows, p = system.design, summary.agents, summary.premises
    return DesignRound(
        round=index,
        input_bound_max=largest(d.input_bound),
        input_rate_bound_max=largest(d.input_rate_bound),
        theta_max=float(d.theta.max(initial=0.0)),
        pi_max=float(d.pi.max(initial=0.0)),
        input_error_sup_max=largest(a.input_error_sup for a in rows),
        input_rate_sup_max=largest(a.input_rate_sup for a in rows),
        theorem1=p.theorem1,
        theorem2=p.theorem2,
        box=p.box,
        state_euler_floor_max=largest(a.state_euler_floor for a in rows),
        input_euler_floor_max=largest(a.input_euler_floor for a in rows),
        objective_error_final=summary.objective_error_final,
        wall_time=summary.wall_time,
    )


def _why_unknown(unsure, summary) -> str:
    unmeasured = [a.label for a in unsure if a.input_error_sup is None]
    if unmeasured:
        return f"the premises of agents {_few(unmeasured)} were not measured on this run"
    return (
        f"no premise is broken, but Theorem 2's for agents {_few([a.label for a in unsure])} "
        "lies within forward Euler's chattering excess (the measured rate carries the sign "
        "terms' flips): the run cannot tell; method = 'implicit' settles it"
    )


def _why_runaway(latest: DesignRound, scenario: Scenario) -> str:
    sim = scenario.simulation
    why = (
        f"under forward Euler at dt = {sim.dt:g} the suprema grow with the gains (the sign "
        "terms chatter at theta dt and pi dt); method = 'implicit' has no floor, or a smaller "
        "dt lowers it"
        if sim.method == "euler"
        else "the run's suprema grow with the gains they set"
    )
    return (
        f"the bounds ran away: round {latest.round} raised them more than {RUNAWAY:g} times "
        f"(d_ũ up to {latest.input_bound_max:.3g}, d_u̇ up to "
        f"{latest.input_rate_bound_max:.3g}) and the premises broke as often; {why}"
    )


def _why_chattering(latest: DesignRound, scenario: Scenario) -> str:
    sim = scenario.simulation
    return (
        f"under forward Euler at dt = {sim.dt:g} the gains these bounds need chatter above "
        f"them: the input error's floor pi dt sqrt(N |K_l|) (up to "
        f"{latest.input_euler_floor_max:.3g}) reached d_ũ,l for some agent in round "
        f"{latest.round} as in the one before, so each raise lifts the error it must bound; "
        "method = 'implicit' has no floor, or a smaller dt lowers it"
    )


def _why_not(pending, rounds: int) -> str:
    first = [a.label for a in pending if a.theorem1_premise == "broken"]
    second = [a.label for a in pending if a.theorem2_premise == "broken"]
    parts = []
    if first:
        parts.append(f"Theorem 1's (sup‖ũ‖ <= d_ũ) for agents {_few(first)}")
    if second:
        parts.append(f"Theorem 2's (sup‖u̇‖ <= d_u̇) for agents {_few(second)}")
    return (
        f"after {rounds} rounds the premises still break: {' and '.join(parts)}; each raise "
        "changes the run it is measured on (a larger theta moves the estimates faster, and "
        "under Euler a larger pi lifts the input error's floor); more rounds (--rounds) may "
        "settle it"
    )


def _few(labels) -> str:
    shown = ", ".join(str(v) for v in labels[:6])
    return shown + (f" and {len(labels) - 6} more" if len(labels) > 6 else "")


def _up(value: float) -> str:
    """Six significant digits, rounded up: a bound written shorter must not shrink."""
    return f"{value * (1 + 1e-5):.6g}"


def _observer_toml(bounds: dict, rates: dict) -> str:
    """``[observer]`` lines for these bounds: a number when every agent has the same."""

    def value(table: dict) -> str:
        values = set(table.values())
        if len(values) == 1:
            return _up(values.pop())
        return "{ " + ", ".join(f'"{k}" = {_up(v)}' for k, v in table.items()) + " }"

    return f"input_bound = {value(bounds)}\ninput_rate_bound = {value(rates)}\n"
