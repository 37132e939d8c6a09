"""Design: the paper's bounds from literal formulas, Lemma 3's inequality, the step bound."""

from __future__ import annotations

import warnings

import networkx as nx
import numpy as np
import pytest

from khop.control.design import design_observer, euler_dt_max, g_condition, make_G
from khop.control.dynamics import make_model
from khop.errors import KhopInputError, KhopWarning
from khop.network.graph import Network, pair_structure

PATH = Network.from_edges([[1, 2], [2, 3], [3, 4]])


def random_structures(count: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        n = int(rng.integers(5, 16))
        g = nx.connected_watts_strogatz_graph(n, 4, 0.3, seed=int(rng.integers(1 << 30)))
        yield rng, pair_structure(Network.from_networkx(g), int(rng.integers(2, 5)))


def test_paper_parameters_are_reproduced():
    """The paper's Section VI (docs/design-notes.md, "Signs and gains"): omega = 1/lmin(M_l)
    with l_f = 0, pi with d_udot = 1, on the path 1-2-3-4 with k = 3."""
    st = pair_structure(PATH, 3)
    d = design_observer(st, make_model("single_integrator", 2), 20.0, input_rate_bound=1.0)
    np.testing.assert_allclose(d.omega_min, [2.618034, 1.0, 1.0, 2.618034], atol=1e-6)
    np.testing.assert_allclose(d.pi_min, [9.693, 1.0, 1.0, 9.693], atol=1e-3)
    # theta > lmax/lmin * d_utilde for G = g I: the condition number of M_l.
    np.testing.assert_allclose(d.theta_min, [6.854102 * 0.5, 0.5, 0.5, 6.854102 * 0.5], atol=1e-6)
    np.testing.assert_allclose(d.omega, 1.05 * d.omega_min)


def test_bounds_against_literal_kronecker_formulas():
    for rng, st in random_structures(15):
        N = int(rng.integers(1, 4))
        A = rng.normal(size=(N, N))
        B = rng.normal(size=(N, N))
        G = B @ B.T + (2 + 2 * abs(np.linalg.eigvalsh((A + A.T) / 2)).max()) * np.eye(N)
        model = make_model("sinusoidal", N, A=A, amplitude=float(rng.uniform(0.1, 2)))
        d_ut, d_ud = float(rng.uniform(0, 2)), float(rng.uniform(0, 2))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            d = design_observer(st, model, G, input_bound=d_ut, input_rate_bound=d_ud)
        for l, M in enumerate(st.blocks):
            if M.size == 0:
                assert d.omega[l] == 0 and np.isnan(d.omega_min[l])
                continue
            ev = np.linalg.eigvalsh(M)
            gev = np.linalg.eigvalsh(G)
            MG = np.linalg.norm(np.kron(M, G), 2)
            lf = model.lipschitz
            omega_min = 1 / ev[0] * (1 + lf * MG / (ev[0] * np.linalg.eigvalsh(G.T @ G)[0]))
            theta_min = ev[-1] * gev[-1] / (ev[0] * gev[0]) * d_ut
            pi_min = ev[-1] / ev[0] * np.sqrt(len(M)) * d_ud
            assert d.omega_min[l] == pytest.approx(omega_min, rel=1e-10)
            assert d.theta_min[l] == pytest.approx(theta_min, rel=1e-10, abs=1e-14)
            assert d.pi_min[l] == pytest.approx(pi_min, rel=1e-10, abs=1e-14)
            phi = d.theta[l] * ev[0] * gev[0] - MG * d_ut
            psi = (
                d.pi[l] * ev[0] - np.linalg.norm(np.kron(M, np.eye(N)), 2) * np.sqrt(len(M)) * d_ud
            )
            assert d.phi[l] == pytest.approx(phi, rel=1e-9, abs=1e-12)
            assert d.psi[l] == pytest.approx(psi, rel=1e-9, abs=1e-12)
            e0 = np.array([0.0] * l + [3.0] + [0.0] * (st.network.n - l - 1))
            assert d.state_time_bound(e0)[l] == pytest.approx(ev[-1] * gev[-1] / phi * 3.0)
            assert d.input_time_bound(e0)[l] == pytest.approx(ev[-1] / psi * 3.0)


def test_lemma_3_inequality_holds_at_the_omega_bound():
    """(M ⊗ G)(I ⊗ A - omega M ⊗ G) + l_f ||M ⊗ G|| I < 0 (symmetric part) at omega_min."""
    for rng, st in random_structures(12, seed=1):
        N = int(rng.integers(1, 4))
        A = rng.normal(size=(N, N))
        g = 1.01 * max(np.linalg.eigvalsh((A + A.T) / 2)[-1], 0.05)
        G = g * np.eye(N)
        model = make_model("saturated", N, A=A, amplitude=float(rng.uniform(0, 1)))
        d = design_observer(st, model, G, omega="auto", margin=1.0 + 1e-9)
        for l, M in enumerate(st.blocks):
            if M.size == 0:
                continue
            MG = np.kron(M, G)
            X = MG @ (np.kron(np.eye(len(M)), A) - d.omega[l] * MG)
            X += model.lipschitz * np.linalg.norm(MG, 2) * np.eye(len(X))
            assert np.linalg.eigvalsh((X + X.T) / 2)[-1] < 0


@pytest.mark.parametrize("seed", range(5))
def test_scalar_G_passes_exactly_above_the_symmetric_part(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3)) + 2 * np.eye(3)
    lam = np.linalg.eigvalsh((A + A.T) / 2)[-1]
    assert lam > 0
    assert g_condition(1.001 * lam * np.eye(3), A) < 0
    assert g_condition(0.999 * lam * np.eye(3), A) > 0
    make_G(1.001 * lam, A)
    with pytest.raises(KhopInputError, match=r"G = g I passes for any g >"):
        make_G(0.999 * lam, A)


