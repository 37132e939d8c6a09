"""Reports: self-contained HTML pages from a run's or a study's data and figures.

* :mod:`~khop.report.html`: the page's frame and its pieces.
* :mod:`~khop.report.run`: a run's and a comparison's report.
* :mod:`~khop.report.sweep`: a study's report.
"""
