"""The fused Euler kernel equals the numpy observer step bit for bit, and is chosen sensibly.

The oracle is the numpy path (``observer_rates`` and ``xhat + dt xhat'``),
itself held to the paper's literal ``P-hat`` form and to the per-agent update
elsewhere.  Equality is exact: ``np.array_equal`` and equal sign bits, so a
``-0.0`` where numpy has ``+0.0`` fails.  The kernel's plain-Python form runs
without numba; the compiled one is skipped cleanly when numba is missing.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import networkx as nx
import numpy as np
import pytest

import khop
from khop.control.agent import agent_observers, messages_from
from khop.control.design import design_observer
from khop.control.dynamics import make_model
from khop.control.observer import ObserverGains, observer_rates
from khop.control.team import Team
from khop.network.generators import generated_network
from khop.network.graph import Network, pair_structure
from khop.scenario.schema import GeneratorSpec
from khop.stepping import kernels, methods
from khop.stepping.kernels import EulerKernel, pair_terms
from khop.stepping.methods import (
    METHODS,
    ClosedLoop,
    LoopState,
    euler_init,
    euler_step,
    kernel_choice,
)

DT = 1e-3


def _geometric(n: int) -> Network:
    """khop's own random geometric generator (largest component), mean degree 8."""
    spec = GeneratorSpec(type="random_geometric", n=n, mean_degree=8.0, seed=3, component="largest")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        return generated_network(spec)


def _graphs():
    """(id, network, k): Petersen, seeded random graphs, and (slow) a geometric one."""
    out = [("petersen", Network.from_networkx(nx.petersen_graph()), 2)]
    ws = nx.connected_watts_strogatz_graph(60, 6, 0.3, seed=7)
    out.append(("watts-strogatz", Network.from_networkx(ws), 3))
    for seed in range(3):
        g = nx.gnp_random_graph(40, 0.12, seed=seed)
        g = g.subgraph(max(nx.connected_components(g), key=len)).copy()
        out.append((f"gnp{seed}", Network.from_networkx(g), 2 + seed))
    return out


def _case(network, k, scheme, dim, kind, rng):
    """Structure, model, gains (per pair and per target) and the drift the kernel computes."""
    st = pair_structure(network, k, scheme)
    A = None if kind == "single_integrator" else 0.4 * rng.normal(size=(dim, dim))
    model = make_model(kind, dim, A=A)
    n = network.n
    omega, theta, pi = rng.uniform(1, 3, n), rng.uniform(0.1, 2, n), rng.uniform(1, 5, n)
    B = rng.normal(size=(dim, dim))
    G = B @ B.T + 2 * np.eye(dim)  # non-diagonal: every G[c, k] enters
    t = st.target
    gains = ObserverGains(G, omega[t][:, None], theta[t][:, None], pi[t][:, None])
    return st, model, gains


def _state(st, dim, rng, agree):
    n = st.network.n
    x, u = rng.normal(size=(n, dim)), rng.normal(size=(n, dim))
    if agree:  # every estimate exact: innovations +0.0, signs +1
        return x, u, x[st.target], u[st.target]
    return x, u, rng.normal(size=(st.n_pairs, dim)), rng.normal(size=(st.n_pairs, dim))


def _numpy_step(st, model, gains, x, u, xhat, uhat):
    targets = Team.homogeneous(model, st.network.n).rows(st.target)
    xd, ud = observer_rates(st, targets, gains, x, u, xhat, uhat)
    return xhat + DT * xd, uhat + DT * ud


def _kernel_step(st, model, gains, x, u, xhat, uhat, compiled):
    linear = None if model.is_zero or model.nonlinearity else model.A
    kernel = EulerKernel.build(st, gains.G, linear, *gains.per_target(st), compiled=compiled)
    drift = model.drift(xhat) if model.nonlinearity else None
    out = kernel.advance(x, u, xhat, uhat, DT, drift)
    assert out is not None
    return out


def _assert_identical(got, want):
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        np.testing.assert_array_equal(g, w)
        np.testing.assert_array_equal(np.signbit(g), np.signbit(w))


def test_pair_terms_list_each_pairs_sources_in_summation_order():
    for _, network, k in _graphs():
        for scheme in ("khop", "predecessor"):
            st = pair_structure(network, k, scheme)
            pt = pair_terms(st.terms)
            assert pt.ptr[0] == 0 and pt.ptr[-1] == len(st.terms.source)
            for p in range(st.n_pairs):
                got = pt.source[pt.ptr[p] : pt.ptr[p + 1]]
                np.testing.assert_array_equal(got, st.terms.sources_of(p))


