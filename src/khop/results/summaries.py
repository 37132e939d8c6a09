"""The analyze and design reports, as their typed contracts.

A run's summary is :mod:`khop.results.run_summary`'s.

Each function returns a frozen struct of :mod:`khop.results.contracts`
(labels as stored, floats, ``None`` for NaN or infinity) that the CLI prints
as a table or JSON, that the report renders and that ``summary.json`` holds.
They read a built :class:`~khop.system.System`; given a
:class:`~khop.scenario.spec.Scenario` they build one.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

from khop.control.stability import recommended_steps
from khop.errors import KhopInputError
from khop.network.norms import error_norms
from khop.results.contract_base import Distribution
from khop.results.metrics import FLOOR_FACTOR
from khop.results.report_contracts import (
    AnalysisAgent,
    AnalysisAggregates,
    AnalysisReport,
    DesignAgent,
    DesignAggregates,
    DesignReport,
    RecommendedSteps,
)
from khop.scenario.spec import Scenario
from khop.system import System, build_system

__all__ = [
    "analyze_report",
    "design_report",
    "distribution",
    "label",
    "labels_of",
    "largest",
    "number",
    "numbers",
    "select_agents",
    "structs_of_columns",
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


def labels_of(values) -> list:
    """:func:`label` of each value (a sequence of length n) -> a list of length n."""
    if isinstance(values, np.ndarray) and values.dtype.kind in "iu":
        return values.tolist()  # numpy ints become Python ints: label's answer, at C speed
    # Python ints (the usual labels) are their own label: skip the call.
    return [v if type(v) is int else label(v) for v in values]


def numbers(values) -> list[float | None]:
    """:func:`number` of each value: floats for JSON, ``None`` for NaN or infinity.

    ``values``: array_like, shape (n,); returns a list of length n.
    """
    values = np.asarray(values, dtype=float)
    out = values.tolist()
    for i in np.flatnonzero(~np.isfinite(values)).tolist():
        out[i] = None
    return out


def structs_of_columns(kind: type, columns: dict[str, list]) -> tuple[list[dict], tuple]:
    """One row per index of ``columns`` (field name -> its value for every row, in order).

    Returns
    -------
    rows : list of dict
        The rows as plain builtins, each dict's keys in ``columns``' order: what
        ``to_dict()`` gives of them when the values are builtins (floats finite or None).
    structs : tuple of ``kind``
        The same rows as typed structs, validated (a value of the wrong type raises
        ``msgspec.ValidationError``).  msgspec builds them from the dicts in C: for
        10^5 summary rows 0.2 s, where ``kind(**row)`` row by row takes 0.4 to 0.6 s.
    """
    names = list(columns)
    if tuple(names) != kind.__struct_fields__:  # the rows' keys in the JSON's order
        raise ValueError(f"columns {names} are not {kind.__name__}'s fields in order")
    rows = [dict(zip(names, row, strict=True)) for row in zip(*columns.values(), strict=True)]
    return rows, msgspec.convert(rows, tuple[kind, ...])


def largest(values) -> float | None:
    """The largest finite value, None if none (nobody estimates anyone).

    ``values``: an array, or any iterable of numbers and Nones (a column of rows).
    """
    if not isinstance(values, np.ndarray):
        values = np.array([np.nan if v is None else v for v in values], dtype=float)
    finite = values[np.isfinite(values)]
    return float(finite.max()) if finite.size else None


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
        :class:`~khop.results.report_contracts.AnalysisAgent` per agent listed:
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
        :class:`~khop.results.report_contracts.DesignAgent` per agent listed (each
        gain beside its bound, ``Tx_bound``, ``Tu_bound``); ``aggregates``
        holds the distributions (min, median, max) over agents of ``|K_l|``,
        the gains, their bounds and the time bounds (docs/results.md).
    """
    system = _system(target)
    scenario = system.scenario
    d, st = system.design, system.structure
    init = system.initial_view()
    # Initial errors too large for floating point give no finite bound (null),
    # not warnings: the run itself refuses such a scenario.
    with np.errstate(over="ignore", invalid="ignore"):
        u0 = system.loop.input(init.x, init.xhat)
        ex0 = error_norms(st, init.x[None], init.xhat[None])[0]
        eu0 = error_norms(st, u0[None], init.uhat[None])[0]
        tx, tu = d.state_time_bound(ex0), d.input_time_bound(eu0)
    plant = system.plant_dt_max()
    recommended = recommended_steps(
        d, plant, scenario.simulation.tolerance, FLOOR_FACTOR, system.team.input_dim
    )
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
        "input_bound": d.input_bound,
        "input_rate_bound": d.input_rate_bound,
        "Tx_bound": tx,
        "Tu_bound": tu,
    }
    always_finite = {"omega", "theta", "pi"}
    team = system.team
    lipschitz = team.per_agent(lambda m: m.lipschitz)
    input_gain = team.per_agent(lambda m: m.input_gain)
    # Column by column over the agents listed: numpy picks them, one tolist() each.
    shown = select_agents(system, agents)
    listed = {
        "label": labels_of([labels[i] for i in shown.tolist()]),
        "group": [team.names[g] for g in np.asarray(team.group)[shown].tolist()],
        "lipschitz": np.asarray(lipschitz, dtype=float)[shown].tolist(),
        "input_gain": np.asarray(input_gain, dtype=float)[shown].tolist(),
        "estimators": np.asarray(d.block_size)[shown].astype(int).tolist(),
    }
    for key, values in columns.items():
        if key != "estimators":
            picked = np.asarray(values, dtype=float)[shown]
            listed[key] = picked.tolist() if key in always_finite else numbers(picked)
    _, rows = structs_of_columns(DesignAgent, listed)
    return DesignReport(
        scenario=scenario.name,
        scheme=st.scheme,
        n=int(st.network.n),
        G=tuple(tuple(row) for row in d.G.tolist()),
        G_condition=float(d.g_condition),
        lipschitz=float(np.max(lipschitz, initial=0.0)),
        input_bound=largest(d.input_bound),
        input_rate_bound=largest(d.input_rate_bound),
        input_bound_auto=scenario.observer.input_bound == "auto",
        input_rate_bound_auto=scenario.observer.input_rate_bound == "auto",
        euler_dt_max=number(d.euler_dt_max),
        plant_dt_max=number(plant),
        recommended_dt=RecommendedSteps(**recommended),
        dt=scenario.simulation.dt,
        method=scenario.simulation.method,
        warnings=tuple(system.warnings),
        aggregates=DesignAggregates(
            **{
                key: distribution(values)
                for key, values in columns.items()
                if key not in ("input_bound", "input_rate_bound")
            }
        ),
        agents=tuple(rows),
    )
