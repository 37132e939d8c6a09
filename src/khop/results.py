"""Running a scenario and what comes out: the result object and its files.

:func:`simulate` runs a scenario (or a built system) and returns a
:class:`SimulationResult`, whose :meth:`~SimulationResult.summary` is the
JSON contract of :func:`khop.summaries.run_summary`.  What a run records is
planned by :func:`khop.recording.plan_recording` (``[output]``): every
agent's error norms always, the full arrays of all agents or of some.

:func:`khop.run_folder.run_to_folder` runs and writes a folder in one go,
streaming the samples into ``results.nc`` as they come.  Files are
written atomically: each goes to a temporary name in the same folder and is
renamed into place only when complete, and the folder is swapped in whole
(:func:`khop.fileio.write_folder`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from khop.config import Scenario
from khop.errors import KhopInputError
from khop.fileio import STUDY_FOLDERS, atomic_write, copy_json, write_folder, write_json
from khop.integrate import Trajectory, integrate
from khop.recording import (
    MEASURES,
    SampleRecorder,
    dataset_layout,
    measure,
    plan_recording,
)
from khop.system import System, build_system

__all__ = [
    "MIN_PARTIAL_SAMPLES",
    "SimulationResult",
    "check_measurable",
    "run_system",
    "simulate",
    "system_of",
    "write_outputs",
]

#: An interrupted run is kept only if it recorded at least this many samples
#: (the initial state alone says nothing a new run would not).
MIN_PARTIAL_SAMPLES = 2


# ------------------------------------------------------------------ results
@dataclass(frozen=True, slots=True, eq=False)
class SimulationResult:
    """A run: the scenario, its built system and the recorded trajectory.

    Use :meth:`to_xarray` for the data, :meth:`summary` for the measured
    convergence against the theorems' bounds, :meth:`plot` for figures and
    :meth:`save` to write them all.  A run stopped part-way (Ctrl-C while
    :func:`run_to_folder` streamed it) has ``complete`` False: its samples
    end where it stopped, and its summary judges the bounds by the time it
    reached.
    """

    system: System
    trajectory: Trajectory
    centralised: bool = False
    # The summary is read by save(), the CLI and the report: compute it once.
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def scenario(self) -> Scenario:
        """The scenario that was run (its ``[simulation]`` table is the run's)."""
        return self.system.scenario

    @property
    def t(self) -> np.ndarray:
        """Recorded times, shape (n_samples,)."""
        return self.trajectory.t

    @property
    def complete(self) -> bool:
        """Whether the run reached ``T``."""
        return self.trajectory.complete

    def _measures(self, name: str) -> np.ndarray:
        tr = self.trajectory
        if getattr(tr, name) is not None:
            return np.asarray(getattr(tr, name))
        if "measures" not in self._cache:  # a trajectory of full arrays only
            self._cache["measures"] = measure(self.system, tr.x, tr.u, tr.xhat, tr.uhat)
        return self._cache["measures"][name]

    def state_errors(self) -> np.ndarray:
        """``||x~_l(t)||`` for every agent ``l``, shape (n_samples, n)."""
        return self._measures("state_error")

    def input_errors(self) -> np.ndarray:
        """``||u~_l(t)||`` for every agent ``l``, shape (n_samples, n)."""
        return self._measures("input_error")

    def objective_errors(self) -> np.ndarray:
        """The objective error over time, shape (n_samples,) (docs/design-notes.md)."""
        return self._measures("objective_error")

    def state_scale(self) -> float:
        """The largest state magnitude ``max |x_{i,c}(t)|`` of the run, over every agent."""
        return float(self._measures("state_scale").max(initial=0.0))

    def input_scale(self) -> float:
        """The largest input magnitude ``max |u_{i,c}(t)|`` of the run, over every agent."""
        return float(self._measures("input_scale").max(initial=0.0))

    def summary(self) -> dict:
        """Measured convergence per agent beside Theorem 1 and 2's bounds.

        Returns
        -------
        dict
            ``{"scenario", "method", "dt", "T", "tolerance", "objective",
            "objective_error_final", "warnings", "complete", "steps",
            "steps_total", "recorded_agents", "agents": [{"label",
            "state_error_initial", "state_error_final", "state_converged_at",
            "Tx_bound", "state_verdict", "state_verdict_reason",
            "input_error_final", "input_converged_at", "Tu_bound",
            "input_verdict", ...}]}``; ``*_converged_at`` is null if the error
            is not below tolerance at the end.  A verdict is ``"holds"``
            (converged before the bound), ``"violated"`` (after it, or not
            converged although ``T`` passed it) or ``"open"`` (not converged,
            ``T`` before the bound), with its reason
            (:func:`khop.metrics.time_verdict`); null for an agent nobody
            estimates.  ``"modelled"`` says what a run models beyond the
            paper's world (``{"communication", "disturbance"}``, null for the
            paper's); then every verdict is ``"open"``, the theorems' bounds
            being no guarantee there.  Under Euler, ``*_floor_estimate`` is the chattering
            floor (:func:`khop.metrics.euler_floor`).  The events per agent:
            ``*_reached_at`` (first time below tolerance), ``*_stays_below``
            (whether it never rises above again), and ``*_exact_at`` (first
            time after which the error stays below ``EXACT_RTOL`` times the
            largest state or input magnitude: exact zero to round-off).  For
            an incomplete run ``T`` is the last recorded time, so the
            verdicts judge what was computed; ``T_scenario`` is the planned one.
        """
        if "summary" not in self._cache:
            from khop.summaries import run_summary

            judged = self
            tr = self.trajectory
            if not tr.complete and len(tr.t) >= MIN_PARTIAL_SAMPLES:
                # Judge the bounds by the time reached, not the one planned.
                system = self.system.with_simulation(T=float(tr.t[-1]))
                judged = dataclasses.replace(self, system=system)
                judged._cache.update(self._cache)
            summary = run_summary(judged)
            summary["complete"] = tr.complete
            summary["steps_total"] = tr.steps_total if tr.steps_total is not None else tr.steps
            summary["recorded_agents"] = (
                self.system.network.n if tr.agents is None else len(tr.agents)
            )
            if not tr.complete:
                summary["T_scenario"] = self.scenario.simulation.T
            summary["engine"] = tr.engine if tr.engine is not None else {"name": "local"}
            self._cache["summary"] = summary
        return copy_json(self._cache["summary"])

    def to_xarray(self):
        """The run as an ``xarray.Dataset`` (dims ``time, agent, component, pair``).

        Variables ``x, u (time, agent, component)``, ``xhat, uhat (time, pair,
        component)`` with coords ``estimator(pair)`` and ``target(pair)``;
        the measures ``state_error, input_error (time, agent)``,
        ``objective_error``, ``state_scale``, ``input_scale (time)``; the
        scenario text, the gains, ``complete`` and ``steps`` in attrs; with
        some agents recorded, ``x, u`` along ``recorded_agent`` and ``xhat,
        uhat`` along ``recorded_pair`` (:func:`khop.recording.dataset_layout`).
        A streamed run's Dataset is its file, opened lazily.
        """
        import xarray as xr

        tr = self.trajectory
        if tr.source is not None:
            return xr.open_dataset(tr.source, engine="netcdf4")
        layout = dataset_layout(self.system, tr.agents, tr.pairs, centralised=self.centralised)
        coords = {"time": tr.t, **layout.coords}
        values = {"x": tr.x, "u": tr.u, "xhat": tr.xhat, "uhat": tr.uhat}
        values.update({name: self._measures(name) for name in MEASURES})
        data = {name: (("time", *dims), values[name]) for name, dims in layout.series.items()}
        ds = xr.Dataset({**data, **layout.static}, coords=coords)
        ds.attrs.update(layout.attrs)
        ds.attrs.update(
            complete=int(tr.complete),
            steps=tr.steps,
            steps_total=tr.steps_total if tr.steps_total is not None else tr.steps,
        )
        ds["time"].attrs["units"] = "s"
        return ds

    def plot(self) -> dict:
        """Figures: ``{"states", "errors", "inputs", "estimates", "objective"}`` -> Figure.

        In the manner of the paper's Fig. 3, plus each state beside its
        estimates (:func:`khop.plotting.plot_run_estimates`).
        """
        from khop.plotting import plot_run

        return plot_run(self.to_xarray())

    def save(
        self, folder: str | Path, *, figures: bool = True, animation: bool = False
    ) -> dict[str, Path]:
        """Write the run's folder: ``results.nc``, ``summary.json``, ``figures/``, ``report.html``.

        The folder is written fresh beside ``folder`` and swapped in whole
        (:func:`khop.fileio.write_folder`): it never mixes two runs, and an
        error or interruption leaves the previous contents as they were.  A
        previous run's ``compare/`` and ``study/`` folders inside it are kept.

        Parameters
        ----------
        folder : path
        figures : bool
            Draw ``figures/*.png`` (the report then embeds them).
        animation : bool
            Also write ``animation.gif`` (2-D positions only).

        Returns
        -------
        dict
            What was written: name -> path.
        """
        source = self.trajectory.source

        def write(out: Path) -> dict[str, Path]:
            nc = out / "results.nc"
            if source is not None:
                import shutil

                atomic_write(nc, lambda p: shutil.copyfile(source, p))
            else:
                ds = self.to_xarray()
                atomic_write(nc, lambda p: ds.to_netcdf(p, engine="netcdf4"))
            return {"results": nc, **write_outputs(self, out, figures, animation)}

        return write_folder(folder, write, keep=("compare", *STUDY_FOLDERS))


def write_outputs(result: SimulationResult, out: Path, figures: bool, animation: bool) -> dict:
    """``summary.json``, the figures, ``report.html`` (and the animation) of a run into ``out``."""
    from khop.report import run_report, write_report

    summary = result.summary()
    written: dict[str, Path] = {"summary": write_json(out / "summary.json", summary)}
    pngs: dict[str, Path] = {}
    if figures and result.complete:
        from khop.plotting import plot_run, save_figures

        ds = result.to_xarray()
        try:
            pngs = save_figures(plot_run(ds), out / "figures")
        finally:
            ds.close()
        written.update(pngs)
    # The report embeds the PNGs just written rather than drawing them again.
    report = run_report(result, figures=pngs, summary=summary)
    written["report"] = write_report(report, out / "report.html")
    if animation and result.complete:
        from khop.plotting.animation import animate

        written["animation"] = animate(result, out / "animation.gif")
    return written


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

    The samples are kept in memory as :func:`khop.recording.plan_recording`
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
    system.check_recording()
    recorder = SampleRecorder(system, plan_recording(system), centralised=centralised)
    result = run_system(system, recorder, centralised, progress)
    check_measurable(result)
    return result


def run_system(
    system: System, recorder, centralised: bool, progress, engine=None
) -> SimulationResult:
    """Step a checked system into ``recorder``, with :func:`khop.integrate.integrate` or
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
