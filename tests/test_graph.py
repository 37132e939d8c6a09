"""Graph facts: k-hop sets against networkx BFS, the pair index, M_l and the paper's lemmas."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khop.errors import KhopInputError
from khop.network.graph import Network, khop_sets, pair_structure


@st.composite
def connected_graphs(draw, max_n: int = 14):
    """A random connected graph: a random tree plus random extra edges."""
    n = draw(st.integers(2, max_n))
    parents = [draw(st.integers(0, i - 1)) for i in range(1, n)]
    edges = {(p, i) for i, p in zip(range(1, n), parents, strict=True)}
    extra = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=2 * n))
    edges |= {(min(a, b), max(a, b)) for a, b in extra if a != b}
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_edges_from(edges)
    return g


def bfs_khop(g: nx.Graph, node, k: int) -> set:
    lengths = nx.single_source_shortest_path_length(g, node, cutoff=k)
    return {v for v, d in lengths.items() if d >= 2}


@settings(max_examples=60, deadline=None)
@given(connected_graphs(), st.integers(2, 5))
def test_khop_sets_equal_networkx_bfs(g, k):
    net = Network.from_networkx(g)
    sets = khop_sets(net, k)
    for i, node in enumerate(net.labels):
        assert {net.labels[j] for j in sets[i]} == bfs_khop(g, node, k)


@settings(max_examples=60, deadline=None)
@given(connected_graphs(), st.integers(2, 5))
def test_khop_sets_symmetric_and_monotone_in_k(g, k):
    net = Network.from_networkx(g)
    sets = [set(s) for s in khop_sets(net, k)]
    bigger = [set(s) for s in khop_sets(net, k + 1)]
    for i in range(net.n):
        assert i not in sets[i]
        assert not sets[i] & set(net.neighbors(i))
        for j in sets[i]:
            assert i in sets[j]  # l in K_i <=> i in K_l
        assert sets[i] <= bigger[i]


def _positive_definite(a: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        return False
    return True


@settings(max_examples=60, deadline=None)
@given(connected_graphs(), st.integers(2, 4))
def test_pair_structure_matches_literal_M_and_lemma_2(g, k):
    net = Network.from_networkx(g)
    ps = pair_structure(net, k)
    sets = khop_sets(net, k)
    adj = nx.to_numpy_array(g, nodelist=net.labels)
    assert ps.n_pairs == sum(len(s) for s in sets)
    for l in range(net.n):
        block = ps.block(l)
        np.testing.assert_array_equal(ps.estimator[block], sets[l])
        assert np.all(ps.target[block] == l)
        K = sets[l]
        if len(K) == 0:
            assert np.isnan(ps.eig_min[l])
            continue
        # M_l = Laplacian of the subgraph induced by K_l + diag(|N_i ∩ N_l|), literally.
        sub = g.subgraph([net.labels[i] for i in K])
        lap = nx.laplacian_matrix(sub, nodelist=[net.labels[i] for i in K]).toarray()
        common = np.array([adj[i] @ adj[l] for i in K])
        expected = lap + np.diag(common)
        np.testing.assert_array_equal(ps.blocks[l], expected)
        np.testing.assert_array_equal(ps.M[block, block].toarray(), expected)
        # Lemma 2 (connected graph => M_l positive definite), by Cholesky, not eigvalsh.
        assert _positive_definite(expected)
        # The extreme eigenvalues by their defining inertia: M - mu I is positive
        # definite for mu below lmin and not above it; lmax likewise for mu I - M.
        lo, hi = ps.eig_min[l], ps.eig_max[l]
        step = 1e-9 * hi
        eye = np.eye(len(K))
        assert _positive_definite(expected - (lo - step) * eye)
        assert not _positive_definite(expected - (lo + step) * eye)
        assert _positive_definite((hi + step) * eye - expected)
        assert not _positive_definite((hi - step) * eye - expected)
        for p, i in zip(range(block.start, block.stop), K, strict=True):
            assert ps.pair_index(i, l) == p


@settings(max_examples=60, deadline=None)
@given(connected_graphs(), st.integers(2, 4))
def test_lemma_1_every_estimator_hears_about_its_target(g, k):
    """Lemma 1: each i in K_l has a neighbour in K_l or in N_l, and every connected
    component of the subgraph induced by K_l contains a pinned agent."""
    net = Network.from_networkx(g)
    ps = pair_structure(net, k)
    for l in range(net.n):
        K = set(ps.estimator[ps.block(l)])
        N_l = set(net.neighbors(l))
        for i in K:
            N_i = set(net.neighbors(i))
            assert N_i & K or N_i & N_l
        sub = g.subgraph([net.labels[i] for i in K])
        pinned = {
            net.labels[i]
            for i, h in zip(ps.estimator[ps.block(l)], ps.pin[ps.block(l)], strict=True)
            if h > 0
        }
        for comp in nx.connected_components(sub):
            assert comp & pinned


def test_paper_path_example():
    """The paper's Example 1 and Remark 2: path 1-2-3-4, k = 3."""
    net = Network.from_edges([[1, 2], [2, 3], [3, 4]])
    ps = pair_structure(net, 3)
    assert [list(map(int, ps.targets_of(i))) for i in range(4)] == [[2, 3], [3], [0], [0, 1]]
    np.testing.assert_allclose([ps.eig_min[0], ps.eig_max[0]], [0.381966, 2.618034], atol=1e-6)
    np.testing.assert_array_equal(ps.blocks[1], [[1.0]])  # M_2^kc = 1
    pre = pair_structure(net, 3, scheme="predecessor")
    assert pre.eig_min[1] == pytest.approx(0.173, abs=5e-4)
    assert pre.eig_max[1] == pytest.approx(3.956, abs=5e-4)
    # The predecessor stores the whole ball: every agent estimates every agent here.
    assert pre.n_pairs == 16 and ps.n_pairs == 6