@pytest.mark.parametrize("agree", [False, True], ids=["random", "agreement"])
@pytest.mark.parametrize("scheme", ["khop", "predecessor"])
def test_python_kernel_equals_numpy_step(scheme, agree):
    """The kernel's source run as Python (no numba needed): the same floats."""
    rng = np.random.default_rng([1, agree, scheme == "khop"])
    for (_, network, k), dim, kind in zip(
        _graphs()[:3], (1, 2, 3), ("single_integrator", "linear", "sinusoidal"), strict=True
    ):
        st, model, gains = _case(network, k, scheme, dim, kind, rng)
        x, u, xhat, uhat = _state(st, dim, rng, agree)
        want = _numpy_step(st, model, gains, x, u, xhat, uhat)
        _assert_identical(_kernel_step(st, model, gains, x, u, xhat, uhat, False), want)


@pytest.mark.parametrize("agree", [False, True], ids=["random", "agreement"])
@pytest.mark.parametrize("kind", ["single_integrator", "linear", "saturated"])
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("scheme", ["khop", "predecessor"])
def test_numba_kernel_equals_numpy_step(scheme, dim, kind, agree):
    pytest.importorskip("numba")
    rng = np.random.default_rng([dim, agree, scheme == "khop", len(kind)])
    for _, network, k in _graphs():
        st, model, gains = _case(network, k, scheme, dim, kind, rng)
        x, u, xhat, uhat = _state(st, dim, rng, agree)
        want = _numpy_step(st, model, gains, x, u, xhat, uhat)
        _assert_identical(_kernel_step(st, model, gains, x, u, xhat, uhat, True), want)
        if agree:  # the paper's sign(0) = +1: +theta, +pi everywhere, no rounding
            assert not np.any(np.signbit(want[1] - uhat))


@pytest.mark.parametrize("scheme", ["khop", "predecessor"])
def test_numba_kernel_equals_numpy_on_a_generated_geometric_graph(scheme):
    """A few thousand agents: many rows (numpy's long-array branches) and deep blocks."""
    pytest.importorskip("numba")
    network = _geometric(2500 if scheme == "khop" else 800)
    rng = np.random.default_rng(5)
    for dim, kind, agree in (
        (2, "single_integrator", False),
        (3, "linear", True),
        (1, "linear", False),
    ):
        st, model, gains = _case(network, 3 if scheme == "khop" else 2, scheme, dim, kind, rng)
        x, u, xhat, uhat = _state(st, dim, rng, agree)
        want = _numpy_step(st, model, gains, x, u, xhat, uhat)
        _assert_identical(_kernel_step(st, model, gains, x, u, xhat, uhat, True), want)


def test_kernel_step_equals_the_per_agent_update():
    """Transitively true; checked directly on one graph, from messages alone."""
    pytest.importorskip("numba")
    network = Network.from_networkx(nx.connected_watts_strogatz_graph(30, 4, 0.3, seed=2))
    st = pair_structure(network, 3)
    model = make_model("linear", 2, A=[[0.0, 1.0], [-0.5, 0.0]])
    design = design_observer(st, model, 3.0 * np.eye(2))
    gains = ObserverGains.from_design(st, design)
    rng = np.random.default_rng(9)
    x, u, xhat, uhat = _state(st, 2, rng, False)
    got = _kernel_step(st, model, gains, x, u, xhat, uhat, True)
    inbox = {i: [] for i in range(network.n)}
    for sender in range(network.n):
        for message in messages_from(st, sender, x, u, xhat, uhat):
            inbox[message.receiver].append(message)
    for agent in agent_observers(st, design, Team.homogeneous(model, network.n)):
        rows = [st.pair_index(agent.index, l) for l in agent.targets]
        xd, ud = agent.rates(
            x[agent.index], u[agent.index], xhat[rows], uhat[rows], inbox[agent.index]
        )
        np.testing.assert_array_equal(got[0][rows], xhat[rows] + DT * xd)
        np.testing.assert_array_equal(got[1][rows], uhat[rows] + DT * ud)


def _loop(n_agents=40, kind="linear", dim=2, seed=4):
    rng = np.random.default_rng(seed)
    g = nx.connected_watts_strogatz_graph(n_agents, 4, 0.3, seed=seed)
    st, model, gains = _case(Network.from_networkx(g), 3, "khop", dim, kind, rng)
    return st, model, gains, rng


