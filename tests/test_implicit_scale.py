"""The implicit method at scale: per-piece problems, stacked by size, nothing dense kept.

The oracle is the dense per-block solver khop had before
(``tests/reference/dense_implicit.py``, a copy): every block's ``Q``, ``R``
and ``Q_AA^{-1}`` held, each re-solve one block at a time.  The trajectories
of both must agree to round-off on the built-in examples and on generated
networks (isotropic and matrix ``G``, linear and nonlinear drift, both
schemes), with the same exact zeros.  The batched kernel is held to the
set-valued optimality condition and to :func:`khop.stepping.lasso.solve_lasso`.
"""

from __future__ import annotations

import warnings

import networkx as nx
import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

import khop
from khop.engines.local import integrate
from khop.errors import KhopWarning
from khop.network.graph import Network, pair_structure
from khop.stepping.implicit import BlockLassoSet, Pieces
from khop.stepping.lasso import kkt_residual, lasso_pdas_batch, solve_lasso, solve_lasso_error
from tests.reference.dense_implicit import reference_init, reference_step


def _reference_run(system, steps: int, dt: float):
    """The dense per-block solver's trajectory, every step: ``(x, u, xhat, uhat)``."""
    loop = system.loop
    aux = reference_init(loop, dt)
    state = system.initial_state()
    out = []
    for k in range(steps + 1):
        u = loop.input(state.x, state.xhat) if state.u is None else state.u
        out.append((state.x, u, state.xhat, state.uhat))
        if k < steps:
            state = reference_step(loop, aux, state, dt, u)
    return [np.array(v) for v in zip(*out, strict=True)]


def _assert_same_run(scenario) -> int:
    """Run the implicit method and the reference; same trajectories and exact zeros.

    Returns the number of (step, pair) state errors that are exactly zero.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)
        system = khop.build_system(scenario)
    sim = scenario.simulation
    steps = int(round(sim.T / sim.dt))
    new = integrate(system.loop, system.initial_state(), sim.T, sim.dt, method="implicit")
    x, u, xhat, uhat = _reference_run(system, steps, sim.dt)
    target = system.structure.target
    for got, want in ((new.x, x), (new.u, u), (new.xhat, xhat), (new.uhat, uhat)):
        # Round-off only: a 1-ulp change of x0 moves the reference itself by ~1e-13 here.
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    zero_x = np.all(xhat == x[:, target], axis=2)
    zero_u = np.all(uhat == u[:, target], axis=2)
    np.testing.assert_array_equal(np.all(new.xhat == new.x[:, target], axis=2), zero_x)
    np.testing.assert_array_equal(np.all(new.uhat == new.u[:, target], axis=2), zero_u)
    return int(zero_x.sum() + zero_u.sum())


@pytest.mark.parametrize("name", ["paper", "flocking", "formation", "nonlinear-consensus"])
def test_examples_match_the_dense_per_block_solver(name):
    sc = khop.builtin_scenario(name).replace(simulation={"method": "implicit"})
    assert _assert_same_run(sc) > 0  # the runs do reach exact zeros


def _generated(n, graph, *, seed, k=3, extra="", observer="", agents="", T=0.3):
    hops = "[2, 3]" if k >= 3 else "[2]"
    return khop.parse_scenario(f"""
