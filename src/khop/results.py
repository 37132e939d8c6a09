"""Running a scenario and what comes out: the result object and its files.

:func:`simulate` runs a scenario (or a built system) and returns a
:class:`SimulationResult`, whose :meth:`~SimulationResult.summary` is the
JSON contract of :func:`khop.summaries.run_summary`.  Files are written
atomically: each goes to a temporary name in the same folder and is renamed
into place only when complete, so an interrupted run never leaves a
half-written file under the final name.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from khop import __version__
from khop.config import Scenario
from khop.errors import KhopInputError
from khop.fileio import atomic_write, write_folder, write_json
from khop.integrate import Trajectory, integrate
from khop.metrics import error_norms
from khop.system import System, build_system

__all__ = ["SimulationResult", "simulate"]


# ------------------------------------------------------------------ results
@dataclass(frozen=True, slots=True, eq=False)
class SimulationResult:
    """A finished run: the scenario, its built system and the recorded trajectory.

    Use :meth:`to_xarray` for the data, :meth:`summary` for the measured
    convergence against the theorems' bounds, :meth:`plot` for figures and
    :meth:`save` to write them all.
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

    def state_errors(self) -> np.ndarray:
        """``||x~_l(t)||`` for every agent ``l``, shape (n_samples, n)."""
        tr = self.trajectory
        return error_norms(self.system.structure, tr.x, tr.xhat)

    def input_errors(self) -> np.ndarray:
        """``||u~_l(t)||`` for every agent ``l``, shape (n_samples, n)."""
        tr = self.trajectory
        return error_norms(self.system.structure, tr.u, tr.uhat)

    def objective_errors(self) -> np.ndarray:
        """The objective error over time, shape (n_samples,) (docs/design-notes.md)."""
        return self.system.controller.objective_error(self.trajectory.x)

    def summary(self) -> dict:
        """Measured convergence per agent beside Theorem 1 and 2's bounds.

        Returns
        -------
        dict
            ``{"scenario", "method", "dt", "T", "tolerance", "objective",
            "objective_error_final", "warnings", "agents": [{"label",
            "state_error_initial", "state_error_final", "state_converged_at",
            "Tx_bound", "state_verdict", "state_verdict_reason",
            "input_error_final", "input_converged_at", "Tu_bound",
            "input_verdict", ...}]}``; ``*_converged_at`` is null if the error
            is not below tolerance at the end.  A verdict is ``"holds"``
            (converged before the bound), ``"violated"`` (after it, or not
            converged although ``T`` passed it) or ``"open"`` (not converged,
            ``T`` before the bound), with its reason
            (:func:`khop.metrics.time_verdict`); null for an agent nobody
            estimates.  Under Euler, ``*_floor_estimate`` is the chattering
            floor (:func:`khop.metrics.euler_floor`).  The events per agent:
            ``*_reached_at`` (first time below tolerance), ``*_stays_below``
            (whether it never rises above again), and ``*_exact_at`` (first
            time after which the error stays below ``EXACT_RTOL`` times the
            largest state or input magnitude: exact zero to round-off).
        """
        if "summary" not in self._cache:
            from khop.summaries import run_summary

            self._cache["summary"] = run_summary(self)
        return copy.deepcopy(self._cache["summary"])

    def to_xarray(self):
        """The run as an ``xarray.Dataset`` (dims ``time, agent, component, pair``).

        Variables ``x, u (time, agent, component)``, ``xhat, uhat (time, pair,
        component)`` with coords ``estimator(pair)`` and ``target(pair)``;
        derived ``state_error, input_error (time, agent)`` and
        ``objective_error (time)``; the scenario text and the gains in attrs.
        """
        import xarray as xr

        st, d, tr = self.system.structure, self.system.design, self.trajectory
        labels = _coord_labels(st.network.labels)
        coords = {
            "time": tr.t,
            "agent": labels,
            "component": np.arange(tr.x.shape[-1]),
            "pair": np.arange(st.n_pairs),
            "estimator": ("pair", labels[st.estimator]),
            "target": ("pair", labels[st.target]),
        }
        ds = xr.Dataset(
            {
                "x": (("time", "agent", "component"), tr.x),
                "u": (("time", "agent", "component"), tr.u),
                "xhat": (("time", "pair", "component"), tr.xhat),
                "uhat": (("time", "pair", "component"), tr.uhat),
                "state_error": (("time", "agent"), self.state_errors()),
                "input_error": (("time", "agent"), self.input_errors()),
                "objective_error": (("time",), self.objective_errors()),
                "omega": (("agent",), d.omega),
                "theta": (("agent",), d.theta),
                "pi": (("agent",), d.pi),
                "omega_min": (("agent",), d.omega_min),
                "theta_min": (("agent",), d.theta_min),
                "pi_min": (("agent",), d.pi_min),
            },
            coords=coords,
        )
        sc = self.scenario
        ds.attrs.update(
            {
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
                "G": d.G.ravel(),
                "G_shape": np.array(d.G.shape),
                "input_bound": d.input_bound,
                "input_rate_bound": d.input_rate_bound,
                "euler_dt_max": d.euler_dt_max,
                "khop_version": __version__,
            }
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
        from khop.report import run_report, write_report

        ds = self.to_xarray()

        def write(out: Path) -> dict[str, Path]:
            written: dict[str, Path] = {}
            nc = out / "results.nc"
            atomic_write(nc, lambda p: ds.to_netcdf(p, engine="netcdf4"))
            written["results"] = nc
            written["summary"] = write_json(out / "summary.json", self.summary())
            pngs: dict[str, Path] = {}
            if figures:
                from khop.plotting import plot_run, save_figures

                pngs = save_figures(plot_run(ds), out / "figures")
                written.update(pngs)
            # The report embeds the PNGs just written rather than drawing them again.
            report = run_report(self, figures=pngs)
            written["report"] = write_report(report, out / "report.html")
            if animation:
                from khop.plotting.animation import animate

                written["animation"] = animate(self, out / "animation.gif")
            return written

        return write_folder(folder, write, keep=("compare", "study"))


def _coord_labels(labels) -> np.ndarray:
    """Labels as a homogeneous array: ints stay ints, anything else becomes str."""
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in labels):
        return np.array(labels, dtype=np.int64)
    return np.array([str(v) for v in labels], dtype=object)


