"""Task-graph controllers against hand-derived inputs on small cases.

Each case fixes states and estimates, works the law out by hand (the numbers
in the comments), and checks that with exact estimates the observer-fed law
is the centralised one.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

import khop
from khop.control.controllers import flocking_gains, make_controller
from khop.control.objectives import flocking_error, objective_error
from khop.errors import KhopInputError
from khop.network.graph import Network, pair_structure

PATH3 = Network.from_edges([[1, 2], [2, 3]])
PATH4 = Network.from_edges([[1, 2], [2, 3], [3, 4]])


def _estimates(structure, network, values: dict, dim: int) -> np.ndarray:
    """xhat with the given ``{(estimator, target): row}`` and zero elsewhere."""
    xhat = np.zeros((structure.n_pairs, dim))
    for (i, l), v in values.items():
        p = structure.pair_index(network.index(i), network.index(l))
        assert p >= 0, f"{i} does not estimate {l}"
        xhat[p] = v
    return xhat


def _laplacian(n: int, edges) -> np.ndarray:
    g = nx.Graph([(a - 1, b - 1) for a, b in edges])
    g.add_nodes_from(range(n))
    return nx.laplacian_matrix(g, nodelist=range(n)).toarray().astype(float)


def test_consensus_by_hand_with_gain():
    """Path 1-2-3, k = 2, task edges 1-2 (true) and 1-3 (2 hops: estimates), gain 2."""
    st = pair_structure(PATH3, 2)
    c = make_controller(st, "consensus", [[1, 2], [1, 3]], dim=2, gain=2.0)
    x = np.array([[0.0, 1.0], [2.0, 0.0], [4.0, -2.0]])
    xhat = _estimates(st, PATH3, {(1, 3): [3.0, -1.0], (3, 1): [1.0, 2.0]}, 2)
    expected = 2.0 * np.array(
        [
            [(2 - 0) + (3 - 0), (0 - 1) + (-1 - 1)],  # x_2 true, xhat^1_3
            [0 - 2, 1 - 0],  # x_1 true
            [1 - 4, 2 + 2],  # xhat^3_1
        ]
    )
    np.testing.assert_allclose(c.input(x, xhat), expected)
    lap = _laplacian(3, [[1, 2], [1, 3]])
    np.testing.assert_allclose(c.input(x, x[st.target]), -2.0 * lap @ x)
    np.testing.assert_allclose(c.centralised_input(x), -2.0 * lap @ x)
    # Largest distance from the mean (2, -1/3): agent 3, |(2, -5/3)|.
    assert c.objective_error(x) == pytest.approx(np.hypot(2.0, 5.0 / 3.0))


def test_formation_by_hand():
    """Path 1-2-3-4, k = 3, task edges 1-2 (true), 1-4 (3 hops), 2-4 (2 hops), 1-D."""
    st = pair_structure(PATH4, 3)
    off = np.array([[0.0], [1.0], [2.0], [3.0]])
    c = make_controller(st, "formation", [[1, 2], [1, 4], [2, 4]], dim=1, offsets=off)
    x = np.array([[0.5], [1.0], [7.0], [2.0]])
    xhat = _estimates(st, PATH4, {(1, 4): [4.0], (2, 4): [2.5], (4, 1): [1.0], (4, 2): [0.0]}, 1)
    # u_i = sum_j ((y_ij - c_j) - (x_i - c_i)); x_i - c_i = 0.5, 0, 5, -1.
    expected = [
        (1.0 - 1.0 - 0.5) + (4.0 - 3.0 - 0.5),  # x_2 true, xhat^1_4
        (0.5 - 0.0 - 0.0) + (2.5 - 3.0 - 0.0),  # x_1 true, xhat^2_4
        0.0,  # agent 3 has no task edge
        (1.0 - 0.0 + 1.0) + (0.0 - 1.0 + 1.0),  # xhat^4_1, xhat^4_2
    ]
    np.testing.assert_allclose(c.input(x, xhat)[:, 0], expected)
    lap = _laplacian(4, [[1, 2], [1, 4], [2, 4]])
    np.testing.assert_allclose(c.input(x, x[st.target]), -lap @ (x - off))
    np.testing.assert_allclose(c.centralised_input(x), -lap @ (x - off))
    # x - c = (0.5, 0, 5, -1), mean 1.125: agent 3 is 3.875 away.
    assert c.objective_error(x) == pytest.approx(3.875)
    assert c.objective_error(off + 4.0) == pytest.approx(0.0, abs=1e-14)


def _flock():
    """Path 1-2-3-4, k = 3, 1-D double integrators x = [p, v], task edges 1-2 (true),
    1-3, 2-4 (2 hops) and 1-4 (3 hops), k_p = 2, k_v = 0.5, k_d = 0.1, c = (0, 1, 2, 3)."""
    st = pair_structure(PATH4, 3)
    c = make_controller(
        st,
        "flocking",
        [[1, 2], [1, 3], [2, 4], [1, 4]],
        dim=2,
        offsets=[[0.0], [1.0], [2.0], [3.0]],
        gain={"position": 2.0, "velocity": 0.5, "damping": 0.1},
    )
    return st, c


def test_flocking_by_hand():
    st, c = _flock()
    x = np.array([[0.0, 1.0], [1.5, 0.0], [2.0, -1.0], [4.0, 2.0]])  # rows [p, v]
    xhat = _estimates(
        st,
        PATH4,
        {
            (1, 3): [2.5, -0.5],
            (1, 4): [3.0, 1.0],
            (2, 4): [4.5, 1.5],
            (3, 1): [0.5, 0.5],
            (4, 1): [-1.0, 0.0],
            (4, 2): [1.0, 1.0],
        },
        2,
    )
    # a_i = sum_j -2 ((p_i - p_j) - (c_i - c_j)) - 0.5 (v_i - v_j), then - 0.1 v_i.
    a = [
        (-2 * (-1.5 + 1) - 0.5 * 1) + (-2 * (-2.5 + 2) - 0.5 * 1.5) + 0.0 - 0.1,  # 0.65
        (-2 * (1.5 - 1) - 0.5 * -1) + (-2 * (-3 + 2) - 0.5 * -1.5),  # 2.25
        (-2 * (1.5 - 2) - 0.5 * -1.5) + 0.1,  # 1.85
        (-2 * (5 - 3) - 0.5 * 2) + (-2 * (3 - 2) - 0.5 * 1) - 0.2,  # -7.7
    ]
    np.testing.assert_allclose(a, [0.65, 2.25, 1.85, -7.7])
    u = c.input(x, xhat)
    np.testing.assert_allclose(u[:, 1], a)
    np.testing.assert_array_equal(u[:, 0], 0.0)  # the input acts on velocities only
    # Exact estimates: the centralised law a = -k_p L (p - c) - k_v L v - k_d v.
    lap = _laplacian(4, [[1, 2], [1, 3], [2, 4], [1, 4]])
    p, v = x[:, 0], x[:, 1]
    central = -2.0 * lap @ (p - [0, 1, 2, 3]) - 0.5 * lap @ v - 0.1 * v
    np.testing.assert_allclose(c.input(x, x[st.target])[:, 1], central)
    np.testing.assert_allclose(c.centralised_input(x)[:, 1], central)
    np.testing.assert_array_equal(c.centralised_input(x)[:, 0], 0.0)


def test_flocking_objective_error():
    st, c = _flock()
    x = np.array([[0.0, 1.0], [1.5, 0.0], [2.0, -1.0], [4.0, 2.0]])
    # v = (1, 0, -1, 2), mean 0.5: 1.5; p - c = (0, 0.5, 0, 1), mean 0.375: 0.625.
    assert c.objective_error(x) == pytest.approx(1.5 + 0.625)
    # A translated formation moving at a common velocity is a flock: error 0,
    # and it stays one under the undamped law.
    flock = np.array([[0.0 + 7.0, -0.3], [1.0 + 7.0, -0.3], [2.0 + 7.0, -0.3], [3.0 + 7.0, -0.3]])
    assert c.objective_error(flock) == pytest.approx(0.0, abs=1e-14)
    undamped = make_controller(
        st, "flocking", c.task_edges + 1, dim=2, offsets=[[0.0], [1.0], [2.0], [3.0]]
    )
    np.testing.assert_allclose(undamped.centralised_input(flock), 0.0, atol=1e-14)
    # Batched over leading axes, as results.py calls it.
    batch = np.stack([x, flock])
    np.testing.assert_allclose(c.objective_error(batch), [2.125, 0.0], atol=1e-14)
    np.testing.assert_allclose(flocking_error(batch, c.offsets[:, :1]), [2.125, 0.0], atol=1e-14)


def test_flocking_in_the_plane_error_uses_norms():
    """dim 4: positions (0, 1), velocities (2, 3); deviations are Euclidean norms."""
    x = np.array([[0.0, 0.0, 1.0, 0.0], [2.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 3.0]])
    # v mean (0, 1): deviations |(1, -1)|, |(-1, -1)|, |(0, 2)| = 2.
    # p mean (2/3, 0): farthest is agent 2 at 4/3.
    assert flocking_error(x) == pytest.approx(2.0 + 4.0 / 3.0)
    # Consensus and formation errors are the plain distance from the mean.
    assert objective_error(x[:, :2]) == pytest.approx(4.0 / 3.0)


def test_flocking_nominal_loop_is_hurwitz_off_the_flock():
    """The set-ISS argument: with true states, x' = A x + u(x) is linear; its
    eigenvalues are 0 on the flock (translation, common velocity) and have
    negative real parts on the disagreement subspace."""
    n = 6
    net = Network.from_networkx(nx.cycle_graph(n))
    st = pair_structure(net, 3)
    edges = [(i, (i + s) % n) for i in range(n) for s in (2, 3)]
    c = make_controller(st, "flocking", edges, dim=2, gain={"position": 1.0, "velocity": 0.9})
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    # The Jacobian of x -> x A^T + u(x), column by column (u is affine with zero bias).
    J = np.empty((2 * n, 2 * n))
    for k in range(2 * n):
        e = np.zeros(2 * n)
        e[k] = 1.0
        xe = e.reshape(n, 2)
        J[:, k] = (xe @ A.T + c.centralised_input(xe)).ravel()
    ones = np.kron(np.ones((n, 1)) / np.sqrt(n), np.eye(2))  # the flock directions
    basis = np.linalg.svd(np.eye(2 * n) - ones @ ones.T)[0][:, : 2 * (n - 1)]
    off = basis.T @ J @ basis
    assert np.linalg.eigvals(off).real.max() < -0.1
    # On the flock the loop is the double integrator itself (a Jordan block at 0).
    np.testing.assert_allclose(ones.T @ J @ ones, A, atol=1e-12)


def test_flocking_gains_parsing():
    assert flocking_gains(2.0) == (2.0, 2.0, 0.0)
    assert flocking_gains({"velocity": 3}) == (1.0, 3.0, 0.0)
    with pytest.raises(
        KhopInputError, match=r"\[controller\] gain\.velocty \(did you mean 'velocity'"
    ):
        flocking_gains({"velocty": 1.0})
    with pytest.raises(
        KhopInputError, match=r"\[controller\] gain\.velocity = 0 is not a positive"
    ):
        flocking_gains({"velocity": 0})
    with pytest.raises(
        KhopInputError, match=r"\[controller\] gain\.damping = -1 is not a non-negative"
    ):
        flocking_gains({"damping": -1})


def test_controller_input_errors():
    st = pair_structure(PATH4, 3)
    with pytest.raises(KhopInputError, match="even state dimension"):
        make_controller(st, "flocking", [[1, 3]], dim=3)
    with pytest.raises(KhopInputError, match=r"shape \(4, 2\), expected \(4, 1\)"):
        make_controller(st, "flocking", [[1, 3]], dim=2, offsets=np.zeros((4, 2)))
    with pytest.raises(KhopInputError, match="a table of gains is for flocking"):
        make_controller(st, "consensus", [[1, 3]], dim=2, gain={"position": 1.0})
    with pytest.raises(KhopInputError, match="did you mean 'flocking'"):
        make_controller(st, "flocking2", [[1, 3]], dim=2)


FLOCK_TOML = """
name = "tiny-flock"
[network]
edges = [[1, 2], [2, 3], [3, 4]]
k = 3
[agents]
dim = 4
model = "double_integrator"
x0 = {{ uniform = [-1.0, 1.0] }}
[controller]
type = "flocking"
task_edges = [[1, 3], [2, 4], [1, 4]]
{extra}
"""


def test_scenario_flocking_keys():
    sc = khop.parse_scenario(
        FLOCK_TOML.format(
            extra="offsets = [[0, 0], [1, 0], [2, 0], [3, 0]]\n"
            "gain = { position = 2.0, velocity = 3.0, damping = 0.5 }"
        )
    )
    K = khop.build_system(sc).controller
    np.testing.assert_array_equal(K.feedback[2:, :2], 2.0 * np.eye(2))
    np.testing.assert_array_equal(K.feedback[2:, 2:], 3.0 * np.eye(2))
    np.testing.assert_array_equal(K.feedback[:2], 0.0)
    np.testing.assert_array_equal(K.damping[2:, 2:], 0.5 * np.eye(2))
    np.testing.assert_array_equal(K.offsets[:, 2:], 0.0)  # no velocity offsets
    np.testing.assert_array_equal(K.offsets[:, 0], [0, 1, 2, 3])


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("offsets = [[0, 0, 0, 0], [1, 0, 0, 0], [2, 0, 0, 0], [3, 0, 0, 0]]", r"\(4, 2\)"),
        ("gain = { position = 1.0, velocty = 2.0 }", "did you mean 'velocity'"),
        ("gain = -1.0", "gain = -1.0 is not a positive number"),
    ],
)
def test_scenario_flocking_bad_keys(extra, message):
    with pytest.raises(KhopInputError, match=message):
        khop.parse_scenario(FLOCK_TOML.format(extra=extra))


def test_scenario_flocking_needs_a_double_integrator():
    text = FLOCK_TOML.format(extra="").replace('"double_integrator"', '"linear"')
    text = text.replace(
        "x0 =", "A = [[0.0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 0]]\nx0 ="
    )
    with pytest.raises(KhopInputError, match="needs \\[agents\\] model = 'double_integrator'"):
        khop.parse_scenario(text)


# ------------------------------------------------ difference form, fixed order
def _mixed(kind: str, dim: int = 2, seed: int = 3):
    """A Watts-Strogatz graph of 14, k = 3, task edges at distances 1..3 (true and
    estimated terms in one row, up to a dozen per agent, so the order shows)."""
    g = nx.connected_watts_strogatz_graph(14, 4, 0.3, seed=seed)
    st = pair_structure(Network.from_networkx(g), 3)
    hops = dict(nx.all_pairs_shortest_path_length(g, cutoff=3))
    edges = [(a, b) for a in g for b in hops[a] if a < b]
    rng = np.random.default_rng(seed)
    width = dim // 2 if kind == "flocking" else dim
    offsets = None if kind == "consensus" else rng.normal(size=(14, width))
    gain = {"position": 1.3, "velocity": 0.7, "damping": 0.2} if kind == "flocking" else 1.7
    c = make_controller(st, kind, edges, dim=dim, offsets=offsets, gain=gain)
    return st, c, rng


def _literal_law(st, c, x, xhat):
    """u_i written out: 0.0, then + (y_ij - x_i) per partner j, 1-hop partners ascending,
    then estimated partners ascending; then + (0.0 - sum_j (c_j - c_i)) in that order,
    then each entry of K (then K_d) times e, k ascending from 0.0, zeros skipped."""
    n, dim = x.shape
    hops = st.hops.toarray()
    task = c.adjacency.toarray() > 0
    u = np.empty_like(x)
    for i in range(n):
        partners = np.flatnonzero(task[i])
        order = [j for j in partners if hops[i, j] == 1] + [j for j in partners if hops[i, j] > 1]
        acc, off = np.zeros(dim), np.zeros(dim)
        for j in order:
            y = x[j] if hops[i, j] == 1 else xhat[st.pair_index(i, j)]
            acc = acc + (y - x[i])
            off = off + (c.offsets[j] - c.offsets[i])
        e = acc + (0.0 - off)
        for row in range(dim):
            total = 0.0
            for k in range(dim):
                if c.feedback[row, k] != 0:
                    total += c.feedback[row, k] * e[k]
            damp = sum(c.damping[row, k] * x[i, k] for k in range(dim) if c.damping[row, k])
            u[i, row] = total - damp if np.any(c.damping) else total
    return u


@pytest.mark.parametrize(("kind", "dim"), [("consensus", 2), ("formation", 3), ("flocking", 4)])
def test_the_law_is_its_differences_summed_in_the_documented_order(kind, dim):
    """Bit for bit against the sum written out term by term (the order matters for
    three terms or more: a product form or another order differs in the last bit)."""
    st, c, rng = _mixed(kind, dim)
    x = rng.normal(size=(14, dim))
    xhat = rng.normal(size=(st.n_pairs, dim))
    assert int(c.degree.max()) >= 6
    np.testing.assert_array_equal(c.input(x, xhat), _literal_law(st, c, x, xhat))
    # The reference law is the same partners in the same order on true states.
    np.testing.assert_array_equal(c.centralised_input(x), c.input(x, x[st.target]))
    np.testing.assert_array_equal(c.centralised_input(x), _literal_law(st, c, x, x[st.target]))
    # Received 1-hop states, one row per entry of true_part: x itself gives input().
    received = x[c.true_part.indices]
    np.testing.assert_array_equal(c.input_received(received, x, xhat), c.input(x, xhat))
    with pytest.raises(ValueError, match="not one per term"):
        c.input_received(c.true_part @ x, x, xhat)  # the old (n, N) sums


@pytest.mark.parametrize("kind", ["consensus", "formation", "flocking"])
def test_the_laws_are_exactly_plus_zero_at_agreement(kind):
    """At the objective with exact estimates u is +0.0 in every component, both laws.

    Consensus at 0.3 (not dyadic, so deg * 0.3 rounds in a product form); a
    formation or flock at x = c itself (random offsets; the damped flock at
    rest, velocity 0), where each fl(x_j - x_i) is fl(c_j - c_i) and cancels
    ``L_T c`` summed in the same order exactly.
    """
    dim = 4 if kind == "flocking" else 2
    st, c, _ = _mixed(kind, dim)
    x = np.full((14, dim), 0.3) if kind == "consensus" else c.offsets.copy()
    for u in (c.input(x, x[st.target]), c.centralised_input(x)):
        assert np.all(u == 0.0) and not np.any(np.signbit(u)), u


@pytest.mark.parametrize("n", [14, 200])
def test_padded_and_rank_by_rank_sums_are_the_same_floats(n):
    """The two layouts of the sums (few rows: padded (n, t) tables; many: rank by rank),
    for the observer-fed law, the received-values form and the centralised law."""
    from khop.control.task_terms import TermSum, central_parts

    g = nx.connected_watts_strogatz_graph(n, 6, 0.3, seed=n)
    st = pair_structure(Network.from_networkx(g), 3)
    hops = dict(nx.all_pairs_shortest_path_length(g, cutoff=3))
    rng = np.random.default_rng(n)
    edges = [(a, b) for a in g for b in hops[a] if a < b and rng.random() < 0.6]
    c = make_controller(st, "consensus", edges, dim=3)
    x, xhat = rng.normal(size=(n, 3)), rng.normal(size=(st.n_pairs, 3))
    received = rng.normal(size=(c.true_part.nnz, 3))
    for parts, tables, by_entry in [
        ((c.true_part, c.estimate_part), (x, xhat), ()),
        ((c.true_part, c.estimate_part), (received, xhat), (True, False)),
        (central_parts(c.true_part, c.adjacency), (x, x), ()),
    ]:
        padded, ranked = TermSum.of(parts, padded=True), TermSum.of(parts, padded=False)
        assert padded.padded is not None and ranked.padded is None
        np.testing.assert_array_equal(padded(x, tables, by_entry), ranked(x, tables, by_entry))


def test_a_row_gain_is_each_row_alone_and_blas_to_rounding():
    """K and K_d row by row: one row alone, a slice or all rows, the same floats; the
    literal sum k ascending; and v @ K^T to rounding."""
    from khop.control.task_terms import RowGain

    rng = np.random.default_rng(5)
    B = rng.normal(size=(5, 5)) * (rng.random((5, 5)) < 0.6)
    v = rng.normal(size=(40, 5))
    gain = RowGain.of(B)
    full = gain(v)
    for rows in (slice(0, 1), slice(7, 8), slice(3, 29)):
        np.testing.assert_array_equal(gain(v[rows]), full[rows])
    literal = np.zeros_like(full)
    for p in range(40):
        for r in range(5):
            for k in range(5):
                if B[r, k]:
                    literal[p, r] += B[r, k] * v[p, k]
    np.testing.assert_array_equal(full, literal)
    np.testing.assert_allclose(full, v @ B.T, rtol=1e-14, atol=1e-14)
    assert RowGain.of(2.0 * np.eye(3)).scale == 2.0  # k I: one multiply
