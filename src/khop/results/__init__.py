"""Results: what a run records, the result object, its measures and its folder.

* :mod:`~khop.results.trajectory`: the recorder protocol, the in-memory record, a run's length.
* :mod:`~khop.results.trajectory` and :mod:`~khop.results.recording`: what a run
  records, and the recorder that streams it to NetCDF.
* :mod:`~khop.results.result`: :class:`~khop.results.result.SimulationResult`.
* :mod:`~khop.results.metrics` and :mod:`~khop.results.summaries`: error
  measures, verdicts, and the JSON reports.
* :mod:`~khop.results.files` and :mod:`~khop.results.folder`: atomic files and
  the run folder's one writer.
"""
