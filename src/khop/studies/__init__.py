"""Studies: many runs of one scenario, as data.

* :mod:`~khop.studies.dt`: the step-size study.
* :mod:`~khop.studies.sweeps`: the robustness sweeps (delay, loss, noise, disturbance).
* :mod:`~khop.studies.compare`: khop against the predecessor and the centralised run.
* :mod:`~khop.studies.interrupted`: an interrupted study keeps its finished runs.
"""
