"""What a run records: the plan, the recorder protocol, the record, the run's length.

* :func:`plan_recording` chooses, before a run starts, what it records
  under ``[output]``: every sample keeps the *measures* of all agents
  (``2 n + 4`` numbers); the full arrays (``x_l, u_l`` and every estimate of
  ``l``) are kept for every agent when the whole results file fits in
  ``max_bytes``, otherwise for the named agents, then as many others as fit.
  :func:`check_recording` refuses a run that would not fit in the machine's
  memory, before anything is allocated; :func:`check_run` adds the step bounds.
* Every engine hands its recorded samples to a :class:`Recorder` with the same
  two calls, ``record`` and ``close``: by default an :class:`ArrayRecorder`
  keeps every array in memory and returns a :class:`Trajectory`;
  :class:`khop.results.recording.SampleRecorder` follows the plan, in memory
  or streamed to a NetCDF file.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from khop.errors import KhopInputError
from khop.network.norms import error_norms
from khop.stepping.budget import (
    FLOAT_BYTES,
    agent_record_bytes,
    agent_sample_bytes,
    available_memory,
    check_memory,
    file_values_budget,
    measures_bytes,
    measures_sample_bytes,
    recorded_bytes,
    recorded_steps,
    run_length,
    run_memory,
)
from khop.stepping.methods import kernel_choice

__all__ = [
    "FLOAT_BYTES",
    "PRIORITY_AGENTS",
    "RecordingPlan",
    "available_memory",
    "check_recording",
    "check_run",
    "plan_recording",
    "ArrayRecorder",
    "Recorder",
    "Trajectory",
    "agent_record_bytes",
    "agent_sample_bytes",
    "measures_sample_bytes",
    "recorded_steps",
    "run_length",
    "step_times",
]


def step_times(steps: np.ndarray, dt: float) -> np.ndarray:
    """Times ``k dt`` of steps ``k``, rounded to the step's precision.

    ``41 * 0.01`` is ``0.41000000000000003`` in floating point; six digits
    below the step's own keep every time exact as written (``0.41``).
    """
    decimals = max(0, int(np.ceil(-np.log10(dt)))) + 6
    return np.round(np.asarray(steps, dtype=float) * dt, decimals)


@dataclass(frozen=True, slots=True, eq=False)
class Trajectory:
    """Recorded samples of a run.

    Attributes
    ----------
    t : ndarray, shape (n_samples,)
    x, u : ndarray, shape (n_samples, m, N)
        The recorded agents' states and inputs: all ``n`` agents, or those of
        ``agents``.
    xhat, uhat : ndarray, shape (n_samples, p, N)
        The recorded estimates: all pairs, or those of ``pairs``.
    steps : int
        Steps taken.
    wall_time : float
        Seconds spent stepping.
    agents : ndarray of int, shape (m,), optional
        Which agents ``x, u`` hold (sorted); None: all of them.
    pairs : ndarray of int, shape (p,), optional
        Which pairs ``xhat, uhat`` hold (sorted; every estimate of each agent
        of ``agents``); None: all of them.
    state_error, input_error : ndarray, shape (n_samples, n), optional
        ``||x~_l||``, ``||u~_l||`` of every agent (:func:`khop.network.norms.error_norms`),
        where a recorder measured them; None: to be computed from the full arrays.
    objective_error, state_scale, input_scale : ndarray, shape (n_samples,), optional
        The objective error and ``max |x|``, ``max |u|`` over all agents, likewise.
    complete : bool
        False for a run interrupted before its last step.
    steps_total : int, optional
        Steps the run was to take (``steps`` when complete).
    source : path, optional
        The NetCDF file the samples were streamed to, if any.
    engine : dict, optional
        What the engine that made the samples measured about itself (its
        ``"name"``, and for ``agents`` and ``deploy`` the messages, bytes
        and delays on the wire); None: :func:`khop.engines.local.integrate` in this process.
    premises : PremiseMeasures, optional
        The theorems' premises measured at every step
        (:class:`khop.results.premises.PremiseMeasures`); None: not measured.
    x_final : ndarray, shape (n, N), optional
        Every agent's state at the last sample, whatever ``agents`` holds
        (:class:`khop.results.recording.SampleRecorder` keeps it); None: ``x[-1]``.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    xhat: np.ndarray
    uhat: np.ndarray
    steps: int
    wall_time: float
    agents: np.ndarray | None = None
    pairs: np.ndarray | None = None
    state_error: np.ndarray | None = None
    input_error: np.ndarray | None = None
    objective_error: np.ndarray | None = None
    state_scale: np.ndarray | None = None
    input_scale: np.ndarray | None = None
    complete: bool = True
    steps_total: int | None = None
    source: Any = None
    engine: dict | None = None
    premises: Any = None
    x_final: np.ndarray | None = None

    @property
    def full(self) -> bool:
        """Whether every agent's and every pair's arrays were recorded."""
        return self.agents is None and self.pairs is None


