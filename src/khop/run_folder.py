"""``khop run``: a run streamed into its output folder as it goes.

:func:`run_to_folder` runs and writes a folder in one go, streaming the
samples into ``results.nc`` as they come (memory stays flat); an interrupted
run leaves the steps it computed, marked ``complete = 0``, and the folder is
swapped in whole (:func:`khop.fileio.write_folder`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from khop.config import Scenario
from khop.errors import KhopInputError
from khop.fileio import STUDY_FOLDERS, write_folder
from khop.recording import SampleRecorder, plan_recording, relocated
from khop.results import (
    MIN_PARTIAL_SAMPLES,
    SimulationResult,
    check_measurable,
    run_system,
    system_of,
    write_outputs,
)
from khop.system import System

__all__ = ["CliHooks", "run_to_folder"]


@dataclass(frozen=True, slots=True)
class CliHooks:
    """The CLI's own steps, so that another engine's command (``--ranks``, ``khop deploy``)
    loads, checks and prints as ``khop run`` does.

    Attributes
    ----------
    load : callable
        ``load(path_or_name) -> Scenario``.
    build : callable
        ``build(scenario) -> System``, its step and recording checked.
    output_folder : callable
        ``output_folder(scenario) -> Path``, checked (rank 0 only).
    progress : callable
        ``progress(label)``: a context manager giving ``progress(done, total)`` or None.
    finish : callable
        ``finish(summary, written) -> int``: print the table or JSON (rank 0 only).
    """

    load: Callable
    build: Callable
    output_folder: Callable
    progress: Callable
    finish: Callable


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
    and swapped in whole (:func:`khop.fileio.write_folder`), as by
    :meth:`SimulationResult.save`; the samples go to its ``results.nc`` as
    the run makes them (:class:`khop.recording.SampleRecorder`), so memory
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
        instead of :func:`khop.integrate.integrate` (the MPI engine's rank
        0): it feeds ``recorder`` every sample (:class:`khop.integrate.Recorder`)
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
    system.check_recording()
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
        return {"results": nc, **write_outputs(result, out, figures, animation)}

    written = write_folder(folder, write, keep=("compare", *STUDY_FOLDERS))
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
