"""A run's ``summary.json``: measured convergence beside Theorems 1 and 2, with their premises.

:func:`run_summary` judges each agent's measured convergence times against
the theorems' bounds (:func:`khop.results.metrics.time_verdicts`) and each
bound's premise as the run measured it at every step
(:mod:`khop.results.premises`, :mod:`khop.results.premise_verdicts`): a
bound whose premise broke is never *holds*, and where only Theorem 1's broke
the state is judged against the Lemma's ``T_u + T_x``.  It adds the
objective's verdict (:func:`khop.results.objective.objective_verdict`).

The work is column by column over every agent (numpy for the numbers and
the cases, Python only to word the reasons and make the rows), so that a
run of 10^5 agents is summarised in a second or two; :func:`summary_and_rows`
also gives the rows' values as the JSON holds them, as columns, which the
writer takes instead of converting the summary back
(:meth:`khop.results.result.SimulationResult.save`): no dict per agent is
made for the file, and the typed rows hold the columns' objects.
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
    reached_at,
    time_verdict_cases,
    time_verdicts,
    verdicts_of_cases,
)
from khop.results.objective import objective_verdict
from khop.results.premise_verdicts import JudgedPremises
from khop.results.premises import premise_box
from khop.results.summaries import (
    floats,
    labels_of,
    number,
    numbers,
    shared_floats,
    structs_of_columns,
)
from khop.stepping.perturbed import perturbation

__all__ = ["run_summary", "summary_and_rows"]

#: The rows' float fields that cannot be null: a NaN there is a bug upstream, which
#: ``to_dict()`` refuses.
_FINITE_FIELDS = (
    "state_error_initial", "state_error_max", "state_error_final", "input_error_initial",
    "input_error_max", "input_error_final", "input_box_bound",
)  # fmt: skip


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
    return summary_and_rows(result, T_scenario=T_scenario)[0]


def summary_and_rows(
    result, *, T_scenario: float | None = None
) -> tuple[RunSummary, dict[str, list] | None]:
    """:func:`run_summary`, and its ``agents`` as the JSON holds them, as columns.

    Returns
    -------
    summary : RunSummary
    columns : dict of list, or None
        AgentSummary's fields in order, each -> its value for every agent (length
        n): the values of ``summary.to_dict()["agents"]``, whose rows are
        :func:`khop.results.files.row_dicts` of them, made beside the typed rows
        rather than from them (every float finite or None, as the JSON has it);
        None where a field that cannot be null holds a NaN or infinity, for
        ``to_dict()`` to refuse.  The typed rows hold the same objects: the
        columns cost a pointer per value, and no dict per row is made for them.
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
    labels = labels_of(system.structure.network.labels)
    T, dt, method = sc.simulation.T, sc.simulation.dt, sc.simulation.method
    dim, input_dim = system.team.dim, system.team.input_dim
    interval = sc.simulation.record_every * dt  # how finely a convergence time is known
    modelled = perturbation(system.loop)
    premises = _premises(result, labels)
    premise = premises.columns()
    txu = _combined_time_bound(system, t, ex, tu, zu)
    size = np.asarray(d.block_size).astype(int)
    if method == "euler":
        # Euler's floors (khop.results.metrics.euler_floor, theta dt sqrt(|K_l| N) in its
        # order of operations), and the step that keeps them under the tolerance.
        floor_x = d.theta * dt * np.sqrt(size * dim)
        floor_u = d.pi * dt * np.sqrt(size * input_dim)
        euler_dt = recommended_steps(d, system.plant_dt_max(), tol, FLOOR_FACTOR, input_dim)[
            "euler"
        ]
    else:
        floor_x = floor_u = euler_dt = None
    theorem1 = np.asarray(premise["theorem1"], dtype=object)
    theorem2 = np.asarray(premise["theorem2"], dtype=object)
    # The state is judged against Theorem 1's T_x unless its premise is broken;
    # then against the Lemma's T_u + T_x where Theorem 2's premise is met.
    broken1, broken2 = theorem1 == "broken", theorem2 == "broken"
    combined = broken1 & (theorem2 == "met")
    bound_x = np.where(combined, txu, tx)
    state, state_why = time_verdicts(cx, bound_x, T, floor=floor_x, tolerance=tol, gain="θ",
                                     resolution=interval, euler_dt=euler_dt)  # fmt: skip
    inputs, inputs_why = time_verdicts(cu, tu, T, floor=floor_u, tolerance=tol, gain="π",
                                       resolution=interval, euler_dt=euler_dt)  # fmt: skip
    zero_x = verdicts_of_cases(time_verdict_cases(zx, bound_x, T, resolution=interval))
    zero_u = verdicts_of_cases(time_verdict_cases(zu, tu, T, resolution=interval))
    zero_x, zero_u = _judge_breaches(
        premises, broken1, broken2, combined, txu, (state, state_why, zero_x),
        (inputs, inputs_why, zero_u), cx, bound_x, cu, tu, zu, eu[-1], modelled is not None,
    )  # fmt: skip
    # Agents' equal reasons (the same words and numbers) held once, not once per agent.
    state_why, inputs_why = _shared(state_why), _shared(inputs_why)
    no_floors = [None] * len(labels)
    # Floats as the JSON holds them, an equal one (bit for bit) of an agent's row one
    # object: its largest error is often its first.
    state0, input0 = floats(ex[0]), floats(eu[0])
    # In AgentSummary's field order: the rows' keys are the JSON's.
    columns = {
        "label": labels,
        "estimators": size.tolist(),
        "state_error_initial": state0,
        "state_error_max": shared_floats(ex.max(axis=0), ex[0], state0),
        "state_error_final": shared_floats(ex[-1], ex[0], state0),
        "state_converged_at": numbers(cx),
        "Tx_bound": numbers(tx),
        "state_verdict": state,
        "state_verdict_reason": state_why,
        "state_bound": np.array([None, "Tx", "Txu"], dtype=object)[
            np.where(combined, 2, np.isfinite(tx).astype(int))
        ].tolist(),
        "Txu_bound": numbers(np.where(combined, txu, np.nan)),
        "state_euler_floor": no_floors if floor_x is None else numbers(floor_x),
        "state_first_below_at": numbers(rx),
        "state_rose_again": (~np.isnan(rx) & (rx != cx)).tolist(),
        "state_zero_at": numbers(zx),
        "state_zero_verdict": zero_x,
        "state_error_sup": shared_floats(premise["state_error_sup"], ex[0], state0),
        "input_error_initial": input0,
        "input_error_max": shared_floats(eu.max(axis=0), eu[0], input0),
        "input_error_final": shared_floats(eu[-1], eu[0], input0),
        "input_converged_at": numbers(cu),
        "Tu_bound": numbers(tu),
        "input_verdict": inputs,
        "input_verdict_reason": inputs_why,
        "input_euler_floor": no_floors if floor_u is None else numbers(floor_u),
        "input_first_below_at": numbers(ru),
        "input_rose_again": (~np.isnan(ru) & (ru != cu)).tolist(),
        "input_zero_at": numbers(zu),
        "input_zero_verdict": zero_u,
        "input_bound": numbers(d.input_bound),
        "input_error_sup": shared_floats(premise["input_error_sup"], eu[0], input0),
        "input_error_sup_at": premise["input_error_sup_at"],
        "theorem1_premise": premise["theorem1"],
        "input_rate_bound": numbers(d.input_rate_bound),
        "input_rate_sup": premise["input_rate_sup"],
        "input_rate_sup_at": premise["input_rate_sup_at"],
        "input_rate_euler_excess": premise["input_rate_euler_excess"],
        "theorem2_premise": premise["theorem2"],
        "input_sup": premise["input_sup"],
        "input_box_bound": floats(premises.input_box),
        "box_excess": premise["box_excess"],
        "box_excess_at": premise["box_excess_at"],
        "box_premise": premise["box"],
    }
    agents = structs_of_columns(AgentSummary, columns)
    obj = result.objective_errors()
    # An engine's own measures (wire counts, ranks) as it reported them, validated.
    local = {"name": "local"}
    if system.setup_seconds:  # a system built here, by build_system: its set-up's wall time
        local["setup_s"] = float(sum(seconds for _, seconds in system.setup_seconds))
    engine = from_plain(tr.engine if tr.engine is not None else local, EngineInfo)
    summary = RunSummary(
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
        objective_verdict=objective_verdict(result, input_rate_premises=premise["theorem2"]),
        premises=premises.summary(premise),
        warnings=tuple(system.warnings),
        modelled=None if modelled is None else from_plain(modelled, Modelled),
        khop_version=__version__,
        agents=agents,
        complete=bool(tr.complete),
        steps_total=int(tr.steps_total if tr.steps_total is not None else tr.steps),
        recorded_agents=int(system.network.n if tr.agents is None else len(tr.agents)),
        T_scenario=UNSET if T_scenario is None else T_scenario,
        engine=engine,
    )
    # Every other float of a row went through numbers(): finite or None, as the JSON has it.
    clean = all(np.isfinite(np.asarray(columns[f], dtype=float)).all() for f in _FINITE_FIELDS)
    return summary, columns if clean else None


