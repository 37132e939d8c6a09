"""The set-up's faster controller and design steps give the floats and integers of the old ones.

Each shortcut is checked against the formula it replaced, on random inputs:
eigenvalues read off diagonal blocks against ``np.linalg.eigvals`` (and the
Euler bound built on them), the binary-search membership against
``np.isin``, the radix row orders against ``np.argsort(-counts)``, the task
edges' integer-key unique against ``np.unique(..., axis=0)``.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import khop.control.euler_bound as euler_bound
from khop.control import task_terms
from khop.control.controllers import make_controller
from khop.control.g_matrix import block_eigenvalues
from khop.control.task_edges import within_k
from khop.network.generators import _canonical
from khop.network.graph import Network, pair_structure


def as_sets(values: np.ndarray) -> np.ndarray:
    """Each block's eigenvalues sorted (the shortcut's order is not LAPACK's), as bytes."""
    return np.sort(values, axis=1)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4), st.integers(0, 10_000), st.sampled_from([1e-3, 1.0, 1e6]))
def test_diagonal_blocks_have_eigvals_own_floats(N, seed, scale):
    rng = np.random.default_rng(seed)
    blocks = np.zeros((50, N, N))
    diagonal = scale * rng.normal(size=(50, N))
    diagonal[rng.random(size=(50, N)) < 0.2] = 0.0  # zero modes, and -0.0 below
    diagonal[rng.random(size=(50, N)) < 0.05] = -0.0
    blocks[:, np.arange(N), np.arange(N)] = diagonal
    got, want = block_eigenvalues(blocks), np.linalg.eigvals(blocks)
    assert got.dtype == want.dtype
    assert as_sets(got).tobytes() == as_sets(want).tobytes()


def test_other_blocks_keep_eigvals():
    rng = np.random.default_rng(3)
    full = rng.normal(size=(20, 2, 2))
    np.testing.assert_array_equal(block_eigenvalues(full), np.linalg.eigvals(full))
    tiny = np.zeros((3, 2, 2))
    tiny[:, 0, 0], tiny[:, 1, 1] = 1e-200, 2.0  # dgeev would scale: not read off
    np.testing.assert_array_equal(block_eigenvalues(tiny), np.linalg.eigvals(tiny))


@pytest.mark.parametrize("A", [np.zeros((2, 2)), np.diag([0.3, -0.5]), np.diag([1e-140, 2.0])])
@pytest.mark.parametrize("g", [20.0, 0.7])
def test_the_euler_bound_is_the_one_from_eigvals(A, g, monkeypatch):
    network = Network.from_networkx(nx.connected_watts_strogatz_graph(60, 4, 0.3, seed=2))
    structure = pair_structure(network, 3)
    omega = np.random.default_rng(1).uniform(0.0, 5.0, size=network.n)
    omega[::7] = 0.0  # zero modes, which set no bound
    G = g * np.eye(2)
    fast = euler_bound.euler_dt_max_per_target(structure, A, G, omega)
    monkeypatch.setattr(euler_bound, "block_eigenvalues", np.linalg.eigvals)
    slow = euler_bound.euler_dt_max_per_target(structure, A, G, omega)
    assert fast.tobytes() == slow.tobytes()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 200), st.integers(0, 200), st.integers(0, 10_000))
def test_membership_by_binary_search_is_isin(m, k, seed):
    rng = np.random.default_rng(seed)
    values = rng.integers(0, 300, size=m)
    table = np.unique(rng.integers(0, 300, size=k))  # strictly ascending
    np.testing.assert_array_equal(task_terms._member(values, table), np.isin(values, table))
    unsorted = rng.integers(0, 300, size=k)
    np.testing.assert_array_equal(task_terms._member(values, unsorted), np.isin(values, unsorted))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 80), st.integers(0, 10_000))
def test_the_rank_layout_orders_rows_as_the_argsort_of_minus_counts(n, seed):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 6, size=n)
    matrix = sp.csr_array(
        (np.ones(counts.sum()), rng.integers(0, n, size=counts.sum()),
         np.concatenate([[0], np.cumsum(counts)])),
        shape=(n, n),
    )  # fmt: skip
    phase = task_terms.TermPhase.of(matrix)
    np.testing.assert_array_equal(phase.order, np.argsort(-counts, kind="stable"))
    assert phase.order.dtype == np.intp


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 40), st.integers(0, 10_000))
def test_edges_are_canonicalised_as_before(n, seed):
    rng = np.random.default_rng(seed)
    edges = rng.integers(0, n, size=(3 * n, 2))
    old = np.sort(edges.astype(np.intp), axis=1)
    old = np.unique(old[old[:, 0] != old[:, 1]], axis=0)
    new = _canonical(edges)
    assert new.dtype == old.dtype and new.shape == old.shape
    np.testing.assert_array_equal(new, old)


def test_within_k_and_the_controller_are_the_old_formulas():
    network = Network.from_networkx(nx.connected_watts_strogatz_graph(80, 4, 0.2, seed=5))
    structure = pair_structure(network, 3)
    rng = np.random.default_rng(0)
    hops = structure.hops.toarray()
    i, j = np.nonzero((hops >= 2) & (hops <= 3) | (hops == 1))
    pick = rng.choice(len(i), size=120, replace=False)
    ends = np.stack([i[pick], j[pick]], axis=1).astype(np.intp)
    want = np.unique(np.sort(ends, axis=1), axis=0)
    got = within_k(structure, ends)
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)
    controller = make_controller(structure, "consensus", None, 2, task_index=ends)
    directed = np.r_[got, got[:, ::-1]]
    adjacent = hops[directed[:, 0], directed[:, 1]] == 1
    true_part = controller.true_part.toarray()
    np.testing.assert_array_equal(true_part[directed[adjacent, 0], directed[adjacent, 1]], 1)
    assert controller.true_part.nnz == adjacent.sum()