def test_predecessor_pins_only_the_target():
    net = Network.from_networkx(nx.cycle_graph(7))
    pre = pair_structure(net, 2, scheme="predecessor")
    for l in range(7):
        b = pre.block(l)
        assert pre.pin[b].sum() == 1
        assert pre.estimator[b][pre.pin[b] == 1][0] == l


def test_string_labels_keep_their_order():
    g = nx.Graph()
    g.add_nodes_from(["c", "a", "b", "d"])
    g.add_edges_from([("a", "b"), ("b", "c"), ("c", "d")])
    net = Network.from_networkx(g)
    assert net.labels == ("c", "a", "b", "d")
    ps = pair_structure(net, 2)
    assert {net.labels[j] for j in ps.targets_of(net.index("a"))} == {"c"}


def test_disconnected_graph_names_its_components():
    with pytest.raises(KhopInputError, match=r"disconnected \(2 components: \{1, 2\}; \{3, 4\}\)"):
        Network.from_edges([[1, 2], [3, 4]])


def test_isolated_node_is_a_component():
    with pytest.raises(KhopInputError, match="disconnected"):
        Network.from_edges([[1, 2]], nodes=[1, 2, 3])


@pytest.mark.parametrize("k", [1, 0, -3, 2.5, "3", True])
def test_bad_k_refused(k):
    net = Network.from_edges([[1, 2], [2, 3]])
    with pytest.raises(KhopInputError, match="k"):
        pair_structure(net, k)


def test_self_loop_refused():
    with pytest.raises(KhopInputError, match="self-loop"):
        Network.from_edges([[1, 2], [2, 2]])


def test_duplicate_edges_merge():
    net = Network.from_edges([[1, 2], [2, 1], [2, 3]])
    assert len(net.edges) == 2


@settings(max_examples=60, deadline=None)
@given(connected_graphs(), st.integers(2, 4), st.sampled_from(["khop", "predecessor"]))
def test_innovation_terms_are_the_messages_in_sender_order(g, k, scheme):
    """Each pair's terms, literally: per neighbour j of the estimator, ascending, its
    estimate of the target or (khop) its relay of the true target; then the self
    term (predecessor, i == l).  Their number is M's diagonal, deg + h."""
    net = Network.from_networkx(g)
    ps = pair_structure(net, k, scheme)
    terms = ps.terms
    assert np.all(np.diff(terms.counts) <= 0)
    assert np.array_equal(np.sort(terms.order), np.arange(ps.n_pairs))
    assert np.array_equal(terms.order[terms.position], np.arange(ps.n_pairs))
    for p, (i, l) in enumerate(zip(ps.estimator, ps.target, strict=True)):
        want = []
        for j in sorted(net.neighbors(i)):
            if ps.pair_index(j, l) >= 0:
                want.append(ps.pair_index(j, l))
            elif scheme == "khop" and l in net.neighbors(j):
                want.append(ps.n_pairs + l)
        if scheme == "predecessor" and i == l:
            want.append(ps.n_pairs + l)
        assert list(terms.sources_of(p)) == want
        assert len(want) == ps.M[p, p]