def _premises(result, labels: list) -> JudgedPremises:
    """The run's measured premises judged against the design's bounds (``labels``: as stored)."""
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
        labels=tuple(labels),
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


def _judge_breaches(premises, broken1, broken2, combined, txu, state, inputs,
                    cx, bound_x, cu, tu, zu, final_u, outside: bool):  # fmt: skip
    """A broken premise: the bound is no guarantee; a modelled run: none is.

    ``state``, ``inputs``: each ``(verdicts, reasons, zero_verdicts)``, the
    verdicts and reasons changed in place.  Python only here, to word the
    reasons; its lists of every agent's floats go when it returns.  Returns
    the zero verdicts of the state and the input.
    """
    (verdict_x, why_x, zero_x), (verdict_u, why_u, zero_u) = state, inputs
    cx_list, bound_x_list, cu_list, tu_list = (v.tolist() for v in (cx, bound_x, cu, tu))
    rows1 = np.flatnonzero(broken1)
    combined_list, no_txu = combined.tolist(), (combined & np.isnan(txu)).tolist()
    zu_list, final_list = zu.tolist(), final_u.tolist()
    for i, breach in zip(rows1.tolist(), premises.breach_texts(rows1, "theorem1"), strict=True):
        if no_txu[i]:
            why = _why_no_txu(tu_list[i], zu_list[i], final_list[i])
            verdict_x[i], why_x[i], zero_x[i] = "open", f"{breach}; {why}", None
        elif not combined_list[i]:
            verdict_x[i], why_x[i] = _no_guarantee(
                verdict_x[i], why_x[i], cx_list[i], bound_x_list[i], breach
            )
            zero_x[i] = None if zero_x[i] is None else "open"
    rows2 = np.flatnonzero(broken2)
    for i, breach in zip(rows2.tolist(), premises.breach_texts(rows2, "theorem2"), strict=True):
        verdict_u[i], why_u[i] = _no_guarantee(
            verdict_u[i], why_u[i], cu_list[i], tu_list[i], breach
        )
        zero_u[i] = None if zero_u[i] is None else "open"
    if outside:  # the theorems say nothing of this run
        _outside(verdict_x, why_x, bound_x_list)
        _outside(verdict_u, why_u, tu_list)
        zero_x = zero_u = [None] * len(verdict_x)
    return zero_x, zero_u


