"""At exact agreement the task laws give ``u = +0.0``, so one Euler step moves every
estimate by exactly ``+theta dt`` and every input estimate to exactly ``+pi dt``.

Every state and every state estimate at one value, input estimates zero,
single integrators (``f = 0``, ``A = 0``).  Each difference an agent adds is
``fl(a - a) = +0.0``, a sum of ``+0.0`` started at ``+0.0`` is ``+0.0``, so
the paper's ``sign(0) = +1`` gives, after one step ``dt``,

* ``xhat^i_l <- xhat^i_l + dt (omega G xi + theta_l sign(G xi) + uhat)
  = xhat^i_l + dt theta_l`` (``xi = +0.0``, ``uhat = 0``);
* ``uhat^i_l <- 0 + dt pi_l sign(rho) = dt pi_l`` (``rho = h u_l - M U =
  +0.0`` since ``u = +0.0`` and ``U = 0``).

The product form ``C x - D x`` that khop used before leaves ``u = +-1e-16``
(``deg x`` rounds), and ``sign`` turns that into ``-pi dt`` for about a
quarter of the input estimates (298 of 1,188 on the Watts-Strogatz graph).
The task edges are every pair exactly 2 hops apart with ``k = 2``, so every
term is an estimate; a second task set (distances 1 to 3, ``k = 3``) mixes
true 1-hop states with estimates in one row.
"""

from __future__ import annotations

import dataclasses
import warnings

import networkx as nx
import numpy as np
import pytest

import khop
from khop.control.observer import ObserverGains
from khop.engines.deploy.plan import agent_plans
from khop.stepping.methods import METHODS

VALUE = 0.3  # fl(0.3) is no dyadic number: deg * 0.3 rounds for most degrees
DT = 1e-3


def _graphs():
    geometric = nx.random_geometric_graph(40, 0.3, seed=11)
    largest = geometric.subgraph(max(nx.connected_components(geometric), key=len)).copy()
    return {
        "petersen": nx.petersen_graph(),
        "watts-strogatz-30": nx.connected_watts_strogatz_graph(30, 4, 0.3, seed=5),
        "grid-5x6": nx.grid_2d_graph(5, 6),
        "geometric-40": nx.convert_node_labels_to_integers(largest),
    }


GRAPHS = _graphs()
TASKS = {"distance 2, k = 2": (2, (2,)), "distances 1..3, k = 3": (3, (1, 2, 3))}


def _system(graph: nx.Graph, k: int, distances: tuple[int, ...]):
    """Consensus of single integrators in the plane over the pairs at ``distances``."""
    g = nx.convert_node_labels_to_integers(graph)
    hops = dict(nx.all_pairs_shortest_path_length(g, cutoff=max(distances)))
    tasks = [(a, b) for a in g for b, d in hops[a].items() if a < b and d in distances]
    assert tasks
    scenario = khop.Scenario.from_graph(
        g,
        k=k,
        task_edges=tasks,
        x0=np.full((g.number_of_nodes(), 2), VALUE),
        simulation={"T": 10 * DT, "dt": DT, "method": "euler"},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a disconnected task graph is no matter here
        return khop.build_system(scenario)


def _agreement(system):
    """Every ``x`` and every state estimate at :data:`VALUE`, input estimates ``+0.0``."""
    state = system.initial_state()
    shape = state.xhat.shape
    return dataclasses.replace(
        state,
        x=np.full_like(state.x, VALUE),
        xhat=np.full(shape, VALUE),
        uhat=np.zeros(shape),
    )


def _assert_exact_step(system, u, xhat_new, uhat_new, xhat_old):
    """The oracle: ``xhat_old + dt theta_l`` and ``dt pi_l``, each pair by its target."""
    gains = ObserverGains.from_design(system.structure, system.design)
    theta_dt = DT * np.broadcast_to(gains.theta, xhat_old.shape)
    pi_dt = DT * np.broadcast_to(gains.pi, xhat_old.shape)
    moved = np.count_nonzero(xhat_new != xhat_old + theta_dt)
    flipped = np.count_nonzero(uhat_new != pi_dt)
    not_zero = np.count_nonzero((u != 0.0) | np.signbit(u))
    assert (moved, flipped, not_zero) == (0, 0, 0), (
        f"{moved} of {xhat_new.size} state-estimate and {flipped} of {uhat_new.size} "
        f"input-estimate components did not take +theta dt, +pi dt; {not_zero} of {u.size} "
        "input components are not +0.0"
    )


@pytest.mark.parametrize("tasks", list(TASKS))
@pytest.mark.parametrize("name", list(GRAPHS))
def test_one_euler_step_from_agreement_takes_plus_theta_and_plus_pi(name, tasks):
    k, distances = TASKS[tasks]
    system = _system(GRAPHS[name], k, distances)
    loop, method = system.loop, METHODS["euler"]
    state = _agreement(system)
    aux = method.init(loop, DT)
    u = method.control(loop, aux, state)
    after = method.step(loop, aux, state, DT, u)
    _assert_exact_step(system, u, after.xhat, after.uhat, state.xhat)
    np.testing.assert_array_equal(after.x, state.x)  # x + dt (+0.0)
    # The reference law on true states is exactly zero too.
    central = system.controller.centralised_input(state.x)
    assert np.all(central == 0.0) and not np.any(np.signbit(central))


@pytest.mark.parametrize("tasks", list(TASKS))
@pytest.mark.parametrize("name", list(GRAPHS))
def test_the_per_agent_law_and_observers_take_the_same_exact_step(name, tasks):
    """Each agent alone (:mod:`khop.engines.deploy.plan`, :mod:`khop.control.agent`):
    its law from its neighbours' states and its own estimates, its observers
    from the messages its neighbours send."""
    k, distances = TASKS[tasks]
    system = _system(GRAPHS[name], k, distances)
    st, state = system.structure, _agreement(system)
    x, xhat, uhat = state.x, state.xhat, state.uhat
    plans = agent_plans(system)
    u = np.empty_like(x)
    for plan in plans:
        rows = plan.pair_rows
        u[plan.index] = plan.law.input(x[plan.index], x[plan.neighbours], xhat[rows])
    inbox = {i: [] for i in range(st.network.n)}
    for sender in range(st.network.n):
        for message in khop.control.agent.messages_from(st, sender, x, u, xhat, uhat):
            inbox[message.receiver].append(message)
    xhat_new, uhat_new = np.empty_like(xhat), np.empty_like(uhat)
    for plan in plans:
        rows, i = plan.pair_rows, plan.index
        rate_x, rate_u = plan.observer.rates(x[i], u[i], xhat[rows], uhat[rows], inbox[i])
        xhat_new[rows] = xhat[rows] + DT * rate_x
        uhat_new[rows] = uhat[rows] + DT * rate_u
    _assert_exact_step(system, u, xhat_new, uhat_new, xhat)
