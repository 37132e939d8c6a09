"""The distributed run: each rank steps its part, exchanges the halo, rank 0 records.

Per step a rank does what :func:`khop.engines.local.integrate` does on one
process, on its own rows: the control input (after one halo exchange,
:class:`Exchange`), the recorded sample (gathered to rank 0 in the
1-process order, :class:`Gather`), then the method's step
(:data:`khop.stepping.methods.METHODS`, the same functions as on one process).  The
implicit step computes ``u(t + h)`` in the middle of its step, so its
exchange happens there, through the same controller.

Failures
--------
The collectives of the step loop follow a fixed sequence on every rank:
an exchange, at most one gather, an exchange, ...  A rank whose own work
fails runs the collectives that the others run next (a zero-filled gather
if one is due) up to the next exchange, which it sends with its flag set;
every rank sees the flag in that same exchange, stops, and all agree on
the failing rank's message (:func:`khop.engines.mpi.transport.settle`).  A run that
ends normally closes with one more exchange, so that a failure in the last
steps is heard too.

Premises
--------
Each rank measures the premises of its own agents at every step
(:func:`khop.results.premises.monitor_for` over its local pair structure,
handed its own rows right after the input, where one process measures).
After :func:`~khop.engines.mpi.transport.settle`, which every rank reaches
whether the run succeeded or failed, one more collective brings them to
rank 0 (:class:`~khop.engines.mpi.messages.PremiseGather`), combined
(:meth:`khop.results.premises.PremiseMeasures.combine`) into its recorder's
``premises``: the per-agent measures equal one process's, the ``||v||``
bound per interval is an upper bound of its.  A stopped or failed run
keeps the steps each rank measured (``steps`` is the fewest); :func:`abandon`
joins that collective too.  Rank 0 gets None (every premise *unknown*)
where some rank could not measure.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from khop.engines.mpi.loop import STEP_EXCHANGES, StepLoop, StopRequest
from khop.engines.mpi.messages import Exchange, Gather, PlanGather, PremiseGather
from khop.engines.mpi.partition import HaloController, LocalPart, check_ranks, local_part
from khop.engines.mpi.partition import partition_agents as _partition
from khop.engines.mpi.transport import (
    RankFailure,
    Transport,
    agree,
    describe,
    settle,
)
from khop.engines.run import check_measurable
from khop.errors import KhopInputError
from khop.results.premises import PremiseMonitor, monitor_for
from khop.results.recording import SampleRecorder
from khop.results.result import SimulationResult
from khop.results.trajectory import (
    ArrayRecorder,
    check_recording,
    plan_recording,
    run_length,
    step_times,
)
from khop.stepping.methods import METHODS, kernel_choice
from khop.stepping.perturbed import require_ideal
from khop.system import System

__all__ = [
    "MpiRankEngine",
    "RankSetup",
    "abandon",
    "check_method",
    "rank_setup",
    "prepare_rank",
    "run_rank",
    "simulate_mpi",
]


def partition(transport: Transport, system: System) -> np.ndarray:
    """Rank 0 partitions the agents (METIS), every rank receives the same membership."""
    n = system.network.n
    membership = np.zeros(n, dtype=np.int64)
    if transport.rank == 0:
        membership[:] = agree(transport, lambda: _partition(system.structure, transport.size))
    else:
        agree(transport, lambda: None)
    return transport.bcast(membership).astype(np.intp)


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class RankSetup:
    """What a rank steps with: its part, its loop (halo-exchanging controller), the
    method's per-run constants, its initial rows, the exchange and the partition,
    and for the premises its (one run's) monitor over its own agents and the gather
    that brings every rank's to rank 0."""

    part: LocalPart
    loop: object
    aux: object
    initial: object
    exchange: Exchange
    membership: np.ndarray
    monitor: PremiseMonitor
    premises: PremiseGather
    pair_ptr: np.ndarray | None = None  # a run built by ranks: its block bounds (PlanGather)
    info: dict = dataclasses.field(default_factory=dict)  # for the summary's engine block


def check_method(method: str) -> None:
    if method not in STEP_EXCHANGES:
        raise KhopInputError(
            f"method {method!r} is not available under MPI; use one of {', '.join(STEP_EXCHANGES)}"
        )


def prepare_rank(system: System, transport: Transport) -> RankSetup:
    """Check the run, partition the agents and build this rank's share, on every rank at once.

    Raises
    ------
    RankFailure
        On every rank, when any rank's set-up failed.
    """
    sim = system.scenario.simulation

    def checks():
        check_ranks(transport.size, system.network.n)
        check_method(sim.method)
        require_ideal(system, "the MPI engine")
        system.check_step()
        check_recording(system)

    agree(transport, checks)
    membership = partition(transport, system)

    def share() -> RankSetup:
        part = local_part(system, membership, transport.rank, transport.size)
        initial = part.initial_state(system.initial_state())
        return rank_setup(transport, system, part, initial, membership)

    return agree(transport, share)


def rank_setup(transport, run, part: LocalPart, initial, membership, pair_ptr=None) -> RankSetup:
    """A rank's :class:`RankSetup` around its ``part``: the halo exchange, the loop that
    exchanges, the method's per-run constants, the premise monitor of its agents and
    the premises' gather.

    ``run`` is what the monitor reads of the whole run (a :class:`~khop.system.System`,
    or a rank's :class:`~khop.engines.mpi.build.RankBuild`); ``pair_ptr``: the run's
    block bounds where the ranks built it (:class:`PlanGather` then).
    """
    sim = run.scenario.simulation
    exchange = Exchange(transport, part, run.team.dim)
    loop = dataclasses.replace(
        part.loop, controller=HaloController(part.controller, exchange, part.n_own)
    )
    aux = METHODS[sim.method].init(loop, sim.dt)
    _, record_at = run_length(sim.T, sim.dt, sim.record_every)
    monitor = monitor_for(run, record_at, part=(loop.structure, part.agents))
    premises = PremiseGather(transport, membership, len(record_at))
    return RankSetup(part, loop, aux, initial, exchange, membership, monitor, premises, pair_ptr)


def simulate_mpi(
    system: System,
    transport: Transport,
    *,
    progress: Callable[[int, int], None] | None = None,
    recorder=None,
) -> SimulationResult | None:
    """Run a built system on every rank of ``transport``; rank 0 gets the result.

    Every rank passes the same system (each builds it from the scenario: the
    build is deterministic).  The result equals :func:`khop.simulate`'s.

    Parameters
    ----------
    system : System
    transport : Transport
        :func:`khop.engines.mpi.mpi_transport` for MPI.
    progress : callable, optional
        ``progress(done, total)`` on rank 0.
    recorder : optional
        Rank 0's recorder (:func:`run_rank`); by default what :func:`khop.simulate`
        records (:func:`khop.results.trajectory.plan_recording`), in memory.

    Returns
    -------
    SimulationResult on rank 0, None on the other ranks.

    Raises
    ------
    RankFailure
        On every rank, when any rank failed (bad input, a diverging run, a bug).
    """
    setup = prepare_rank(system, transport)
    if recorder is None:  # what simulate() records; made under a checkpoint: it can fail
        root = transport.rank == 0
        recorder = agree(
            transport, lambda: SampleRecorder(system, plan_recording(system)) if root else None
        )
    trajectory = run_rank(system, transport, setup, recorder=recorder, progress=progress)
    return None if trajectory is None else check_measurable(SimulationResult(system, trajectory))


def run_rank(
    system: System,
    transport: Transport,
    setup: RankSetup,
    *,
    recorder=None,
    progress: Callable[[int, int], None] | None = None,
    stop: StopRequest | None = None,
):
    """Step this rank's share to ``T``, every rank at once; rank 0 records.

    On rank 0 this is an ``engine(system, recorder, progress)`` as
    :func:`khop.engines.run.run_to_folder` takes one (bind ``transport`` and
    ``setup``): it feeds ``recorder`` every sample in the 1-process order
    and returns ``recorder.close(...)``, closing it with ``complete=False``
    if the run stops early.

    Parameters
    ----------
    system : System
    transport : Transport
    setup : RankSetup
        From :func:`prepare_rank`.
    recorder : optional
        Rank 0's: ``record(index, t, x, u, xhat, uhat)`` per sample and
        ``close(steps, wall_time, complete)`` (:class:`khop.results.trajectory.Recorder`);
        by default :class:`khop.results.trajectory.ArrayRecorder` (every array).  Ignored
        on the other ranks.
    progress : callable, optional
        ``progress(done, total)`` on rank 0.
    stop : StopRequest, optional
        Rank 0's: a stop asked while the loop runs ends it on every rank at
        the next step, as a :class:`RankFailure` of kind ``"interrupted"``
        whose message is the signal's number.

    Returns
    -------
    What ``recorder.close`` returns (a Trajectory by default) on rank 0; None elsewhere.
    The recorder's ``premises`` are set first, also when the run stops early
    (module docstring, "Premises").

    Raises
    ------
    RankFailure
        On every rank, when any rank failed.
    """
    sim, st = system.scenario.simulation, system.structure
    dim, input_dim = system.team.dim, system.team.input_dim
    membership = setup.membership
    total, record_at = run_length(sim.T, sim.dt, sim.record_every)
    samples = None
    if setup.pair_ptr is not None:  # built by ranks: rank 0's recorder made under a checkpoint
        recorder = _plan_recorder(transport, system, recorder)
    if transport.rank == 0:
        times = step_times(record_at, sim.dt)
        samples = recorder or ArrayRecorder(times, st.network.n, st.n_pairs, dim, total, input_dim)
        samples.engine_info = {"name": "mpi", "ranks": transport.size, **setup.info}
    if setup.pair_ptr is None:  # every rank holds the whole system
        pairs_of = [np.flatnonzero(membership[st.target] == r) for r in range(transport.size)]
        gather = Gather(transport, membership, pairs_of, st.n_pairs, dim, input_dim)
    else:
        gather = _plan_gather(transport, setup, samples, dim, input_dim)
    run = StepLoop(
        transport,
        setup.loop,
        setup.aux,
        sim.method,
        setup.exchange,
        gather,
        record_at,
        sim.dt,
        total,
        stop if transport.rank == 0 else None,
        setup.monitor,
    )
    start = time.perf_counter()
    held = stop if transport.rank == 0 else None
    if held is not None:  # from here to the last collective a signal is held (StopRequest)
        held.armed = True
    try:
        failure = run.steps(setup.initial, samples, progress)
        wall = time.perf_counter() - start
        try:
            settle(transport, failure)
        except RankFailure as exc:
            premises = _gather_premises(setup)  # every rank is here: each one's steps so far
            if samples is not None:  # the recorder keeps what it has, as on one process
                try:
                    samples.premises = premises
                    samples.close(run.done, wall, False)
                except Exception:
                    pass  # the run's own failure says more than a recorder failing after it
            source = system.scenario.source
            if exc.kind == "input" and not exc.message.startswith(source):  # as simulate() says
                raise RankFailure(exc.kind, f"{source}: {exc.message}", exc.rank) from None
            raise
        premises = _gather_premises(setup)
    finally:
        if held is not None:
            held.armed = False
    if samples is None:
        return None
    if held is not None and held.signum is not None:
        # Asked to stop after the last step, while the collectives ran: every rank is past
        # them now, so rank 0 unwinds as one process would, its record kept incomplete.
        samples.premises = premises
        samples.close(run.done, wall, False)
        raise RankFailure("interrupted", str(held.signum), 0)
    if progress is not None:
        progress(total, total)
    samples.premises = premises
    return samples.close(total, wall, True)


def _plan_recorder(transport: Transport, system, recorder):
    """Rank 0's recorder of a run built by ranks (what the plan keeps, in memory, unless
    given), made or checked where every rank hears of a failure; None elsewhere."""

    def made():
        if transport.rank != 0:
            return None
        chosen = SampleRecorder(system, plan_recording(system)) if recorder is None else recorder
        if not isinstance(chosen, SampleRecorder):  # it must take the ranks' measured norms
            raise TypeError(
                "a run that the ranks built each their share of records through a "
                f"khop.results.recording.SampleRecorder, not {type(chosen).__name__}"
            )
        return chosen

    return agree(transport, made)


def _plan_gather(transport: Transport, setup: RankSetup, samples, dim: int, input_dim: int):
    """The gather of a run built by ranks: rank 0's recording plan, told to every rank."""
    plan = None if samples is None else samples.plan
    # Rank 0 says how many pairs it records (-1: all), then which: one broadcast, no pickle.
    count = np.array([-1 if plan is None or plan.full else len(plan.pairs)], dtype=np.int64)
    count = int(transport.bcast(count)[0])
    n_pairs = int(setup.pair_ptr[-1])
    if count < 0:  # a full plan: every pair
        recorded = np.arange(n_pairs)
    else:
        given = None if plan is None else np.ascontiguousarray(plan.pairs, dtype=np.int64)
        recorded = transport.bcast(np.empty(count, np.int64) if given is None else given)
    gather = PlanGather(
        transport, setup.part, setup.membership, setup.pair_ptr, np.asarray(recorded, np.intp),
        dim, input_dim, kernel_choice(n_pairs),
    )  # fmt: skip
    gather.into = getattr(samples, "next_rows", None)  # a SampleRecorder's own rows
    return gather


def _gather_premises(setup: RankSetup):
    """Every rank's premise measures, combined on rank 0 (None elsewhere, or if any failed).

    A collective: every rank calls it at the same point (after :func:`settle`).
    A rank whose monitor fails still joins it, saying so.
    """
    try:
        measures = setup.monitor.finish()
    except Exception:
        measures = None  # rank 0 then gets None: not measured everywhere
    return setup.premises(measures)


@dataclasses.dataclass(eq=False)
class MpiRankEngine:
    """Rank 0's :class:`khop.engines.run.Engine`: this rank's share, stepped with the others.

    :func:`prepare_rank` has checked the run on every rank (the step bounds,
    the memory), so :meth:`check` has nothing left to do; :meth:`run` is
    :func:`run_rank`, and a stop asked through ``stop`` unwinds rank 0 as
    the signal would one process (``KeyboardInterrupt`` or
    :class:`~khop.errors.Terminated`), after every rank left the loop at
    the same step and the recorder kept the steps so far.
    """

    transport: Transport
    setup: RankSetup | None  # None once run() took it
    stop: StopRequest | None = None
    started: bool = False  # whether run() was entered: the others then hear of a failure
    name: str = "mpi"

    def check(self, system: System) -> None:
        """Nothing: :func:`prepare_rank` agreed on the checks on every rank."""

    def run(self, system: System, recorder, progress=None):
        self.started = True
        # The steps' arrays go with the run: the summary, the report and the figures
        # that follow on rank 0 read none of them.
        setup, self.setup = self.setup, None
        try:
            return run_rank(
                system, self.transport, setup, recorder=recorder, progress=progress,
                stop=self.stop,
            )  # fmt: skip
        except RankFailure as failure:
            if failure.kind == "interrupted":
                raise failure.as_error() from None
            raise


def abandon(transport: Transport, setup: RankSetup, exc: BaseException) -> None:
    """Rank 0 failed after :func:`prepare_rank` but before :func:`run_rank`: tell the others.

    They are waiting in the first exchange of the step loop; this sends it
    with the failure flag, joins the premises' gather that follows, and every
    rank raises the failure.  In a run built by ranks (``setup.pair_ptr`` set)
    they wait at :func:`run_rank`'s first checkpoint instead, the recorder's,
    which this joins.
    """
    failure = describe(exc, transport.rank)
    if setup.pair_ptr is not None:  # built by ranks: the others wait at run_rank's checkpoint
        settle(transport, failure)  # (the recorder's), which raises it on every rank
    setup.exchange.signal(True)
    try:
        settle(transport, failure)
    finally:
        setup.premises(None)  # the others gather the premises next (module docstring)
