"""What a run records of each sample, and the NetCDF file it streams to as it goes.

Every recorded sample keeps the *measures* of all agents: each agent's state
and input estimation-error norms (:func:`khop.network.norms.error_norms`), the
objective error and the largest state and input magnitudes, ``2 n + 4``
numbers.  The full arrays (``x_l, u_l`` and every estimate of ``l``) are
kept for every agent when the whole results file fits in ``[output]
max_bytes``, otherwise for the agents that :func:`plan_recording` picks: the
named ones, then as many others as fit (:class:`khop.results.trajectory.RecordingPlan`).

A :class:`SampleRecorder` is the :class:`khop.results.trajectory.Recorder` that does
this.  Without a path it keeps the samples in memory; with one it writes
them to a NetCDF-4 file with an unlimited ``time`` dimension, one chunk of
samples at a time (about :data:`CHUNK_BYTES` of them), so that memory stays
flat however long the run.  The file says ``complete = 0`` from the moment it
is created until :meth:`~SampleRecorder.close` marks it ``complete = 1``, so
a run stopped part-way leaves a valid file of the samples written so far,
marked as such.  :func:`dataset_layout` is the one description of the file's
variables, shared by the writer and by
:meth:`khop.results.result.SimulationResult.to_xarray`; what each means (the
CF attributes) is :mod:`khop.results.cf`'s.
Whatever it records, the file holds every agent's last recorded state
(``x_final``) and both graphs' edges: O(n + edges) values.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khop import __version__
from khop.errors import KhopInputError
from khop.network.norms import error_norms
from khop.results.cf import global_attrs
from khop.results.files import StoredArray, create_netcdf
from khop.results.summaries import largest
from khop.results.trajectory import (
    FLOAT_BYTES,
    RecordingPlan,
    Trajectory,
)
from khop.stepping.methods import kernel_choice

__all__ = [
    "CHUNK_BYTES",
    "MEASURES",
    "SampleRecorder",
    "dataset_layout",
    "final_state",
    "measure",
    "relocated",
]

#: About how many bytes of samples a streaming recorder holds before writing them.
CHUNK_BYTES = 64 * 2**20
#: The measures every sample records, (time, agent) or (time,).
MEASURES = ("state_error", "input_error", "objective_error", "state_scale", "input_scale")
_FULL = ("x", "u", "xhat", "uhat")


def measure(system, x, u, xhat, uhat, *, norms=None) -> dict[str, np.ndarray]:
    """The measures of samples, computed from their full arrays.

    Parameters
    ----------
    system : System
    x, u : ndarray, shape (s, n, N)
    xhat, uhat : ndarray, shape (s, n_pairs, N)
        Not read where ``norms`` is given.
    norms : (ndarray, ndarray) of shape (s, n), optional
        ``state_error`` and ``input_error`` as an engine measured them
        (MPI ranks, each over its own blocks: the same floats).

    Returns
    -------
    dict
        ``state_error``, ``input_error`` shape (s, n); ``objective_error``,
        ``state_scale`` (``max |x|``), ``input_scale`` (``max |u|``) shape (s,).

    Raises
    ------
    KhopInputError
        If a norm leaves floating point (states near 1e300: their squares overflow).
    """
    st = system.structure
    kernel = kernel_choice(st.n_pairs)  # the Euler step's choice, by the pair count
    with np.errstate(over="raise", invalid="raise"):
        try:
            state_error, input_error = norms or (
                error_norms(st, x, xhat, kernel=kernel), error_norms(st, u, uhat, kernel=kernel)
            )
            return {
                "state_error": state_error,
                "input_error": input_error,
                "objective_error": system.controller.objective_error(x),
                "state_scale": np.abs(x).max(axis=(1, 2)),
                "input_scale": np.abs(u).max(axis=(1, 2)),
            }
        except FloatingPointError as exc:
            raise KhopInputError(
                f"{system.scenario.source}: the run's values are too large to measure ({exc} "
                "in its error norms); scale the scenario (x0, G, the gains) to moderate magnitudes"
            ) from None


@dataclass(frozen=True, slots=True, eq=False)
class Layout:
    """A results file's variables apart from the samples: see :func:`dataset_layout`."""

    dims: dict  # name -> size, besides the unlimited "time"
    coords: dict  # name -> (dims, values): the coordinates besides "time"
    # name -> (dims, values): per-agent design values, x_final (NaN: written as the
    # samples come) and the graphs' edges
    static: dict
    series: dict  # name -> dims after "time"
    attrs: dict


