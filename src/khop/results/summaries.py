"""The analyze and design reports and a run's summary, as their typed contracts.

Each function returns a frozen struct of :mod:`khop.results.contracts`
(labels as stored, floats, ``None`` for NaN or infinity) that the CLI prints
as a table or JSON, that the report renders and that ``summary.json`` holds.
They read a built :class:`~khop.system.System`; given a
:class:`~khop.scenario.spec.Scenario` they build one.
"""

from __future__ import annotations

import math

import numpy as np
from msgspec import UNSET

from khop import __version__
from khop.control.stability import recommended_steps
from khop.errors import KhopInputError
from khop.network.pairs import error_norms
from khop.results.contract_base import Distribution, from_plain
from khop.results.contracts import (
    AgentSummary,
    AnalysisAgent,
    AnalysisAggregates,
    AnalysisReport,
    DesignAgent,
    DesignAggregates,
    DesignReport,
    EngineInfo,
    Modelled,
    RecommendedSteps,
    RunSummary,
)
from khop.results.metrics import (
    EXACT_RTOL,
    FLOOR_FACTOR,
    converged_at,
    euler_floor,
    reached_at,
    time_verdict,
)
from khop.scenario.spec import Scenario
from khop.stepping.perturbed import perturbation
from khop.system import System, build_system

__all__ = [
    "analyze_report",
    "design_report",
    "distribution",
    "run_summary",
    "select_agents",
]


def label(v):
    """A label as JSON/NetCDF can store it (numpy ints to int)."""
    return int(v) if isinstance(v, (int, np.integer)) and not isinstance(v, bool) else v