def simulate(
    target: Scenario | System,
    *,
    scheme: str | None = None,
    centralised: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Run a scenario: build it (unless given a built system), check the step, integrate.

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
        explicit-Euler bound, the plant's), if the recorded samples would not
        fit in memory, or if the run diverges.
    """
    if isinstance(target, System):
        if scheme is not None and scheme != target.structure.scheme:
            raise KhopInputError(
                f"scheme = {scheme!r} given with a system built for {target.structure.scheme!r}; "
                "build the system for that scheme"
            )
        system = target
    else:
        system = build_system(target, scheme=scheme)
    system.check_step()
    system.check_recording()
    scenario, sim = system.scenario, system.scenario.simulation
    loop = dataclasses.replace(system.loop, centralised=True) if centralised else system.loop
    try:
        trajectory = integrate(
            loop,
            system.initial_state(),
            sim.T,
            sim.dt,
            record_every=sim.record_every,
            method=sim.method,
            progress=progress,
        )
    except KhopInputError as exc:  # a diverging run: say which scenario
        raise exc.within(scenario.source) from None
    result = SimulationResult(system, trajectory, centralised=centralised)
    # Measure now, so that a run whose errors cannot be measured in floating
    # point (states near 1e300: their squares overflow) is refused, not saved.
    with np.errstate(over="raise", invalid="raise"):
        try:
            result.summary()
        except FloatingPointError as exc:
            raise KhopInputError(
                f"{scenario.source}: the run's values are too large to measure ({exc} in its "
                "error norms); scale the scenario (x0, G, the gains) to moderate magnitudes"
            ) from None
    return result
