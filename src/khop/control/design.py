"""Observer design from the paper's Lemma 3 and Theorems 1 and 2.

Per target ``l``, with its own model ``x_l' = f_l(x_l) + A_l x_l + B_l u_l``
(:class:`khop.control.team.Team`), ``lmin, lmax`` the extreme eigenvalues of
``M_l`` and ``sigma_l = sigma_max(B_l)`` (1 without an input matrix):

* ``G``: one for the team, symmetric positive definite with ``G^T A_l +
  A_l^T G - 2 G^T G < 0`` for every ``A_l`` (condition (26),
  :mod:`khop.control.g_matrix`); ``G = g I`` passes iff ``g > max_l
  lambda_max((A_l + A_l^T) / 2)``.
* ``omega_l >= (1/lmin) (1 + l_f,l ||M_l ⊗ G|| / (lmin lambda_min(G^T G)))`` (25).
* ``theta_l > lmax lambda_max(G) / (lmin lambda_min(G)) sigma_l d_utilde`` (34).
* ``pi_l > lmax / lmin sqrt(|K_l|) d_udot`` (Theorem 2, ``u`` in ``R^m``).
* ``T_x,l <= lmax lambda_max(G) / phi_l ||x~_l(0)||``,
  ``phi_l = theta_l lmin lambda_min(G) - ||M_l ⊗ G|| sigma_l d_utilde`` (35, 36).
* ``T_u,l <= lmax / psi_l ||u~_l(0)||``,
  ``psi_l = pi_l lmin - ||M_l ⊗ I|| sqrt(|K_l|) d_udot`` (46).

The input enters target ``l``'s state error as ``(I ⊗ B_l) u~_l``, whence
``sigma_l`` (docs/design-notes.md, "Heterogeneous teams and input
matrices").  For a team of one model without input matrix every float is
the paper's: ``sigma_l = 1`` multiplies exactly.

Equation numbers are those of the paper's source as it compiles.

An ``"auto"`` gain is ``margin`` times its lower bound.  Agents that nobody
estimates (``K_l`` empty) get gain 0 and NaN bounds.

Round-off and the strict bounds
-------------------------------
``theta`` and ``pi`` must lie *strictly* above their bounds, and ``phi``,
``psi`` are differences of two nearly equal terms there, so both decisions
are made with an explicit round-off slack:

* a strict gain counts as above its bound only if ``gain > bound (1 +
  16 eps)`` (the bound and the rate's two terms each carry a few roundings);
  otherwise it warns and its rate is clamped to ``<= 0``, so that its time
  bound is infinite rather than ``scale / round-off``;
* an ``"auto"`` strict gain is ``max(margin, 1 + sqrt(eps)) x bound``: at
  ``margin = 1`` it sits ``1.5e-8`` relative above the bound, the gain
  passes, and ``phi = sqrt(eps) ||M_l ⊗ G|| d_utilde`` is positive and
  resolved (to ``~1e-7``).  As ``phi = (margin - 1) ||M_l ⊗ G|| d_utilde``,
  its time bound is then finite but ``3e6`` times that at ``margin = 1.05``:
  at equality a strict bound guarantees convergence, not a useful time.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from khop.control.dynamics import AgentModel
from khop.control.euler_bound import MARGINAL_RTOL, euler_dt_max, euler_dt_max_per_target
from khop.control.g_matrix import g_condition, make_G
from khop.control.premises import as_team, checked_bound
from khop.control.team import Team
from khop.errors import KhopInputError, KhopWarning, listed
from khop.network.graph import PairStructure

__all__ = [
    "bound_warnings",
    "AUTO_STEP",
    "MARGINAL_RTOL",
    "STRICT_SLACK",
    "ObserverDesign",
    "design_observer",
    "euler_dt_max",
    "euler_dt_max_per_target",
    "g_condition",
    "make_G",
]

_EPS = float(np.finfo(float).eps)
#: A strict gain must exceed its bound by this relative round-off slack.
STRICT_SLACK = 16 * _EPS
#: ``"auto"`` strict gains are at least ``(1 + AUTO_STEP) x bound``.
AUTO_STEP = float(np.sqrt(_EPS))


@dataclass(frozen=True, slots=True, eq=False)
class ObserverDesign:
    """Gains, their lower bounds and the convergence-rate constants, per target.

    Arrays have shape (n,) and are indexed by the *estimated* agent ``l``.

    Attributes
    ----------
    G : ndarray, shape (N, N)
    omega, theta, pi : ndarray
        The gains used.
    omega_min, theta_min, pi_min : ndarray
        Lower bounds from (25), (34) and Theorem 2 (NaN where ``K_l`` is empty).
    phi, psi : ndarray
        The decrease rates of Theorems 1 and 2 (positive when the bounds hold;
        clamped to ``<= 0`` where the gain is not above its bound by more than
        round-off, :data:`STRICT_SLACK`).
    eig_min, eig_max : ndarray
        Extreme eigenvalues of ``M_l``.
    block_size : ndarray of int
        ``|K_l|``.
    input_bound, input_rate_bound : ndarray
        ``d_utilde,l`` and ``d_udot,l`` per target (the scenario's number for
        every agent, or derived: :mod:`khop.control.premises`).
    lipschitz : float or ndarray
        ``l_f``: a float for a team of one model, else ``l_f,l`` per target, shape (n,).
    input_gain : ndarray
        ``sigma_max(B_l)`` per target (1 without an input matrix).
    g_condition : float
        Largest eigenvalue of ``G^T A_l + A_l^T G - 2 G^T G`` over the team's
        models (negative).
    euler_dt_max : float
        Largest stable forward-Euler step of the observers' linear part: the
        smallest of ``euler_dt_max_per_target``.
    euler_dt_max_per_target : ndarray
        That bound per target, with its own ``A_l`` (``inf`` where it sets none).
    warnings : tuple of str
        Gains below their bounds.
    """

    G: np.ndarray
    omega: np.ndarray
    theta: np.ndarray
    pi: np.ndarray
    omega_min: np.ndarray
    theta_min: np.ndarray
    pi_min: np.ndarray
    phi: np.ndarray
    psi: np.ndarray
    eig_min: np.ndarray
    eig_max: np.ndarray
    block_size: np.ndarray
    input_bound: np.ndarray
    input_rate_bound: np.ndarray
    lipschitz: float | np.ndarray
    input_gain: np.ndarray
    g_condition: float
    euler_dt_max: float
    euler_dt_max_per_target: np.ndarray
    warnings: tuple[str, ...] = ()

    def __repr__(self) -> str:
        # G and each gain's range: the default would print every per-agent array.
        from khop.control.display import design_repr

        return design_repr(self)

    def _repr_html_(self) -> str:
        """A small table of the gains' ranges and the step bound, for notebooks."""
        from khop.control.display import design_html

        return design_html(self)

    def state_time_bound(self, initial_error: np.ndarray) -> np.ndarray:
        """Theorem 1's ``T_x,l`` for the given ``||x~_l(0)||``, shape (n,).

        Infinite where ``phi_l <= 0`` (the bound does not apply); NaN where
        nobody estimates ``l``; zero where the initial error is.
        """
        g_max = np.linalg.eigvalsh(self.G)[-1]
        return _time_bound(self.eig_max * g_max, self.phi, initial_error)

    def input_time_bound(self, initial_error: np.ndarray) -> np.ndarray:
        """Theorem 2's ``T_u,l`` for the given ``||u~_l(0)||``, shape (n,)."""
        return _time_bound(self.eig_max, self.psi, initial_error)