def _shared(texts: list) -> list:
    """``texts`` with each distinct text held once (equal strings: one object)."""
    seen: dict = {}
    return [seen.setdefault(text, text) for text in texts]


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


def _no_guarantee(verdict, reason, measured: float, bound: float, breach: str):
    """A bound whose premise broke: *open*, saying what happened and why it is no guarantee.

    ``verdict, reason``: what :func:`~khop.results.metrics.time_verdict` said; returns the pair.
    """
    if verdict is None:  # no finite bound: nothing to judge, the premise aside
        return verdict, reason
    if math.isnan(measured):  # why it did not converge (Euler's floor, T), as judged
        happened = reason
    elif measured <= bound:
        happened = f"converged at {measured:g} s, before the bound {bound:.4g} s"
    else:
        happened = f"converged at {measured:g} s, after the bound {bound:.4g} s"
    return "open", f"{happened}; but the bound is not a guarantee here: {breach}"


def _outside(verdicts: list, reasons: list, bounds: list) -> None:
    """Each time bound's verdict on a run the theorems do not cover (a channel, a
    disturbance), in place: open, saying why; None where there was no bound to judge."""
    for i, (verdict, bound) in enumerate(zip(verdicts, bounds, strict=True)):
        if verdict is not None:
            verdicts[i] = "open"
            reasons[i] = (
                f"this run models [communication] or a disturbance, outside the theorems' "
                f"assumptions (a perfect channel, exact plants): the bound {bound:.4g} s is no "
                "guarantee here"
            )
