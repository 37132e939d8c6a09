"""The set-up's compiled paths give the numpy paths' arrays bit for bit.

Each compiled loop (:func:`khop.network.pairs.numba_kernel`) is plain Python
that numba compiles, so it is checked twice: run as Python (the path's logic,
with or without numba installed) and compiled (numba's arithmetic), both
against the numpy path on random graphs, both schemes, k = 2..4.
"""

from __future__ import annotations

import importlib.util

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import khop.network.graph as graph
import khop.network.pairs as pairs
import khop.network.search as search
import khop.network.tasks as tasks
from khop.network.graph import Network, pair_structure
from khop.network.tasks import task_edges_of, unique_pairs
from khop.scenario.schema import TaskSpec

HAS_NUMBA = importlib.util.find_spec("numba") is not None


def structure_arrays(structure) -> dict:
    """Every array of a pair structure (sparse ones as their three arrays)."""
    out = {
        name: getattr(structure, name)
        for name in ("estimator", "target", "target_ptr", "pin", "eig_min", "eig_max",
                     "eigenvalues")
    }  # fmt: skip
    for name in ("hops", "M", "pair_of"):
        matrix = getattr(structure, name)
        for part in ("data", "indices", "indptr"):
            out[f"{name}.{part}"] = getattr(matrix, part)
    for part in ("order", "position", "counts", "source", "offsets"):
        out[f"terms.{part}"] = getattr(structure.terms, part)
    out["blocks"] = np.concatenate([b.ravel() for b in structure.blocks])
    return out


def assert_bitwise(mine: dict, theirs: dict) -> None:
    assert mine.keys() == theirs.keys()
    for name, a in mine.items():
        b = theirs[name]
        assert (a.dtype, a.shape) == (b.dtype, b.shape), name
        assert a.tobytes() == b.tobytes(), name


def on_path(path: str, call):
    """``call()`` with the set-up on one path: ``numpy``, ``python`` (the compiled
    paths' code run as plain Python) or ``numba`` (compiled, at every size)."""
    with pytest.MonkeyPatch.context() as m:
        if path == "numpy":
            m.setenv("KHOP_KERNEL", "numpy")
        elif path == "python":
            for module in (pairs, search, tasks):
                m.setattr(module, "numba_kernel", lambda function, agents: function)
        else:
            m.setenv("KHOP_KERNEL", "numba")
        return call()


#: The paths checked against numpy's.
FAST = ["python"] + (["numba"] if HAS_NUMBA else [])


def random_network(n: int, p: float, seed: int) -> Network:
    g = nx.gnp_random_graph(n, p, seed=seed)
    if not nx.is_connected(g):
        g = nx.compose(g, nx.path_graph(n))
    return Network.from_networkx(g)


@settings(max_examples=25, deadline=None)
@given(
    st.integers(3, 40),
    st.floats(0.05, 0.5),
    st.integers(0, 10_000),
    st.integers(2, 4),
    st.sampled_from(["khop", "predecessor"]),
)
def test_the_compiled_pair_structure_is_the_numpy_one(n, p, seed, k, scheme):
    network = random_network(n, p, seed)

    def build():
        return structure_arrays(pair_structure(network, k, scheme))

    want = on_path("numpy", build)
    for path in FAST:
        assert_bitwise(on_path(path, build), want)


@pytest.mark.parametrize("scheme", ["khop", "predecessor"])
@pytest.mark.parametrize(
    "graph",
    [
        nx.random_geometric_graph(300, 0.11, seed=2),
        nx.connected_watts_strogatz_graph(200, 6, 0.2, seed=4),
        nx.star_graph(12),
        nx.path_graph(9),
    ],
    ids=["geometric", "small-world", "star", "path"],
)
@pytest.mark.parametrize("path", FAST)
def test_the_compiled_paths_agree_on_larger_graphs(graph, scheme, path):
    if not nx.is_connected(graph):
        graph = graph.subgraph(max(nx.connected_components(graph), key=len)).copy()
    network = Network.from_networkx(graph)

    def build():
        return structure_arrays(pair_structure(network, 3, scheme))

    assert_bitwise(on_path(path, build), on_path("numpy", build))


def test_pair_rows_declines_below_the_threshold_and_without_numba(monkeypatch):
    network = random_network(30, 0.2, 1)
    adjacency = sp.csr_array(network.adjacency)
    assert pairs.numba_kernel(graph._hop_rows, 30) is None  # below NUMBA_MIN_AGENTS
    assert graph.pair_rows(adjacency, 3, "khop") is None
    monkeypatch.setenv("KHOP_KERNEL", "numpy")
    assert pairs.numba_kernel(graph._hop_rows, 10**7) is None


def test_the_common_neighbours_are_the_two_hop_path_counts():
    network = random_network(25, 0.25, 7)
    adjacency = sp.csr_array(network.adjacency)
    found = on_path("python", lambda: graph.pair_rows(adjacency, 3, "khop"))
    hops, target_ptr, estimators, common, _ = found
    targets = np.repeat(np.arange(network.n), np.diff(target_ptr))
    paths = (adjacency @ adjacency).toarray()
    np.testing.assert_array_equal(common, paths[estimators, targets])
    assert hops.has_sorted_indices


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 60), st.integers(0, 10_000))
def test_unique_pairs_is_the_row_unique_of_the_sorted_pairs(n, seed):
    rng = np.random.default_rng(seed)
    first, second = rng.integers(0, n, size=(2, 3 * n)).astype(np.int64)
    want = np.unique(np.sort(np.stack([first, second], axis=1), axis=1), axis=0)
    got = unique_pairs(first, second, n)
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("path", FAST)
@pytest.mark.parametrize("per_agent", [1, 2, 5])
@pytest.mark.parametrize("seed", [0, 3])
def test_the_compiled_task_picks_are_the_sorted_ones(per_agent, seed, path):
    network = Network.from_networkx(nx.connected_watts_strogatz_graph(120, 4, 0.3, seed=seed))
    hops = pair_structure(network, 3).hops
    spec = TaskSpec(type="hops", hops=(2, 3), per_agent=per_agent, seed=seed)
    want = on_path("numpy", lambda: task_edges_of(network, spec, hops))
    got = on_path(path, lambda: task_edges_of(network, spec, hops))
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    # Without the structure's hop matrix (its own sum of levels): the same picks.
    np.testing.assert_array_equal(on_path(path, lambda: task_edges_of(network, spec)), want)