def _time_bound(scale: np.ndarray, rate: np.ndarray, initial_error: np.ndarray) -> np.ndarray:
    # A rate of a few ulps above zero gives a bound beyond floating point: inf, the
    # same "no finite bound" as a rate of zero.
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        bound = np.where(rate > 0, scale / np.where(rate > 0, rate, 1.0) * initial_error, np.inf)
    bound = np.where(np.asarray(initial_error) == 0, 0.0, bound)
    return np.where(np.isnan(scale), np.nan, bound)


def design_observer(
    structure: PairStructure,
    team: Team | AgentModel,
    G=20.0,
    *,
    omega="auto",
    theta="auto",
    pi="auto",
    margin: float = 1.05,
    input_bound=0.5,
    input_rate_bound=1.0,
) -> ObserverDesign:
    """Design the observer gains for a pair structure and a team of agents.

    Each target ``l`` is designed with its own model: ``l_f,l`` in omega's
    bound, ``sigma_max(B_l)`` in theta's and in ``phi_l``, ``A_l`` in the
    Euler bound; one ``G`` serves the team (condition (26) for every ``A_l``).

    Parameters
    ----------
    structure : PairStructure
    team : Team or AgentModel
        The agents' models; one bare model is every agent's
        (``Team.homogeneous``).
    G : float, array_like of shape (N, N), or "auto"
        ``g`` for ``G = g I``, or the matrix; ``"auto"`` takes ``g = max(1,
        2 max_l lambda_max((A_l + A_l^T) / 2))`` (:func:`make_G`).
    omega, theta, pi : "auto", float, mapping of label to float, or array_like of shape (n,)
        A mapping may omit agents; those get the automatic value.
    margin : float
        ``"auto"`` gain = ``margin`` x lower bound; at least 1.
    input_bound : float or array_like of shape (n,)
        ``d_utilde,l``, the bound on the input estimation error ``||u~_l||``,
        ``u~_l`` in ``R^(m |K_l|)`` (theta's bound).
    input_rate_bound : float, array_like of shape (n,), or callable
        ``d_udot,l``, the bound on the input rate (pi's bound).  A callable is
        called as ``input_rate_bound(omega=..., theta=..., G=...)`` once those
        gains are known and returns the array: the design order
        ``d_utilde -> theta -> d_udot -> pi`` of ``input_rate_bound = "auto"``
        (:func:`khop.control.premises.auto_input_rate_bound`).

    Returns
    -------
    ObserverDesign

    Warns
    -----
    KhopWarning
        For each gain below its bound, naming the bound.

    Raises
    ------
    KhopInputError
        For a bad gain, margin or bound, or a ``G`` that fails (26) for some
        group's ``A`` (naming the group).
    """
    network = structure.network
    team = as_team(team, network.n)
    empty = structure.block_sizes() == 0
    if not np.isfinite(margin):
        raise KhopInputError("[observer] margin is NaN or infinity")
    if margin < 0:
        raise KhopInputError(f"[observer] margin = {margin} is negative; it must be >= 0")
    input_bound = checked_bound("input_bound", input_bound, empty)
    if not callable(input_rate_bound):
        input_rate_bound = checked_bound("input_rate_bound", input_rate_bound, empty)
    if margin < 1:
        raise KhopInputError(
            f"[observer] margin = {margin} is below 1; auto gains need margin >= 1"
        )
    drifts = [m.A for m in team.models]
    Gm = make_G(G, drifts, team.names)
    g_eig = np.linalg.eigvalsh(Gm)
    g_min, g_max = g_eig[0], g_eig[-1]
    gtg_min = np.linalg.eigvalsh(Gm.T @ Gm)[0]
    lmin, lmax = structure.eig_min, structure.eig_max
    size = structure.block_sizes()
    norm_MG = lmax * g_max  # ||M ⊗ G||_2 for symmetric PD factors
    # Each target's own model: l_f,l and sigma_l = sigma_max(B_l) (1.0 for B = I, exact).
    l_f = team.model.lipschitz if team.is_homogeneous else team.per_agent(lambda m: m.lipschitz)
    sigma = team.per_agent(lambda m: m.input_gain)
    with np.errstate(invalid="ignore"):
        omega_min = (1.0 / lmin) * (1.0 + l_f * norm_MG / (lmin * gtg_min))
        theta_min = lmax * g_max / (lmin * g_min) * sigma * input_bound

    found: list[str] = []
    omega_v = _gain("omega", omega, omega_min, margin, network.labels, empty, found, strict=False)
    theta_v = _gain("theta", theta, theta_min, margin, network.labels, empty, found, strict=True)
    if callable(input_rate_bound):  # derived from the gains so far (the design order)
        derived = input_rate_bound(omega=omega_v, theta=theta_v, G=Gm)
        input_rate_bound = checked_bound("input_rate_bound", derived, empty)
    with np.errstate(invalid="ignore"):
        pi_min = lmax / lmin * np.sqrt(size) * input_rate_bound
    pi_v = _gain("pi", pi, pi_min, margin, network.labels, empty, found, strict=True)
    with np.errstate(invalid="ignore"):
        phi = theta_v * lmin * g_min - norm_MG * sigma * input_bound
        psi = pi_v * lmin - lmax * np.sqrt(size) * input_rate_bound
        # Not strictly above its bound (to round-off): no positive rate, no finite time.
        phi = np.where(_strictly_above(theta_v, theta_min), phi, np.minimum(phi, 0.0))
        psi = np.where(_strictly_above(pi_v, pi_min), psi, np.minimum(psi, 0.0))
    for message in found:
        warnings.warn(message, KhopWarning, stacklevel=2)
    per_target = euler_dt_max_per_target(structure, team, Gm, omega_v)
    return ObserverDesign(
        G=Gm,
        omega=omega_v,
        theta=theta_v,
        pi=pi_v,
        omega_min=omega_min,
        theta_min=theta_min,
        pi_min=pi_min,
        phi=phi,
        psi=psi,
        eig_min=lmin,
        eig_max=lmax,
        block_size=size,
        input_bound=input_bound,
        input_rate_bound=input_rate_bound,
        lipschitz=l_f,
        input_gain=sigma,
        g_condition=g_condition(Gm, drifts),
        euler_dt_max=float(np.min(per_target, initial=np.inf)),
        euler_dt_max_per_target=per_target,
        warnings=tuple(found),
    )