class Recorder(Protocol):
    """What :func:`integrate` (or any engine) hands its recorded samples to.

    ``record(index, t, x, u, xhat, uhat)`` is called once per recorded
    sample, ``index = 0, 1, ...`` in order, with the full arrays of that
    instant (``x, u`` shape (n, N), ``xhat, uhat`` shape (n_pairs, N)); a
    recorder copies what it keeps, since the caller may reuse the arrays.
    An engine other than :func:`integrate` may set ``engine_info`` (a
    JSON-able dict with ``"name"``) before closing; the record keeps it.
    Every engine sets ``premises`` (a :class:`khop.results.premises.PremiseMeasures`,
    measured at every step) before closing, also when it stops early.
    ``close(steps, wall_time, complete)`` is called exactly once at the end,
    also when the run stops early (an interrupt, an error: then ``complete``
    is False and ``steps`` counts the steps taken), and returns the run's
    record (for :class:`ArrayRecorder`, a :class:`Trajectory`).
    """

    def record(
        self,
        index: int,
        t: float,
        x: np.ndarray,
        u: np.ndarray,
        xhat: np.ndarray,
        uhat: np.ndarray,
    ) -> None: ...

    def close(self, steps: int, wall_time: float, complete: bool) -> Any: ...


class ArrayRecorder:
    """The default recorder: every array of every sample, in memory.

    Parameters
    ----------
    t : ndarray, shape (n_samples,)
        The times that will be recorded.
    n, n_pairs, dim : int
    steps_total : int
    input_dim : int, optional
        ``m``, the width of ``u`` and ``uhat`` (default ``N``).
    """

    def __init__(
        self, t: np.ndarray, n: int, n_pairs: int, dim: int, steps_total: int,
        input_dim: int | None = None,
    ):  # fmt: skip
        self.t = t
        self.steps_total = steps_total
        width = dim if input_dim is None else input_dim
        self.x = np.empty((len(t), n, dim))
        self.u = np.empty((len(t), n, width))
        self.xhat = np.empty((len(t), n_pairs, dim))
        self.uhat = np.empty((len(t), n_pairs, width))
        self.count = 0
        self.engine_info: dict | None = None  # set by an engine before close
        self.premises = None  # a PremiseMeasures, set by an engine before close

    def record(self, index, t, x, u, xhat, uhat) -> None:
        self.x[index], self.u[index] = x, u
        self.xhat[index], self.uhat[index] = xhat, uhat
        self.count = index + 1

    def close(self, steps: int, wall_time: float, complete: bool) -> Trajectory:
        k = self.count
        return Trajectory(
            t=self.t[:k],
            x=self.x[:k],
            u=self.u[:k],
            xhat=self.xhat[:k],
            uhat=self.uhat[:k],
            steps=steps,
            wall_time=wall_time,
            complete=complete,
            steps_total=self.steps_total,
            engine=self.engine_info,
            premises=self.premises,
        )


def check_run(system) -> None:
    """The checks every engine makes once before a run: the step bounds and the memory."""
    if system.structure._cache.get("index_only"):  # rank 0's record of a run built by ranks
        raise KhopInputError(
            f"{system.scenario.source}: this system describes a run that MPI ranks built each "
            "their share of (its pairs' operators stayed on the ranks); build the scenario "
            "with khop.build_system to run it on one process"
        )
    system.check_step()
    check_recording(system)


#: Without ``[output] agents``, the targets with the largest initial state error
#: that a partial recording keeps first: the ones the estimates figure shows.
PRIORITY_AGENTS = 4


@dataclass(frozen=True, slots=True, eq=False)
class RecordingPlan:
    """Which samples a run records and which agents' full arrays each keeps.

    Attributes
    ----------
    times : ndarray, shape (n_samples,)
        The recorded times.
    steps_total : int
    agents : ndarray of int, shape (m,), or None
        Agents whose ``x, u`` and estimates are kept (sorted); None: all.
    pairs : ndarray of int, shape (p,), or None
        The pairs estimating those agents (sorted); None: all.
    bytes : int
        What the recorded samples take, measures included.
    """

    times: np.ndarray
    steps_total: int
    agents: np.ndarray | None
    pairs: np.ndarray | None
    bytes: int

    @property
    def full(self) -> bool:
        return self.agents is None

    @property
    def samples(self) -> int:
        return len(self.times)


