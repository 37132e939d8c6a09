"""The theorems' premises before a run: the box, the automatic bounds, Euler's excess.

Theorem 1 needs ``||K[u~_l]|| <= d_utilde,l`` and Theorem 2 ``||K[u'_l]|| <=
d_udot,l``.  ``input_bound = "auto"`` and ``input_rate_bound = "auto"``
derive them in the design's order ``d_utilde -> theta -> d_udot -> pi``
(docs/design-notes.md, "The premises"):

* :func:`auto_input_bound`: under Theorem 2's premise ``V_l = 1/2 u~_l^T
  (M_l ⊗ I) u~_l`` does not increase, so ``||u~_l(t)|| <= sqrt(lmax / lmin)
  ||u~_l(0)||``, and ``u~_l(0)`` is known at ``t = 0``;
* :func:`auto_input_rate_bound`: the controller is linear in what it reads,
  ``u_i = K_i (sum_j (y_ij - x_i) + (L_T c)_i) - D_i x_i``, so ``u'_i`` is
  bounded by the rates of the states and estimates it reads; an estimate's
  rate contains ``omega G xi``, ``theta sign(G xi)`` and ``B_j uhat``, so the
  bound grows with ``theta`` and ``omega``, and a state box bounds the rest.

Every agent is bounded with its own model (``f_i``, ``A_i``, ``B_i``) and its
own gains ``K_i, D_i`` (``controller.gains``); for a team of one model
without input matrix the floats are the paper's (docs/design-notes.md,
"Heterogeneous teams and input matrices").

The box (:func:`state_box`) is a premise too: the case study's ``||u_i|| <=
|N^T_i| d_max`` and the rate bound assume the states and their estimates stay
in it; a run measures whether they did (:mod:`khop.results.premises`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np

from khop.control.controllers import TaskController
from khop.control.dynamics import AgentModel
from khop.control.team import Team
from khop.errors import KhopInputError, listed
from khop.network.graph import PairStructure
from khop.network.norms import error_norms

__all__ = [
    "AUTO_INPUT_FLOOR",
    "as_team",
    "auto_input_bound",
    "auto_input_rate_bound",
    "checked_bound",
    "disturbance_weights",
    "estimate_partners",
    "euler_rate_excess",
    "input_box_bound",
    "premise_bounds",
    "state_box",
]


def as_team(team: Team | AgentModel, n: int) -> Team:
    """``team``, or a bare model as every one of ``n`` agents' (``Team.homogeneous``).

    Raises
    ------
    KhopInputError
        For a team of another size than ``n``.
    """
    if isinstance(team, AgentModel):
        return Team.homogeneous(team, n)
    if team.n != n:
        raise KhopInputError(f"the team has {team.n} agents, the network {n}")
    return team


def state_box(x0: np.ndarray, xhat0: np.ndarray, offsets: np.ndarray | None = None):
    """The box ``[lo, hi]`` (per component) the states and estimates start in.

    The componentwise hull of ``x(0)`` and every ``xhat(0)``; with formation
    offsets ``c`` also ``z(0) + c_i`` for ``z = x - c``, where the formation's
    agents stay under true-state control (``z_i`` in the hull of ``z(0)``).

    Parameters
    ----------
    x0 : ndarray, shape (n, N)
    xhat0 : ndarray, shape (n_pairs, N)
    offsets : ndarray, shape (n, N), optional
        Offsets in state coordinates (zero velocity offsets for a flock).

    Returns
    -------
    lo, hi : ndarray, shape (N,)
    """
    rows = [x0, xhat0] if len(xhat0) else [x0]
    lo = np.min([r.min(axis=0) for r in rows], axis=0)
    hi = np.max([r.max(axis=0) for r in rows], axis=0)
    if offsets is not None and np.any(offsets):
        z = x0 - offsets
        lo = np.minimum(lo, z.min(axis=0) + offsets.min(axis=0))
        hi = np.maximum(hi, z.max(axis=0) + offsets.max(axis=0))
    return lo, hi


def estimate_partners(controller: TaskController) -> np.ndarray:
    """``|S_i|``: the task partners agent ``i``'s law reads through its estimates, shape (n,)."""
    return np.diff(controller.estimate_part.indptr).astype(np.int64)