def dataset_layout(system, agents=None, pairs=None, *, centralised=False) -> Layout:
    """The variables of a run's results, for the file and for ``to_xarray`` alike.

    With every array recorded (``agents`` and ``pairs`` None) the layout is
    khop's since its first version: ``x, u (time, agent, component)``,
    ``xhat, uhat (time, pair, component)`` with coords ``estimator(pair)``,
    ``target(pair)``.  A team with inputs of another width than its
    states (``B_i`` of shape ``N x m``, ``m < N``) has ``u, uhat`` along
    ``input_component`` (``m``) instead, and a mixed team has each agent's
    ``group`` (its model's group name) as a coordinate along ``agent``.  With
    some agents recorded, ``x, u`` lie along
    ``recorded_agent`` (their labels) and ``xhat, uhat`` along
    ``recorded_pair`` (the pairs' indices), with ``estimator`` and
    ``target`` along it.  The measures are always over ``agent`` or ``time``.

    Whatever is recorded, ``x_final (agent, component)`` holds every agent's
    state at the last sample (NaN here: the recorder fills it), and
    ``comm_edge_source, comm_edge_target (comm_edge)`` and
    ``task_edge_source, task_edge_target (task_edge)`` (int64) the
    communication graph's and the controller's undirected edges as agent
    indices, source < target, sorted (:func:`_edges`).
    """
    st, d, sc = system.structure, system.design, system.scenario
    labels = _coord_labels(st.network.labels)
    team = system.team
    dim, input_dim = team.dim, team.input_dim
    coords = {"agent": (("agent",), labels), "component": (("component",), np.arange(dim))}
    inputs = "component"
    if input_dim != dim:
        inputs = "input_component"
        coords[inputs] = ((inputs,), np.arange(input_dim))
    if not team.is_homogeneous:  # each agent's group, by name, as a coordinate along agent
        coords["group"] = (("agent",), np.array(team.names, dtype=object)[team.group])
    if agents is None:
        along, pair_dim = "agent", "pair"
        coords["pair"] = (("pair",), np.arange(st.n_pairs))
        shown = np.arange(st.n_pairs)
    else:
        along, pair_dim = "recorded_agent", "recorded_pair"
        coords["recorded_agent"] = (("recorded_agent",), labels[agents])
        coords["recorded_pair"] = (("recorded_pair",), np.asarray(pairs, dtype=np.int64))
        shown = pairs
    coords["estimator"] = ((pair_dim,), labels[st.estimator[shown]])
    coords["target"] = ((pair_dim,), labels[st.target[shown]])
    dims = {name: len(values) for name, ((dim_name,), values) in coords.items() if name == dim_name}
    static = {
        name: (("agent",), getattr(d, name))
        for name in ("omega", "theta", "pi", "omega_min", "theta_min", "pi_min")
    }
    static["x_final"] = (("agent", "component"), np.full((st.network.n, dim), np.nan))
    for kind, edges in (("comm", st.network.edges), ("task", system.controller.task_edges)):
        ends = _edges(edges)
        dims[f"{kind}_edge"] = len(ends)
        static[f"{kind}_edge_source"] = ((f"{kind}_edge",), ends[:, 0])
        static[f"{kind}_edge_target"] = ((f"{kind}_edge",), ends[:, 1])
    series = {
        "x": (along, "component"),
        "u": (along, inputs),
        "xhat": (pair_dim, "component"),
        "uhat": (pair_dim, inputs),
        "state_error": ("agent",),
        "input_error": ("agent",),
        "objective_error": (),
        "state_scale": (),
        "input_scale": (),
    }
    attrs = {
        **global_attrs(__version__),
        "title": f"khop run of scenario {sc.name}",
        "scenario_name": sc.name,
        "scenario": sc.text,
        "scheme": st.scheme,
        "method": sc.simulation.method,
        "dt": sc.simulation.dt,
        "T": sc.simulation.T,
        "k": st.k,
        "tolerance": sc.simulation.tolerance,
        "objective": sc.controller.type,
        "controller_feed": "true states (centralised)" if centralised else "observers",
        "G": d.G.ravel(),
        "G_shape": np.array(d.G.shape),
        # The largest over agents (each agent's is in summary.json); NaN: nobody estimates.
        "input_bound": _or_nan(largest(d.input_bound)),
        "input_rate_bound": _or_nan(largest(d.input_rate_bound)),
        "euler_dt_max": d.euler_dt_max,
        "recorded_agents": st.network.n if agents is None else len(agents),
        "engine": "local",
        "khop_version": __version__,
    }
    return Layout(dims, coords, static, series, attrs)


def _edges(edges) -> np.ndarray:
    """Undirected edges as int64 index pairs, shape (m, 2): each ``i < j``, sorted.

    The network's and the controller's are kept so already: sorting again makes
    the file's order a promise, not a coincidence."""
    ends = np.sort(np.asarray(edges, dtype=np.int64).reshape(-1, 2), axis=1)
    return ends[np.lexsort((ends[:, 1], ends[:, 0]))]