def _gain(name, spec, lower, margin, labels, empty, found, *, strict) -> np.ndarray:
    """Resolve one gain spec to an array over targets, collecting bound warnings."""
    n = len(labels)
    # A strict bound cannot be met with equality: margin 1 still lands above it.
    factor = max(margin, 1.0 + AUTO_STEP) if strict else margin
    auto = np.where(empty, 0.0, factor * np.nan_to_num(lower))
    if isinstance(spec, str):
        if spec != "auto":
            raise KhopInputError(
                f"[observer] {name} = {spec!r}; give 'auto', a number or a table {{label = value}}"
            )
        values = auto
    elif isinstance(spec, Mapping):
        values = auto.copy()
        # By the label as text, as files write them (labels are distinct as text).
        lookup = {str(v): i for i, v in enumerate(labels)}
        for key, val in spec.items():
            i = lookup.get(str(key))
            if i is None:
                raise KhopInputError(
                    f"[observer] {name} names unknown agent {key!r}; agents are {listed(labels)}"
                )
            values[i] = _number(f"{name} for agent {labels[i]!r}", val)
    elif isinstance(spec, (list, tuple, np.ndarray)):
        if len(spec) != n:
            raise KhopInputError(
                f"[observer] {name} lists {len(spec)} values for {n} agents; give one per agent, "
                "a number, 'auto' or a table {label = value}"
            )
        values = np.array(
            [_number(f"{name} for agent {lab!r}", v) for lab, v in zip(labels, spec, strict=True)]
        )
    else:
        values = np.full(n, _number(name, spec))
    values = np.where(empty, 0.0, values)
    message = _bound_warning(name, values, lower, labels, ~empty, strict=strict)
    if message is not None:
        found.append(message)
    return values