def disturbance_weights(controller: TaskController, structure: PairStructure) -> np.ndarray:
    """``c_l`` with ``||v||^2 <= sum_l c_l ||x~_l||^2``, shape (n,).

    ``v_i = sum_{p in S_i} x~_p`` is what agent ``i``'s estimates add to its
    law's sum (the paper's (57)); by Cauchy-Schwarz ``||v_i||^2 <= |S_i|
    sum_{p in S_i} ||x~_p||^2``, so ``c_l`` is the largest ``|S_i|`` over the
    pairs of target ``l`` that a law reads (0 if none does).
    """
    part = controller.estimate_part.tocoo()
    out = np.zeros(structure.network.n)  # a maximum: the order of the entries does not matter
    reads = estimate_partners(controller)[part.row].astype(float)
    np.maximum.at(out, structure.target_of(part.col), reads)
    return out


def euler_rate_excess(
    controller: TaskController, structure: PairStructure, theta: np.ndarray, dim: int
) -> np.ndarray:
    """Forward Euler's excess on the measured ``||u_i(k) - u_i(k-1)|| / dt``, shape (n,).

    Once an estimate slides, Euler moves each of its ``N`` components by
    ``theta_j dt`` with a sign that flips from step to step, where the
    continuous (Filippov) solution slides with the equivalent value
    ``s_eq`` in ``[-theta_j, theta_j]``: the measured rate's sign term differs
    from the continuous one by up to ``2 theta_j`` per component (the ``N``
    of the estimate's state; ``B_j`` does not enter the sign term).  Through
    agent ``i``'s law each estimate-fed partner adds up to ``2 ||K_i||
    theta_j sqrt(N)``: ``sum_{p in S_i} 2 ||K_i|| theta_target(p) sqrt(N)``.
    """
    part = controller.estimate_part.tocoo()
    per_pair = 2.0 * theta[structure.target_of(part.col)] * np.sqrt(dim)
    out = np.zeros(structure.network.n)
    np.add.at(out, part.row, per_pair)
    k_norm, _ = controller.gains.norms()
    return k_norm * out


def auto_input_bound(
    structure: PairStructure, u0: np.ndarray, uhat0: np.ndarray, floor: float
) -> np.ndarray:
    """``d_utilde,l = sqrt(lmax(M_l) / lmin(M_l)) ||u~_l(0)||``, at least ``floor``, shape (n,).

    NaN where nobody estimates ``l``.  The floor keeps ``theta_l`` positive
    (a finite-time bound) where ``u~_l(0) = 0``.

    Parameters
    ----------
    u0 : ndarray, shape (n, m)
        The inputs at ``t = 0``.
    uhat0 : ndarray, shape (n_pairs, m)
        Their estimates: ``u~`` is ``u0[target] - uhat0``, in ``R^m`` per pair.
    """
    err2 = np.zeros(structure.network.n)
    np.add.at(err2, structure.target, ((u0[structure.target] - uhat0) ** 2).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        bound = np.sqrt(structure.eig_max / structure.eig_min) * np.sqrt(err2)
    return np.where(structure.block_sizes() > 0, np.maximum(bound, floor), np.nan)


def input_box_bound(
    controller: TaskController, box: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """``U_i >= ||u_i||`` while every state and estimate stays in ``box``, shape (n,).

    ``||K_i|| (|N^T_i| d_max + ||(L_T c)_i||) + ||D_i|| r_max``, with ``d_max
    = ||hi - lo||`` the box's diameter, ``r_max`` its largest norm and
    ``K_i, D_i`` agent ``i``'s own gains (``controller.gains``): for
    consensus with ``K = I`` the case study's ``|N^T_i| d_max``.
    """
    lo, hi = box
    d_max = float(np.linalg.norm(hi - lo))
    r_max = float(np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi))))
    degree = np.asarray(controller.degree, dtype=float).ravel()
    k_norm, kd_norm = controller.gains.norms()
    bias = np.linalg.norm(controller.bias, axis=1)
    return k_norm * (degree * d_max + bias) + kd_norm * r_max


