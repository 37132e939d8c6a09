"""Networks: graphs, k-hop sets, the pair operators ``M_l`` and their spectra.

* :mod:`~khop.network.pairs`: hop levels and the (estimator, target) pairs, in sparse operations.
* :mod:`~khop.network.graph`: :class:`~khop.network.graph.Network`,
  :class:`~khop.network.graph.PairStructure` and Lemma 2's check.
* :mod:`~khop.network.generators`: generated graphs.
* :mod:`~khop.network.tasks`: task graphs and formation offsets.
"""
