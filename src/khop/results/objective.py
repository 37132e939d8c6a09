"""What a run says of the team objective: Theorem 3 and the set-ISS estimate of its controller.

Theorem 3 gives the objective once the observers converge, provided the
controller is set-ISS with respect to the estimation error.  For khop's
consensus and formation laws that is the paper's (57) with the drift
(:mod:`khop.results.envelope`); :func:`objective_verdict` checks it on every
recorded sample, fits the objective error's decay rate after the estimates
converged, and says whether the run bears the theorem out
(:class:`~khop.results.contracts.ObjectiveVerdict`).  The flock has modes
``s^2 + (k_v lambda + k_d) s + k_p lambda`` but no closed-form constant of
its modal transformation, so it gets a rate and the errors against the
tolerance, no envelope.  ``lambda_2`` comes from :func:`task_lambda2`
(:mod:`khop.results.spectrum`); docs/design-notes.md, "The objective's
verdict", gives the choices.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from khop.control.objectives import objective_error
from khop.results.contracts import ObjectiveVerdict
from khop.results.envelope import (
    ENVELOPE_ATOL,
    ENVELOPE_RTOL,
    MIXED_TEAM,
    disagreement,
    disturbance_intervals,
    disturbance_sup,
    first_stay_below,
    fit_rate,
    hitting_times,
    judge_envelope,
    linear_rates,
    states_converged_index,
    suffix_max,
)
from khop.results.spectrum import DENSE_LIMIT, flocking_rate, task_lambda2, task_spectrum

__all__ = ["combine_premises", "objective_verdict", "task_lambda2"]


def combine_premises(premises: Sequence[str | None] | None) -> str | None:
    """Theorem 3's premise over all agents from each agent's Theorem 2 premise.

    Parameters
    ----------
    premises : sequence of {"met", "broken", "unknown", None}, or None

    Returns
    -------
    {"met", "broken", "unknown"} or None
        ``broken`` if any agent's is, ``met`` if every agent's that has one
        is, else ``unknown``; None when no agent has one (or none was given).
    """
    given = [p for p in (premises or ()) if p is not None]
    if not given:
        return None
    if "broken" in given:
        return "broken"
    return "met" if all(p == "met" for p in given) else "unknown"


def _premise_clause(premise: str | None) -> str:
    if premise == "broken":
        return "Theorem 3's premise is broken: some agent's input rate ||u'|| exceeded its bound"
    if premise == "unknown":
        return "Theorem 3's premise (bounded u', Theorem 2) is unknown for some agent"
    return "Theorem 3's premise (bounded u', Theorem 2) was not judged on this run"


def _ended(error_final: float, tolerance: float, T: float) -> str:
    return (
        f"the objective error is {error_final:.3g} at T = {T:.3g} s, not below the tolerance "
        f"{tolerance:g}"
    )


def objective_verdict(
    result,
    *,
    input_rate_premises: Sequence[str | None] | None = None,
    dense_limit: int = DENSE_LIMIT,
    budget_seconds: float | None = None,
) -> ObjectiveVerdict:
    """What a run says of its team objective (Theorem 3 and the set-ISS estimate).

    Parameters
    ----------
    result : SimulationResult
        Reads ``result.system`` (scenario, model, controller), the recorded
        ``t``, ``x`` (every agent's, for the envelope), the objective and
        state errors and ``trajectory.premises`` (``disturbance_sup``, the
        ``||v||`` bound per sample; None: not measured).
    input_rate_premises : sequence of {"met", "broken", "unknown", None}, optional
        Each agent's Theorem 2 premise (the summary's ``theorem2_premise``),
        combined by :func:`combine_premises`.
    dense_limit : int
        :func:`task_lambda2`'s.
    budget_seconds : float, optional
        The sparse eigensolver's budget; default a tenth of the system's
        set-up time, at least 1 s.

    Returns
    -------
    ObjectiveVerdict
        ``holds``: the objective error came below the tolerance for good, the
        envelope is not violated and Theorem 3's premise is met (or not
        needed: centralised, or no law reads an estimate).  ``violated``:
        the envelope failed on a sample beyond the plant step's margin, or
        the premise is met, the envelope restarted at some sample reaches
        the tolerance by ``T``, and the error is not below it at ``T``.
        ``open``: otherwise (``T`` too short, no decay rate, premise broken
        or unknown, a modelled channel or disturbance); the reason says which.
    """
    system = result.system
    ctrl, sim = system.controller, system.scenario.simulation
    tr = result.trajectory
    t = np.asarray(tr.t, dtype=float)
    error = np.asarray(result.objective_errors(), dtype=float)
    tolerance, dt, T = float(sim.tolerance), float(sim.dt), float(t[-1])
    if budget_seconds is None:
        setup = sum(seconds for _, seconds in system.setup_seconds)
        budget_seconds = max(1.0, 0.1 * setup)
    spectrum = task_spectrum(
        ctrl,
        dense_limit=dense_limit,
        budget_seconds=budget_seconds,
        need_max=ctrl.second_order,
    )
    premise = combine_premises(input_rate_premises)
    # Theorem 3's premise matters only where a law reads an estimate.
    needs_premise = not result.centralised and ctrl.estimate_part.nnz > 0
    premise_ok = premise == "met" or not needs_premise
    # The fit starts once the estimates the laws read have converged (at once if they read none).
    start = states_converged_index(result, t, tolerance) if needs_premise else 0
    rate_measured = fit_rate(t, error, start, tolerance)
    stays = first_stay_below(t, error, tolerance)
    converged = stays is not None
    full = tr.agents is None
    # A channel or disturbance, and the deployments whose laws read what the ideal loop does
    # not (async: stale neighbours; degraded: a lost agent frozen): outside Theorem 3's world.
    engine = result.trajectory.engine or {}
    if getattr(system.loop, "perturbed", False):
        outside = "models a channel or a disturbance"
    elif engine.get("mode") == "async":
        outside = "ran asynchronously (its laws read stale neighbour values)"
    elif engine.get("outcome") == "degraded":
        outside = "lost agents (held at their last values)"
    else:
        outside = None
    modelled = outside is not None

    common = {
        "kind": ctrl.kind,
        "task_lambda2": spectrum.lambda2,
        "lambda2_method": spectrum.method,
        "rate_measured": rate_measured,
        "input_rate_premise": premise,
    }
    converged_text = (
        f"the objective converged (below the tolerance {tolerance:g} from t = {t[stays]:.3g} s)"
        if converged
        else ""
    )

    if ctrl.second_order:  # flocking, or a formation with flocking's law
        return _flocking_verdict(
            result,
            spectrum,
            common,
            error,
            t,
            tolerance,
            converged,
            converged_text,
            premise,
            premise_ok,
            outside,
            full,
        )

    rates = linear_rates(system, spectrum)
    # The envelope on every recorded sample.
    envelope, envelope_reason, ratio_max = "open", None, None
    z, slack = None, 0.0
    S = disturbance_sup(result, len(t))
    if full:
        z, scale = disagreement(tr.x, np.asarray(ctrl.offsets, dtype=float))
        slack = ENVELOPE_ATOL * max(scale, 1e-300)
    if modelled:
        envelope_reason = f"the run {outside}, outside the estimate's loop"
    elif rates.rate is None:
        envelope_reason = f"no decay rate: {rates.why_none}"
    elif rates.rate <= 0:
        envelope_reason = (
            f"no decay rate: g lambda_2 = {rates.gain * spectrum.lambda2:.3g} <= l_f + mu(A) = "
            f"{rates.drift:.3g}"
            + (" (the task graph is disconnected)" if spectrum.components > 1 else "")
        )
    elif S is None:
        envelope_reason = "the premises were not measured on this run"
    elif not full:
        envelope_reason = "the run recorded only some agents' states"
    else:
        envelope, envelope_reason, ratio_max = judge_envelope(t, z, S, rates, dt, slack)

    head = {
        **common,
        "rate_predicted": rates.rate,
        "envelope": envelope,
        "envelope_reason": envelope_reason,
        "envelope_ratio_max": ratio_max,
        "velocity_error_final": None,
        "spacing_error_final": None,
    }

    def verdict(v: str, why: str | None) -> ObjectiveVerdict:
        return ObjectiveVerdict(**head, verdict=v, reason=why)

    if modelled:
        state = converged_text or _ended(error[-1], tolerance, T)
        return verdict(
            "open",
            f"{state}, but the run {outside}, where Theorem 3 gives no guarantee",
        )
    if envelope == "violated":
        return verdict("violated", f"the set-ISS envelope is violated: {envelope_reason}")
    if converged:
        if rates.rate is None or rates.rate <= 0:  # set-ISS not established: no guarantee
            return verdict("open", f"{converged_text}, but there is {envelope_reason}")
        if premise_ok:
            return verdict("holds", None)
        return verdict("open", f"{converged_text}, but {_premise_clause(premise)}")
    ended = _ended(error[-1], tolerance, T)
    if rates.rate is None or rates.rate <= 0:
        return verdict("open", f"{ended}, and there is {envelope_reason}")
    if S is None:
        return verdict(
            "open", f"{ended}, and the premises were not measured on this run: no time to judge by"
        )
    # The envelope restarted at each sample: when does it reach the tolerance?
    # Without every agent's states, ||.||_F <= sqrt(n) max_i ||.||: the objective error bounds it.
    zs = z if z is not None else math.sqrt(ctrl.adjacency.shape[0]) * error
    V = suffix_max(disturbance_intervals(result, len(t)))
    known = np.isfinite(V) & np.isfinite(zs)
    if not known.any():
        return verdict("open", f"{ended}, and ||v|| was not measured on this run")
    # Reaching tolerance / (1 + rtol) less the slack: round-off cannot make a violation.
    slack = slack if z is not None else ENVELOPE_ATOL * float(np.max(zs))
    reachable = (tolerance - slack) / (1.0 + ENVELOPE_RTOL)
    reach_c, reach = hitting_times(t[known], zs[known], V[known], rates, dt, reachable)
    t_pred_c, t_pred = float(reach_c.min()), float(reach.min())
    if math.isinf(t_pred_c):
        floor = float((rates.k_norm * V[known] / rates.rate).min())
        return verdict(
            "open",
            f"{ended}, and within the run the set-ISS envelope does not reach it (its floor "
            f"||K|| sup||v|| / r is at least {floor:.3g})",
        )
    if t_pred_c > T:
        return verdict(
            "open",
            f"{ended}, but the set-ISS envelope reaches the tolerance only by t = "
            f"{t_pred_c:.3g} s: T is too short to judge",
        )
    if t_pred > T:
        return verdict(
            "open",
            f"{ended}; the continuous-time envelope reaches the tolerance by t = {t_pred_c:.3g} "
            f"s, the explicit plant step's own only by {t_pred:.3g} s: within the "
            "discretisation margin",
        )
    restart = float(t[known][int(np.argmin(reach))])
    if not premise_ok:
        return verdict(
            "open",
            f"{ended}, although the set-ISS envelope from t = {restart:.3g} s reaches it by "
            f"t = {t_pred:.3g} s; but {_premise_clause(premise)}",
        )
    return verdict(
        "violated",
        f"{ended}, although the set-ISS envelope with the measured ||v||, from t = "
        f"{restart:.3g} s, reaches it by t = {t_pred:.3g} s",
    )


def _flocking_verdict(
    result,
    spectrum,
    common,
    error,
    t,
    tolerance,
    converged,
    converged_text,
    premise,
    premise_ok,
    outside,
    full,
) -> ObjectiveVerdict:
    """Flocking: the slowest mode's rate, the two errors at ``T``, no envelope."""
    system = result.system
    ctrl, team = system.controller, system.team
    dim = ctrl.feedback.shape[0]
    half = dim // 2
    k_p, k_v = float(ctrl.feedback[half, 0]), float(ctrl.feedback[half, half])
    k_d = float(ctrl.damping[half, half])
    double = np.zeros((dim, dim))
    double[:half, half:] = np.eye(half)
    rate = None
    # The modal rate is the identical double integrators' (u on the velocities, B = I).
    plain = team.is_homogeneous and not team.has_input_matrix
    if plain and team.model.lipschitz == 0 and np.array_equal(team.model.A, double):
        if spectrum.components > 1:
            rate = 0.0
        elif spectrum.nonzero is not None:
            rate = flocking_rate(spectrum.nonzero, k_p, k_v, k_d)
        elif spectrum.lambda2 is not None and spectrum.lambda_max is not None:
            # Sparse: the rate at the spectrum's ends (-Re of the slow root rises, then
            # falls with lambda, so its least over [lambda_2, lambda_max] is at an end).
            rate = flocking_rate([spectrum.lambda2, spectrum.lambda_max], k_p, k_v, k_d)
    velocity = spacing = None
    if full:
        last = np.asarray(result.trajectory.x[-1], dtype=float)
        velocity = float(objective_error(last[:, half:]))
        spacing = float(objective_error(last[:, :half], ctrl.offsets[:, :half]))
    head = {
        **common,
        "rate_predicted": rate,
        "envelope": None,
        "envelope_reason": None,
        "envelope_ratio_max": None,
        "velocity_error_final": velocity,
        "spacing_error_final": spacing,
    }
    T = float(t[-1])
    if outside is not None:
        state = converged_text or _ended(error[-1], tolerance, T)
        return ObjectiveVerdict(
            **head,
            verdict="open",
            reason=f"{state}, but the run {outside}, where Theorem 3 gives no guarantee",
        )
    if converged:
        if rate is None or rate <= 0:  # no decaying modes shown: Theorem 3 is not established
            why = (
                f"there is no decay rate: {MIXED_TEAM}"
                if not plain
                else "khop finds no decay rate for this flock (its modes are not shown to "
                "decay), so Theorem 3 is not established"
            )
            return ObjectiveVerdict(**head, verdict="open", reason=f"{converged_text}, but {why}")
        if premise_ok:
            return ObjectiveVerdict(**head, verdict="holds", reason=None)
        return ObjectiveVerdict(
            **head, verdict="open", reason=f"{converged_text}, but {_premise_clause(premise)}"
        )
    parts = (
        f" (velocity error {velocity:.3g}, spacing error {spacing:.3g})"
        if velocity is not None
        else ""
    )
    if rate is None or rate <= 0:
        why = (
            "the task graph is disconnected"
            if spectrum.components > 1
            else MIXED_TEAM
            if not plain
            else "no decay rate is known for this model"
            if rate is None
            else "no decay rate"
        )
        reason = f"{_ended(error[-1], tolerance, T)}{parts}, and {why}"
    else:
        reason = (
            f"{_ended(error[-1], tolerance, T)}{parts}; khop has no closed-form constant for "
            f"the flock's modal transformation, so no time to judge it by (slowest mode's "
            f"rate {rate:.3g})"
        )
    return ObjectiveVerdict(**head, verdict="open", reason=reason)