def number(v) -> float | None:
    """A float for JSON, ``None`` for None, NaN or infinity."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _system(target: Scenario | System) -> System:
    return target if isinstance(target, System) else build_system(target)


def select_agents(system: System, wanted) -> np.ndarray:
    """Indices of the agents named in ``wanted`` (labels, or their text as typed), in order.

    ``None`` selects every agent.

    Raises
    ------
    KhopInputError
        For a label that names no agent.
    """
    n = system.structure.network.n
    if wanted is None:
        return np.arange(n)
    by_text = {str(lab): i for i, lab in enumerate(system.structure.network.labels)}
    picked = []
    for name in wanted:
        if str(name) not in by_text:
            raise KhopInputError(
                f"--agents: no agent is labelled {str(name)!r} (labels such as "
                f"{', '.join(list(by_text)[:5])})"
            )
        picked.append(by_text[str(name)])
    return np.asarray(picked, dtype=np.intp)


def distribution(values) -> Distribution:
    """Min, median and max of the finite values (all ``None`` when there are none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return Distribution(min=None, median=None, max=None)
    return Distribution(min=float(v.min()), median=float(np.median(v)), max=float(v.max()))


def analyze_report(target: Scenario | System, agents=None) -> AnalysisReport:
    """The k-hop structure: neighbourhoods, pairs and the spectrum of each ``M_l``.

    Parameters
    ----------
    target : Scenario or System
    agents : sequence of labels, optional
        The agents of the per-agent list (default: all of them).

    Returns
    -------
    AnalysisReport
        ``n, k, scheme, edges, pairs, aggregates`` and one
        :class:`~khop.results.contracts.AnalysisAgent` per agent listed:
        ``khop`` lists the agents that ``label`` estimates, ``estimated_by``
        those that estimate it, and the eigenvalues are those of ``M_label``
        (null when nobody does).  ``aggregates`` holds the distributions
        (min, median, max) over agents of the degree, ``|K_i|`` (targets
        estimated), ``|K_l|`` (estimators of each target) and the extreme
        eigenvalues of ``M_l`` (docs/results.md).
    """
    system = _system(target)
    st = system.structure
    net = st.network
    labels = [label(v) for v in net.labels]
    # Pairs are grouped by target; a stable sort by estimator groups them by
    # estimator with targets ascending: each agent's K_i without a search per agent.
    by_estimator = np.argsort(st.estimator, kind="stable")
    estimator_ptr = np.searchsorted(st.estimator[by_estimator], np.arange(net.n + 1))
    adj = net.adjacency
    rows = []
    for i in select_agents(system, agents).tolist():
        rows.append(
            AnalysisAgent(
                label=labels[i],
                neighbors=tuple(labels[j] for j in net.neighbors(i)),
                khop=tuple(
                    labels[j]
                    for j in st.target[by_estimator[estimator_ptr[i] : estimator_ptr[i + 1]]]
                ),
                estimated_by=tuple(labels[j] for j in st.estimator[st.block(i)]),
                M_eigmin=number(st.eig_min[i]),
                M_eigmax=number(st.eig_max[i]),
            )
        )
    return AnalysisReport(
        scenario=system.scenario.name,
        n=int(net.n),
        k=int(st.k),
        scheme=st.scheme,
        edges=len(net.edges),
        pairs=int(st.n_pairs),
        aggregates=AnalysisAggregates(
            degree=distribution(np.diff(adj.indptr)),
            targets_per_agent=distribution(np.diff(estimator_ptr)),
            estimators_per_target=distribution(st.block_sizes()),
            M_eigmin=distribution(st.eig_min),
            M_eigmax=distribution(st.eig_max),
        ),
        agents=tuple(rows),
    )


def design_report(target: Scenario | System, agents=None) -> DesignReport:
    """The observer design: ``G``, each gain beside its bound, time bounds, step bound.

    Time bounds use the scenario's initial conditions (``x0`` and the
    estimates' starting values, and the controller's initial input).

    Parameters
    ----------
    target : Scenario or System
    agents : sequence of labels, optional
        The agents of the per-agent list (default: all of them).

    Returns
    -------
    DesignReport
        ``G, G_condition, euler_dt_max, plant_dt_max, recommended_dt
        (euler, implicit), dt, aggregates`` and one
        :class:`~khop.results.contracts.DesignAgent` per agent listed (each
        gain beside its bound, ``Tx_bound``, ``Tu_bound``); ``aggregates``
        holds the distributions (min, median, max) over agents of ``|K_l|``,
        the gains, their bounds and the time bounds (docs/results.md).
    """
    system = _system(target)
    scenario = system.scenario
    d, st = system.design, system.structure
    init = system.initial_state()
    # Initial errors too large for floating point give no finite bound (null),
    # not warnings: the run itself refuses such a scenario.
    with np.errstate(over="ignore", invalid="ignore"):
        u0 = system.loop.input(init.x, init.xhat)
        ex0 = error_norms(st, init.x[None], init.xhat[None])[0]
        eu0 = error_norms(st, u0[None], init.uhat[None])[0]
        tx, tu = d.state_time_bound(ex0), d.input_time_bound(eu0)
    plant = system.plant_dt_max()
    recommended = recommended_steps(d, plant, scenario.simulation.tolerance, FLOOR_FACTOR)
    labels = st.network.labels
    columns = {
        "estimators": d.block_size,
        "M_eigmin": d.eig_min,
        "M_eigmax": d.eig_max,
        "omega": d.omega,
        "omega_min": d.omega_min,
        "theta": d.theta,
        "theta_min": d.theta_min,
        "pi": d.pi,
        "pi_min": d.pi_min,
        "phi": d.phi,
        "psi": d.psi,
        "Tx_bound": tx,
        "Tu_bound": tu,
    }
    always_finite = {"omega", "theta", "pi"}
    rows = []
    for i in select_agents(system, agents).tolist():
        row = {
            key: float(values[i]) if key in always_finite else number(values[i])
            for key, values in columns.items()
            if key != "estimators"
        }
        rows.append(DesignAgent(label=label(labels[i]), estimators=int(d.block_size[i]), **row))
    return DesignReport(
        scenario=scenario.name,
        scheme=st.scheme,
        n=int(st.network.n),
        G=tuple(tuple(row) for row in d.G.tolist()),
        G_condition=float(d.g_condition),
        lipschitz=float(d.lipschitz),
        input_bound=float(d.input_bound),
        input_rate_bound=float(d.input_rate_bound),
        euler_dt_max=number(d.euler_dt_max),
        plant_dt_max=number(plant),
        recommended_dt=RecommendedSteps(**recommended),
        dt=scenario.simulation.dt,
        method=scenario.simulation.method,
        warnings=tuple(system.warnings),
        aggregates=DesignAggregates(
            **{key: distribution(values) for key, values in columns.items()}
        ),
        agents=tuple(rows),
    )


def run_summary(result, *, T_scenario: float | None = None) -> RunSummary:
    """Measured convergence per agent beside Theorem 1 and 2's bounds (``summary.json``).

    Parameters
    ----------
    result : SimulationResult
        The run, its scenario's ``T`` the horizon the verdicts judge.
    T_scenario : float, optional
        The planned ``T`` of an incomplete run (written as ``T_scenario``).

    See :meth:`khop.results.result.SimulationResult.summary` and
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
    T, dt, dim, euler = sc.simulation.T, sc.simulation.dt, system.model.dim, sc.simulation.method
    interval = sc.simulation.record_every * dt  # how finely a convergence time is known
    modelled = perturbation(system.loop)
    agents = []
    for i in range(len(labels)):
        size = int(d.block_size[i])
        floors = (
            (euler_floor(d.theta[i], dt, size, dim), euler_floor(d.pi[i], dt, size, dim))
            if euler == "euler"
            else (None, None)
        )
        state = time_verdict(
            cx[i], tx[i], T, floor=floors[0], tolerance=tol, gain="θ", resolution=interval
        )
        inputs = time_verdict(
            cu[i], tu[i], T, floor=floors[1], tolerance=tol, gain="π", resolution=interval
        )
        exact = (
            time_verdict(zx[i], tx[i], T, resolution=interval)[0],
            time_verdict(zu[i], tu[i], T, resolution=interval)[0],
        )
        if modelled is not None:  # the theorems say nothing of this run
            state, inputs, exact = _outside(state, tx[i]), _outside(inputs, tu[i]), (None, None)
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
                state_floor_estimate=floors[0],
                state_reached_at=number(rx[i]),
                state_stays_below=bool(rx[i] == cx[i]),
                state_exact_at=number(zx[i]),
                state_exact_verdict=exact[0],
                input_error_initial=float(eu[0, i]),
                input_error_max=float(eu[:, i].max()),
                input_error_final=float(eu[-1, i]),
                input_converged_at=number(cu[i]),
                Tu_bound=number(tu[i]),
                input_verdict=inputs[0],
                input_verdict_reason=inputs[1],
                input_floor_estimate=floors[1],
                input_reached_at=number(ru[i]),
                input_stays_below=bool(ru[i] == cu[i]),
                input_exact_at=number(zu[i]),
                input_exact_verdict=exact[1],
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
