"""The sparse pair structure equals the dense construction it replaced, bit for bit."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import khop
from khop.network.graph import Network, pair_structure
from khop.network.pairs import entries
from tests.reference.dense_pairs import dense_pair_parts


def assert_same(structure, dense) -> None:
    dist = dense["distances"]
    for name in ("estimator", "target", "target_ptr", "pin"):
        np.testing.assert_array_equal(getattr(structure, name), dense[name], err_msg=name)
    difference = sp.csr_array(structure.M - dense["M"])
    assert difference.count_nonzero() == 0 and structure.M.shape == dense["M"].shape
    for mine, theirs in zip(structure.blocks, dense["blocks"], strict=True):
        np.testing.assert_array_equal(mine, theirs)
    # The same LAPACK routine on the same matrices: the same eigenvalues.
    np.testing.assert_array_equal(structure.eig_min, dense["eig_min"])
    np.testing.assert_array_equal(structure.eig_max, dense["eig_max"])
    for l, block in enumerate(dense["blocks"]):  # the full spectra, batched, are each block's own
        np.testing.assert_array_equal(
            structure.eigenvalues[structure.block(l)], np.linalg.eigvalsh(block)
        )
    # Each pair's terms, in summation order: a neighbour's estimate or relayed truth.
    n_pairs = structure.n_pairs
    for p in range(n_pairs):
        i, l = structure.estimator[p], structure.target[p]
        want = []
        for j in sorted(
            structure.network.adjacency.indices[
                structure.network.adjacency.indptr[i] : structure.network.adjacency.indptr[i + 1]
            ]
        ):
            q = structure.pair_index(int(j), int(l))
            if q >= 0:
                want.append(q)
            elif structure.scheme == "khop" and dist[j, l] == 1:
                want.append(n_pairs + l)
        if structure.scheme == "predecessor" and i == l:
            want.append(n_pairs + l)
        np.testing.assert_array_equal(structure.terms.sources_of(p), want)
    within = (dist >= 1) & (dist <= structure.k)
    i, j = np.nonzero(np.ones_like(dist, dtype=bool))
    got = entries(structure.hops, i, j).reshape(dist.shape)
    np.testing.assert_array_equal(got, np.where(within, dist, 0))


@pytest.mark.parametrize("name", list(khop.example_names()))
@pytest.mark.parametrize("scheme", ["khop", "predecessor"])
def test_every_example_builds_the_same_structure(name, scheme):
    system = khop.build_system(khop.builtin_scenario(name), scheme=scheme)
    st_ = system.structure
    assert_same(st_, dense_pair_parts(st_.network, st_.k, scheme))


@settings(max_examples=40, deadline=None)
@given(
    st.integers(3, 28),
    st.floats(0.08, 0.6),
    st.integers(0, 10_000),
    st.integers(2, 4),
    st.sampled_from(["khop", "predecessor"]),
)
def test_random_graphs_build_the_same_structure(n, p, seed, k, scheme):
    g = nx.gnp_random_graph(n, p, seed=seed)
    if not nx.is_connected(g):
        g = nx.compose(g, nx.path_graph(n))
    net = Network.from_networkx(g)
    assert_same(pair_structure(net, k, scheme), dense_pair_parts(net, k, scheme))


def test_distance_beyond_k_is_found_by_search():
    net = Network.from_networkx(nx.path_graph(8))
    structure = pair_structure(net, 2)
    assert structure.distance(0, 1) == 1 and structure.distance(0, 2) == 2
    assert structure.distance(0, 7) == 7 and structure.distance(3, 3) == 0


def test_entries_is_a_sparse_lookup():
    m = sp.csr_array(np.array([[0, 2, 0], [3, 0, 0], [0, 0, 5]]))
    got = entries(m, np.array([0, 0, 1, 2, 2]), np.array([1, 0, 0, 2, 1]))
    np.testing.assert_array_equal(got, [2, 0, 3, 5, 0])


@pytest.mark.parametrize("name", ["paper", "formation", "flocking", "nonlinear-consensus"])
def test_the_large_system_plant_bound_agrees_with_the_dense_one(name, monkeypatch):
    """Above DENSE_LIMIT the bound comes from the blocks A - λ K - K_d over [0, λ_max(L_T)];
    forced on the examples, it matches the dense Jacobian's to the grid's resolution."""
    import khop.control.stability as plant

    system = khop.build_system(khop.builtin_scenario(name))
    dense = plant.plant_dt_max(system.loop)
    monkeypatch.setattr(plant, "DENSE_LIMIT", 0)
    sampled = plant.plant_dt_max(system.loop)
    assert sampled <= dense * (1 + 1e-9)  # the grid holds the spectrum's hull: never larger
    assert sampled >= dense * (1 - 1e-3)
    spectrum = plant.nominal_spectrum(system.loop)
    assert spectrum.growing().size == 0


@pytest.mark.parametrize("chunk", [1, 5, 64])
@pytest.mark.parametrize("scheme", ["khop", "predecessor"])
def test_terms_and_M_do_not_depend_on_the_chunking(chunk, scheme, monkeypatch):
    """The set-up works on chunks of pairs to bound its memory; any chunking gives the same."""
    import khop.network.pairs

    network = Network.from_networkx(nx.connected_watts_strogatz_graph(40, 4, 0.3, seed=3))
    whole = pair_structure(network, 3, scheme)
    monkeypatch.setattr(khop.network.pairs, "_CHUNK_CANDIDATES", chunk)
    pieces = pair_structure(network, 3, scheme)
    for name in ("order", "position", "counts", "source", "offsets"):
        np.testing.assert_array_equal(getattr(pieces.terms, name), getattr(whole.terms, name))
    assert (pieces.M != whole.M).nnz == 0
    assert_same(pieces, dense_pair_parts(network, 3, scheme))
