"""A run's result: the scenario, its built system and the recorded trajectory.

:class:`SimulationResult` gives the data (:meth:`~SimulationResult.to_xarray`),
the measured convergence against the theorems' bounds
(:meth:`~SimulationResult.summary`, the JSON contract of
:func:`khop.results.run_summary.run_summary`), figures
(:meth:`~SimulationResult.plot`) and the run's folder
(:meth:`~SimulationResult.save`, through
:func:`khop.results.folder.write_run_folder`).  Runs are made by the engines
(:func:`khop.simulate`, :func:`khop.run_to_folder`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np

from khop.results.contracts import RunSummary
from khop.results.files import atomic_write, row_dicts, write_summary
from khop.results.folder import (
    AGENTS_FILE,
    ANIMATION_FILE,
    FIGURES_FOLDER,
    REPORT_FILE,
    RESULTS_FILE,
    SUMMARY_FILE,
    write_run_folder,
)
from khop.results.recording import MEASURES, dataset_layout, measure
from khop.results.trajectory import Trajectory
from khop.scenario.spec import Scenario
from khop.stepping.heap import release_free_memory
from khop.system import System, replace_cached

__all__ = ["MIN_PARTIAL_SAMPLES", "SimulationResult"]

#: An interrupted run is kept only if it recorded at least this many samples
#: (the initial state alone says nothing a new run would not).
MIN_PARTIAL_SAMPLES = 2


@dataclass(frozen=True, slots=True, eq=False)
class SimulationResult:
    """A run: the scenario, its built system and the recorded trajectory.

    Use :meth:`to_xarray` for the data, :meth:`summary` for the measured
    convergence against the theorems' bounds, :meth:`plot` for figures and
    :meth:`save` to write them all.  A run stopped part-way (Ctrl-C while
    :func:`khop.run_to_folder` streamed it) has ``complete`` False: its samples
    end where it stopped, and its summary judges the bounds by the time it
    reached.
    """

    system: System
    trajectory: Trajectory
    centralised: bool = False
    # The summary is read by save(), the CLI and the report: compute it once.
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def __repr__(self) -> str:
        # A few lines of facts: the default would print every recorded array.
        from khop.results.display import result_repr

        return result_repr(self)

    def _repr_html_(self) -> str:
        """A small table of the run's facts, final errors and verdicts, for notebooks."""
        from khop.results.display import result_html

        return result_html(self)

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

    def summary(self) -> RunSummary:
        """Measured convergence per agent beside Theorem 1 and 2's bounds (``summary.json``).

        Returns
        -------
        RunSummary
            Frozen, computed once; read as a dict (``summary["agents"][0]["label"]``)
            or by attribute (``summary.agents[0].label``), ``to_dict()`` for the
            JSON's builtins (:mod:`khop.results.contracts`; every key in
            docs/results.md).  Per agent, ``*_converged_at`` is null if the error
            is not below tolerance at the end.  A verdict is ``"holds"``
            (converged before the bound), ``"violated"`` (after it, or not
            converged although ``T`` passed it) or ``"open"`` (not converged,
            ``T`` before the bound), with its reason
            (:func:`khop.results.metrics.time_verdict`); null for an agent nobody
            estimates.  ``modelled`` says what a run models beyond the paper's
            world (null for the paper's); then every verdict is ``"open"``, the
            theorems' bounds being no guarantee there.  For an incomplete run
            ``T`` is the last recorded time, so the verdicts judge what was
            computed; ``T_scenario`` is the planned one.
        """
        if "summary" not in self._cache:
            from khop.results.run_summary import summary_and_rows

            judged = self
            tr = self.trajectory
            if not tr.complete and len(tr.t) >= MIN_PARTIAL_SAMPLES:
                # Judge the bounds by the time reached, not the one planned.
                system = self.system.with_simulation(T=float(tr.t[-1]))
                # The measures are the same samples' whatever T the bounds are judged by.
                judged = replace_cached(self, system=system)
            planned = None if tr.complete else self.scenario.simulation.T
            # The rows' values as the JSON holds them, as columns, come with it: save()
            # writes them as they are.
            summary, columns = summary_and_rows(judged, T_scenario=planned)
            self._cache["summary"], self._cache["summary_rows"] = summary, columns
        return self._cache["summary"]

    def _summary_parts(self) -> tuple[dict, dict | None]:
        """``self.summary().to_dict()`` for the writer: the document, and its rows' columns.

        Encoding 10^5 rows to JSON, checking them and decoding them again to
        dicts (what ``to_dict()`` does) would cost seconds only to copy them;
        the summary's other keys, few, go through ``to_dict()`` and its checks,
        and the rows are the columns made with the summary
        (:func:`khop.results.run_summary.summary_and_rows`), the document's
        ``agents`` empty.  The columns are handed over once: kept, they would
        hold a pointer per value of 10^5 rows for the result's life (a later call
        converts the summary, as before; then the columns are None).
        """
        summary = self.summary()
        columns = self._cache.pop("summary_rows", None)
        if columns is None:  # handed over already, or a NaN where null is refused: to_dict() says
            return summary.to_dict(), None
        return msgspec.structs.replace(summary, agents=()).to_dict(), columns

    def _summary_document(self) -> dict:
        """``self.summary().to_dict()``, its rows made from the columns made with the summary."""
        document, columns = self._summary_parts()
        if columns is not None:
            document["agents"] = row_dicts(columns)
        return document

    def _write_summary(self, out: Path) -> dict[str, Path]:
        """``summary.json`` (and ``agents.csv``) in ``out``, of :meth:`_summary_parts`.

        The columns go when it returns, before the report is made."""
        document, columns = self._summary_parts()
        return write_summary(out / SUMMARY_FILE, document, out / AGENTS_FILE, columns=columns)

    def to_xarray(self):
        """The run as an ``xarray.Dataset`` (dims ``time, agent, component, pair``).

        Variables ``x, u (time, agent, component)``, ``xhat, uhat (time, pair,
        component)`` with coords ``estimator(pair)`` and ``target(pair)``;
        the measures ``state_error, input_error (time, agent)``,
        ``objective_error``, ``state_scale``, ``input_scale (time)``; the
        scenario text, the gains, ``complete`` and ``steps`` in attrs; with
        some agents recorded, ``x, u`` along ``recorded_agent`` and ``xhat,
        uhat`` along ``recorded_pair`` (:func:`khop.results.recording.dataset_layout`).
        Whatever is recorded, ``x_final (agent, component)`` (every agent's
        state at the last sample, its ``time`` an attribute) and the graphs'
        edges ``comm_edge_*``, ``task_edge_*``; every variable has its CF
        attributes (:mod:`khop.results.cf`).
        A streamed run's Dataset is its file, opened lazily.
        """
        import xarray as xr

        from khop.results.cf import describe
        from khop.results.recording import final_state

        tr = self.trajectory
        if tr.source is not None:
            return xr.open_dataset(tr.source, engine="netcdf4")
        layout = dataset_layout(self.system, tr.agents, tr.pairs, centralised=self.centralised)
        coords = {"time": tr.t, **layout.coords}
        values = {"x": tr.x, "u": tr.u, "xhat": tr.xhat, "uhat": tr.uhat}
        values.update({name: self._measures(name) for name in MEASURES})
        data = {name: (("time", *dims), values[name]) for name, dims in layout.series.items()}
        x_final, final_time = final_state(self.system, tr)
        static = {**layout.static, "x_final": (layout.static["x_final"][0], x_final)}
        ds = xr.Dataset({**data, **static}, coords=coords)
        ds.attrs.update(layout.attrs)
        ds.attrs.update(
            complete=int(tr.complete),
            steps=tr.steps,
            steps_total=tr.steps_total if tr.steps_total is not None else tr.steps,
        )
        describe(ds, final_time)
        return ds

    def plot(self, kind: str | None = None):
        """The run's figures, or one of them.

        In the manner of the paper's Fig. 3, plus each state beside its
        estimates (:func:`khop.plotting.plot_run_estimates`).

        Parameters
        ----------
        kind : str, optional
            One figure's name (``"states"``, ``"errors"``, ...: those of
            :data:`khop.plotting.run.RUN_FIGURES`), drawn alone.

        Returns
        -------
        dict or Figure
            Without ``kind``, every figure: name -> Figure; with it, that Figure.
        """
        from khop.plotting import plot_run

        if kind is None:
            return plot_run(self.to_xarray())
        return plot_run(self.to_xarray(), kinds=(kind,))[kind]

    def save(
        self,
        folder: str | Path,
        *,
        figures: bool = True,
        animation: bool = False,
        swap: bool = True,
    ) -> dict[str, Path]:
        """Write the run's folder: ``results.nc``, ``summary.json``, ``figures/``, ``report.html``.

        The folder is written fresh beside ``folder`` and swapped in whole
        (:func:`khop.results.folder.write_folder`): it never mixes two runs, and an
        error or interruption leaves the previous contents as they were.  A
        previous run's ``compare/`` and ``study/`` folders inside it are kept.

        Parameters
        ----------
        folder : path
        figures : bool
            Draw ``figures/*.png`` (the report then embeds them).
        animation : bool
            Also write ``animation.gif`` (2-D positions only).
        swap : bool
            True: write a fresh folder and swap it in.  False: ``folder`` is
            the staging folder of a run being written
            (:func:`khop.engines.run.run_to_folder`), whose ``results.nc`` is
            already there; add the other files to it.

        Returns
        -------
        dict
            What was written: name -> path.
        """
        if swap:
            return self._swapped_in(folder, figures, animation)
        out = Path(folder)
        from khop.report.run import run_report, write_report

        summary = self.summary()
        written: dict[str, Path] = self._write_summary(out)
        release_free_memory()  # the rows' columns, gone: room for the report's work
        pngs: dict[str, Path] = {}
        if figures and self.complete:
            from khop.plotting import plot_run, save_figures

            ds = self.to_xarray()
            try:
                pngs = save_figures(plot_run(ds), out / FIGURES_FOLDER)
            finally:
                ds.close()
            written.update(pngs)
        # The report embeds the PNGs just written rather than drawing them again.
        report = run_report(self, figures=pngs, summary=summary)
        written["report"] = write_report(report, out / REPORT_FILE)
        if animation and self.complete:
            from khop.plotting.animation import animate

            written["animation"] = animate(self, out / ANIMATION_FILE)
        return written

    def _swapped_in(self, folder, figures: bool, animation: bool) -> dict[str, Path]:
        """:meth:`save` into a fresh folder, swapped in whole."""
        source = self.trajectory.source

        def write(out: Path) -> dict[str, Path]:
            nc = out / RESULTS_FILE
            if source is not None:
                import shutil

                atomic_write(nc, lambda p: shutil.copyfile(source, p))
            else:
                ds = self.to_xarray()
                atomic_write(nc, lambda p: ds.to_netcdf(p, engine="netcdf4"))
            outputs = self.save(out, figures=figures, animation=animation, swap=False)
            return {"results": nc, **outputs}

        return write_run_folder(folder, write)
