"""Figures of a large run read each per-agent array once and draw what each figure alone draws."""

from __future__ import annotations

import numpy as np
import pytest
from test_plotting import _synthetic

from khop import plotting
from khop.plotting import bands, reads
from khop.plotting.common import LOG_FLOOR, _colors


@pytest.mark.parametrize("n", [1, 4, 10, 11, 12, 257])
def test_colors_are_the_colormap_at_each_index(n):
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "viridis"]
    one_by_one = [cmap(i if n <= 10 else i / max(1, n - 1)) for i in range(n)]
    assert _colors(n) == [tuple(float(v) for v in c) for c in one_by_one]


def _old_worst(scores, k, at=-1):
    """The ranking as it was: each column's floored value at ``at``, then its mean log."""
    v = np.maximum(np.asarray(scores, dtype=float), LOG_FLOOR)
    return np.lexsort((-np.log10(v).mean(axis=0), -v[at]))[:k]


def _errors(n_time: int, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    err = rng.uniform(0.0, 10.0, (n_time, n)) ** 4
    err[:, ::5] = 0.0  # exact zeros tie at the floor: the mean log decides
    err[: n_time // 2, ::10] = 1.0
    return err


@pytest.mark.parametrize("n_time, n", [(3, 50), (40, 1000), (300, 20)])
def test_the_shared_ranking_is_the_ranking_of_each_subset(n_time, n):
    err = _errors(n_time, n)
    omega = np.ones(n)
    norms = reads.reduce_norms(err, omega)
    rng = np.random.default_rng(1)
    for _ in range(5):
        cols = np.sort(rng.choice(n, size=n // 3, replace=False))
        for at in (0, -1):
            assert list(norms.worst(cols, 4, at=at)) == list(bands._worst(err[:, cols], 4, at=at))
            # The same agents as before up to the tie-break's last bit.
            old = set(_old_worst(err[:, cols], 4, at))
            assert set(norms.worst(cols, 4, at=at)) == old


def test_the_reduced_norm_is_what_the_errors_figure_drew_from_the_whole_array():
    n_time, n = 30, 200
    err = _errors(n_time, n)
    omega = np.ones(n)
    omega[7] = 0.0  # nobody estimates agent 7 ...
    err[:, 7] = 0.0  # ... so its zero norm is left out
    norms = reads.reduce_norms(err, omega)
    kept = [i for i in range(n) if not (np.all(err[:, i] == 0) and omega[i] == 0)]
    assert list(norms.kept) == kept
    v = np.maximum(err[:, kept], LOG_FLOOR)
    np.testing.assert_array_equal(norms.bands, np.quantile(v, (0, 0.1, 0.5, 0.9, 1), axis=1))
    worst = bands._worst(err[:, kept])
    assert list(norms.line_agents) == [kept[j] for j in worst]
    np.testing.assert_array_equal(norms.lines, v[:, worst])
    assert norms.zeros == bool(np.any(err[:, kept] == 0))


def test_a_few_agents_keep_every_line():
    err = _errors(10, 6)
    norms = reads.reduce_norms(err, np.ones(6))
    assert norms.bands is None and list(norms.line_agents) == list(range(6))
    np.testing.assert_array_equal(norms.lines, np.maximum(err, LOG_FLOOR))


def test_plot_run_reduces_each_norm_once(monkeypatch):
    calls = []
    reduce = reads.reduce_norms

    def counted(values, omega):
        calls.append(values.shape)
        return reduce(values, omega)

    monkeypatch.setattr(reads, "reduce_norms", counted)
    ds = _synthetic(1000, crowd=20)
    plotting.plot_run(ds)
    # state_error (estimates, errors) and input_error (errors, inputs): one reduction each.
    assert len(calls) == 2


@pytest.mark.parametrize("n", [8, 1000])
def test_shared_reads_draw_what_each_figure_draws_alone(n):
    ds = _synthetic(n, crowd=20)
    together = plotting.plot_run(ds)
    alone = {
        "states": plotting.plot_run_states(ds),
        "estimates": plotting.plot_run_estimates(ds),
        "errors": plotting.plot_run_errors(ds),
        "inputs": plotting.plot_run_inputs(ds),
    }
    for name, fig in alone.items():
        assert plotting.figure_png(fig) == plotting.figure_png(together[name]), name