def test_repeated_steps_through_the_alternating_buffers(monkeypatch):
    """Many euler_step calls, each fed the last output: the numpy sequence exactly,
    also when a state mixes a buffer's array with an outside one."""
    pytest.importorskip("numba")
    monkeypatch.setenv("KHOP_KERNEL", "numba")
    system = khop.build_system(khop.builtin_scenario())
    loop = system.loop
    aux = euler_init(loop, DT)
    assert isinstance(aux, EulerKernel)
    fused = plain = system.initial_state()
    for k in range(12):
        u_f, u_p = loop.input(fused.x, fused.xhat), loop.input(plain.x, plain.xhat)
        fused = euler_step(loop, aux, fused, DT, u_f)
        plain = euler_step(loop, None, plain, DT, u_p)
        _assert_identical((fused.x, fused.xhat, fused.uhat), (plain.x, plain.xhat, plain.uhat))
        if k == 5:  # an outside uhat next to the buffer's xhat
            fused = LoopState(fused.x, fused.xhat, fused.uhat.copy())
        if k == 8:  # an outside xhat next to the buffer's uhat
            fused = LoopState(fused.x, fused.xhat.copy(), fused.uhat)


@pytest.mark.parametrize("example", ["paper", "nonlinear-consensus", "flocking"])
def test_simulate_gives_identical_trajectories_with_either_kernel(monkeypatch, example):
    """Zero drift, a nonlinear drift passed in, and a linear ``A`` in the kernel."""
    pytest.importorskip("numba")
    scenario = khop.builtin_scenario(example)
    scenario = scenario.replace(
        simulation={"T": min(2.0, scenario.simulation.T), "method": "euler"}
    )
    calls = []
    advance = EulerKernel.advance

    def counted(self, *args, **kwargs):
        out = advance(self, *args, **kwargs)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(EulerKernel, "advance", counted)
    runs = {}
    for which in ("numpy", "numba"):
        monkeypatch.setenv("KHOP_KERNEL", which)
        runs[which] = khop.simulate(scenario).trajectory
    assert len(calls) == runs["numba"].steps and all(calls)  # every step fused
    for name in ("t", "x", "u", "xhat", "uhat"):
        a, b = getattr(runs["numpy"], name), getattr(runs["numba"], name)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(np.signbit(a), np.signbit(b))


def test_a_diverging_run_is_reported_the_same_way_by_both_kernels(monkeypatch):
    """Compiled code raises no floating-point errors; the step redoes itself in numpy."""
    pytest.importorskip("numba")
    st, model, gains, rng = _loop()
    x, u, xhat, uhat = _state(st, 2, rng, False)
    monkeypatch.setenv("KHOP_KERNEL", "numba")
    team = Team.homogeneous(model, st.network.n)
    loop = ClosedLoop(st, team, None, gains)  # a step needs no controller
    aux = euler_init(loop, DT)
    assert aux is not None
    huge = np.finfo(float).max
    for bad in ("xhat", "rho"):
        xh, uh, uu = xhat.copy(), uhat.copy(), u.copy()
        if bad == "xhat":
            xh[0] = huge  # omega G xi overflows in the state observer
        else:
            uu[:] = huge  # only u - uhat overflows; copysign would hide it
            uh[:] = -huge
        state = LoopState(x, xh, uh)
        for a in (aux, None):
            with np.errstate(over="raise", invalid="raise"), pytest.raises(FloatingPointError):
                euler_step(loop, a, state, DT, uu)


# Heterogeneous teams: each target's own A_l, B_l (N x m, m <= N) and drift.

#: (N, m, models): every branch of the kernel's passes over the terms (two
#: state and two input components, an odd last input with two or one state
#: components, state components beyond the inputs, two or one), linear drifts
#: computed in the kernel and nonlinear ones passed in, B = I next to a B,
#: and teams without input matrices.
HETERO = [
    (4, 2, ("linear", "linear", "single_integrator")),
    (3, 2, ("sinusoidal", "saturated", "linear")),
    (2, 1, ("linear", "single_integrator")),
    (4, 3, ("single_integrator", "linear", "sinusoidal")),
    (3, 1, ("linear", "linear", "linear")),
    (5, 2, ("saturated", "single_integrator")),
    (2, 2, ("single_integrator", "linear", "identity-linear")),
    (3, 3, ("identity-linear", "identity-linear", "identity-single_integrator")),
    (1, 1, ("identity-sinusoidal", "identity-saturated")),
]


