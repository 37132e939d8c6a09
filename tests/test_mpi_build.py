"""Each MPI rank builds only its share (``khop.engines.mpi.build``): the same floats as one process.

Ranks run as threads (:func:`test_mpi.ranks_as_threads`, which checks that
every rank calls the same collectives).  The oracle is :func:`khop.build_system`
and :func:`khop.simulate` on one process: every design array, the
controller's matrices, every block's pairs and operators, and the recorded
trajectory must be equal bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import msgspec
import numpy as np
import pytest
import scipy.sparse as sp
from test_mpi import _mpiexec, generated, needs_mpiexec, ranks_as_threads

import khop
from khop.engines.mpi.build import agent_weights, build_rank, simulate_ranks
from khop.engines.mpi.transport import RankFailure
from khop.network.generators import Network
from khop.network.tasks import keys_at, task_edges_of

HAS_NUMBA = khop.network.tasks.numba_kernel(lambda: None, 10**6) is not None


def quiet(call):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)
        return call()


def on_ranks(ranks: int, body):
    out = ranks_as_threads(ranks, body)
    for value in out:
        if isinstance(value, BaseException):
            raise value
    return out


def variant(name: str):
    """Scenarios that reach every branch of the rank's build."""
    if name == "hops":  # generated picks at 1, 2 and 3 hops: both halo kinds
        return generated(240)
    if name == "predecessor":
        return generated(200).replace(observer={"scheme": "predecessor"})
    if name == "rate-auto":  # d_udot from the partners' gains, across ranks
        return generated(220).replace(observer={"input_rate_bound": "auto", "input_bound": "auto"})
    if name == "gains-given":  # omega below its bound somewhere: the warnings' words
        return generated(220).replace(observer={"omega": 0.5, "theta": {"3": 0.01}})
    return khop.builtin_scenario(name)


VARIANTS = ["hops", "predecessor", "rate-auto", "gains-given", "paper", "formation", "flocking"]


def same_arrays(a, b, name: str) -> None:
    if sp.issparse(a):
        a, b = sp.csr_array(a), sp.csr_array(b)
        for part in ("indptr", "indices", "data"):
            assert np.array_equal(getattr(a, part), getattr(b, part)), f"{name}.{part}"
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, name
    assert a.tobytes() == b.tobytes(), name


@pytest.mark.parametrize("ranks", [2, 3])
@pytest.mark.parametrize("name", VARIANTS)
def test_each_ranks_share_has_the_one_process_floats(name, ranks):
    scenario = variant(name)
    whole = quiet(lambda: khop.build_system(scenario))
    builds = on_ranks(ranks, lambda r, t: quiet(lambda: build_rank(scenario, t)))
    st = whole.structure
    owned = np.zeros(st.n_pairs, dtype=int)
    for r, built in enumerate(builds):
        assert (built.system is None) == (r != 0)
        own, mine = built.own, built.membership == r
        # Only its own targets' blocks: nobody else's pairs, every one of its own.
        assert np.all(np.diff(own.target_ptr)[~mine] == 0)
        rows = built.pairs
        owned[rows] += 1
        same_arrays(own.estimator, st.estimator[rows], "estimator")
        same_arrays(own.target, st.target[rows], "target")
        for name_ in ("pin", "eigenvalues"):
            same_arrays(getattr(own, name_), getattr(st, name_)[rows], name_)
        same_arrays(own.M, st.M[rows][:, rows], "M")
        same_arrays(built.pair_ptr, st.target_ptr, "pair_ptr")
        # The O(n) parts whole on every rank.
        for f in ("true_part", "estimate_part", "degree", "bias", "offsets", "task_edges"):
            same_arrays(getattr(built.controller, f), getattr(whole.controller, f), f)
        for f in dataclasses.fields(whole.design):
            want, got = getattr(whole.design, f.name), getattr(built.design, f.name)
            if isinstance(want, np.ndarray):
                same_arrays(got, want, f"design.{f.name}")
            else:
                assert got == want, f"design.{f.name}"
    assert np.all(owned == 1), "every pair is built by exactly one rank"
    lean = builds[0].system
    # Rank 0's pair index: the same values (in the narrowest integers that hold them).
    assert np.array_equal(lean.structure.estimator, st.estimator)
    assert np.array_equal(lean.structure.target, st.target)
    assert lean.plant_dt_max() == pytest.approx(whole.plant_dt_max(), rel=1e-12)


