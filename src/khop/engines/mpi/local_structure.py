"""A rank's target blocks as a pair structure over its own agents, for its steps.

:func:`local_structure` relabels a structure's blocks of the rank's agents
into local indices (agents ``0..n_own-1``, pairs ``0..n_own_pairs-1``),
each pair keeping its terms in their order: the steps read the same values
in the same order as one process.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from khop.network.graph import Network, PairStructure
from khop.network.pairs import InnovationTerms

__all__ = ["local_structure", "rows_of"]


def rows_of(matrix: sp.csr_array, rows: np.ndarray, column_map: np.ndarray, shape) -> sp.csr_array:
    """``matrix[rows]`` with columns relabelled, entries in their stored order.

    Keeping the storage order keeps each row's summation order in a product,
    so a row's result is the 1-process one bit for bit.
    """
    starts, stops = matrix.indptr[rows], matrix.indptr[rows + 1]
    length = stops - starts
    take = np.repeat(starts - np.cumsum(length) + length, length) + np.arange(length.sum())
    indptr = np.zeros(shape[0] + 1, dtype=np.intp)
    indptr[1 : len(rows) + 1] = np.cumsum(length)
    indptr[len(rows) + 1 :] = indptr[len(rows)]
    indices = column_map[matrix.indices[take]]
    assert not len(indices) or indices.min() >= 0, "a controller reads a row not in the halo"
    return sp.csr_array((matrix.data[take], indices.astype(np.intp), indptr), shape=shape)


def _local_terms(terms: InnovationTerms, own: np.ndarray, pair_local, agent_local, n_pairs):
    """The owned pairs' innovation terms, each pair's sources in its own order.

    The global layout filtered to the owned pairs stays sorted by descending
    term count (ties by pair index), as :func:`khop.network.pairs.innovation_terms`
    lays it out, and a pair's sources are all in its own target's block.
    """
    n_local = int(own.sum())
    kept = own[terms.order]
    order = pair_local[terms.order[kept]]
    position = np.empty(n_local, dtype=np.intp)
    position[order] = np.arange(n_local)
    before = np.concatenate([[0], np.cumsum(kept)])
    counts = before[terms.counts]
    counts = counts[counts > 0].astype(np.intp)
    rank_of = np.repeat(np.arange(len(terms.counts)), terms.counts)
    column = np.arange(len(terms.source)) - terms.offsets[rank_of]
    src = terms.source[kept[column]]
    is_estimate = src < n_pairs
    local_src = np.where(
        is_estimate,
        pair_local[np.where(is_estimate, src, 0)],
        n_local + agent_local[np.where(is_estimate, 0, src - n_pairs)],
    )
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.intp)
    return InnovationTerms(order, position, counts, local_src.astype(np.intp), offsets)


def _local_network(net: Network, agents: np.ndarray) -> Network:
    """The communication graph among ``agents`` (local indices)."""
    adjacency = sp.csr_array(net.adjacency[agents][:, agents])
    upper = sp.triu(adjacency, k=1).tocoo()
    return Network(
        tuple(net.labels[i] for i in agents),
        np.stack([upper.row, upper.col], axis=1).astype(np.intp).reshape(-1, 2),
        adjacency,
    )


def _own_structure(st: PairStructure, agents, agent_local) -> PairStructure:
    """:func:`_local_structure` of a structure of the rank's blocks alone (``own_blocks``)."""
    n_own, terms = len(agents), st.terms
    source, n_pairs = terms.source, st.n_pairs
    for start in range(0, len(source), 2**22):  # in place, in slices: no term-sized temporaries
        chunk = source[start : start + 2**22]
        truth = chunk >= n_pairs  # [estimates; true values]: the values' rows become local
        chunk[truth] = n_pairs + agent_local[chunk[truth] - n_pairs]
    sizes = np.diff(st.target_ptr)[agents]
    return dataclasses.replace(
        st,
        network=_local_network(st.network, agents),
        hops=sp.csr_array((n_own, n_own), dtype=np.int8),
        target=agent_local[st.target],
        target_ptr=np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp),
        pair_of=sp.csr_array((n_own, n_own), dtype=np.intp),
        eig_min=st.eig_min[agents],
        eig_max=st.eig_max[agents],
    )


def local_structure(
    st: PairStructure, agents, pairs, agent_local, pair_local, *, own_blocks: bool = False
) -> PairStructure:
    """The rank's target blocks as a pair structure over its own agents (a view for stepping).

    ``estimator`` keeps global agent indices (estimators may live on other
    ranks); ``pair_of`` is empty.  What the steps read (``terms``,
    ``target``, ``target_ptr``, ``M``, the gains' layout) is local and exact.

    ``own_blocks``: ``st`` holds the rank's blocks alone, its pairs in local
    order already (:func:`khop.engines.mpi.build.build_rank`).  Its arrays are
    then taken as they are, the terms' sources relabelled in place (``st``
    is spent), and ``hops`` left empty (no step reads it): no second copy.
    """
    if own_blocks:
        return _own_structure(st, agents, agent_local)
    net = st.network
    network = _local_network(net, agents)
    own = np.zeros(st.n_pairs, dtype=bool)
    own[pairs] = True
    n_own = len(agents)
    sizes = np.diff(st.target_ptr)[agents]
    fields = {
        "network": network,
        "hops": sp.csr_array(st.hops[agents][:, agents]),
        "target": agent_local[st.target[pairs]],
        "target_ptr": np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp),
        "M": rows_of(st.M, pairs, pair_local, (len(pairs), len(pairs))),
        "pair_of": sp.csr_array((n_own, n_own), dtype=np.intp),
        "terms": _local_terms(st.terms, own, pair_local, agent_local, st.n_pairs),
    }
    for f in dataclasses.fields(PairStructure):
        if not f.init or f.name in fields:
            continue
        value = getattr(st, f.name)
        # Per-pair and per-agent arrays (estimator, pin, the spectra) keep the rank's rows;
        # whole blocks are kept, so per-block layouts stay valid.
        if isinstance(value, np.ndarray) and value.shape[:1] == (st.n_pairs,):
            value = value[pairs]
        elif isinstance(value, np.ndarray) and value.shape[:1] == (net.n,):
            value = value[agents]
        elif isinstance(value, (np.ndarray, sp.sparray)):
            raise TypeError(f"PairStructure.{f.name}: no rule to split it between ranks")
        fields[f.name] = value
    return PairStructure(**fields)