def auto_input_rate_bound(
    structure: PairStructure,
    team: Team | AgentModel,
    controller: TaskController,
    box: tuple[np.ndarray, np.ndarray],
    *,
    G: np.ndarray,
    omega: np.ndarray,
    theta: np.ndarray,
    input_bound: np.ndarray,
    state_error0: np.ndarray,
) -> np.ndarray:
    """``d_udot,i`` from the law, the box and the observer's gains, shape (n,).

    With ``F_j >= ||f_j(z) + A_j z||`` (agent ``j``'s own model), ``U_j >=
    ||u_j||`` on the box (:func:`input_box_bound`) and ``sigma_j =
    sigma_max(B_j)``, a true partner moves at ``||x'_j|| <= F_j + sigma_j
    U_j`` and an estimate, ``xhat' = f_j(xhat) + A_j xhat + omega_j G xi +
    theta_j sign(G xi) + B_j uhat``, at ``||xhat'^i_j|| <= F_j + omega_j
    lmax(G) lmax(M_j) X_j + theta_j sqrt(N) + sigma_j (U_j + d_utilde,j)``,
    with ``X_j`` bounding ``||x~_j||``: the smaller of ``sqrt(|K_j|) d_max``
    (the box) and ``sqrt(kappa(M_j) kappa(G)) ||x~_j(0)||`` (Theorem 1's
    Lyapunov function).  Then ``u'_i = K_i sum_j (y'_ij - x'_i) - D_i x'_i`` gives

        ``d_udot,i = ||K_i|| (sum_j ||y'_ij|| + |N^T_i| ||x'_i||) + ||D_i|| ||x'_i||``.

    Parameters
    ----------
    team : Team or AgentModel
        The agents' models (a bare model is every agent's).
    box : (lo, hi)
    G : ndarray, shape (N, N)
    omega, theta, input_bound : ndarray, shape (n,)
        The gains and ``d_utilde`` per target (NaN or 0 where nobody estimates).
    state_error0 : ndarray, shape (n,)
        ``||x~_l(0)||``.
    """
    team = as_team(team, structure.network.n)
    lo, hi = box
    dim = team.dim
    d_max = float(np.linalg.norm(hi - lo))
    centre = (lo + hi) / 2

    def drift_bound(model: AgentModel) -> float:  # F >= ||f(z) + A z|| on the box
        drift_at_centre = float(np.linalg.norm(model.drift(centre[None])[0]))
        return drift_at_centre + (model.lipschitz + np.linalg.norm(model.A, 2)) * d_max / 2

    F = team.per_agent(drift_bound)
    sigma = team.per_agent(lambda model: model.input_gain)  # 1.0 for B = I: exact
    U = input_box_bound(controller, box)
    moves = F + sigma * U  # ||x'_j||
    g_eig = np.linalg.eigvalsh(G)
    sizes = structure.block_sizes()
    with np.errstate(invalid="ignore", divide="ignore"):
        kappa = structure.eig_max / structure.eig_min * g_eig[-1] / g_eig[0]
        from_lyapunov = np.sqrt(kappa) * state_error0
    X = np.fmin(np.sqrt(sizes) * d_max, from_lyapunov)
    est_rate = np.nan_to_num(
        F
        + omega * g_eig[-1] * structure.eig_max * X
        + theta * np.sqrt(dim)
        + sigma * U
        + sigma * input_bound
    )
    true_part = controller.true_part.tocoo()
    est_part = controller.estimate_part.tocoo()
    partners = np.zeros(structure.network.n)
    np.add.at(partners, true_part.row, moves[true_part.col])
    np.add.at(partners, est_part.row, est_rate[structure.target_of(est_part.col)])
    degree = np.asarray(controller.degree, dtype=float).ravel()
    k_norm, kd_norm = controller.gains.norms()
    return k_norm * (partners + degree * moves) + kd_norm * moves


#: ``input_bound = "auto"`` is at least this times ``max(1, max_i ||u_i(0)||)``: where
#: ``u~_l(0) = 0`` it keeps ``theta_l`` positive, so that Theorem 1 still gives a time.
AUTO_INPUT_FLOOR = 1e-6