name = "gen"
seed = {seed}
[network]
generator = {{ type = "{graph}", n = {n}, seed = {seed}{extra} }}
k = {k}
[agents]
{agents}
[controller]
task = {{ type = "hops", hops = {hops}, per_agent = 1, seed = {seed} }}
[observer]
{observer}
[simulation]
T = {T}
dt = 1e-3
method = "implicit"
""")


RGG = ', mean_degree = 7, component = "largest"'
GENERATED = {
    "rgg-isotropic": dict(n=120, graph="random_geometric", seed=1, extra=RGG),
    "rgg-matrix-G": dict(
        n=80, graph="random_geometric", seed=2, extra=RGG, observer="G = [[21.0, 3.0], [3.0, 18.0]]"
    ),
    "small-world-linear": dict(
        n=40,
        graph="small_world",
        seed=3,
        extra=", degree = 4, p = 0.3",
        agents='model = "linear"\nA = [[0.0, 0.4], [-0.4, 0.1]]',
    ),
    "er-sinusoidal": dict(
        n=30,
        graph="erdos_renyi",
        seed=4,
        extra=", p = 0.2",
        agents='model = "sinusoidal"\namplitude = 0.5',
    ),
    "ring-predecessor": dict(n=14, graph="ring", seed=5, observer='scheme = "predecessor"'),
    "path-k2-scalar-pieces": dict(n=10, graph="path", seed=6, k=2, T=0.6),
}


@pytest.mark.parametrize("case", list(GENERATED), ids=list(GENERATED))
def test_generated_networks_match_the_dense_per_block_solver(case):
    _assert_same_run(_generated(**GENERATED[case]))


def _graphs():
    g = nx.union(nx.star_graph(30), nx.complete_graph(range(31, 40)))
    g.add_edge(0, 31)
    return [
        ("star-clique", g, 3, "khop"),
        ("ring", nx.cycle_graph(11), 3, "khop"),
        ("ws", nx.connected_watts_strogatz_graph(40, 4, 0.3, seed=4), 3, "khop"),
        ("tree", nx.random_labeled_tree(30, seed=5), 4, "khop"),
        ("grid-pred", nx.convert_node_labels_to_integers(nx.grid_2d_graph(4, 5)), 2, "predecessor"),
    ]


@pytest.mark.parametrize(("name", "graph", "k", "scheme"), _graphs(), ids=[g[0] for g in _graphs()])
def test_pieces_are_the_connected_pieces_of_each_block(name, graph, k, scheme):
    """Against the dense blocks: each piece is one connected component of one M_l."""
    st = pair_structure(Network.from_networkx(graph), k, scheme)
    pieces = Pieces.of(st)
    sizes = pieces.sizes
    assert np.all(np.diff(sizes) >= 0) and sizes.sum() == st.n_pairs
    np.testing.assert_array_equal(np.sort(pieces.pairs), np.arange(st.n_pairs))
    expected = set()
    for l, M in enumerate(st.blocks):
        if M.size:
            _, label = connected_components(M != 0, directed=False)
            for c in np.unique(label):
                expected.add(tuple(st.target_ptr[l] + np.flatnonzero(label == c)))
    got = {tuple(pieces.pairs[pieces.ptr[p] : pieces.ptr[p + 1]]) for p in range(pieces.n_pieces)}
    assert got == expected
    assert np.all(st.target[pieces.pairs[pieces.ptr[:-1]]] == pieces.target)
    np.testing.assert_array_equal(
        pieces.pairs[pieces.ptr[pieces.piece_of] + pieces.local], np.arange(st.n_pairs)
    )
    # Size classes cover the pieces in order; a class of mixed sizes is small.
    classes = pieces.classes
    assert classes[0] == 0 and classes[-1] == pieces.n_pieces and np.all(np.diff(classes) > 0)
    for a, b in zip(classes[:-1], classes[1:], strict=True):
        if sizes[a] != sizes[b - 1]:
            assert (b - a) * sizes[b - 1] ** 2 <= 2**15


def _nbytes(obj, seen=None) -> int:
    """Bytes of every array reachable from ``obj``'s fields (dataclasses, dicts, tuples)."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if hasattr(obj, "data") and hasattr(obj, "indptr"):  # a sparse matrix: shared, not ours
        return 0
    if isinstance(obj, dict):
        return sum(_nbytes(v, seen) for v in obj.values())
    if isinstance(obj, (tuple, list)):
        return sum(_nbytes(v, seen) for v in obj)
    slots = getattr(type(obj), "__slots__", ())
    return sum(_nbytes(getattr(obj, s), seen) for s in slots if hasattr(obj, s))