def test_G_matrix_checks():
    A = np.zeros((2, 2))
    with pytest.raises(KhopInputError, match="not symmetric"):
        make_G([[1.0, 0.5], [0.0, 1.0]], A)
    with pytest.raises(KhopInputError, match="not positive definite"):
        make_G([[1.0, 0.0], [0.0, -1.0]], A)
    with pytest.raises(KhopInputError, match="shape"):
        make_G(np.eye(3), A)
    np.testing.assert_array_equal(make_G(20.0, A), 20 * np.eye(2))


def test_gain_below_bound_warns_and_names_the_bound():
    st = pair_structure(PATH, 3)
    with pytest.warns(
        KhopWarning,
        match=r"omega is below its bound for agent 1 0.5 \(bound omega >= 2.618\), agent 2",
    ):
        d = design_observer(st, make_model("single_integrator", 2), 20.0, omega=0.5)
    assert np.all(d.omega == 0.5)


def test_gain_table_by_label_and_auto_for_the_rest():
    st = pair_structure(PATH, 3)
    d = design_observer(st, make_model("single_integrator", 2), 20.0, omega={1: 3.0, "4": 4.0})
    assert d.omega[0] == 3.0 and d.omega[3] == 4.0
    assert d.omega[1] == pytest.approx(1.05)


def test_negative_gain_refused():
    st = pair_structure(PATH, 3)
    with pytest.raises(KhopInputError, match="negative"):
        design_observer(st, make_model("single_integrator", 2), 20.0, theta=-1.0)


def test_euler_bound_closed_form_for_scalar_G():
    """With A = 0 and G = g I the bound is min_l 2 / (omega_l lmax(M_l) g)."""
    for rng, st in random_structures(10, seed=2):
        omega = rng.uniform(0.5, 3, st.network.n)
        g = float(rng.uniform(1, 30))
        dt = euler_dt_max(st, np.zeros((2, 2)), g * np.eye(2), omega)
        has = ~np.isnan(st.eig_max)
        expected = np.min(2 / (omega[has] * st.eig_max[has] * g))
        assert dt == pytest.approx(expected, rel=1e-10)


def test_euler_bound_separates_decay_from_growth():
    """Iterate the linear error map I + dt (I ⊗ A - omega M ⊗ G) just below and above the bound."""
    rng = np.random.default_rng(3)
    st = pair_structure(Network.from_networkx(nx.cycle_graph(9)), 3)
    A = np.array([[0.0, 1.0], [-1.0, 0.0]])
    G = np.array([[3.0, 0.5], [0.5, 2.0]])
    omega = rng.uniform(1, 2, st.network.n)
    dt_max = euler_dt_max(st, A, G, omega)
    for factor, grows in ((0.98, False), (1.02, True)):
        dt = factor * dt_max
        radius = 0.0
        for l, M in enumerate(st.blocks):
            J = np.kron(np.eye(len(M)), A) - omega[l] * np.kron(M, G)
            radius = max(radius, np.abs(np.linalg.eigvals(np.eye(len(J)) + dt * J)).max())
        assert (radius > 1) == grows


