"""Networks: graphs, k-hop sets, the pair operators ``M_l`` and their spectra.

* :mod:`~khop.network.generators`: :class:`~khop.network.generators.Network`
  (also :mod:`~khop.network.graph`'s) and generated graphs.
* :mod:`~khop.network.tasks`: hop levels, the locality order the compiled
  set-up walks in, task graphs and formation offsets.
* :mod:`~khop.network.pairs`: the (estimator, target) pairs' innovation terms
  and the blocks' spectra, in sparse operations.
* :mod:`~khop.network.graph`: :class:`~khop.network.graph.PairStructure`,
  its compiled k-hop rows and Lemma 2's check.
* :mod:`~khop.network.norms`: each agent's estimation-error norm.
* :mod:`~khop.network.jit`: numba compilation, once, for every kernel of khop.
"""
