"""Each agent's error norm: the literal formula, and the numpy and compiled paths' floats."""

from __future__ import annotations

import numpy as np
import pytest

from khop.network.generators import generated_network
from khop.network.graph import pair_structure
from khop.network.norms import error_norms
from khop.scenario.schema import GeneratorSpec

numba = pytest.importorskip("numba")


def _structure(n: int, seed: int):
    spec = GeneratorSpec(
        type="random_geometric", n=n, mean_degree=5, seed=seed, component="largest"
    )
    network = generated_network(spec)
    return pair_structure(network, 3)


@pytest.mark.filterwarnings("ignore:.*largest component")
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("dim", [1, 2, 4, 9])
def test_norms_are_the_formula_and_both_paths_agree_bit_for_bit(seed, dim):
    st = _structure(40, seed)
    rng = np.random.default_rng(seed)
    n = st.network.n
    true = rng.normal(size=(3, n, dim))
    estimate = rng.normal(size=(3, st.n_pairs, dim))
    by_numpy = error_norms(st, true, estimate)
    by_numba = error_norms(st, true, estimate, kernel="numba")
    assert np.array_equal(by_numpy, by_numba)
    # np.add.at's order (in pair order, from zero): the floats of every earlier release.
    added = np.zeros((3, n))
    np.add.at(added, (slice(None), st.target), ((true[:, st.target] - estimate) ** 2).sum(-1))
    assert np.array_equal(by_numpy, np.sqrt(added))
    # The literal formula, agent by agent: sqrt of the sum over its estimators.
    for s in range(3):
        for ell in range(n):
            rows = estimate[s, st.target == ell]
            expected = np.sqrt(((rows - true[s, ell]) ** 2).sum())
            assert by_numpy[s, ell] == pytest.approx(expected, rel=1e-14, abs=0)
    # Agents nobody estimates have norm zero.
    assert np.all(by_numpy[:, st.block_sizes() == 0] == 0)


@pytest.mark.filterwarnings("ignore:.*largest component")
@pytest.mark.parametrize("kernel", ["numpy", "numba"])
@pytest.mark.parametrize("value", [1e300, 6e153])  # the square overflows; or only the sum
def test_an_overflow_still_raises_on_either_path(kernel, value):
    st = _structure(30, 4)
    true = np.full((1, st.network.n, 2), value)
    estimate = np.full((1, st.n_pairs, 2), -value)
    with np.errstate(over="raise"), pytest.raises(FloatingPointError):
        error_norms(st, true, estimate, kernel=kernel)