def test_time_bounds_infinite_when_rate_not_positive():
    st = pair_structure(PATH, 3)
    with pytest.warns(KhopWarning):
        d = design_observer(st, make_model("single_integrator", 2), 20.0, theta={1: 0.1})
    bound = d.state_time_bound(np.ones(4))
    assert np.isinf(bound[0]) and np.isfinite(bound[1])


def _euler_crossing(st, A, G, omega) -> float:
    """Where the spectral radius of the Euler map I + dt J crosses 1, by bisection.

    ``J = I ⊗ A - omega_l (M_l ⊗ G)`` per target, built literally with np.kron.
    ``rho(dt)^2 - 1`` is convex in ``dt`` (a max of ``2 dt Re mu + dt^2 |mu|^2``)
    and negative just after 0, so it crosses zero once.
    """
    Js = [
        np.kron(np.eye(len(M)), A) - omega[l] * np.kron(M, G)
        for l, M in enumerate(st.blocks)
        if M.size
    ]

    def radius(dt):
        return max(np.abs(np.linalg.eigvals(np.eye(len(J)) + dt * J)).max() for J in Js)

    lo, hi = 0.0, 1e-3
    while radius(hi) < 1:
        lo, hi = hi, 2 * hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if radius(mid) < 1 else (lo, mid)
    return 0.5 * (lo + hi)


def test_euler_bound_is_where_the_euler_map_stops_contracting():
    """euler_dt_max against the literal Kronecker error dynamics, non-normal A and G."""
    for rng, st in random_structures(6, seed=5):
        if st.n_pairs == 0:
            continue
        N = int(rng.integers(1, 4))
        A = rng.normal(size=(N, N))
        B = rng.normal(size=(N, N))
        G = B @ B.T + (1 + abs(np.linalg.eigvalsh((A + A.T) / 2)).max()) * np.eye(N)
        omega = rng.uniform(0.5, 3, st.network.n)
        bound = euler_dt_max(st, A, G, omega)
        assert bound == pytest.approx(_euler_crossing(st, A, G, omega), rel=1e-7)


