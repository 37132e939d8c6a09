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
from types import SimpleNamespace

import msgspec
import numpy as np

from khop.control.stability import recommended_steps
from khop.errors import KhopInputError
from khop.network.norms import error_norms
from khop.results.contract_base import Distribution
from khop.results.files import row_dicts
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
    "floats",
    "label",
    "labels_of",
    "largest",
    "number",
    "numbers",
    "select_agents",
    "shared_floats",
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

    ``values``: array_like, shape (n,); returns a list of length n, equal
    floats (bit for bit) one object (:func:`floats`).
    """
    values = np.asarray(values, dtype=float)
    return floats(values, nulls=~np.isfinite(values))


#: Columns shorter than this are listed as they are (:func:`floats`).
_SHARED_MIN = 256


def floats(values, *, nulls=None) -> list:
    """``values.tolist()`` (None where ``nulls``, a mask, is true), each distinct float
    (bit for bit: 0.0 and -0.0 apart) one object where few are distinct.

    A run's column of 10^5 agents repeats values (a scenario's bound, sample
    times): a float object each, 24 bytes, is 2.4 MB a column.  Where the
    first values are mostly distinct, as measured errors are, the column is
    listed as it is.  ``values``: array_like, shape (n,).
    """
    values = np.asarray(values, dtype=float)
    out = None
    if values.ndim == 1 and values.size >= _SHARED_MIN:
        bits = np.ascontiguousarray(values).view(np.int64)
        if 4 * len(np.unique(bits[:_SHARED_MIN])) <= _SHARED_MIN:  # a quarter distinct, or less
            distinct, where = np.unique(bits, return_inverse=True)
            if 4 * len(distinct) <= len(bits):
                table = distinct.view(float).tolist()
                out = np.array(table, dtype=object)[where.reshape(-1)].tolist()
    if out is None:
        out = values.tolist()
    if nulls is not None:
        for i in np.flatnonzero(nulls).tolist():
            out[i] = None
    return out


def shared_floats(values, base, base_list: list) -> list:
    """``values`` listed (:func:`floats`; a list as it is), holding the objects of
    ``base_list`` (``base`` listed) where a value equals ``base``'s bit for bit.

    A run's largest error is often its first: one float for both.
    ``values``: an array or a list (None for null) of n; ``base``: an array of n.
    """
    listed = isinstance(values, list)
    arr = np.asarray(values, dtype=float)  # a list's None as NaN
    base = np.asarray(base, dtype=float)
    same = np.isfinite(base) & (
        np.ascontiguousarray(arr).view(np.int64) == np.ascontiguousarray(base).view(np.int64)
    )
    if not same.any():
        return values if listed else floats(arr)
    out = np.array(base_list, dtype=object)
    rest = np.flatnonzero(~same)
    picked = [values[i] for i in rest.tolist()] if listed else arr[rest].tolist()
    out[rest] = np.array(picked + [None], dtype=object)[:-1]  # a 1-D array of the objects
    return out.tolist()


#: Rows made into typed structs at a time (:func:`structs_of_columns`): msgspec reads
#: dicts, and one dict per row of 10^5 agents held at once came to some 200 MB.
STRUCT_CHUNK = 1024


def structs_of_columns(kind: type, columns: dict[str, list]) -> tuple:
    """One typed struct ``kind`` per index of ``columns`` (field name -> its value for
    every row, in order), validated: a value of the wrong type raises
    ``msgspec.ValidationError``, naming the row as of all of them.

    msgspec builds them from dicts in C (for 10^5 summary rows 0.2 s, where
    ``kind(**row)`` row by row takes 0.4 to 0.6 s), :data:`STRUCT_CHUNK` rows at a
    time, so that only that many dicts live at once.  The structs hold the
    columns' values themselves, not copies.
    """
    names = list(columns)
    if tuple(names) != kind.__struct_fields__:  # the rows' keys in the JSON's order
        raise ValueError(f"columns {names} are not {kind.__name__}'s fields in order")
    lengths = {len(values) for values in columns.values()}
    if len(lengths) > 1:
        raise ValueError(f"columns of different lengths {sorted(lengths)}")
    structs: list = []
    for start in range(0, lengths.pop() if lengths else 0, STRUCT_CHUNK):
        rows = row_dicts(columns, start, start + STRUCT_CHUNK)
        try:
            structs.extend(msgspec.convert(rows, list[kind]))
        except msgspec.ValidationError:
            del rows
            msgspec.convert(row_dicts(columns), tuple[kind, ...])  # the message of all rows
            raise
    return tuple(structs)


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


def design_report(target: Scenario | System, agents=None, *, rows=None) -> DesignReport:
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
        ex0 = _initial_norms(st, init.x, init.xhat)
        eu0 = _initial_norms(st, u0, init.uhat)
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
    shown = select_agents(system, agents) if rows is None else np.asarray(rows, dtype=np.intp)
    listed = {
        "label": labels_of([labels[i] for i in shown.tolist()]),
        "group": [team.names[g] for g in np.asarray(team.group)[shown].tolist()],
        "lipschitz": floats(np.asarray(lipschitz, dtype=float)[shown]),
        "input_gain": floats(np.asarray(input_gain, dtype=float)[shown]),
        "estimators": np.asarray(d.block_size)[shown].astype(int).tolist(),
    }
    for key, values in columns.items():
        if key != "estimators":
            picked = np.asarray(values, dtype=float)[shown]
            listed[key] = floats(picked) if key in always_finite else numbers(picked)
    rows = structs_of_columns(DesignAgent, listed)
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


#: Pairs whose errors :func:`_initial_norms` takes at a time.
NORM_PAIRS = 2**17


def _initial_norms(st, true: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """``error_norms(st, true[None], estimate[None])[0]``, shape (n,), whole targets' blocks
    of about :data:`NORM_PAIRS` pairs at a time.

    The same floats (each target's pairs summed in order from zero, as the
    whole does), without its ``n_pairs x N`` temporaries: some 70 MB for
    10^5 agents of 3 * 10^6 pairs, while a run's summary is held.
    """
    ptr = np.asarray(st.target_ptr)
    n = len(ptr) - 1
    out = np.empty(n)
    a = 0
    while a < n:
        b = min(max(int(np.searchsorted(ptr, ptr[a] + NORM_PAIRS, side="right")) - 1, a + 1), n)
        lo, hi = int(ptr[a]), int(ptr[b])
        block = SimpleNamespace(target=st.target[lo:hi] - a)
        out[a:b] = error_norms(block, true[None, a:b], estimate[None, lo:hi])[0]
        a = b
    return out