def _hetero_team(n, dim, idim, kinds, rng):
    """A team of ``len(kinds)`` models, each agent's drawn at random (every model used).

    ``identity-`` kinds have no input matrix (``m = N``); the others a random
    full-column-rank ``B``.  Nonlinear models get a per-component amplitude.
    """
    models = []
    for kind in kinds:
        identity = kind.startswith("identity-")
        name = kind.removeprefix("identity-")
        A = None if name == "single_integrator" else 0.4 * rng.normal(size=(dim, dim))
        amplitude = rng.uniform(-1, 1, dim) if name in ("sinusoidal", "saturated") else None
        B = None if identity else rng.normal(size=(dim, idim))
        models.append(make_model(name, dim, A=A, amplitude=amplitude, B=B))
    group = rng.permutation(np.arange(n) % len(models))
    team = Team(models=tuple(models), group=group, names=tuple("abc"[: len(models)]))
    assert (team.dim, team.input_dim) == (dim, idim)
    return team


def _hetero_case(network, k, scheme, dim, idim, kinds, rng):
    st = pair_structure(network, k, scheme)
    team = _hetero_team(network.n, dim, idim, kinds, rng)
    _, _, gains = _case(network, k, scheme, dim, "single_integrator", rng)
    return st, team, gains


def _hetero_state(st, dim, idim, rng, agree):
    n = st.network.n
    x, u = rng.normal(size=(n, dim)), rng.normal(size=(n, idim))
    if agree:
        return x, u, x[st.target], u[st.target]
    return x, u, rng.normal(size=(st.n_pairs, dim)), rng.normal(size=(st.n_pairs, idim))


def _team_kernel(st, team, gains, compiled):
    """:func:`euler_init`'s kernel for ``team``, compiled or not."""
    models = team.models
    linear = None
    if not any(m.nonlinearity for m in models) and any(np.any(m.A) for m in models):
        linear = np.stack([m.A for m in models])
    B = np.stack([m.input_matrix for m in models]) if team.has_input_matrix else None
    return EulerKernel.build(
        st, gains.G, linear, *gains.per_target(st), B=B, block_model=team.group, compiled=compiled
    )


def _hetero_steps(st, team, gains, state, compiled):
    """(numpy, kernel) next estimates of one step from ``state``."""
    x, u, xhat, uhat = state
    targets = team.rows(st.target)
    xd, ud = observer_rates(st, targets, gains, x, u, xhat, uhat)
    want = xhat + DT * xd, uhat + DT * ud
    kernel = _team_kernel(st, team, gains, compiled)
    drift = targets.drift(xhat) if any(m.nonlinearity for m in team.models) else None
    got = kernel.advance(x, u, xhat, uhat, DT, drift)
    assert got is not None
    return want, got


@pytest.mark.parametrize("agree", [False, True], ids=["random", "agreement"])
@pytest.mark.parametrize(
    ("dim", "idim", "kinds"), HETERO, ids=[f"N{d}m{i}-{len(k)}models" for d, i, k in HETERO]
)
def test_python_kernel_equals_numpy_step_on_heterogeneous_teams(dim, idim, kinds, agree):
    """Different A_l, B_l (m <= N) and drifts per group, the kernel run as Python."""
    rng = np.random.default_rng([dim, idim, len(kinds), agree])
    for (_, network, k), scheme in zip(_graphs()[:4], ("khop", "predecessor") * 2, strict=True):
        st, team, gains = _hetero_case(network, k, scheme, dim, idim, kinds, rng)
        state = _hetero_state(st, dim, idim, rng, agree)
        want, got = _hetero_steps(st, team, gains, state, False)
        assert got[0].shape == (st.n_pairs, dim) and got[1].shape == (st.n_pairs, idim)
        _assert_identical(got, want)


@pytest.mark.parametrize("agree", [False, True], ids=["random", "agreement"])
@pytest.mark.parametrize("scheme", ["khop", "predecessor"])
@pytest.mark.parametrize(
    ("dim", "idim", "kinds"), HETERO, ids=[f"N{d}m{i}-{len(k)}models" for d, i, k in HETERO]
)
def test_numba_kernel_equals_numpy_step_on_heterogeneous_teams(dim, idim, kinds, scheme, agree):
    pytest.importorskip("numba")
    rng = np.random.default_rng([dim, idim, len(kinds), agree, scheme == "khop"])
    for _, network, k in _graphs():
        st, team, gains = _hetero_case(network, k, scheme, dim, idim, kinds, rng)
        state = _hetero_state(st, dim, idim, rng, agree)
        want, got = _hetero_steps(st, team, gains, state, True)
        _assert_identical(got, want)
        if agree:  # sign(0) = +1 on every one of the m input components
            assert not np.any(np.signbit(want[1] - state[3]))


