"""Running a scenario on an engine: :func:`simulate` in memory, :func:`run_to_folder` into a folder.

Both check the system once, plan the recording, step it with an engine and
measure the result; a divergence names the scenario.  :func:`run_to_folder`
streams the samples into the folder's ``results.nc`` as the run goes and
swaps the folder in whole (:func:`khop.results.folder.write_run_folder`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from khop.engines.local import integrate
from khop.errors import KhopInputError
from khop.results.folder import write_run_folder
from khop.results.plan import check_recording, plan_recording
from khop.results.recording import SampleRecorder, relocated
from khop.results.result import MIN_PARTIAL_SAMPLES, SimulationResult
from khop.scenario.spec import Scenario
from khop.system import System, build_system

__all__ = [
    "check_measurable",
    "run_system",
    "run_to_folder",
    "simulate",
    "system_of",
]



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
    scheme: str | None = None,
    centralised: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Run a scenario: build it (unless given a built system), check the step, integrate.

    The samples are kept in memory as :func:`khop.results.plan.plan_recording`
    plans them: every array when they fit in ``[output] max_bytes``, else
    every agent's error norms and the full arrays of some agents.

    Parameters
    ----------
    target : Scenario or System
        A scenario, built here, or a system from :func:`khop.build_system`
        (reused as it is: give one to run several methods or steps, with
        :meth:`~khop.system.System.with_simulation`, without rebuilding).
    scheme : {"khop", "predecessor"}, optional
        Override the scenario's observer scheme (only with a scenario).
    centralised : bool
        Feed the controller true states everywhere (the reference run); the
        observers still run alongside.
    progress : callable, optional
        ``progress(done, total)``, called now and then.

    Raises
    ------
    KhopInputError
        If ``dt`` is above a stability bound that applies (the observers'
        explicit-Euler bound, the plant's), if the run would not fit in the
        machine's memory, or if the run diverges.
    """
    system = system_of(target, scheme)
    system.check_step()
    check_recording(system)
    recorder = SampleRecorder(system, plan_recording(system), centralised=centralised)
    result = run_system(system, recorder, centralised, progress)
    check_measurable(result)
    return result


def run_system(
    system: System, recorder, centralised: bool, progress, engine=None
) -> SimulationResult:
    """Step a checked system into ``recorder``, with :func:`khop.engines.local.integrate` or
    ``engine(system, recorder, progress)``; a divergence names the scenario."""
    sim = system.scenario.simulation
    loop = dataclasses.replace(system.loop, centralised=True) if centralised else system.loop
    try:
        if engine is not None:
            trajectory = engine(system, recorder, progress)
        else:
            trajectory = integrate(
                loop,
                system.initial_state(),
                sim.T,
                sim.dt,
                record_every=sim.record_every,
                method=sim.method,
                progress=progress,
                recorder=recorder,
            )
    except KhopInputError as exc:  # a diverging run: say which scenario
        message = str(exc)
        source = system.scenario.source
        raise (exc if message.startswith(source) else exc.within(source)) from None
    return SimulationResult(system, trajectory, centralised=centralised)


def check_measurable(result: SimulationResult) -> SimulationResult:
    """``result``, once its summary is known to be measurable: refuse, rather than save,
    a run whose error norms leave floating point (every engine checks its runs so)."""
    with np.errstate(over="raise", invalid="raise"):
        try:
            result.summary()
        except FloatingPointError as exc:
            raise KhopInputError(
                f"{result.scenario.source}: the run's values are too large to measure ({exc} in "
                "its error norms); scale the scenario (x0, G, the gains) to moderate magnitudes"
            ) from None
    return result


def run_to_folder(
    target: Scenario | System,
    folder: str | Path,
    *,
    scheme: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    figures: bool = True,
    animation: bool = False,
    engine: Callable | None = None,
) -> tuple[SimulationResult, dict[str, Path]]:
    """Run a scenario and write its folder, streaming the samples into ``results.nc``.

    What ``khop run`` does.  The folder is written fresh beside ``folder``
    and swapped in whole (:func:`khop.results.files.write_folder`), as by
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
    progress : callable, optional
        ``progress(done, total)``, called now and then.
    figures, animation : bool
        As in :meth:`SimulationResult.save`.
    engine : callable, optional
        ``engine(system, recorder, progress) -> Trajectory`` steps the run
        instead of :func:`khop.engines.local.integrate` (the MPI engine's rank
        0): it feeds ``recorder`` every sample (:class:`khop.results.trajectory.Recorder`)
        and returns what ``recorder.close`` returns, closing it with
        ``complete=False`` if it stops early.

    Returns
    -------
    result : SimulationResult
        Reading its samples from the written ``results.nc``.
    written : dict
        What was written: name -> path.
    """
    system = system_of(target, scheme)
    system.check_step()
    check_recording(system)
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
        nc = out / "results.nc"
        recorder = SampleRecorder(system, plan, nc)
        try:
            result = run_system(system, recorder, False, progress, engine)
        except BaseException as exc:  # Ctrl-C, SIGTERM: keep what was computed
            partial = recorder.result  # None if the recorder failed too
            if isinstance(exc, Exception) or len(getattr(partial, "t", ())) < MIN_PARTIAL_SAMPLES:
                raise
            stopped.append(exc)
            result = SimulationResult(system, partial)
        check_measurable(result)
        runs.append(result)
        return {"results": nc, **result.save(out, figures=figures, animation=animation, swap=False)}

    written = write_run_folder(folder, write)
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
    moved = dataclasses.replace(result, trajectory=relocated(result.trajectory, path))
    moved._cache.update(result._cache)
    return moved
