"""The stepping contract (khop.stepping.methods.Method): the step index in the state, the
one registry with a channel or disturbance wrapping a method, and the buffer lifetimes
written in the contract, pinned against the fused kernel's real buffers.

Oracles: the numpy step (the kernel's floats bit for bit, tests/test_kernels.py), the
plant's update written out by hand, and memory sharing read off the arrays themselves.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import khop
from khop.engines.local import integrate
from khop.stepping import perturbed as perturbed_module
from khop.stepping.kernels import EulerKernel
from khop.stepping.methods import EULER, IMPLICIT, METHODS, LoopState, euler_step, method_for
from khop.stepping.perturbed import PerturbedAux, perturbed

DT = 1e-3
AMPLITUDE, FREQUENCY = 0.3, 2.0  # the sinusoidal disturbance below


@pytest.fixture(scope="module")
def system():
    return khop.build_system(khop.builtin_scenario("paper"))


def _python_kernel(loop) -> EulerKernel:
    """The fused kernel as plain Python: its real buffers, without numba."""
    st = loop.structure
    return EulerKernel.build(st, loop.gains.G, None, *loop.gains.per_target(st), compiled=False)


def _copied(state: LoopState) -> tuple[np.ndarray, ...]:
    return state.x.copy(), state.xhat.copy(), state.uhat.copy()


def _same(state: LoopState, arrays) -> bool:
    return all(np.array_equal(a, b) for a, b in zip(_copied(state), arrays, strict=True))


def test_the_kernels_estimates_are_overwritten_two_steps_later_as_the_contract_says(system):
    loop = system.loop
    aux = _python_kernel(loop)
    s0 = system.initial_state()
    given = _copied(s0)
    states, kept, plain = [s0], [given], s0
    for _ in range(3):
        u = loop.input(states[-1].x, states[-1].xhat)
        states.append(euler_step(loop, aux, states[-1], DT, u))
        kept.append(_copied(states[-1]))
        plain = euler_step(loop, None, plain, DT, loop.input(plain.x, plain.xhat))
        assert _same(states[-1], _copied(plain))  # the kernel's floats are numpy's
    s0, s1, s2, s3 = states
    assert [s.k for s in states] == [0, 1, 2, 3]
    assert _same(s0, given)  # a step never writes into the state it reads
    # Step 2 read s1's buffer and wrote the other: s1 is intact as the previous state.
    assert not np.shares_memory(s1.xhat, s2.xhat) and not np.shares_memory(s1.uhat, s2.uhat)
    # Step 3 wrote s1's buffer again: s1's estimates are now s3's, its x is its own.
    assert np.shares_memory(s1.xhat, s3.xhat) and np.shares_memory(s1.uhat, s3.uhat)
    assert not np.array_equal(s1.xhat, kept[1][1]) and np.array_equal(s1.xhat, kept[3][1])
    assert not np.array_equal(s1.uhat, kept[1][2]) and np.array_equal(s1.uhat, kept[3][2])
    assert np.array_equal(s1.x, kept[1][0])
    assert _same(s2, kept[2]) and _same(s3, kept[3])


def test_integrate_records_copies_of_the_kernels_buffers(system, monkeypatch):
    """A recorder that kept the arrays it is handed would show every sample two steps on."""
    loop, T = system.loop, 0.03
    plain = integrate(loop, system.initial_state(), T, DT, record_every=1)
    fused_init = []

    def init(loop, dt):
        fused_init.append(_python_kernel(loop))
        return fused_init[-1]

    monkeypatch.setitem(METHODS, "euler", dataclasses.replace(EULER, init=init))
    fused = integrate(loop, system.initial_state(), T, DT, record_every=1)
    assert len(fused_init) == 1 and fused.steps == 30
    for name in ("x", "u", "xhat", "uhat"):
        np.testing.assert_array_equal(getattr(fused, name), getattr(plain, name))
    assert len({fused.xhat[i].tobytes() for i in range(len(fused.t))}) == len(fused.t)


def _disturbed(system, method: str, communication=None):
    table = {"type": "sinusoid", "amplitude": AMPLITUDE, "frequency": FREQUENCY}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        built = system.with_perturbations(communication=communication, disturbance=[table])
    return built.loop, method_for(built.loop, method)


@pytest.mark.parametrize("name", ["euler", "implicit"])
def test_the_step_index_is_the_states_and_drives_the_disturbance(system, name):
    """d(k) = a sin(2 pi f k dt) read at the state's own k: a step from the same state twice
    is the same step (nothing else counts), and the plant's update is the literal one."""
    loop, method = _disturbed(system, name)
    aux = method.init(loop, DT)
    assert isinstance(aux, PerturbedAux)
    with pytest.raises(dataclasses.FrozenInstanceError):
        aux.dt = 2 * DT  # the wrapped method's run state is frozen
    state = system.initial_state()
    for _ in range(4):
        state = method.step(loop, aux, state, DT, method.control(loop, aux, state))
    assert state.k == 4
    u = method.control(loop, aux, state)
    first, again = (method.step(loop, aux, state, DT, u) for _ in range(2))
    assert first.k == again.k == 5
    for a, b in zip(_copied(first), _copied(again), strict=True):
        np.testing.assert_array_equal(a, b)
    d = AMPLITUDE * np.sin(2 * np.pi * FREQUENCY * (4 * DT))  # the paper's plants: x' = u + d
    np.testing.assert_array_equal(first.x, state.x + DT * (u + d))


def test_one_registry_and_the_loop_picks_the_wrapping(system):
    for name, method in (("euler", EULER), ("implicit", IMPLICIT)):
        assert METHODS[name] is method
        assert method_for(system.loop, name) is method  # the paper's world: never wrapped
        loop, wrapped = _disturbed(system, name, communication={"relay_delay": 0.002})
        assert wrapped is not method and wrapped.name == name
        assert wrapped.description == method.description
        assert wrapped.init(loop, DT).channel is not None  # its rings, the run's own
    with pytest.raises(khop.KhopInputError, match="unknown method 'rk4'; valid: euler, implicit"):
        method_for(system.loop, "rk4")
    # A method with no form through a channel is refused when a channel run starts.
    loop, _ = _disturbed(system, "euler", communication={"loss": 0.1})
    other = perturbed(dataclasses.replace(EULER, name="heun"))
    with pytest.raises(khop.KhopInputError, match="'heun' cannot step a modelled") as info:
        other.init(loop, DT)
    assert "\n" not in str(info.value)
    assert not hasattr(perturbed_module, "PERTURBED")  # no second registry


def test_a_perturbed_runs_states_count_their_steps(system):
    """Through a channel: the k of every state a run passes through is its step."""
    loop, method = _disturbed(system, "implicit", communication={"relay_delay": 0.002})
    aux = method.init(loop, DT)
    assert aux.channel is not None
    state = system.initial_state()
    seen = []
    for _ in range(5):
        state = method.step(loop, aux, state, DT, method.control(loop, aux, state))
        seen.append(state.k)
    assert seen == [1, 2, 3, 4, 5]