def test_euler_bound_ignores_marginal_modes_whatever_their_rounding():
    """omega_l = 0 for some targets and A a rotation seen in a rotated basis: those
    modes are +-i to round-off (Re mu = +-1e-16), marginal, and set no bound; a
    growing mode (Re mu > 0) gives 0.  Scaling J scales the bound, down to 1e-8."""
    st = pair_structure(Network.from_networkx(nx.cycle_graph(9)), 3)
    rng = np.random.default_rng(8)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    A = Q @ np.array([[0.0, 2.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]) @ Q.T
    mu = np.linalg.eigvals(A)
    assert np.all(np.abs(mu.real) < 1e-14) and np.any(mu.real != 0)  # round-off, both ways
    G = 3.0 * np.eye(3)
    assert euler_dt_max(st, A, G, np.zeros(9)) == float("inf")
    omega = np.where(np.arange(9) % 2 == 0, 0.0, rng.uniform(1, 2, 9))
    for scale in (1e-8, 1.0, 1e6):
        got = euler_dt_max(st, scale * A, scale * G, omega)
        live = omega > 0
        st_live = [(M, omega[l]) for l, M in enumerate(st.blocks) if live[l]]
        # The live blocks alone: A - c G with c = omega lambda_j, eigenvalues -3c +- 2i, -3c.
        want = min(
            float(np.min(-2 * m.real / np.abs(m) ** 2))
            for M, w in st_live
            for lam in np.linalg.eigvalsh(M)
            for m in [np.linalg.eigvals(A - w * lam * G)]
        )
        assert got * scale == pytest.approx(want, rel=1e-9)
    growing = A + 0.01 * np.eye(3)
    assert euler_dt_max(st, growing, G, np.zeros(9)) == 0.0


def test_margin_one_lands_strictly_above_the_strict_bounds():
    """margin = 1: omega at its (non-strict) bound; theta and pi (1 + sqrt(eps)) above theirs,
    no warning, and phi, psi positive and resolved: sqrt(eps) times the subtracted term."""
    st = pair_structure(PATH, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = design_observer(st, make_model("single_integrator", 2), 20.0, margin=1.0)
    np.testing.assert_array_equal(d.omega, d.omega_min)
    assert np.all(d.theta > d.theta_min) and np.all(d.pi > d.pi_min)
    step = np.sqrt(np.finfo(float).eps)
    subtracted_x = d.eig_max * 20.0 * d.input_bound  # ||M_l ⊗ G|| d_utilde
    subtracted_u = d.eig_max * np.sqrt(d.block_size) * d.input_rate_bound
    np.testing.assert_allclose(d.phi, step * subtracted_x, rtol=1e-6)
    np.testing.assert_allclose(d.psi, step * subtracted_u, rtol=1e-6)
    # Finite, and 1 / (margin - 1) times larger than a unit-margin rate would give.
    t_u = d.input_time_bound(np.ones(4))
    np.testing.assert_allclose(t_u, d.eig_max / (step * subtracted_u), rtol=1e-6)


def test_a_gain_at_its_strict_bound_warns_and_has_no_time_bound():
    """theta given exactly at (or within round-off of) its bound: not strictly above it,
    so it warns and phi is not a round-off positive number (no T_x of 1e16)."""
    st = pair_structure(PATH, 3)
    model = make_model("single_integrator", 2)
    bound = design_observer(st, model, 20.0).theta_min
    for theta in (bound, bound * (1 + 4e-16)):
        with pytest.warns(KhopWarning, match=r"theta is at its bound .*\(the bound is strict\)"):
            d = design_observer(st, model, 20.0, theta=theta)
        assert np.all(d.phi <= 0)
        assert np.all(np.isinf(d.state_time_bound(np.ones(4))))
    with pytest.warns(KhopWarning, match=r"theta is below its bound"):
        design_observer(st, model, 20.0, theta=0.9 * bound)


def test_accepted_G_is_exactly_symmetric():
    """An asymmetry within the 1e-12 acceptance is removed: G == G.T exactly."""
    G = np.array([[3.0, 0.5 + 1e-13], [0.5, 2.0]])
    got = make_G(G, np.zeros((2, 2)))
    np.testing.assert_array_equal(got, got.T)
    np.testing.assert_allclose(got, G, rtol=0, atol=1e-13)


def _euler_dt_max_per_block(structure, A, G, omega) -> float:
    """The bound as computed before the batched spectra: one ``eigvalsh`` per dense block."""
    from khop.control.design import MARGINAL_RTOL

    lams = np.concatenate([np.linalg.eigvalsh(b) for b in structure.blocks if b.size] or [[]])
    c = np.repeat(omega, structure.block_sizes()) * lams
    if c.size == 0:
        return float("inf")
    blocks = A[None, :, :] - c[:, None, None] * G[None, :, :]
    mu = np.linalg.eigvals(blocks)
    tol = MARGINAL_RTOL * np.linalg.norm(blocks, axis=(1, 2))[:, None]
    if np.any(mu.real > tol):
        return 0.0
    decaying = mu[mu.real < -tol]
    if decaying.size == 0:
        return float("inf")
    return float(np.min(-2.0 * decaying.real / np.abs(decaying) ** 2))


@pytest.mark.parametrize("name", list(__import__("khop").example_names()))
def test_every_example_keeps_its_design_and_euler_bound(name):
    """The batched spectra give every example the same gains and step bound, to the bit."""
    import khop

    system = khop.build_system(khop.builtin_scenario(name))
    st, d = system.structure, system.design
    A = system.model.A if system.model.A is not None else np.zeros((d.G.shape[0],) * 2)
    assert d.euler_dt_max == _euler_dt_max_per_block(st, A, d.G, d.omega)
    for l, block in enumerate(st.blocks):
        if block.size:
            lam = np.linalg.eigvalsh(block)
            assert (d.eig_min[l], d.eig_max[l]) == (lam[0], lam[-1])


@pytest.mark.parametrize("chunk", [1, 3, 1000])
def test_the_euler_bound_does_not_depend_on_its_chunking(chunk, monkeypatch):
    import khop
    import khop.control.euler_bound

    system = khop.build_system(khop.builtin_scenario("formation"))
    st, d = system.structure, system.design
    A = np.array([[0.0, 1.0], [-1.0, -0.1]])
    whole = euler_dt_max(st, A, d.G, d.omega)
    monkeypatch.setattr(khop.control.euler_bound, "_MODES_AT_ONCE", chunk)
    assert (
        euler_dt_max(st, A, d.G, d.omega) == whole == _euler_dt_max_per_block(st, A, d.G, d.omega)
    )