@pytest.mark.parametrize("ranks", [1, 2, 3])
@pytest.mark.parametrize("name", ["hops", "paper", "flocking"])
def test_a_run_built_by_ranks_equals_one_process_bit_for_bit(name, ranks):
    scenario = variant(name)
    if name != "hops":
        scenario = scenario.replace(simulation={"T": 0.05})
    one = quiet(lambda: khop.simulate(scenario))
    got = on_ranks(ranks, lambda r, t: quiet(lambda: simulate_ranks(scenario, t)))[0]
    for field in ("t", "x", "u", "xhat", "uhat"):
        same_arrays(getattr(got.trajectory, field), getattr(one.trajectory, field), field)
    a = json.loads(msgspec.json.encode(got.summary()))
    b = json.loads(msgspec.json.encode(one.summary()))
    # Wall time and engine differ; the build's warnings are caught per process, and
    # ranks as threads share one warnings registry (the mpiexec test compares them).
    for key in ("wall_time", "engine", "warnings"):
        a.pop(key), b.pop(key)
    assert a == b


@pytest.mark.skipif(not HAS_NUMBA, reason="numba is not installed")
def test_the_compiled_set_up_on_ranks_equals_one_process(monkeypatch):
    monkeypatch.setenv("KHOP_KERNEL", "numba")
    scenario = generated(400)
    one = quiet(lambda: khop.simulate(scenario))
    got = on_ranks(2, lambda r, t: quiet(lambda: simulate_ranks(scenario, t)))[0]
    for field in ("x", "u", "xhat", "uhat"):
        same_arrays(getattr(got.trajectory, field), getattr(one.trajectory, field), field)


def random_graph(n: int, p: float, seed: int) -> Network:
    rng = np.random.default_rng(seed)
    edges = [(i, i + 1) for i in range(n - 1)]  # a path keeps it connected
    edges += [(i, j) for i in range(n) for j in range(i + 2, n) if rng.random() < p]
    return Network.from_edges(edges)


@pytest.mark.parametrize("per_agent", [1, 3, 6])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_task_picks_on_ranks_are_one_processs(per_agent, seed):
    network = random_graph(60, 0.05, seed)
    scenario = khop.parse_scenario(network_scenario(network, per_agent, seed))
    whole = quiet(lambda: khop.build_system(scenario))
    want = task_edges_of(whole.network, scenario.controller.task, whole.structure.hops)
    for ranks in (2, 3):
        for built in on_ranks(ranks, lambda r, t: quiet(lambda: build_rank(scenario, t))):
            same_arrays(built.controller.task_edges, want, "task edges")


def network_scenario(network: Network, per_agent: int, seed: int) -> str:
    edges = ", ".join(f"[{int(a) + 1}, {int(b) + 1}]" for a, b in network.edges)
    return f"""
name = "picks"
[network]
edges = [{edges}]
k = 3
[controller]
task = {{ type = "hops", hops = [2, 3], per_agent = {per_agent}, seed = {seed} }}
[simulation]
T = 0.01
dt = 1e-4
"""


@pytest.mark.parametrize("chunk", [1, 3, 7, 1000])
def test_keys_at_are_the_one_stream_at_those_places(chunk):
    rng = np.random.default_rng(5)
    total = 97
    positions = np.sort(rng.choice(total, size=40, replace=False))
    want = np.random.default_rng(11).random(total)[positions]
    assert np.array_equal(keys_at(11, positions, chunk=chunk), want)
    assert keys_at(11, np.zeros(0, dtype=int)).shape == (0,)


def test_agent_weights_are_one_plus_degree_plus_the_neighbours_degrees():
    network = Network.from_edges([(1, 2), (2, 3), (3, 4), (2, 4), (4, 5)])
    degree = np.array([1, 3, 2, 3, 1])
    # 1 + d_i + sum over i's neighbours of d_j, by hand:
    want = 1 + degree + np.array([3, 1 + 2 + 3, 3 + 3, 3 + 2 + 1, 3])
    assert np.array_equal(agent_weights(network), want)


def refused_alike(scenario, *, ranks: int) -> None:
    """The scenario is refused on one process and on every rank, in the same words."""
    with pytest.raises(khop.KhopInputError) as one:
        quiet(lambda: khop.build_system(scenario))
    out = ranks_as_threads(ranks, lambda r, t: quiet(lambda: build_rank(scenario, t)))
    assert all(isinstance(o, RankFailure) for o in out)
    assert {o.message for o in out} == {str(one.value)}