def test_nothing_dense_is_kept_between_steps():
    """Past the cache bound the solver holds O(pairs) numbers, not sum (|piece| N)^2."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KhopWarning)
        system = khop.build_system(
            _generated(n=400, graph="random_geometric", seed=7, extra=RGG, T=0.01)
        )
    st = system.structure
    dim = 2
    rng = np.random.default_rng(3)
    blocks = BlockLassoSet.build(
        st, dim, 20 * np.eye(dim), np.full(st.network.n, 0.02), np.full(st.network.n, 0.01),
        cache_floats=0, stack_floats=2**12,
    )  # fmt: skip
    # The per-block solver kept Q, R and Q_AA^{-1} per problem: 3 N |piece|^2 numbers a piece.
    dense = 3 * (blocks.pieces.sizes.astype(float) ** 2).sum() * dim * 8
    r = rng.normal(size=st.n_pairs * dim)
    warm = blocks.cold_start(r)
    for _ in range(3):
        err, warm, _ = blocks.solve(r, warm)
        r = 0.5 * r
    held = _nbytes(blocks) + _nbytes(warm)
    assert held <= 80 * st.n_pairs  # about 9 numbers per pair
    assert held < dense / 5
    assert warm.sign.dtype == np.int8 and warm.sign.shape == (st.n_pairs, dim)


def _random_stack(rng, c, m, P):
    B = rng.normal(size=(c, m, m))
    A = B @ B.transpose(0, 2, 1) + rng.uniform(0.05, 2, (c, 1, 1)) * np.eye(m)
    r = rng.normal(size=(c * P, m)) * rng.uniform(0.1, 10, (c * P, 1))
    lam = rng.uniform(0, 1.2, c * P) * np.abs(r).max(axis=1)
    lam[::7] = 0.0
    gain = rng.uniform(0, 0.5, c * P)
    gain[::3] = 0.0  # the input observer's problems
    return A, r, lam, gain


@pytest.mark.parametrize("seed", range(12))
def test_batched_pdas_is_optimal_and_matches_solve_lasso(seed):
    """From random guesses, with max_iter cut short; the rest finished one by one."""
    rng = np.random.default_rng(900 + seed)
    c, m, P = int(rng.integers(1, 12)), int(rng.integers(1, 14)), int(rng.integers(1, 3))
    A, r, lam, gain = _random_stack(rng, c, m, P)
    active = rng.random(r.shape) < 0.5
    sign = np.where(active, rng.choice([-1.0, 1.0], r.shape), 0.0)
    e, active, sign, first, done = lasso_pdas_batch(
        A, r, lam, gain, active, sign, P, max_iter=int(rng.integers(1, 4))
    )
    for b in range(len(r)):
        Ab = A[b // P]
        if not done[b]:
            e[b], active[b], sign[b] = solve_lasso_error(
                Ab, r[b], lam[b], gain[b], active[b], sign[b]
            )
        R = np.linalg.inv(Ab)
        Q = R + gain[b] * np.eye(m)
        w_ref, _, _ = solve_lasso(Q, r[b], lam[b])
        scale = np.abs(r[b]).max() + lam[b]
        np.testing.assert_allclose(e[b], R @ w_ref, atol=1e-10 * scale)
        w = np.where(active[b], Ab @ e[b], 0.0)
        if lam[b] > 0:
            assert kkt_residual(Q, r[b], lam[b], w) <= 1e-11 * scale
        if not active[b].any():
            assert np.all(e[b] == 0) and not np.signbit(e[b]).any()


def test_batched_pdas_first_guess_right_means_one_solve():
    """A warm start that is already optimal is reported as such (no re-solve)."""
    rng = np.random.default_rng(5)
    A, r, lam, gain = _random_stack(rng, 6, 9, 2)
    active = np.abs(r) > lam[:, None]
    sign = np.where(active, np.sign(r), 0.0)
    e, active, sign, _, done = lasso_pdas_batch(A, r, lam, gain, active, sign, 2)
    assert done.all()
    e2, _, _, first, _ = lasso_pdas_batch(A, r, lam, gain, active.copy(), sign.copy(), 2)
    assert first.all()
    np.testing.assert_array_equal(e2, e)


def test_shared_factorisations_change_nothing(monkeypatch):
    """Components of one piece with one active set share a factorisation: same answer."""
    import khop.stepping.lasso

    rng = np.random.default_rng(11)
    A, r, lam, gain = _random_stack(rng, 30, 7, 2)
    gain[1::2] = gain[::2]  # both components of a piece share Q, as in the observers
    active = np.abs(r) > 0.2 * lam[:, None]
    active[: len(r) // 2] = True  # all active: one active set per piece
    sign = np.where(active, np.sign(r), 0.0)
    out = []
    for share in (0, 10**12):
        monkeypatch.setattr(khop.stepping.lasso, "_SHARE_FLOATS", share)
        out.append(lasso_pdas_batch(A, r, lam, gain, active.copy(), sign.copy(), 2))
    (e0, a0, s0, f0, d0), (e1, a1, s1, f1, d1) = out
    np.testing.assert_allclose(e0, e1, rtol=0, atol=1e-13 * np.abs(r).max())
    for x, y in ((a0, a1), (s0, s1), (f0, f1), (d0, d1)):
        np.testing.assert_array_equal(x, y)