def test_numba_kernel_equals_numpy_on_a_heterogeneous_geometric_graph():
    """Many rows: numpy's long-array branches in every group's drift and B uhat."""
    pytest.importorskip("numba")
    network = _geometric(2500)
    rng = np.random.default_rng(11)
    for dim, idim, kinds in HETERO[:2]:
        st, team, gains = _hetero_case(network, 3, "khop", dim, idim, kinds, rng)
        state = _hetero_state(st, dim, idim, rng, False)
        want, got = _hetero_steps(st, team, gains, state, True)
        _assert_identical(got, want)


@pytest.mark.parametrize(
    ("dim", "idim", "kinds"), HETERO[:3], ids=[f"N{d}m{i}" for d, i, _ in HETERO[:3]]
)
def test_euler_steps_of_a_heterogeneous_loop_equal_numpys(monkeypatch, dim, idim, kinds):
    """Through euler_init and euler_step, fed their own outputs: the numpy run exactly."""
    pytest.importorskip("numba")
    monkeypatch.setenv("KHOP_KERNEL", "numba")
    rng = np.random.default_rng([dim, idim, 3])
    _, network, k = _graphs()[1]
    st, team, gains = _hetero_case(network, k, "khop", dim, idim, kinds, rng)
    loop = ClosedLoop(st, team, None, gains)  # a step needs no controller
    aux = euler_init(loop, DT)
    assert isinstance(aux, EulerKernel) and aux.input_dim == idim
    x, _, xhat, uhat = _hetero_state(st, dim, idim, rng, False)
    fused = plain = LoopState(x, xhat, uhat)
    for _ in range(6):
        u = rng.normal(size=(network.n, idim))
        fused = euler_step(loop, aux, fused, DT, u)
        plain = euler_step(loop, None, plain, DT, u)
        _assert_identical((fused.x, fused.xhat, fused.uhat), (plain.x, plain.xhat, plain.uhat))


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "numba"])
def test_an_overflow_in_any_input_component_hands_the_step_to_numpy(compiled):
    """``bad`` covers all m components of rho (m < N) and all N of the state."""
    if compiled:
        pytest.importorskip("numba")
    rng = np.random.default_rng(2)
    _, network, k = _graphs()[0]
    dim, idim = 4, 3
    st, team, gains = _hetero_case(network, k, "khop", dim, idim, ("linear", "linear"), rng)
    kernel = _team_kernel(st, team, gains, compiled)
    x, u, xhat, uhat = _hetero_state(st, dim, idim, rng, False)
    assert kernel.advance(x, u, xhat, uhat, DT) is not None
    huge = np.finfo(float).max
    with np.errstate(all="ignore"):  # the Python form computes with numpy scalars
        for c in range(idim):  # only u - uhat overflows; copysign would hide it
            uu, uh = u.copy(), uhat.copy()
            uu[:, c], uh[:, c] = huge, -huge
            assert kernel.advance(x, uu, xhat, uh, DT) is None
        for c in range(dim):
            xh = xhat.copy()
            xh[:, c] = np.inf
            assert kernel.advance(x, u, xh, uhat, DT) is None


def test_one_A_for_every_target_equals_it_stacked_per_model():
    rng = np.random.default_rng(4)
    _, network, k = _graphs()[0]
    st, model, gains = _case(network, k, "khop", 2, "linear", rng)
    x, u, xhat, uhat = _state(st, 2, rng, False)
    group = np.arange(network.n) % 3
    one = EulerKernel.build(st, gains.G, model.A, *gains.per_target(st), compiled=False)
    many = EulerKernel.build(
        st, gains.G, np.stack([model.A] * 3), *gains.per_target(st), block_model=group,
        compiled=False,
    )  # fmt: skip
    _assert_identical(
        [a.copy() for a in one.advance(x, u, xhat, uhat, DT)],
        many.advance(x, u, xhat, uhat, DT),
    )