def final_state(system, trajectory: Trajectory) -> tuple[np.ndarray, float]:
    """Every agent's state at a record's last sample and its time (s).

    Returns
    -------
    x_final : ndarray, shape (n, N)
        The recorder's; a record without it (``ArrayRecorder``'s: every
        array) its last ``x``; NaN before any sample.
    time : float
    """
    if not len(trajectory.t):
        return np.full((system.network.n, system.team.dim), np.nan), float("nan")
    x = trajectory.x_final if trajectory.x_final is not None else np.asarray(trajectory.x[-1])
    return x, float(trajectory.t[-1])


def _coord_labels(labels) -> np.ndarray:
    """Labels as a homogeneous array: ints stay ints, anything else becomes str."""
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in labels):
        return np.array(labels, dtype=np.int64)
    return np.array([str(v) for v in labels], dtype=object)


class SampleRecorder:
    """The :class:`~khop.results.trajectory.Recorder` of a planned run: measures, arrays, a file.

    Parameters
    ----------
    system : System
    plan : RecordingPlan
    path : path, optional
        Stream the samples to this NetCDF file (created now, ``complete = 0``);
        by default they stay in memory.
    centralised : bool
        Recorded in the file's attrs (``controller_feed``).
    chunk_bytes : int, optional
        About how many bytes of samples are held before they are written
        (default :data:`CHUNK_BYTES`).

    Examples
    --------
    An engine that makes its own samples feeds them the same way
    :func:`khop.engines.local.integrate` does::

        plan = plan_recording(system)
        rec = SampleRecorder(system, plan, "results.nc")
        for index, t in enumerate(plan.times):
            rec.record(index, t, x, u, xhat, uhat)   # full arrays of that sample
        trajectory = rec.close(steps, wall_time, complete=True)
    """

    def __init__(
        self,
        system,
        plan: RecordingPlan,
        path=None,
        *,
        centralised: bool = False,
        chunk_bytes: int | None = None,
    ):
        self.system, self.plan = system, plan
        self.path = None if path is None else Path(path)
        n, dim, width = system.network.n, system.team.dim, system.team.input_dim
        m = n if plan.full else len(plan.agents)
        p = system.structure.n_pairs if plan.full else len(plan.pairs)
        shapes = {"x": (m, dim), "u": (m, width), "xhat": (p, dim), "uhat": (p, width),
                  "state_error": (n,), "input_error": (n,), "objective_error": (),
                  "state_scale": (), "input_scale": ()}  # fmt: skip
        per_sample = sum(int(np.prod(s)) for s in shapes.values()) * FLOAT_BYTES + FLOAT_BYTES
        chunk_bytes = CHUNK_BYTES if chunk_bytes is None else chunk_bytes
        rows = plan.samples if path is None else chunk_bytes // per_sample
        self.chunk = int(min(plan.samples, max(1, rows)))
        self.shapes = shapes
        self.buffer = {name: np.empty((self.chunk, *shape)) for name, shape in shapes.items()}
        self.t = np.empty(self.chunk)
        # Every agent's x at the last sample counted in ``rows``, and its time: copied (the
        # caller reuses its arrays) into the spare, then swapped in with the count.
        self.last = (np.full((n, dim), np.nan), float("nan"))
        self._x_spare = np.empty((n, dim))
        self.rows = 0  # samples in the buffer
        self.measured = 0  # of those, how many have their measures (full plans measure late)
        self.written = 0  # samples already in the file
        self.closed = self.failed = False
        self.result: Trajectory | None = None
        self.engine_info: dict | None = None  # an engine's own measures, set before close
        self.premises = None  # a PremiseMeasures, set by the engine before close
        self._nc = None
        if self.path is not None:
            layout = dataset_layout(system, plan.agents, plan.pairs, centralised=centralised)
            layout.attrs.update(complete=0, steps=0, steps_total=plan.steps_total)
            self._nc = create_netcdf(self.path, layout, shapes, self.chunk)

    def next_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the next sample's recorded estimates go: ``(xhat, uhat)`` views of the
        buffer, shapes ``(p, N)`` and ``(p, m)``, the plan's pairs in its order.

        An engine that gathers the estimates (MPI rank 0) unpacks them there and
        hands the same views to :meth:`record`: no copy of its own.
        """
        i = self.rows
        return self.buffer["xhat"][i], self.buffer["uhat"][i]

    def record(self, index, t, x, u, xhat, uhat, norms=None) -> None:
        """Keep one sample (see :class:`khop.results.trajectory.Recorder`).

        With ``norms`` (``state_error``, ``input_error``, shape (n,) each, as
        the MPI ranks measure them over their blocks) ``xhat`` and ``uhat``
        hold the plan's pairs only, in its order (every pair for a full plan).
        """
        i, b, plan = self.rows, self.buffer, self.plan
        self.t[i] = t
        self._x_spare[...] = x
        if plan.full:
            b["x"][i], b["u"][i], b["xhat"][i], b["uhat"][i] = x, u, xhat, uhat
        else:
            b["x"][i], b["u"][i] = x[plan.agents], u[plan.agents]
            shown = (xhat, uhat) if norms is not None else (xhat[plan.pairs], uhat[plan.pairs])
            b["xhat"][i], b["uhat"][i] = shown
        if norms is not None or not plan.full:
            given = None if norms is None else (norms[0][None], norms[1][None])
            values = measure(self.system, x[None], u[None], xhat[None], uhat[None], norms=given)
            self._store(i, i + 1, values)
        # One statement, no call: a Ctrl-C lands before or after it, so x_final is never a
        # sample ahead of (or behind) the samples counted.
        self.rows, self.last, self._x_spare = i + 1, (self._x_spare, float(t)), self.last[0]
        if self.rows == self.chunk and self._nc is not None:
            self._flush()

    def _store(self, lo: int, hi: int, values: dict) -> None:
        for name in MEASURES:
            self.buffer[name][lo:hi] = values[name]
        self.measured = hi

    def _measure_pending(self) -> None:
        lo, hi, b = self.measured, self.rows, self.buffer
        if hi > lo:  # full plans: the buffer holds every array, measured in one batch
            try:
                values = measure(self.system, *(b[name][lo:hi] for name in _FULL))
            except KhopInputError:
                self.failed = True
                raise
            self._store(lo, hi, values)

    def _flush(self) -> None:
        self._measure_pending()
        lo, rows, nc = self.written, self.rows, self._nc
        # Every variable of these rows, then the time: a flush cut short is
        # written again whole by the next one, so rows never mix two samples.
        for name in self.shapes:
            nc[name][lo : lo + rows] = self.buffer[name][:rows]
        if rows:  # the last of these rows is the last recorded sample
            nc["x_final"][...] = self.last[0]
            nc["x_final"].setncattr("time", self.last[1])
        nc["time"][lo : lo + rows] = self.t[:rows]
        nc.sync()  # what is on disk is a readable file, even after a kill
        self.written, self.rows, self.measured = lo + rows, 0, 0

    def close(self, steps: int, wall_time: float, complete: bool) -> Trajectory:
        """Write what is left, mark the file complete or not, and return the record."""
        if self.closed:
            return self.result
        self.closed = True
        try:
            if not self.failed:
                if self._nc is not None:
                    self._flush()
                else:
                    self._measure_pending()
            if self._nc is not None:
                self._nc.setncatts(
                    {"steps": steps, "complete": int(complete), **self._engine_attrs()}
                )
        finally:
            if self._nc is not None:
                self._nc.close()
        self.result = self._trajectory(steps, wall_time, complete)
        if self._nc is not None:  # the record reads the file now: the buffer goes
            self.buffer = {}
        return self.result

    def _engine_attrs(self) -> dict:
        """``engine`` (its name) and ``engine_info`` (JSON) for the file, if an engine said."""
        if self.engine_info is None:
            return {}
        return {"engine": self.engine_info["name"], "engine_info": json.dumps(self.engine_info)}

    def _trajectory(self, steps: int, wall_time: float, complete: bool) -> Trajectory:
        plan = self.plan
        if self._nc is None:
            k = self.rows
            arrays = {name: self.buffer[name][:k] for name in self.shapes}
            t = self.t[:k]
        else:
            k = self.written
            arrays = {
                name: StoredArray(self.path, name, (k, *s)) for name, s in self.shapes.items()
            }
            t = StoredArray(self.path, "time", (k,))[...] if k else np.empty(0)
        return Trajectory(
            t=t,
            steps=steps,
            wall_time=wall_time,
            agents=plan.agents,
            pairs=plan.pairs,
            complete=complete,
            steps_total=plan.steps_total,
            source=self.path,
            engine=self.engine_info,
            premises=self.premises,
            x_final=self.last[0] if k else None,
            **arrays,
        )


def relocated(trajectory: Trajectory, path: Path) -> Trajectory:
    """A streamed trajectory reading from its file's new place (after a folder swap)."""
    arrays = {
        name: value.moved(path)
        for name in (*_FULL, *MEASURES)
        if isinstance(value := getattr(trajectory, name), StoredArray)
    }
    return dataclasses.replace(trajectory, source=Path(path), **arrays)


def _or_nan(value: float | None) -> float:
    """A NetCDF attribute holds NaN where JSON holds null."""
    return float("nan") if value is None else value
