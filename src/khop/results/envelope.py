"""The set-ISS estimate of the consensus and formation laws, checked on a run's samples.

With the drift, the disagreement ``z = x - c - 1 mean(x - c)`` obeys
``d/dt ||z|| <= -r ||z|| + ||K|| ||v||``, ``r = g lambda_2(L_T) - l_f -
mu(A)`` (:class:`~khop.control.controllers.TaskController`), so

    ||z(t)|| <= e^{-r t} ||z(0)|| + ||K|| sup_{tau <= t} ||v(tau)|| (1 - e^{-r t}) / r,

the paper's (57); ``v`` is what the estimation errors add to the laws' sums,
measured at every step (:meth:`khop.results.premises.PremiseMeasures.disturbance_sup`).
Both methods step the plant by forward Euler, whose loop is not the
continuous one: ``||z_{k+1}|| <= rho ||z_k|| + dt ||K|| ||v_k||`` with
``rho = max over lambda in {lambda_2, lambda_max} of ||I - dt lambda K + dt
A|| + dt l_f`` gives the discrete loop's own envelope, and an excess over the
continuous one within it is the discretisation's, not the theorem's
(:func:`judge_envelope`).  :func:`hitting_times` restarts the envelope at
each sample (the loop is time-invariant) to say by when it reaches the
tolerance; :func:`fit_rate` measures the decay the envelope bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from khop.results.premises import running_sup

__all__ = [
    "CHUNK_BYTES",
    "ENVELOPE_ATOL",
    "ENVELOPE_RTOL",
    "FIT_FLOOR_FACTOR",
    "FIT_MIN_SAMPLES",
    "LinearRates",
    "disagreement",
    "disturbance_intervals",
    "disturbance_sup",
    "envelopes",
    "first_stay_below",
    "fit_rate",
    "hitting_times",
    "judge_envelope",
    "linear_rates",
    "states_converged_index",
    "suffix_max",
]

#: The envelope holds where ``||x||_A <= envelope (1 + ENVELOPE_RTOL) + slack``.
ENVELOPE_RTOL = 1e-6
#: The absolute slack, relative to the largest ``||x - c||`` of the run (round-off).
ENVELOPE_ATOL = 1e-12
#: The fit of the decay rate needs at least this many samples.
FIT_MIN_SAMPLES = 4
#: The fit stops above this many times round-off (and at tolerance / 10).
FIT_FLOOR_FACTOR = 100.0
#: Samples of ``x`` read at a time for ``||x||_A`` (bytes).
CHUNK_BYTES = 32 << 20


def first_stay_below(t: np.ndarray, error: np.ndarray, tolerance: float) -> int | None:
    """The first sample from which ``error`` (shape (n_samples,)) stays below ``tolerance``.

    None when the last sample is not below it (:func:`khop.results.metrics.converged_at`'s rule).
    """
    above = np.flatnonzero(~(error < tolerance))
    if not len(above):
        return 0
    last = int(above[-1])
    return last + 1 if last + 1 < len(t) else None


def states_converged_index(result, t: np.ndarray, tolerance: float) -> int | None:
    """The first sample from which every agent's ``||x~_l||`` stays below ``tolerance``.

    The latest of the agents' ``state_converged_at`` (as an index into ``t``);
    None if some agent's error is not below it at the end.
    """
    errors = np.asarray(result.state_errors(), dtype=float)
    if errors.size == 0:
        return 0
    worst = np.max(errors, axis=1)  # agents nobody estimates have error 0
    return first_stay_below(t, worst, tolerance)


def fit_rate(t, error, start: int | None, tolerance: float) -> float | None:
    """The objective error's decay rate: ``-slope`` of a least-squares line through ``log error``.

    The window runs from ``start`` (the estimates converged) until the error
    first falls below ``tolerance / 10`` (or :data:`FIT_FLOOR_FACTOR` times
    round-off); a run that never gets there (a chattering floor, or ``T``
    cut the decay) stops a decade above the lowest level it reached.  The
    line is fitted to the window's lower half in ``log error``, where the
    slowest mode dominates: the faster modes' transient biases a fit from
    the start (by 7% on the paper's graph).  None with fewer than
    :data:`FIT_MIN_SAMPLES` samples.
    """
    if start is None or start >= len(t):
        return None
    tail = error[start:]
    scale = max(float(np.max(tail)), 1e-300)
    cutoff = max(tolerance / 10.0, FIT_FLOOR_FACTOR * np.finfo(float).eps * scale)
    below = np.flatnonzero(~(tail >= cutoff))
    if not len(below):
        lowest = float(np.min(tail))
        if not lowest > 0:
            return None
        cutoff = 10.0 * lowest
        below = np.flatnonzero(~(tail >= cutoff))
    window = tail[: int(below[0])] if len(below) else tail
    times = t[start : start + len(window)]
    if len(window) < FIT_MIN_SAMPLES:
        return None
    middle = math.sqrt(float(window[0]) * cutoff)
    lower = np.flatnonzero(window <= middle)
    if len(lower) >= FIT_MIN_SAMPLES:
        window, times = window[lower[0] :], times[lower[0] :]
    slope = np.polyfit(times - times[0], np.log(window), 1)[0]
    return float(-slope)


def disagreement(x, offsets: np.ndarray) -> tuple[np.ndarray, float]:
    """``||x||_A = ||x - c - 1 mean(x - c)||`` (Frobenius over every agent) per sample.

    Parameters
    ----------
    x : array_like, shape (n_samples, n, N)
        Every agent's states (a streamed run's :class:`~khop.results.files.StoredArray`
        is read :data:`CHUNK_BYTES` at a time).
    offsets : ndarray, shape (n, N)

    Returns
    -------
    norms : ndarray, shape (n_samples,)
    scale : float
        The largest ``||x - c||`` of the run: the round-off scale of ``norms``.
    """
    n_samples = len(x)
    per_sample = max(1, int(np.prod(x.shape[1:])) * 8)
    chunk = max(1, CHUNK_BYTES // per_sample)
    out = np.empty(n_samples)
    scale = 0.0
    for s in range(0, n_samples, chunk):
        z = np.asarray(x[s : s + chunk], dtype=float) - offsets
        scale = max(scale, float(np.sqrt((z * z).sum(axis=(1, 2))).max(initial=0.0)))
        z -= z.mean(axis=1, keepdims=True)
        out[s : s + chunk] = np.sqrt((z * z).sum(axis=(1, 2)))
    return out, scale


#: Why a team of several models, or one whose inputs act through ``B``, has no predicted rate.
MIXED_TEAM = (
    "the agents' models differ or their inputs act through B: the estimates of one A with u "
    "on every component do not apply, and khop predicts no rate for this loop "
    "(docs/design-notes.md, 'Heterogeneous teams and input matrices')"
)
#: Why ``type = "linear"`` (gains ``K_i, D_i`` given per group) has no predicted rate.
LINEAR_LAW = (
    "type = 'linear' applies K_i and D_i as given: khop derives no decay rate for a generic "
    "linear law (its nominal loop's eigenvalues are checked at set-up)"
)


@dataclass(frozen=True, slots=True)
class LinearRates:
    """The quantities of the consensus/formation estimate (module docstring)."""

    gain: float  # lambda_min((K + K^T) / 2)
    k_norm: float  # ||K||_2
    drift: float  # l_f + mu(A)
    rate: float | None  # g lambda_2 - l_f - mu(A)
    rho: float | None  # the explicit plant step's contraction per step, or None
    why_none: str | None  # why rate is None


def linear_rates(system, spectrum) -> LinearRates:
    """``g``, ``||K||``, ``l_f + mu(A)``, the rate ``r`` and the plant step's ``rho`` of a system.

    Parameters
    ----------
    system : System
        Its controller (``feedback`` ``K``, ``offsets``), model (``A``,
        ``lipschitz``) and ``dt``.
    spectrum : TaskSpectrum
        ``lambda_2`` and ``lambda_max`` (or its upper bound) of ``L_T``.

    Returns
    -------
    LinearRates
        ``rate`` None (with ``why_none``) for a formation under a drift that
        moves its shape (``l_f > 0`` or ``A (c_i - c_j) != 0``: the formation
        is then no equilibrium of the law) or without ``lambda_2``.
    """
    ctrl, team = system.controller, system.team
    if ctrl.feedback is None or not team.is_homogeneous or team.has_input_matrix:
        nan = float("nan")
        return LinearRates(nan, nan, nan, None, None, LINEAR_LAW if ctrl.feedback is None
                           else MIXED_TEAM)  # fmt: skip
    model = team.model
    K = np.asarray(ctrl.feedback, dtype=float)
    A = np.asarray(model.A, dtype=float)
    gain = float(np.linalg.eigvalsh((K + K.T) / 2.0)[0])
    k_norm = float(np.linalg.norm(K, 2))
    mu_a = float(np.linalg.eigvalsh((A + A.T) / 2.0)[-1])
    l_f = float(model.lipschitz)
    drift = l_f + mu_a
    if ctrl.kind == "formation":
        c = np.asarray(ctrl.offsets, dtype=float)
        spread = (c - c.mean(axis=0)) @ A.T
        if l_f > 0 or np.any(np.abs(spread) > 1e-12 * max(1.0, float(np.abs(c).max()))):
            why = (
                "the drift moves the formation's agents apart (f(x_i) - f(x_j) and A (c_i - c_j) "
                "do not vanish on the formation), so the consensus estimate does not carry over"
            )
            return LinearRates(gain, k_norm, drift, None, None, why)
    if spectrum.lambda2 is None:
        return LinearRates(gain, k_norm, drift, None, None, "lambda_2 was not computed")
    rate = gain * spectrum.lambda2 - drift
    rho = None
    dt = float(system.scenario.simulation.dt)
    top = spectrum.lambda_max
    if top is not None:
        eye = np.eye(K.shape[0])
        # ||I - dt lambda K + dt A|| is convex in lambda: its largest over [lambda_2, lambda_max]
        # is at an end.  (lambda_max may be an upper bound: the largest over a wider interval.)
        rho = (
            max(
                float(np.linalg.norm(eye - dt * lam * K + dt * A, 2))
                for lam in (spectrum.lambda2, top)
            )
            + dt * l_f
        )
    return LinearRates(gain, k_norm, drift, rate, rho, None)


def envelopes(t, z0, S, rates: LinearRates, dt: float):
    """The continuous envelope and the explicit plant step's own at each sample.

    Parameters
    ----------
    t : ndarray, shape (n_samples,)
    z0 : float
        ``||x(t_0)||_A``.
    S : ndarray, shape (n_samples,)
        ``sup_{tau <= t} ||v(tau)||`` bound.
    rates : LinearRates
        ``rate > 0``.
    dt : float

    Returns
    -------
    continuous, discrete : ndarray, shape (n_samples,)
        ``e^{-r t} z0 + ||K|| S (1 - e^{-r t}) / r`` and ``rho^k z0 + ||K|| S
        dt sum_{j < k} rho^j`` (``k = t / dt``; the continuous one when
        ``rho`` is None).
    """
    r = rates.rate
    tau = t - t[0]
    with np.errstate(over="ignore", invalid="ignore"):
        continuous = np.exp(-r * tau) * z0 + rates.k_norm * S * (-np.expm1(-r * tau)) / r
        if rates.rho is None:
            return continuous, continuous
        rho = rates.rho
        k = np.rint(tau / dt)
        power = np.power(rho, k)
        geometric = k * dt if rho == 1.0 else dt * (1.0 - power) / (1.0 - rho)
        discrete = power * z0 + rates.k_norm * S * geometric
    return continuous, np.where(np.isnan(discrete), np.inf, discrete)


def judge_envelope(t, z, S, rates: LinearRates, dt: float, slack: float):
    """The envelope's verdict on the samples where ``S`` is known.

    Parameters
    ----------
    t, z, S : ndarray, shape (n_samples,)
        Times, ``||x||_A`` and the ``sup ||v||`` bound (NaN: not measured).
    rates : LinearRates
    dt : float
    slack : float
        Absolute round-off allowance on ``z``.

    Returns
    -------
    verdict : {"holds", "violated", "open"}
        ``holds`` if ``z <= continuous (1 + ENVELOPE_RTOL) + slack`` at every
        sample; ``open`` if some sample exceeds it but none the larger of the
        two envelopes (the discretisation's margin); else ``violated``.
    reason : str or None
    ratio_max : float or None
        ``max z / continuous`` over the samples after ``t_0``.
    """
    known = np.isfinite(S)
    if not known.any():
        return "open", "||v|| was not measured on this run", None
    continuous, discrete = envelopes(t, z[0], S, rates, dt)
    tk, zk, ck, dk = t[known], z[known], continuous[known], discrete[known]
    ratio = zk / np.maximum(ck, slack)
    # At t = 0 the ratio is 1 by construction: the largest after it says how tight it is.
    later = tk > t[0]
    ratio_max = float(ratio[later].max()) if later.any() else None
    beyond = zk > ck * (1 + ENVELOPE_RTOL) + slack
    if not beyond.any():
        return "holds", None, ratio_max
    margin = np.maximum(ck, dk)
    outside = zk > margin * (1 + ENVELOPE_RTOL) + slack
    if not outside.any():
        i = int(np.argmax(np.where(beyond, zk - ck, -np.inf)))
        reason = (
            f"||x||_A exceeds the continuous-time envelope by up to {zk[i] - ck[i]:.3g} (at t = "
            f"{tk[i]:.3g} s, ratio {ratio[i]:.3g}), within the margin of the explicit plant step "
            f"(the discrete loop's own envelope, contraction {rates.rho:.6g} per step)"
        )
        return "open", reason, ratio_max
    i = int(np.flatnonzero(outside)[0])
    reason = (
        f"||x||_A = {zk[i]:.3g} at t = {tk[i]:.3g} s exceeds the envelope {ck[i]:.3g} by "
        f"{zk[i] - ck[i]:.3g} (ratio {zk[i] / max(ck[i], slack):.3g}), beyond the explicit "
        f"plant step's margin {margin[i]:.3g}"
    )
    return "violated", reason, ratio_max


def hitting_times(t, z, V, rates: LinearRates, dt: float, tolerance: float):
    """When the envelope restarted at each sample reaches the tolerance, shape (n_samples,) each.

    Restarted at sample ``s`` (the loop is time-invariant), the envelope
    decays from ``z(t_s)`` toward ``||K|| V_s / r``, ``V_s`` bounding
    ``||v||`` from ``t_s`` to ``T``.

    Parameters
    ----------
    t, z, V : ndarray, shape (m,)
        Restart times, ``||x(t_s)||_A`` (or a bound) and ``V_s``.
    rates : LinearRates
        ``rate > 0``.
    dt, tolerance : float

    Returns
    -------
    continuous, both : ndarray, shape (m,)
        The time the continuous envelope reaches ``tolerance``, and the later
        of it and the explicit step's; infinite where a floor stays at or
        above the tolerance (or ``rho >= 1``).
    """
    r, k = rates.rate, rates.k_norm
    with np.errstate(divide="ignore", invalid="ignore"):
        floor = k * V / r
        tau = np.log((z - floor) / (tolerance - floor)) / r
    tau = np.where(z < tolerance, 0.0, tau)
    tau = np.where(floor >= tolerance, np.inf, tau)
    continuous = t + tau
    if rates.rho is None:
        return continuous, continuous
    rho = rates.rho
    if rho >= 1.0:
        return continuous, np.full_like(continuous, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        floor_d = k * V * dt / (1.0 - rho)
        steps = np.ceil(np.log((z - floor_d) / (tolerance - floor_d)) / -math.log(rho))
    tau_d = np.where(z < tolerance, 0.0, steps * dt)
    tau_d = np.where(floor_d >= tolerance, np.inf, tau_d)
    return continuous, t + np.maximum(tau, tau_d)


def disturbance_intervals(result, n_samples: int) -> np.ndarray | None:
    """The per-interval ``||v||`` bound, shape (n_samples,): 0 centralised, None if not measured."""
    if result.centralised:  # the laws read true states: v = 0
        return np.zeros(n_samples)
    measures = getattr(result.trajectory, "premises", None)
    if measures is None:
        return None
    values = np.asarray(measures.disturbance_interval, dtype=float)[:n_samples]
    return np.concatenate([values, np.full(n_samples - len(values), np.nan)])


def disturbance_sup(result, n_samples: int) -> np.ndarray | None:
    """``sup_{tau <= t_s} ||v(tau)||`` per sample, shape (n_samples,); None if not measured."""
    intervals = disturbance_intervals(result, n_samples)
    return None if intervals is None else running_sup(intervals)


def suffix_max(intervals: np.ndarray | None) -> np.ndarray:
    """``max(intervals[s:])`` per ``s`` (NaN if any is NaN: not bounded), shape (n_samples,)."""
    if intervals is None:
        return np.array([])
    v = np.nan_to_num(intervals, nan=np.inf)
    out = np.maximum.accumulate(v[::-1])[::-1]
    return np.where(np.isinf(out), np.nan, out)