def test_kernel_build_refuses_shapes_and_model_indices_that_do_not_fit():
    rng = np.random.default_rng(5)
    _, network, k = _graphs()[0]
    st, model, gains = _case(network, k, "khop", 3, "linear", rng)
    per_target = gains.per_target(st)
    n = network.n
    group = np.arange(n) % 2

    def build(**kwargs):
        return EulerKernel.build(st, gains.G, kwargs.pop("A", None), *per_target, **kwargs,
                                 compiled=False)  # fmt: skip

    built = build(B=rng.normal(size=(2, 3, 2)), block_model=group)
    assert (built.dim, built.input_dim) == (3, 2)
    assert built.scratch[1].shape == (2,) and built.views[0][1].shape == (st.n_pairs, 2)
    for kwargs in (
        {"A": rng.normal(size=(1, 3, 3)), "block_model": group},  # model 1 has no A
        {"A": rng.normal(size=(2, 2, 2)), "block_model": group},
        {"B": rng.normal(size=(1, 3, 2)), "block_model": group},
        {"B": rng.normal(size=(2, 3, 4)), "block_model": group},  # m > N
        {"B": rng.normal(size=(3, 2)), "block_model": group},
        {"block_model": group[:-1]},
        {"block_model": group - 1},
    ):
        with pytest.raises(ValueError):
            build(**kwargs)


def test_kernel_choice(monkeypatch):
    monkeypatch.delenv("KHOP_KERNEL", raising=False)
    assert kernel_choice(kernels.NUMBA_MIN_PAIRS - 1) == "numpy"
    installed = methods.numba_installed()
    assert kernel_choice(kernels.NUMBA_MIN_PAIRS) == ("numba" if installed else "numpy")
    monkeypatch.setenv("KHOP_KERNEL", "numpy")
    assert kernel_choice(10**9) == "numpy"
    monkeypatch.setenv("KHOP_KERNEL", " Auto ")
    assert kernel_choice(1) == "numpy"
    monkeypatch.setenv("KHOP_KERNEL", "fortran")
    with pytest.raises(khop.KhopInputError, match="KHOP_KERNEL='fortran' is not one of"):
        kernel_choice(1)
    monkeypatch.setenv("KHOP_KERNEL", "numba")
    monkeypatch.setattr(methods, "numba_installed", lambda: False)
    with pytest.raises(khop.KhopInputError, match="numba is not installed") as info:
        kernel_choice(1)
    assert "\n" not in str(info.value)
    assert kernel_choice.__module__ == "khop.stepping.methods"


def test_forced_numba_without_numba_is_an_input_error_from_simulate(monkeypatch):
    monkeypatch.setenv("KHOP_KERNEL", "numba")
    monkeypatch.setattr(methods, "numba_installed", lambda: False)
    with pytest.raises(khop.KhopInputError, match="numba is not installed"):
        khop.simulate(khop.builtin_scenario().replace(simulation={"T": 0.01}))


def test_the_paper_scenario_does_not_import_numba():
    code = (
        "import os, sys; os.environ.pop('KHOP_KERNEL', None); import khop; "
        "khop.simulate(khop.builtin_scenario().replace(simulation={'T': 0.5})); "
        "assert 'numba' not in sys.modules, 'numba was imported'; "
        "from khop.stepping.methods import METHODS; assert METHODS['euler'].init is not None"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_euler_method_init_is_the_kernel_layout():
    assert METHODS["euler"].init is euler_init


def test_per_target_gains_are_the_designs_and_varying_ones_keep_numpy(monkeypatch):
    network = Network.from_networkx(nx.connected_watts_strogatz_graph(30, 4, 0.3, seed=2))
    st = pair_structure(network, 3)
    model = make_model("single_integrator", 2)
    design = design_observer(st, model, 3.0 * np.eye(2))
    gains = ObserverGains.from_design(st, design)
    has = st.block_sizes() > 0
    for got, want in zip(
        gains.per_target(st), (design.omega, design.theta, design.pi), strict=True
    ):
        np.testing.assert_array_equal(got[has], want[has])
        assert np.all(got[~has] == 0)
    rng = np.random.default_rng(0)
    varying = ObserverGains(gains.G, rng.uniform(1, 2, gains.omega.shape), gains.theta, gains.pi)
    assert varying.per_target(st) is None
    monkeypatch.setenv("KHOP_KERNEL", "numba")
    monkeypatch.setattr(methods, "numba_installed", lambda: True)  # not imported: not needed
    loop = ClosedLoop(st, Team.homogeneous(model, network.n), None, varying)
    assert euler_init(loop, DT) is None