def check_recording(system) -> None:
    """Refuse, before anything is allocated, a run that would not fit in memory.

    The estimate (:func:`khop.stepping.budget.run_memory`) is the run's
    modelled peak: the built network and the loop, and the recorded samples
    as :func:`plan_recording` will choose them under ``[output]`` (at most
    ``max_bytes``, or the named agents' arrays, beside every agent's error
    norms), which a streamed run writes as it goes and the summary and the
    figures read back.  It is compared with what the machine had for khop
    when khop started (:func:`khop.stepping.budget.machine_memory`); where
    that is unknown, nothing is refused.  ``build_system`` made the same
    check with the pair count alone; this one knows the named agents' blocks.
    """
    sim, st, team = system.scenario.simulation, system.structure, system.team
    out = system.scenario.output
    steps, at = run_length(sim.T, sim.dt, sim.record_every)
    index = {lab: i for i, lab in enumerate(st.network.labels)}
    named_rows = [index[lab] for lab in out.agents or () if lab in index]

    def recorded_for(samples: int) -> int:
        per_agent = agent_record_bytes(st.block_sizes(), team.dim, team.input_dim, samples)
        named = int(per_agent[named_rows].sum())
        base = measures_bytes(st.network.n, samples, team.dim, _edge_count(system))
        return recorded_bytes(base, int(per_agent.sum()), named, out.max_bytes)

    check_memory(
        system.scenario.source,
        run_memory(st.network.n, st.n_pairs, team.dim, team.input_dim, recorded_for(len(at))),
        n=st.network.n,
        steps=steps,
        record_every=sim.record_every,
        recorded_for=recorded_for,
        max_bytes=out.max_bytes,
        named=bool(out.agents),
    )


def _edge_count(system) -> int:
    """The communication and task edges a results file lists (``comm_edge``, ``task_edge``)."""
    return len(system.structure.network.edges) + len(system.controller.task_edges)


def plan_recording(system) -> RecordingPlan:
    """What a run of ``system`` records, under its ``[output]`` table.

    All full arrays if the samples fit in ``max_bytes``; else the agents of
    ``[output] agents``, then (while the samples fit) the
    :data:`PRIORITY_AGENTS` targets with the largest initial state error,
    then others in a seeded random order: an unbiased sample of the team
    for the states figure.  At least one agent is kept, so that every figure
    has a state to draw.

    Raises
    ------
    KhopInputError
        If ``[output] agents`` names an agent the graph does not have.
    """
    sim, st = system.scenario.simulation, system.structure
    out = system.scenario.output
    total, at = run_length(sim.T, sim.dt, sim.record_every)
    times = step_times(at, sim.dt)
    n = st.network.n
    team = system.team
    per_agent = agent_record_bytes(st.block_sizes(), team.dim, team.input_dim, len(times))
    base = measures_bytes(n, len(times), team.dim, _edge_count(system))
    limit = file_values_budget(out.max_bytes)  # the file's own overhead aside
    if base + int(per_agent.sum()) <= limit:
        return RecordingPlan(times, total, None, None, base + int(per_agent.sum()))
    named = _named(system, out.agents or ())
    init = system.initial_view()
    # The step's path by the pair count (the same floats): the compiled one forms no
    # n_pairs x N temporaries.
    err0 = error_norms(st, init.x[None], init.xhat[None], kernel=kernel_choice(st.n_pairs))[0]
    targets = np.flatnonzero(st.block_sizes() > 0)
    first = targets[np.argsort(-err0[targets], kind="stable")[:PRIORITY_AGENTS]]
    order = np.concatenate([first, np.random.default_rng(0).permutation(n)])
    order = order[~np.isin(order, named)]
    _, keep = np.unique(order, return_index=True)  # first occurrence of each, in order
    order = order[np.sort(keep)]
    budget = limit - base - int(per_agent[named].sum())
    fits = order[np.cumsum(per_agent[order]) <= budget]
    if len(named) + len(fits) == 0:  # at least one agent, so that every figure draws something
        fits = order[:1]
    agents = np.sort(np.concatenate([named, fits]).astype(np.intp))
    if len(agents) == n:
        return RecordingPlan(times, total, None, None, base + int(per_agent.sum()))
    ptr = st.target_ptr
    pairs = np.concatenate([np.arange(ptr[a], ptr[a + 1]) for a in agents] or [[]])
    return RecordingPlan(
        times, total, agents, pairs.astype(np.intp), base + int(per_agent[agents].sum())
    )


def _named(system, labels) -> np.ndarray:
    wanted = set(labels)
    index = {lab: i for i, lab in enumerate(system.network.labels) if lab in wanted}
    missing = [lab for lab in labels if lab not in index]
    if missing:
        raise KhopInputError(
            f"{system.scenario.source}: [output] agents: {missing[0]!r} is not an agent of "
            f"the graph ({system.network.n} agents)"
        )
    return np.array([index[lab] for lab in labels], dtype=np.intp)