def premise_bounds(
    structure: PairStructure,
    team: Team | AgentModel,
    obs,
    controller: TaskController,
    x0: np.ndarray,
):
    """The ``[observer]`` bounds as :func:`khop.control.design.design_observer` takes them.

    A number stays a number, a table ``{label = value}`` becomes an array over
    agents (those it omits keep the default, 0.5 and 1), ``"auto"`` is derived:
    :func:`auto_input_bound` from the initial conditions, and the rate as a
    function of ``omega`` and ``theta`` (:func:`auto_input_rate_bound`), which
    the design calls once it has them.

    Parameters
    ----------
    structure : PairStructure
    team : Team or AgentModel
        The agents' models (a bare model is every agent's).
    obs : ObserverSpec
        ``input_bound``, ``input_rate_bound``, ``xhat0``, ``uhat0`` (the
        estimates start at ``xhat0`` in ``R^N`` and ``uhat0`` in ``R^m``).
    controller : TaskController
    x0 : ndarray, shape (n, N)

    Returns
    -------
    input_bound : float or ndarray, shape (n,)
    input_rate_bound : float, ndarray of shape (n,), or callable
    """
    team = as_team(team, structure.network.n)
    labels = structure.network.labels
    xhat0 = np.full((structure.n_pairs, team.dim), float(obs.xhat0))
    uhat0 = np.full((structure.n_pairs, team.input_dim), float(obs.uhat0))
    # What the law reads, over every pair it may name: an MPI rank's structure holds its
    # own blocks, its controller the run's pair indices (equal values: a broadcast view).
    read = np.broadcast_to(float(obs.xhat0), (controller.estimate_part.shape[1], team.dim))
    input_bound = _bound_values("input_bound", obs.input_bound, labels, 0.5)
    if isinstance(input_bound, str):
        u0 = controller.input(x0, read)
        floor = AUTO_INPUT_FLOOR * max(1.0, float(np.linalg.norm(u0, axis=1).max(initial=0.0)))
        input_bound = auto_input_bound(structure, u0, uhat0, floor)
    rate = _bound_values("input_rate_bound", obs.input_rate_bound, labels, 1.0)
    if isinstance(rate, str):
        rate = functools.partial(
            auto_input_rate_bound,
            structure,
            team,
            controller,
            state_box(x0, read[:1], controller.offsets),  # equal rows: one spans the box
            input_bound=np.nan_to_num(np.broadcast_to(input_bound, (len(labels),))),
            state_error0=error_norms(structure, x0[None], xhat0[None])[0],
        )
    return input_bound, rate


def _bound_values(name: str, spec, labels, default: float):
    """A bound as given: ``"auto"``, a number, or a table {label = value} (agents it omits
    take ``default``) as an array over agents."""
    if not isinstance(spec, Mapping):
        return spec
    values = np.full(len(labels), default)
    lookup = {str(v): i for i, v in enumerate(labels)}
    for key, value in spec.items():
        i = lookup.get(str(key))
        if i is None:
            raise KhopInputError(
                f"[observer] {name} names unknown agent {key!r}; agents are "
                f"{listed(labels)}"
            )
        values[i] = value
    return values


def checked_bound(name: str, value, empty: np.ndarray) -> np.ndarray:
    """A premise's bound (a number or one value per agent) checked, as an array over targets.

    Parameters
    ----------
    name : str
        ``"input_bound"`` or ``"input_rate_bound"``, for the messages.
    value : float or array_like of shape (n,)
    empty : ndarray of bool, shape (n,)
        Targets nobody estimates: their bound is NaN and not checked.

    Raises
    ------
    KhopInputError
        For a wrong length, NaN or infinity, or a negative value.
    """
    values = np.asarray(value, dtype=float)
    if values.ndim and values.shape != empty.shape:
        raise KhopInputError(
            f"[observer] {name} lists {values.size} values for {empty.size} agents"
        )
    live = values if values.ndim == 0 else values[~empty]
    if not np.all(np.isfinite(live)):
        raise KhopInputError(f"[observer] {name} is NaN or infinity")
    if np.any(live < 0):
        raise KhopInputError(
            f"[observer] {name} = {float(np.min(live))} is negative; it must be >= 0"
        )
    return np.where(empty, np.nan, np.broadcast_to(values, empty.shape)).astype(float)
