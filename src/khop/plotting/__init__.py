"""The plotting layer: every figure khop draws, and the one way figures are saved.

Three families, each named after what it draws:

- a run (:func:`plot_run` and its parts ``plot_run_*``, named in
  :data:`RUN_FIGURES`), from the ``xarray.Dataset`` of
  :meth:`khop.results.result.SimulationResult.to_xarray` or one read back from
  ``results.nc``, in the manner of the paper's Fig. 3, plus the agents' paths
  in the plane (:func:`plot_run_plane`) and the communication graph with one
  agent's k-hop set (:func:`plot_run_graph`), see ``docs/figures.md``;
- a comparison (:func:`plot_compare` and its parts ``plot_compare_*``), from
  a :class:`~khop.studies.compare.Comparison` or its ``to_dict()``;
- a step-size study (:func:`plot_study_dt`), from a
  :class:`~khop.studies.dt.DtStudy`, and a robustness sweep
  (:func:`plot_study_sweep`), from a :class:`~khop.studies.sweeps.RobustnessStudy`;
- an animation of a run (:func:`khop.plotting.animation.animate`), written
  as a GIF or MP4 whose pixel size, not a print resolution, sets its DPI.

Every function returns a ``matplotlib.figure.Figure`` (``plot_run`` and
``plot_compare`` a dict of them); nothing here calls ``show()`` or touches
pyplot's global state, and matplotlib is imported only inside functions, so
``import khop`` works without it.  Figures are rendered only by
:func:`figure_png`, at :data:`DPI`; error values on log axes are clipped at
:data:`LOG_FLOOR`, and where some value is exactly zero a dotted line at the
floor is labelled :data:`EXACT_ZERO`.  Lines are drawn through at most
:data:`MAX_POINTS` samples (:func:`decimate` keeps each bucket's min and max,
so no spike is hidden); above a dozen agents, a run figure draws the
distribution over agents (median, 10-90 % band, range) and names the worst.

Axes are placed by fixed margins in inches, with no layout engine: a
constrained layout measures every text again on each save, which cost more
than the drawing itself.
"""

from khop.plotting.common import (
    DPI,
    EXACT_ZERO,
    LOG_FLOOR,
    MAX_POINTS,
    REQUIRED,
    TARGET_PANELS,
    decimate,
    figure_png,
    save_figures,
)
from khop.plotting.compare import (
    plot_compare,
    plot_compare_communication,
    plot_compare_convergence,
    plot_compare_objective,
    plot_compare_spectra,
)
from khop.plotting.graph import plot_run_graph
from khop.plotting.plane import plot_run_plane
from khop.plotting.run import (
    RUN_FIGURES,
    plot_run,
    plot_run_errors,
    plot_run_estimates,
    plot_run_inputs,
    plot_run_objective,
    plot_run_states,
)
from khop.plotting.study import plot_study_dt, plot_study_sweep

__all__ = [
    "DPI",
    "EXACT_ZERO",
    "LOG_FLOOR",
    "MAX_POINTS",
    "REQUIRED",
    "RUN_FIGURES",
    "TARGET_PANELS",
    "decimate",
    "figure_png",
    "plot_compare",
    "plot_compare_communication",
    "plot_compare_convergence",
    "plot_compare_objective",
    "plot_compare_spectra",
    "plot_run",
    "plot_run_errors",
    "plot_run_estimates",
    "plot_run_graph",
    "plot_run_inputs",
    "plot_run_objective",
    "plot_run_plane",
    "plot_run_states",
    "plot_study_dt",
    "plot_study_sweep",
    "save_figures",
]