def test_a_lonely_agent_is_refused_on_every_rank_as_on_one_process():
    # A path of five: the middle agent has nobody 3 hops away.
    text = network_scenario(Network.from_edges([(i, i + 1) for i in range(1, 5)]), 1, 0)
    scenario = khop.parse_scenario(text.replace("hops = [2, 3]", "hops = [3]"))
    refused_alike(scenario, ranks=2)


def test_a_task_edge_beyond_k_is_refused_on_every_rank_as_on_one_process():
    scenario = khop.builtin_scenario("paper").replace(
        network={"k": 2}, controller={"task_edges": [[1, 2], [1, 4]]}
    )
    refused_alike(scenario, ranks=2)


def test_a_rank_whose_agents_estimate_nobody_builds_and_runs_as_one_process():
    # A star, k = 2: the hub is 1 hop from everyone, so nobody estimates it and its rank
    # (one agent a rank) holds no pairs, yet it answers for the task edges it owns.
    edges = ", ".join(f"[1, {leaf}]" for leaf in range(2, 7))
    scenario = khop.parse_scenario(f"""
name = "star"
[network]
edges = [{edges}]
k = 2
[controller]
task_edges = [[2, 3], [3, 4], [1, 5], [5, 6]]
[simulation]
T = 0.02
dt = 1e-3
""")
    one = quiet(lambda: khop.simulate(scenario))
    got = on_ranks(6, lambda r, t: quiet(lambda: simulate_ranks(scenario, t)))[0]
    for field in ("x", "u", "xhat", "uhat"):
        same_arrays(getattr(got.trajectory, field), getattr(one.trajectory, field), field)


@pytest.mark.parametrize(
    "edges, k",
    [
        ([[1, 2], [2, 2]], 3),  # a self-loop: "[controller] task edge [2, 2] is a self-loop"
        ([[6, 1], [4, 1], [1, 3]], 2),  # two beyond k: the first as written is named
        ([[1, 2], [1, 99]], 3),  # an unknown agent
    ],
)
def test_bad_task_edges_are_refused_on_every_rank_in_one_processs_words(edges, k):
    ring = ", ".join(f"[{i}, {i % 8 + 1}]" for i in range(1, 9))
    scenario = khop.parse_scenario(f"""
name = "ring"
[network]
edges = [{ring}]
k = {k}
[controller]
task_edges = {edges}
""")
    refused_alike(scenario, ranks=3)


def test_rank_0s_system_describes_the_run_but_refuses_to_step_it():
    scenario = khop.builtin_scenario("paper")
    got = on_ranks(2, lambda r, t: quiet(lambda: simulate_ranks(scenario, t)))[0]
    with pytest.raises(khop.KhopInputError, match="MPI ranks built each their share"):
        khop.simulate(got.system)


@needs_mpiexec
@pytest.mark.parametrize("case", ["recorded agent missing", "animation of 1-D states"])
def test_a_refusal_on_rank_0_after_the_build_ends_every_rank_with_one_line(case, tmp_path):
    # Found on rank 0 alone, after every rank built its share and before the steps (the
    # recording plan's named agents; the animation's positions): no rank may hang.
    if case == "recorded agent missing":
        # 240 declared, 238 in the largest component: agent 239 is gone after the build.
        scenario = generated(240).replace(output={"agents": [239], "max_bytes": 0})
        extra = []
    else:
        scenario = generated(300).replace(agents={"dim": 1})
        extra = ["--animate"]
    path = tmp_path / "s.toml"
    path.write_text(scenario.text)
    command = [sys.executable, "-m", "khop", "run", str(path), "--no-figures", *extra]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    one = subprocess.run([*command, "--out", "one"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    done = _mpiexec(2, str(path), "--engine", "mpi", "--out", "out", "--no-figures", *extra,
                    cwd=tmp_path)  # fmt: skip

    def errors(stderr: str) -> list[str]:
        return [line for line in stderr.splitlines() if not line.startswith("khop: warning")]

    assert one.returncode == 2 and len(errors(one.stderr)) == 1, one.stderr
    assert done.returncode == 2, done.stderr
    assert errors(done.stderr) == errors(one.stderr)
    assert not (tmp_path / "out").exists()
