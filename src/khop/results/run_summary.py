"""A run's ``summary.json``: measured convergence beside Theorems 1 and 2, with their premises.

:func:`run_summary` judges each agent's measured convergence times against
the theorems' bounds (:func:`khop.results.metrics.time_verdict`) and each
bound's premise as the run measured it at every step
(:mod:`khop.results.premises`, :mod:`khop.results.premise_verdicts`): a
bound whose premise broke is never *holds*, and where only Theorem 1's broke
the state is judged against the Lemma's ``T_u + T_x``.  It adds the
objective's verdict (:func:`khop.results.objective.objective_verdict`).
"""

from __future__ import annotations

import math

import numpy as np
from msgspec import UNSET

from khop import __version__
from khop.control.premises import euler_rate_excess, input_box_bound
from khop.control.stability import recommended_steps
from khop.results.contract_base import from_plain
from khop.results.contracts import AgentSummary, RunSummary
from khop.results.engine_contracts import EngineInfo, Modelled
from khop.results.metrics import (
    EXACT_RTOL,
    FLOOR_FACTOR,
    converged_at,
    euler_floor,
    reached_at,
    time_verdict,
)
from khop.results.objective import objective_verdict
from khop.results.premise_verdicts import JudgedPremises
from khop.results.premises import premise_box
from khop.results.summaries import label, number
from khop.stepping.perturbed import perturbation

__all__ = ["run_summary"]


