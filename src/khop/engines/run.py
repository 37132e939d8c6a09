"""The one way into every engine: :func:`simulate` in memory, :func:`run_to_folder` into a folder.

Both check the system once, plan the recording, step it with an engine and
measure the result; a divergence names the scenario.  :func:`run_to_folder`
streams the samples into the folder's ``results.nc`` as the run goes and
swaps the folder in whole (:func:`khop.results.folder.write_run_folder`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from khop.engines.local import LocalEngine
from khop.engines.progress_bar import progress_of
from khop.errors import KhopInputError
from khop.results.folder import RESULTS_FILE, complete_in, write_run_folder
from khop.results.recording import SampleRecorder, relocated
from khop.results.result import MIN_PARTIAL_SAMPLES, SimulationResult
from khop.results.trajectory import plan_recording
from khop.scenario.spec import Scenario
from khop.stepping.heap import release_free_memory
from khop.system import System, build_system, replace_cached

__all__ = [
    "ENGINES",
    "Engine",
    "engine_named",
    "check_measurable",
    "run_system",
    "run_to_folder",
    "simulate",
    "system_of",
]



@runtime_checkable
class Engine(Protocol):
    """What :func:`khop.simulate` and :func:`khop.run_to_folder` need of an engine.

    Attributes
    ----------
    name : str
        ``"local"``, ``"agents"``, ``"mpi"`` or ``"deploy"``: the ``engine``
        that ``results.nc`` and ``summary.json`` name.
    """

    name: str

    def check(self, system: System) -> None:
        """Refuse, before anything is allocated or written, what this engine cannot run.

        Includes the run's own checks (:func:`check_run`), so that each runs
        once per run.  Raises :class:`~khop.errors.KhopInputError`.
        """
        ...

    def run(
        self, system: System, recorder, progress: Callable[[int, int], None] | None
    ) -> Any:
        """Step the checked ``system`` to ``T``, feeding ``recorder`` every sample.

        Returns what ``recorder.close`` returns (a
        :class:`~khop.results.trajectory.Trajectory`).  If the run stops
        early (Ctrl-C, SIGTERM, a failure), the recorder is closed with
        ``complete=False`` before the exception goes on, so that it keeps
        the samples it has.
        """
        ...


def _agents_engine() -> Engine:
    from khop.engines.deploy.engine import AgentsEngine  # its plans and wire: on demand

    return AgentsEngine()


#: The engines :func:`khop.simulate` can run by name, in this process.
ENGINES: dict[str, Callable[[], Engine]] = {"local": LocalEngine, "agents": _agents_engine}

#: The engines that need processes of their own, and how to reach them.
_ELSEWHERE = {
    "mpi": "it runs on several MPI processes: 'khop run SCENARIO --ranks R', or "
    "khop.engines.mpi.simulate_mpi under mpiexec",
    "deploy": "it runs every agent as its own process: 'khop deploy SCENARIO'",
}


def engine_named(engine: str | Engine) -> Engine:
    """The engine ``engine`` names (or ``engine`` itself, if it is one).

    Raises
    ------
    KhopInputError
        For an unknown name, or one whose engine needs processes of its own.
    """
    if not isinstance(engine, str):
        if not isinstance(engine, Engine):
            raise KhopInputError(f"engine {engine!r} is neither a name nor an engine")
        return engine
    if engine in ENGINES:
        return ENGINES[engine]()
    if engine in _ELSEWHERE:
        raise KhopInputError(f"engine {engine!r} cannot run inside this call: {_ELSEWHERE[engine]}")
    known = ", ".join([*ENGINES, *_ELSEWHERE])
    raise KhopInputError(f"unknown engine {engine!r}; valid: {known}")


def system_of(target: Scenario | System, scheme: str | None) -> System:
    """``target`` built (a scenario), or as it is (a system built for ``scheme``)."""
    if isinstance(target, System):
        if scheme is not None and scheme != target.structure.scheme:
            raise KhopInputError(
                f"scheme = {scheme!r} given with a system built for {target.structure.scheme!r}; "
                "build the system for that scheme"
            )
        return target
    return build_system(target, scheme=scheme)


def simulate(
    target: Scenario | System,
    *,
    engine: str | Engine = "local",
    scheme: str | None = None,
    centralised: bool = False,
    progress: Callable[[int, int], None] | bool | None = None,
) -> SimulationResult:
    """Run a scenario on an engine: build it (unless given a built system), check it, step it.

    The samples are kept in memory as :func:`khop.results.trajectory.plan_recording`
    plans them: every array when they fit in ``[output] max_bytes``, else
    every agent's error norms and the full arrays of some agents.

    Parameters
    ----------
    target : Scenario or System
        A scenario, built here, or a system from :func:`khop.build_system`
        (reused as it is: give one to run several methods or steps, with
        :meth:`~khop.system.System.with_simulation`, without rebuilding).
    engine : {"local", "agents"} or Engine
        Which engine steps the run (:class:`Engine`): the
        vectorised loop, or every agent through its own update.  Both give
        the same result; ``"mpi"`` and ``"deploy"`` need processes of their
        own (``khop run --ranks``, ``khop deploy``).
    scheme : {"khop", "predecessor"}, optional
        Override the scenario's observer scheme (only with a scenario).
    centralised : bool
        Feed the controller true states everywhere (the reference run); the
        observers still run alongside.  The local engine only.
    progress : callable or bool, optional
        ``progress(done, total)``, called now and then; ``True`` draws a
        ready-made bar (:class:`khop.engines.progress_bar.ProgressBar`: rich's
        in a terminal, an HTML one in a notebook).

    Raises
    ------
    KhopInputError
        If ``dt`` is above a stability bound that applies (the observers'
        explicit-Euler bound, the plant's), if the run would not fit in the
        machine's memory, if the engine cannot run this system, or if the
        run diverges.

    Examples
    --------
    >>> import khop
    >>> sc = khop.builtin_scenario("paper").replace(simulation={"T": 0.5})
    >>> a = khop.simulate(sc)
    >>> b = khop.simulate(sc, engine="agents")
    >>> bool((a.to_xarray().x == b.to_xarray().x).all())
    True
    """
    chosen = _engine(engine, centralised)
    with progress_of(progress, _label(target)) as report:  # a bad value: refused before the build
        system = system_of(target, scheme)
        chosen.check(system)
        recorder = SampleRecorder(system, plan_recording(system), centralised=centralised)
        result = run_system(system, recorder, chosen, report)
    return check_measurable(result)


def _label(target) -> str:
    """What a ready-made progress bar says: the run of a scenario, or of a system's."""
    return f"simulating {getattr(getattr(target, 'scenario', target), 'name', 'a scenario')}"


def _engine(engine: str | Engine, centralised: bool) -> Engine:
    if centralised:
        if engine not in ("local", None) and not isinstance(engine, LocalEngine):
            raise KhopInputError("centralised = True runs on the local engine only")
        return LocalEngine(centralised=True)
    return engine_named(engine)


def run_system(
    system: System, recorder, engine: Engine, progress
) -> SimulationResult:
    """Step a checked system into ``recorder`` with ``engine``; a divergence names the scenario."""
    try:
        trajectory = engine.run(system, recorder, progress)
    except KhopInputError as exc:  # a diverging run: say which scenario
        message = str(exc)
        source = system.scenario.source
        raise (exc if message.startswith(source) else exc.within(source)) from None
    release_free_memory()  # what the steps freed, before the output's per-agent work
    centralised = bool(getattr(engine, "centralised", False))
    return SimulationResult(system, trajectory, centralised=centralised)


def check_measurable(result: SimulationResult) -> SimulationResult:
    """``result``, once its measures are known to be finite: refuse, rather than save,
    a run whose error norms leave floating point (every engine checks its runs so).

    The summary is made of these measures and the design's bounds (checked
    finite at design time), so it is not computed here: a run pays for its
    summary only when it is asked for.
    """
    with np.errstate(over="raise", invalid="raise"):
        try:
            measures = (
                result.state_errors(), result.input_errors(), result.objective_errors(),
                result.state_scale(), result.input_scale(),
            )  # fmt: skip
            finite = all(np.isfinite(m).all() for m in measures)
        except FloatingPointError as exc:
            finite, reason = False, f"{exc} in its error norms"
        else:
            reason = "its error norms are not finite"
    if not finite:
        raise KhopInputError(
            f"{result.scenario.source}: the run's values are too large to measure ({reason}); "
            "scale the scenario (x0, G, the gains) to moderate magnitudes"
        )
    return result


def run_to_folder(
    target: Scenario | System,
    folder: str | Path,
    *,
    scheme: str | None = None,
    progress: Callable[[int, int], None] | bool | None = None,
    figures: bool = True,
    animation: bool = False,
    engine: str | Engine = "local",
) -> tuple[SimulationResult, dict[str, Path]]:
    """Run a scenario and write its folder, streaming the samples into ``results.nc``.

    What ``khop run`` does.  The folder is written fresh beside ``folder``
    and swapped in whole (:func:`khop.results.folder.write_folder`), as by
    :meth:`SimulationResult.save`; the samples go to its ``results.nc`` as
    the run makes them (:class:`khop.results.recording.SampleRecorder`), so memory
    stays flat however long the run.  A refused run (a bad step, too little
    memory, a divergence) writes nothing.

    If the run is interrupted (Ctrl-C, or SIGTERM raised as an exception)
    after recording at least two samples, the samples so far are kept: the
    file is closed with ``complete = 0``, ``summary.json`` says
    ``"complete": false`` and judges the bounds by the time reached, the
    report says so (figures are left to ``khop plot``), and this folder
    replaces the previous one, as a complete run would have.  The
    interruption then goes on, with a note naming the folder.  Interrupted
    earlier, or while the figures are drawn, the previous folder stays as it was.

    Parameters
    ----------
    target : Scenario or System
    folder : path
    scheme : {"khop", "predecessor"}, optional
        Override the scenario's observer scheme (only with a scenario).
    progress : callable or bool, optional
        ``progress(done, total)``, called now and then; ``True``: a ready-made
        bar, as in :func:`simulate`.
    figures, animation : bool
        As in :meth:`SimulationResult.save`.
    engine : {"local", "agents"} or Engine
        Which engine steps the run (:class:`Engine`); the MPI
        engine's rank 0 and ``khop deploy`` pass theirs.  Every engine gets
        the same guarantees here: the checks once, the samples streamed,
        the folder swapped in whole, the same interruption semantics.

    Returns
    -------
    result : SimulationResult
        Reading its samples from the written ``results.nc``.
    written : dict
        What was written: name -> path.
    """
    chosen = engine_named(engine)
    system = system_of(target, scheme)
    chosen.check(system)
    plan = plan_recording(system)
    if animation and not plan.full:
        raise KhopInputError(
            f"{system.scenario.source}: --animate draws every agent, but this run records the "
            f"states of {len(plan.agents)} of {system.network.n} agents (its samples exceed "
            "[output] max_bytes); raise max_bytes or [simulation] record_every"
        )
    stopped: list[BaseException] = []
    runs: list[SimulationResult] = []

    def write(out: Path) -> dict[str, Path]:
        nc = out / RESULTS_FILE
        recorder = SampleRecorder(system, plan, nc)
        try:
            result = run_system(system, recorder, chosen, report)
        except BaseException as exc:  # Ctrl-C, SIGTERM: keep what was computed
            partial = recorder.result  # None if the recorder failed too
            if isinstance(exc, Exception) or len(getattr(partial, "t", ())) < MIN_PARTIAL_SAMPLES:
                raise
            stopped.append(exc)
            result = SimulationResult(system, partial)
        check_measurable(result)
        runs.append(result)
        return {"results": nc, **result.save(out, figures=figures, animation=animation, swap=False)}

    # The bar ends with the stepping's last call; closed here too should the writing fail.
    with progress_of(progress, _label(system)) as report:
        written = write_run_folder(folder, write)
    with complete_in(folder, partial=bool(stopped)):
        result = _moved(runs[0], written["results"])
    if stopped:
        tr = result.trajectory
        stopped[0].add_note(
            f"kept {len(tr.t)} samples, to t = {tr.t[-1]:g} s ({tr.steps} of {tr.steps_total} "
            f"steps computed), in {Path(folder)} (complete = 0); 'khop plot' draws their figures"
        )
        raise stopped[0]
    return result, written


def _moved(result: SimulationResult, path: Path) -> SimulationResult:
    """The same result, reading its samples from the file's place after the swap."""
    # The measures and the summary are the same samples', wherever the file lies.
    return replace_cached(result, trajectory=relocated(result.trajectory, path))
