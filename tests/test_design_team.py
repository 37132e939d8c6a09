"""Heterogeneous teams: the design, the premises and the plant's spectrum against literal formulas.

Every target ``l`` is designed with its own model ``x_l' = f_l(x_l) + A_l x_l
+ B_l u_l`` (docs/design-notes.md, "Heterogeneous teams and input matrices"):
``l_f,l`` in omega's bound (25), ``sigma_max(B_l)`` in theta's (34) and in
``phi_l`` (36), ``A_l`` in the Euler bound, one ``G`` for every ``A_l`` (26).
The oracles below are the formulas written out with ``np.kron`` and numpy's
eigenvalues and norms, independently of khop's shortcuts.
"""

from __future__ import annotations

import types
import warnings

import networkx as nx
import numpy as np
import pytest

from khop.control import premises as P
from khop.control.controllers import make_controller
from khop.control.design import (
    design_observer,
    euler_dt_max,
    euler_dt_max_per_target,
    g_condition,
    make_G,
)
from khop.control.dynamics import make_model
from khop.control.team import Team
from khop.errors import KhopInputError
from khop.network.graph import Network, pair_structure

FIELDS = (
    "G", "omega", "theta", "pi", "omega_min", "theta_min", "pi_min", "phi", "psi", "eig_min",
    "eig_max", "block_size", "input_bound", "input_rate_bound", "lipschitz", "input_gain",
    "g_condition", "euler_dt_max", "euler_dt_max_per_target",
)  # fmt: skip


def random_graph(rng):
    n = int(rng.integers(6, 14))
    graph = nx.connected_watts_strogatz_graph(n, 4, 0.3, seed=int(rng.integers(1 << 30)))
    return graph, pair_structure(Network.from_networkx(graph), int(rng.integers(2, 4)), "khop")


def random_team(rng, n: int, N: int, m: int, groups: int | None = None) -> Team:
    """2-3 groups (or ``groups``): different A_l, B_l (N x m) and drift amplitudes."""
    groups = int(rng.integers(2, 4)) if groups is None else groups
    models = []
    for g in range(groups):
        A = 0.7 * rng.normal(size=(N, N))
        B = rng.normal(size=(N, m))
        kind = ("linear", "sinusoidal", "saturated")[g % 3]
        if kind == "linear":
            models.append(make_model("linear", N, A=A, B=B))
        else:  # one amplitude, or one per component (some zero)
            amp = (
                float(rng.uniform(0.1, 2))
                if g == 1
                else rng.uniform(-1.5, 1.5, N) * (rng.random(N) < 0.7)
            )
            models.append(make_model(kind, N, A=A, amplitude=amp, B=B))
    group = np.r_[np.arange(groups), rng.integers(0, groups, n - groups)]
    rng.shuffle(group)
    return Team(models=tuple(models), group=group, names=tuple(f"g{g}" for g in range(groups)))


def passing_G(rng, team: Team) -> np.ndarray:
    """An SPD G with lambda_min(G) > max_l ||A_l||: (26) holds for every A_l."""
    N = team.dim
    S = rng.normal(size=(N, N))
    return S @ S.T + (1.0 + max(np.linalg.norm(m.A, 2) for m in team.models)) * np.eye(N)


def lipschitz_of(model) -> float:
    return float(np.max(np.abs(model.amplitude))) if model.nonlinearity else 0.0