def run_summary(result, *, T_scenario: float | None = None) -> RunSummary:
    """Measured convergence per agent beside Theorem 1 and 2's bounds and their premises.

    Parameters
    ----------
    result : SimulationResult
        The run, its scenario's ``T`` the horizon the verdicts judge.
    T_scenario : float, optional
        The planned ``T`` of an incomplete run (written as ``T_scenario``).

    A bound's verdict carries its theorem's premise, measured at every step
    (:mod:`khop.results.premises`): where Theorem 1's is broken the state is
    judged against the Lemma's ``T_u + T_x`` if Theorem 2's is met, and no
    bound whose premise is broken reads *holds*.  See
    :meth:`khop.results.result.SimulationResult.summary` and
    :class:`~khop.results.contracts.RunSummary` for the keys.
    """
    system, tr = result.system, result.trajectory
    sc, d = system.scenario, system.design
    tol = sc.simulation.tolerance
    t = tr.t
    ex, eu = result.state_errors(), result.input_errors()
    tx, tu = d.state_time_bound(ex[0]), d.input_time_bound(eu[0])
    cx, cu = converged_at(t, ex, tol), converged_at(t, eu, tol)
    rx, ru = reached_at(t, ex, tol), reached_at(t, eu, tol)
    # Every agent's magnitudes (recorded always), not only those recorded in full.
    zx = converged_at(t, ex, EXACT_RTOL * max(result.state_scale(), 1e-300))
    zu = converged_at(t, eu, EXACT_RTOL * max(result.input_scale(), 1e-300))
    labels = system.structure.network.labels
    T, dt, dim, method = sc.simulation.T, sc.simulation.dt, system.team.dim, sc.simulation.method
    interval = sc.simulation.record_every * dt  # how finely a convergence time is known
    modelled = perturbation(system.loop)
    premises = _premises(result)
    txu = _combined_time_bound(system, t, ex, tu, zu)
    # The step that keeps Euler's floors under the tolerance, for the floor's reason.
    euler_dt = (
        recommended_steps(d, system.plant_dt_max(), tol, FLOOR_FACTOR, system.team.input_dim)[
            "euler"
        ]
        if method == "euler"
        else None
    )
    agents, judged = [], []  # the summary rows, and each agent's judged premises
    for i in range(len(labels)):
        size = int(d.block_size[i])
        p = premises.agent(i)
        judged.append(p)
        floors = (
            (
                euler_floor(d.theta[i], dt, size, dim),
                euler_floor(d.pi[i], dt, size, system.team.input_dim),
            )
            if method == "euler"
            else (None, None)
        )
        # The state is judged against Theorem 1's T_x unless its premise is broken;
        # then against the Lemma's T_u + T_x where Theorem 2's premise is met.
        combined = p["theorem1"] == "broken" and p["theorem2"] == "met"
        bound_x = txu[i] if combined else tx[i]
        state = time_verdict(cx[i], bound_x, T, floor=floors[0], tolerance=tol, gain="θ",
                             resolution=interval, euler_dt=euler_dt)  # fmt: skip
        inputs = time_verdict(cu[i], tu[i], T, floor=floors[1], tolerance=tol, gain="π",
                              resolution=interval, euler_dt=euler_dt)  # fmt: skip
        zero = (
            time_verdict(zx[i], bound_x, T, resolution=interval)[0],
            time_verdict(zu[i], tu[i], T, resolution=interval)[0],
        )
        if p["theorem1"] == "broken":
            breach = premises.breach_text(i, "theorem1")
            if combined and math.isnan(txu[i]):
                state = ("open", f"{breach}; {_why_no_txu(tu[i], zu[i], eu[-1, i])}")
                zero = (None, zero[1])
            elif not combined:
                state = _no_guarantee(state, cx[i], bound_x, breach)
                zero = (None if zero[0] is None else "open", zero[1])
        if p["theorem2"] == "broken":
            inputs = _no_guarantee(inputs, cu[i], tu[i], premises.breach_text(i, "theorem2"))
            zero = (zero[0], None if zero[1] is None else "open")
        if modelled is not None:  # the theorems say nothing of this run
            state, inputs, zero = _outside(state, bound_x), _outside(inputs, tu[i]), (None, None)
        agents.append(
            AgentSummary(
                label=label(labels[i]),
                estimators=size,
                state_error_initial=float(ex[0, i]),
                state_error_max=float(ex[:, i].max()),
                state_error_final=float(ex[-1, i]),
                state_converged_at=number(cx[i]),
                Tx_bound=number(tx[i]),
                state_verdict=state[0],
                state_verdict_reason=state[1],
                state_bound="Txu" if combined else ("Tx" if np.isfinite(tx[i]) else None),
                Txu_bound=number(txu[i]) if combined else None,
                state_euler_floor=floors[0],
                state_first_below_at=number(rx[i]),
                state_rose_again=bool(not math.isnan(rx[i]) and rx[i] != cx[i]),
                state_zero_at=number(zx[i]),
                state_zero_verdict=zero[0],
                state_error_sup=p["state_error_sup"],
                input_error_initial=float(eu[0, i]),
                input_error_max=float(eu[:, i].max()),
                input_error_final=float(eu[-1, i]),
                input_converged_at=number(cu[i]),
                Tu_bound=number(tu[i]),
                input_verdict=inputs[0],
                input_verdict_reason=inputs[1],
                input_euler_floor=floors[1],
                input_first_below_at=number(ru[i]),
                input_rose_again=bool(not math.isnan(ru[i]) and ru[i] != cu[i]),
                input_zero_at=number(zu[i]),
                input_zero_verdict=zero[1],
                input_bound=number(d.input_bound[i]),
                input_error_sup=p["input_error_sup"],
                input_error_sup_at=p["input_error_sup_at"],
                theorem1_premise=p["theorem1"],
                input_rate_bound=number(d.input_rate_bound[i]),
                input_rate_sup=p["input_rate_sup"],
                input_rate_sup_at=p["input_rate_sup_at"],
                input_rate_euler_excess=p["input_rate_euler_excess"],
                theorem2_premise=p["theorem2"],
                input_sup=p["input_sup"],
                input_box_bound=float(premises.input_box[i]),
                box_excess=p["box_excess"],
                box_excess_at=p["box_excess_at"],
                box_premise=p["box"],
            )
        )
    obj = result.objective_errors()
    # An engine's own measures (wire counts, ranks) as it reported them, validated.
    engine = from_plain(tr.engine if tr.engine is not None else {"name": "local"}, EngineInfo)
    return RunSummary(
        scenario=sc.name,
        scheme=system.structure.scheme,
        controller_feed="true states (centralised)" if result.centralised else "observers",
        method=sc.simulation.method,
        dt=sc.simulation.dt,
        T=sc.simulation.T,
        steps=int(tr.steps),
        wall_time=float(tr.wall_time),
        tolerance=tol,
        objective=sc.controller.type,
        objective_error_initial=float(obj[0]),
        objective_error_final=float(obj[-1]),
        objective_converged_at=number(converged_at(t, obj[:, None], tol)[0]),
        objective_verdict=objective_verdict(
            result, input_rate_premises=[a.theorem2_premise for a in agents]
        ),
        premises=premises.summary(judged),
        warnings=tuple(system.warnings),
        modelled=None if modelled is None else from_plain(modelled, Modelled),
        khop_version=__version__,
        agents=tuple(agents),
        complete=bool(tr.complete),
        steps_total=int(tr.steps_total if tr.steps_total is not None else tr.steps),
        recorded_agents=int(system.network.n if tr.agents is None else len(tr.agents)),
        T_scenario=UNSET if T_scenario is None else T_scenario,
        engine=engine,
    )


