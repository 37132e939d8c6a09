"""Scenarios: TOML, dicts or Python in, frozen specs out.  Imports no numpy.

* :mod:`~khop.scenario.schema`: the typed, frozen specs (msgspec) and the JSON Schema.
* :mod:`~khop.scenario.messages`: the wording of a spec's refusals.
* :mod:`~khop.scenario.edgefile`: edge-list files.
* :mod:`~khop.scenario.checks`: the checks between values that need no numerics.
* :mod:`~khop.scenario.spec`: :class:`~khop.scenario.spec.Scenario`, files and the
  built-in examples (``examples/*.toml``).
"""

from khop.scenario import spec  # noqa: F401  (khop.scenario.spec.* once khop.scenario is)