def cases(count: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        graph, st = random_graph(rng)
        N = int(rng.integers(2, 5))
        m = int(rng.integers(1, N))
        yield rng, graph, st, random_team(rng, st.network.n, N, m)


def test_bounds_per_target_against_literal_kronecker_formulas():
    for rng, _, st, team in cases(12, seed=0):
        n, m = st.network.n, team.input_dim
        G = passing_G(rng, team)
        d_ut, d_ud = rng.uniform(0, 2, n), rng.uniform(0, 2, n)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            d = design_observer(st, team, G, input_bound=d_ut, input_rate_bound=d_ud)
        gev = np.linalg.eigvalsh(G)
        gtg = np.linalg.eigvalsh(G.T @ G)[0]
        for l, M in enumerate(st.blocks):
            if M.size == 0:
                assert d.omega[l] == 0 and np.isnan(d.theta_min[l])
                continue
            model = team.models[team.group[l]]
            eta = len(M)
            ev = np.linalg.eigvalsh(M)
            MG = np.linalg.norm(np.kron(M, G), 2)
            sigma = np.linalg.svd(model.B, compute_uv=False)[0]
            IB = np.linalg.norm(np.kron(np.eye(eta), model.B), 2)  # ||I ⊗ B_l|| = sigma_max(B_l)
            lf = lipschitz_of(model)
            omega_min = 1 / ev[0] * (1 + lf * MG / (ev[0] * gtg))
            theta_min = ev[-1] * gev[-1] / (ev[0] * gev[0]) * sigma * d_ut[l]
            pi_min = ev[-1] / ev[0] * np.sqrt(eta) * d_ud[l]
            phi = d.theta[l] * ev[0] * gev[0] - MG * IB * d_ut[l]
            psi = (
                d.pi[l] * ev[0] - np.linalg.norm(np.kron(M, np.eye(m)), 2) * np.sqrt(eta) * d_ud[l]
            )
            assert d.omega_min[l] == pytest.approx(omega_min, rel=1e-10)
            assert d.theta_min[l] == pytest.approx(theta_min, rel=1e-10, abs=1e-14)
            assert d.pi_min[l] == pytest.approx(pi_min, rel=1e-10, abs=1e-14)
            assert d.phi[l] == pytest.approx(phi, rel=1e-9, abs=1e-12)
            assert d.psi[l] == pytest.approx(psi, rel=1e-9, abs=1e-12)
            assert d.input_gain[l] == pytest.approx(sigma, rel=1e-14)
            assert d.lipschitz[l] == lf
            e0 = np.where(np.arange(n) == l, 3.0, 0.0)
            assert d.state_time_bound(e0)[l] == pytest.approx(ev[-1] * gev[-1] / phi * 3.0)
            assert d.input_time_bound(e0)[l] == pytest.approx(ev[-1] / psi * 3.0)
        assert d.lipschitz.shape == d.input_gain.shape == (n,)


def test_phi_is_positive_exactly_above_the_theta_bound_with_B():
    """phi_l > 0 iff theta_l > lmax lmax(G) / (lmin lmin(G)) sigma_max(B_l) d_utilde."""
    for rng, _, st, team in cases(6, seed=1):
        G = passing_G(rng, team)
        bound = np.nan_to_num(design_observer(st, team, G, input_bound=0.7).theta_min)
        live = st.block_sizes() > 0
        above = design_observer(st, team, G, input_bound=0.7, theta=bound * (1 + 1e-6))
        assert np.all(above.phi[live] > 0)
        with pytest.warns(Warning, match="theta is below its bound"):
            below = design_observer(st, team, G, input_bound=0.7, theta=bound * (1 - 1e-6))
        assert np.all(below.phi[live] <= 0)


def test_lemma_3_inequality_holds_per_target_with_its_own_A_and_l_f():
    """(M_l ⊗ G)(I ⊗ A_l - omega_l M_l ⊗ G) + l_f,l ||M_l ⊗ G|| I < 0 at omega_min, one G."""
    for _rng, _, st, team in cases(8, seed=2):
        d = design_observer(st, team, "auto", omega="auto", margin=1.0 + 1e-9)
        for l, M in enumerate(st.blocks):
            if M.size == 0:
                continue
            model = team.models[team.group[l]]
            MG = np.kron(M, d.G)
            X = MG @ (np.kron(np.eye(len(M)), model.A) - d.omega[l] * MG)
            X += lipschitz_of(model) * np.linalg.norm(MG, 2) * np.eye(len(X))
            assert np.linalg.eigvalsh((X + X.T) / 2)[-1] < 0


def test_auto_G_is_the_largest_over_groups_and_passes_every_A():
    for _, _, st, team in cases(8, seed=3):
        d = design_observer(st, team, "auto")
        tops = [np.linalg.eigvalsh((m.A + m.A.T) / 2)[-1] for m in team.models]
        g = max(1.0, 2.0 * max(tops))
        np.testing.assert_allclose(d.G, g * np.eye(team.dim), rtol=1e-15, atol=0)
        conditions = []
        for model in team.models:
            lhs = d.G.T @ model.A + model.A.T @ d.G - 2 * d.G.T @ d.G
            conditions.append(np.linalg.eigvalsh((lhs + lhs.T) / 2)[-1])
        assert max(conditions) < 0
        assert d.g_condition == pytest.approx(max(conditions), rel=1e-12)
        assert g_condition(d.G, [m.A for m in team.models]) == d.g_condition


def test_a_G_failing_lemma_3_for_one_group_names_that_group():
    rng = np.random.default_rng(4)
    _, st = random_graph(rng)
    N = 3
    steep = np.diag([4.0, 0.5, -1.0])  # lambda_max of the symmetric part: 4
    mild = 0.3 * rng.normal(size=(N, N))
    models = (
        make_model("linear", N, A=mild, B=rng.normal(size=(N, 2))),
        make_model("sinusoidal", N, A=steep, amplitude=0.5, B=rng.normal(size=(N, 2))),
    )
    group = np.arange(st.network.n) % 2
    team = Team(models=models, group=group, names=("rovers", "drones"))
    assert np.linalg.eigvalsh((mild + mild.T) / 2)[-1] < 2.0
    with pytest.raises(KhopInputError, match=r"for group 'drones'.s A .*passes for every group"):
        design_observer(st, team, 3.0)  # passes the rovers' A, not the drones'
    with pytest.raises(KhopInputError, match="'drones'"):
        make_G(3.0 * np.eye(N), [mild, steep], ("rovers", "drones"))
    d = design_observer(st, team, 4.5)
    assert d.g_condition < 0


def test_euler_bound_per_target_against_the_literal_error_dynamics():
    """Each target's bound from the eigenvalues of I ⊗ A_l - omega_l (M_l ⊗ G), built whole."""
    for rng, _, st, team in cases(6, seed=5):
        G = passing_G(rng, team)
        omega = rng.uniform(0.5, 3, st.network.n)
        per_target = euler_dt_max_per_target(st, team, G, omega)
        for l, M in enumerate(st.blocks):
            if M.size == 0:
                assert per_target[l] == np.inf
                continue
            A = team.models[team.group[l]].A
            mu = np.linalg.eigvals(np.kron(np.eye(len(M)), A) - omega[l] * np.kron(M, G))
            assert np.all(mu.real < 0)
            want = np.min(-2 * mu.real / np.abs(mu) ** 2)
            assert per_target[l] == pytest.approx(want, rel=1e-9)
        assert euler_dt_max(st, team, G, omega) == np.min(per_target)
        d = design_observer(st, team, G)
        np.testing.assert_array_equal(
            d.euler_dt_max_per_target, euler_dt_max_per_target(st, team, G, d.omega)
        )
        assert d.euler_dt_max == np.min(d.euler_dt_max_per_target)


def test_a_growing_mode_zeroes_only_its_targets_bound():
    rng = np.random.default_rng(6)
    _, st = random_graph(rng)
    N = 2
    models = (make_model("single_integrator", N), make_model("linear", N, A=5.0 * np.eye(N)))
    team = Team(models=models, group=np.arange(st.network.n) % 2, names=("still", "growing"))
    omega = np.where(team.group == 1, 0.0, 1.0)  # the growing group's errors are not damped
    got = euler_dt_max_per_target(st, team, np.eye(N), omega)
    live = st.block_sizes() > 0
    assert np.all(got[live & (team.group == 1)] == 0.0)
    assert np.all(got[live & (team.group == 0)] > 0)
    assert euler_dt_max(st, team, np.eye(N), omega) == 0.0


@pytest.mark.parametrize("kind", ["single_integrator", "double_integrator", "sinusoidal", "B"])
def test_a_homogeneous_team_designs_the_floats_of_a_bare_model(kind):
    rng = np.random.default_rng(7)
    for _ in range(4):
        _, st = random_graph(rng)
        N = 4
        A = 0.5 * rng.normal(size=(N, N))
        if kind == "sinusoidal":
            model = make_model("sinusoidal", N, A=A, amplitude=0.8)
        elif kind == "B":
            model = make_model("saturated", N, A=A, B=rng.normal(size=(N, 2)))
        else:
            model = make_model(kind, N)
        kw = dict(
            input_bound=float(rng.uniform(0, 2)), input_rate_bound=rng.uniform(0, 2, st.network.n)
        )
        for G in ("auto", 20.0):
            bare = design_observer(st, model, G, **kw)
            team = design_observer(st, Team.homogeneous(model, st.network.n), G, **kw)
            for name in FIELDS:
                a, b = getattr(bare, name), getattr(team, name)
                assert type(a) is type(b), name
                np.testing.assert_array_equal(a, b, err_msg=name)
            assert isinstance(bare.lipschitz, float)
            # Two groups of the same model's values: every float but l_f's type is the same.
            twin = Team(
                models=(model, make_model("linear", N, A=model.A, B=model.B)),
                group=np.arange(st.network.n) % 2,
                names=("a", "b"),
            )
            if model.nonlinearity is None:
                split = design_observer(st, twin, G, **kw)
                for name in FIELDS:
                    np.testing.assert_array_equal(
                        getattr(split, name), getattr(bare, name), err_msg=name
                    )


# ---- the premises ----------------------------------------------------------------


def task_edges(rng, graph, st):
    """The communication edges plus some pairs 2..k hops apart (served by estimates)."""
    labels = st.network.labels
    edges = [(labels[a], labels[b]) for a, b in graph.edges()]
    n = st.network.n
    far = [(i, j) for i in range(n) for j in range(i + 1, n) if 2 <= st.distance(i, j) <= st.k]
    for p in rng.permutation(len(far))[: max(1, len(far) // 3)]:
        i, j = far[p]
        edges.append((labels[i], labels[j]))
    return edges


def linear_controller(rng, graph, st, team):
    m, N = team.input_dim, team.dim
    feedback = {name: rng.normal(size=(m, N)) for name in team.names}
    damping = {name: 0.3 * rng.normal(size=(m, N)) for name in team.names}
    return (
        make_controller(
            st,
            "linear",
            task_edges(rng, graph, st),
            N,
            team=team,
            feedback=feedback,
            damping=damping,
        ),
        feedback,
        damping,
    )


def test_premises_per_agent_against_literal_formulas():
    for rng, graph, st, team in cases(6, seed=8):
        n, N = st.network.n, team.dim
        ctrl, Ks, Ds = linear_controller(rng, graph, st, team)
        names = [team.names[g] for g in team.group]
        k_norm = np.array([np.linalg.norm(Ks[name], 2) for name in names])
        d_norm = np.array([np.linalg.norm(Ds[name], 2) for name in names])
        x0 = rng.uniform(-2, 2, size=(n, N))
        xhat0 = rng.uniform(-1, 1, size=(st.n_pairs, N))
        box = P.state_box(x0, xhat0)
        lo, hi = box
        d_max = np.linalg.norm(hi - lo)
        r_max = np.linalg.norm(np.maximum(abs(lo), abs(hi)))
        degree = np.asarray(ctrl.degree).ravel()
        bias = np.linalg.norm(ctrl.bias, axis=1)
        U = k_norm * (degree * d_max + bias) + d_norm * r_max
        np.testing.assert_allclose(P.input_box_bound(ctrl, box), U, rtol=1e-13)

        G = passing_G(rng, team)
        omega, theta = rng.uniform(1, 3, n), rng.uniform(0.5, 2, n)
        d_ut, e0 = rng.uniform(0, 1, n), rng.uniform(0, 2, n)
        got = P.auto_input_rate_bound(
            st, team, ctrl, box, G=G, omega=omega, theta=theta, input_bound=d_ut, state_error0=e0
        )
        centre = (lo + hi) / 2
        gev = np.linalg.eigvalsh(G)
        moves, est = np.zeros(n), np.zeros(n)
        for j in range(n):
            model = team.models[team.group[j]]
            f = {"sin": np.sin, "tanh": np.tanh, None: lambda z: 0 * z}[model.nonlinearity]
            F = np.linalg.norm(model.amplitude * f(centre) + model.A @ centre)
            F += (lipschitz_of(model) + np.linalg.norm(model.A, 2)) * d_max / 2
            sigma = np.linalg.svd(model.B, compute_uv=False)[0]
            moves[j] = F + sigma * U[j]
            M = st.blocks[j]
            if M.size:
                ev = np.linalg.eigvalsh(M)
                X = min(np.sqrt(len(M)) * d_max, np.sqrt(ev[-1] / ev[0] * gev[-1] / gev[0]) * e0[j])
                est[j] = F + omega[j] * gev[-1] * ev[-1] * X + theta[j] * np.sqrt(N)
                est[j] += sigma * (U[j] + d_ut[j])
        want, excess = np.zeros(n), np.zeros(n)
        for i in range(n):
            partners = [b if a == i else a for a, b in ctrl.task_edges if i in (a, b)]
            rates = [moves[j] if st.distance(i, j) == 1 else est[j] for j in partners]
            want[i] = k_norm[i] * (sum(rates) + len(partners) * moves[i]) + d_norm[i] * moves[i]
            fed = [j for j in partners if st.distance(i, j) > 1]
            excess[i] = sum(2 * k_norm[i] * theta[j] * np.sqrt(N) for j in fed)
        np.testing.assert_allclose(got, want, rtol=1e-12)
        np.testing.assert_allclose(P.euler_rate_excess(ctrl, st, theta, N), excess, rtol=1e-12)


def test_premise_bounds_take_input_estimates_in_R_m():
    for rng, graph, st, team in cases(4, seed=9):
        n, m = st.network.n, team.input_dim
        ctrl, _, _ = linear_controller(rng, graph, st, team)
        x0 = rng.uniform(-2, 2, size=(n, team.dim))
        obs = types.SimpleNamespace(
            input_bound="auto", input_rate_bound="auto", xhat0=0.3, uhat0=-0.2
        )
        bound, rate = P.premise_bounds(st, team, obs, ctrl, x0)
        u0 = ctrl.input(x0, np.full((st.n_pairs, team.dim), 0.3))
        assert u0.shape == (n, m)
        floor = P.AUTO_INPUT_FLOOR * max(1.0, np.linalg.norm(u0, axis=1).max())
        for l, M in enumerate(st.blocks):
            if M.size == 0:
                assert np.isnan(bound[l])
                continue
            ev = np.linalg.eigvalsh(M)
            err = np.sqrt(len(M) * np.sum((u0[l] + 0.2) ** 2))  # every estimator's uhat is -0.2
            assert bound[l] == pytest.approx(max(np.sqrt(ev[-1] / ev[0]) * err, floor), rel=1e-12)
        d = design_observer(st, team, "auto", input_bound=bound, input_rate_bound=rate)
        assert np.all(np.isfinite(d.pi_min[st.block_sizes() > 0]))


def test_homogeneous_premises_use_the_law_K_norm():
    """controller.gains.norms() of a team-free consensus law is ||K||_2 of its feedback, exactly."""
    rng = np.random.default_rng(10)
    graph, st = random_graph(rng)
    ctrl = make_controller(st, "consensus", task_edges(rng, graph, st), 3, gain=1.7)
    x0 = rng.uniform(-1, 1, size=(st.network.n, 3))
    box = P.state_box(x0, np.zeros((st.n_pairs, 3)))
    lo, hi = box
    d_max = float(np.linalg.norm(hi - lo))
    r_max = float(np.linalg.norm(np.maximum(abs(lo), abs(hi))))
    degree, bias = np.asarray(ctrl.degree).ravel(), np.linalg.norm(ctrl.bias, axis=1)
    U = np.linalg.norm(ctrl.feedback, 2) * (degree * d_max + bias)
    U = U + np.linalg.norm(ctrl.damping, 2) * r_max
    np.testing.assert_array_equal(P.input_box_bound(ctrl, box), U)


# ---- the plant's nominal spectrum -------------------------------------------------


def closed_loop(st, team, ctrl):
    from khop.control.observer import ObserverGains
    from khop.stepping.methods import ClosedLoop

    design = design_observer(st, team, "auto")
    return ClosedLoop(st, team, ctrl, ObserverGains.from_design(st, design))


def literal_jacobian(st, team, Ks, Ds, ctrl):
    """blockdiag(A_i) - blockdiag(B_i K_i) (L_T ⊗ I) - blockdiag(B_i D_i)."""
    n, N = st.network.n, team.dim
    L = np.diag(np.asarray(ctrl.degree).ravel()) - ctrl.adjacency.toarray()
    J = np.zeros((n * N, n * N))
    BK = np.zeros((n * N, n * N))
    for i in range(n):
        model, name = team.models[team.group[i]], team.names[team.group[i]]
        s = slice(i * N, (i + 1) * N)
        J[s, s] = model.A - model.B @ Ds[name]
        BK[s, s] = model.B @ Ks[name]
    return J - BK @ np.kron(L, np.eye(N))


@pytest.mark.parametrize("groups", [1, 2, 3])
def test_dense_nominal_spectrum_is_that_of_the_literal_jacobian(groups):
    from khop.control.stability import nominal_spectrum, plant_dt_max

    rng = np.random.default_rng(11 + groups)
    for _ in range(3):
        graph, st = random_graph(rng)
        team = random_team(rng, st.network.n, 4, 2, groups=groups)
        ctrl, Ks, Ds = linear_controller(rng, graph, st, team)
        spectrum = nominal_spectrum(closed_loop(st, team, ctrl))
        J = literal_jacobian(st, team, Ks, Ds, ctrl)
        want = np.linalg.eigvals(J)
        scale = np.linalg.norm(J)
        assert spectrum.scale == pytest.approx(scale, rel=1e-12)
        tol = 1e-7 * scale
        assert np.all(np.min(np.abs(want[:, None] - spectrum.eigenvalues[None]), axis=1) < tol)
        assert np.all(np.min(np.abs(spectrum.eigenvalues[:, None] - want[None]), axis=1) < tol)
        decaying = want[want.real < -1e-9 * scale]
        if decaying.size and not np.any(want.real > 1e-9 * scale):
            bound = plant_dt_max(closed_loop(st, team, ctrl), spectrum)
            want_bound = np.min(-2 * decaying.real / np.abs(decaying) ** 2)
            assert bound == pytest.approx(want_bound, rel=1e-6)


def test_sampled_spectrum_per_group_of_identical_groups_is_the_homogeneous_one(monkeypatch):
    """Above DENSE_LIMIT a team is sampled per group; groups that share one model's values
    and one law give the homogeneous bound, and every group's N blocks per sample."""
    import khop.control.stability as plant

    rng = np.random.default_rng(14)
    graph, st = random_graph(rng)
    N, n = 4, st.network.n
    A = 0.2 * rng.normal(size=(N, N))
    B = rng.normal(size=(N, 2))
    K, D = rng.normal(size=(2, N)), 0.1 * rng.normal(size=(2, N))
    edges = task_edges(rng, graph, st)
    one = make_model("linear", N, A=A, B=B)
    homogeneous = Team.homogeneous(one, n)
    twins = Team(
        models=(one, make_model("linear", N, A=A, B=B)), group=np.arange(n) % 2, names=("a", "b")
    )
    monkeypatch.setattr(plant, "DENSE_LIMIT", 0)
    bounds = []
    for team in (homogeneous, twins):
        ctrl = make_controller(
            st, "linear", edges, N, team=team,
            feedback={name: K for name in team.names}, damping={name: D for name in team.names},
        )  # fmt: skip
        loop = closed_loop(st, team, ctrl)
        spectrum = plant.nominal_spectrum(loop)
        assert spectrum.eigenvalues.size == len(team.models) * plant.LAMBDA_SAMPLES * N
        bounds.append(plant.plant_dt_max(loop, spectrum))
    assert bounds[1] == pytest.approx(bounds[0], rel=1e-9)
