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
from types import SimpleNamespace

import networkx as nx
import numpy as np
import pytest

import khop
from khop.control.agent import agent_observers, messages_from
from khop.control.design import design_observer
from khop.control.dynamics import make_model
from khop.control.observer import ObserverGains, observer_rates
from khop.network.generators import generated_network
from khop.network.graph import Network, pair_structure
from khop.scenario.schema import GeneratorSpec
from khop.stepping import kernels, methods
from khop.stepping.kernels import EulerKernel, pair_terms
from khop.stepping.methods import METHODS, LoopState, euler_init, euler_step, kernel_choice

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
    xd, ud = observer_rates(st, model, gains, x, u, xhat, uhat)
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
    for agent in agent_observers(st, design, model):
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
    loop = SimpleNamespace(structure=st, model=model, gains=gains)  # a step needs no controller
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
    loop = SimpleNamespace(structure=st, model=model, gains=varying)
    assert euler_init(loop, DT) is None