def _premises(result) -> JudgedPremises:
    """The run's measured premises judged against the design's bounds."""
    system = result.system
    sim = system.scenario.simulation
    excess = (
        euler_rate_excess(system.controller, system.structure, system.design.theta,
                          system.team.dim)
        if sim.method == "euler"
        else None
    )  # fmt: skip
    box = premise_box(system)
    return JudgedPremises(
        measures=result.trajectory.premises,
        design=system.design,
        labels=tuple(label(v) for v in system.structure.network.labels),
        box=box,
        input_box=input_box_bound(system.controller, box),
        euler_excess=excess,
        dt=sim.dt,
        tolerance=sim.tolerance,
    )


def _combined_time_bound(system, t, ex, tu, zu) -> np.ndarray:
    """The Lemma's ``T_xu,l = t_s + lmax(M_l) lmax(G) / (theta_l lmin(M_l) lmin(G)) ||x~_l(t_s)||``.

    The Lemma needs ``u~_l = 0`` from ``T_u,l`` on (Theorem 2); a discrete run
    need not reach it (Euler's floor), so ``t_s`` is the first recorded sample
    at or after both Theorem 2's ``T_u,l`` and the time ``zu`` after which the
    run's ``||u~_l||`` stays at zero (to round-off).  From ``t_s`` Theorem 1
    holds with ``phi_l`` at ``u~_l = 0``, from the error measured there (an
    a-posteriori bound).  NaN where ``T_u,l`` is not finite, the input error
    never reaches zero, or ``t_s`` lies past the last sample; shape (n,).
    """
    d = system.design
    g = np.linalg.eigvalsh(d.G)
    out = np.full(len(tu), np.nan)
    start = np.where(np.isfinite(tu) & ~np.isnan(zu), np.fmax(tu, zu), np.inf)
    at = np.searchsorted(t, start, side="left")
    ok = np.isfinite(start) & (at < len(t)) & (d.block_size > 0) & (d.theta > 0)
    rows = at[ok]
    idx = np.flatnonzero(ok)
    phi0 = d.theta[idx] * d.eig_min[idx] * g[0]
    out[idx] = t[rows] + d.eig_max[idx] * g[-1] / phi0 * ex[rows, idx]
    return out


def _why_no_txu(tu: float, zu: float, final: float) -> str:
    """Why the Lemma's ``T_u + T_x`` cannot be judged (:func:`_combined_time_bound` is NaN)."""
    if not np.isfinite(tu):
        return "Theorem 2 gives no finite T_u,l to start the Lemma's T_u + T_x from"
    if math.isnan(zu):
        return (
            f"the Lemma's T_u + T_x needs u~_l = 0 from T_u,l = {tu:.4g} s on, which this "
            f"run never reaches (||u~_l(T)|| = {final:.3g})"
        )
    return (
        f"the Lemma's T_u + T_x starts once u~_l = 0 (t = {max(tu, zu):.4g} s), past the "
        "run's last sample"
    )


def _no_guarantee(verdict, measured: float, bound: float, breach: str):
    """A bound whose premise broke: *open*, saying what happened and why it is no guarantee."""
    if verdict[0] is None:  # no finite bound: nothing to judge, the premise aside
        return verdict
    if math.isnan(measured):  # why it did not converge (Euler's floor, T), as judged
        happened = verdict[1]
    elif measured <= bound:
        happened = f"converged at {measured:g} s, before the bound {bound:.4g} s"
    else:
        happened = f"converged at {measured:g} s, after the bound {bound:.4g} s"
    return "open", f"{happened}; but the bound is not a guarantee here: {breach}"


def _outside(verdict: tuple, bound: float) -> tuple[str | None, str | None]:
    """A time bound's verdict on a run the theorems do not cover (a channel, a disturbance):
    open, saying why; None where there was no bound to judge."""
    if verdict[0] is None:
        return verdict
    return "open", (
        f"this run models [communication] or a disturbance, outside the theorems' "
        f"assumptions (a perfect channel, exact plants): the bound {bound:.4g} s is no "
        "guarantee here"
    )