def _bound_warning(name, values, lower, labels, live, *, strict) -> str | None:
    """The warning for a gain below its bound on some live target, or None."""
    below = live & (~_strictly_above(values, lower) if strict else (values < lower))
    if not np.any(below):
        return None
    relation = ">" if strict else ">="
    listed = ", ".join(
        f"agent {labels[i]!r} {values[i]:.4g} (bound {name} {relation} {lower[i]:.4g})"
        for i in np.flatnonzero(below)[:6]
    )
    more = f", and {below.sum() - 6} more" if below.sum() > 6 else ""
    # A strict bound met with equality (to round-off) is "at", not "below".
    with np.errstate(invalid="ignore"):
        at = below & (np.abs(values - lower) <= STRICT_SLACK * np.abs(lower))
    where = "at" if np.all(at[below]) else ("at or below" if np.any(at) else "below")
    return (
        f"{name} is {where} its bound for {listed}{more}; "
        "the paper's convergence guarantee does not apply there"
        + (" (the bound is strict)" if strict and np.any(at) else "")
    )


def bound_warnings(design: ObserverDesign, labels) -> tuple[str, ...]:
    """The design's gain warnings, as :func:`design_observer` words them, from its arrays.

    For a design put together from parts (an MPI rank's targets each), so that
    the words count and name agents over the whole team.
    """
    live = design.block_size > 0
    found = []
    for name, strict in (("omega", False), ("theta", True), ("pi", True)):
        values, lower = getattr(design, name), getattr(design, f"{name}_min")
        message = _bound_warning(name, values, lower, labels, live, strict=strict)
        if message is not None:
            found.append(message)
    return tuple(found)


def _strictly_above(values: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """``values > lower`` by more than round-off (:data:`STRICT_SLACK`), shape (n,)."""
    with np.errstate(invalid="ignore"):
        return values > lower * (1.0 + STRICT_SLACK)


def _number(name: str, value) -> float:
    # bool is an int in Python; a gain of `true` is a typo, not 1.0.
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise KhopInputError(f"[observer] {name} value {value!r} is not a number")
    v = float(value)
    if not np.isfinite(v):
        raise KhopInputError(f"[observer] {name} is NaN or infinity")
    if v < 0:
        raise KhopInputError(f"[observer] {name} = {v} is negative; gains must be >= 0")
    return v
