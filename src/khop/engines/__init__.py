"""Engines: the ways a built system is run, each with the same guarantees.

* :mod:`~khop.engines.local`: the vectorised loop in this process.
* :mod:`~khop.engines.run`: :func:`~khop.engines.run.simulate` and
  :func:`~khop.engines.run.run_to_folder`, the one way into every engine.
* :mod:`~khop.engines.deploy`: every agent its own runtime (``agents``), or
  its own process over Zenoh (``deploy``).
* :mod:`~khop.engines.mpi`: one scenario on several MPI ranks.
"""
