"""The objective's verdict: lambda_2 (results.spectrum), the envelope (results.envelope), runs."""

from __future__ import annotations

import dataclasses
import math
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp

import khop
from khop.results.contracts import ObjectiveVerdict
from khop.results.envelope import LinearRates, judge_envelope
from khop.results.objective import combine_premises, objective_verdict, task_lambda2
from khop.results.spectrum import flocking_rate, task_spectrum
from khop.scenario.spec import example_text, parse_scenario
from khop.system import replace_cached

# --------------------------------------------------------------- lambda_2


def graph(edges, n: int) -> SimpleNamespace:
    """What task_lambda2 reads of a controller: ``adjacency`` and ``degree``."""
    e = np.asarray(edges, dtype=np.intp).reshape(-1, 2)
    rows, cols = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    a = sp.csr_array((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    return SimpleNamespace(adjacency=a, degree=np.asarray(a.sum(axis=1)).reshape(-1, 1))


def path(n):
    return graph([(i, i + 1) for i in range(n - 1)], n)


def ring(n):
    return graph([(i, (i + 1) % n) for i in range(n)], n)


def complete(n):
    return graph([(i, j) for i in range(n) for j in range(i + 1, n)], n)


def grid(m):
    at = np.arange(m * m).reshape(m, m)
    across = np.c_[at[:, :-1].ravel(), at[:, 1:].ravel()]
    down = np.c_[at[:-1, :].ravel(), at[1:, :].ravel()]
    return graph(np.r_[across, down], m * m)


def small_world(n, degree=3, p=0.2, seed=0):
    """Ring lattice, each edge rewired with probability p: expander-like, wide RCM band."""
    rng = np.random.default_rng(seed)
    edges = set()
    for i in range(n):
        for j in range(1, degree + 1):
            b = int(rng.integers(n)) if rng.random() < p else (i + j) % n
            if b != i:
                edges.add((min(i, b), max(i, b)))
    return graph(sorted(edges), n)


# 4 sin^2(x / 2) is 2 - 2 cos(x) without its cancellation for small x.
def P(n):
    return 4 * math.sin(math.pi / (2 * n)) ** 2


def C(n):
    return 4 * math.sin(math.pi / n) ** 2


@pytest.mark.parametrize("n", [2, 3, 4, 7, 12])
def test_lambda2_of_paths_cycles_and_complete_graphs_is_the_closed_form(n):
    assert task_lambda2(path(n)) == (pytest.approx(P(n), rel=1e-12), "dense")
    if n >= 3:
        assert task_lambda2(ring(n)) == (pytest.approx(C(n), rel=1e-12), "dense")
    assert task_lambda2(complete(n)) == (pytest.approx(n, rel=1e-12), "dense")


@pytest.mark.parametrize(
    ("name", "make", "exact"),
    [
        ("path", lambda: path(3000), P(3000)),  # banded factorisation, lambda_2 ~ 1e-6
        ("ring", lambda: ring(3000), C(3000)),
        ("small world", lambda: small_world(3000), None),  # Lanczos on L
    ],
)
def test_sparse_and_dense_lambda2_agree_on_3000_nodes(name, make, exact):
    g = make()
    dense, how = task_lambda2(g, dense_limit=5000)
    assert how == "dense"
    sparse, how = task_lambda2(g, dense_limit=100, budget_seconds=30.0)
    assert how == "sparse"
    assert sparse == pytest.approx(dense, rel=1e-8), name
    if exact is not None:
        assert sparse == pytest.approx(exact, rel=1e-9)


def test_a_2d_grid_beyond_the_band_is_factored_by_minimum_degree():
    # 300 x 300: reverse Cuthill-McKee leaves a band of 300, too wide for the banded route.
    value, how = task_lambda2(grid(300), dense_limit=100, budget_seconds=30.0)
    assert how == "sparse"
    assert value == pytest.approx(P(300), rel=1e-8)  # lambda_2(P_m x P_m) = lambda_2(P_m)


@pytest.mark.parametrize("dense_limit", [5000, 10])
def test_a_disconnected_task_graph_has_lambda2_zero(dense_limit):
    two_paths = graph([(0, 1), (1, 2), (3, 4), (4, 5)], 6)
    value, how = task_lambda2(two_paths, dense_limit=dense_limit)
    assert value == 0.0 and how == ("dense" if dense_limit > 6 else "sparse")


def test_a_sparse_solve_past_its_budget_is_not_computed():
    assert task_lambda2(ring(5000), dense_limit=10, budget_seconds=0.0) == (None, "not computed")
    # lambda_max then falls back to the Anderson-Morley bound, max over edges of d_i + d_j.
    spec = task_spectrum(ring(5000), dense_limit=10, budget_seconds=0.0, need_max=True)
    assert spec.lambda_max == 4.0 and not spec.lambda_max_exact


def test_the_sparse_lambda_max_converges_when_asked():
    spec = task_spectrum(small_world(3000), dense_limit=10, budget_seconds=30.0, need_max=True)
    dense = task_spectrum(small_world(3000), dense_limit=5000)
    assert spec.lambda_max_exact
    assert spec.lambda_max == pytest.approx(dense.lambda_max, rel=1e-6)


# ------------------------------------------------------------------- rates


def test_the_flocking_rate_is_the_slowest_mode():
    # The flocking example: L_T's nonzero eigenvalues 3, 4, 6, 7, k_p = 1, k_v = 0.9.
    assert flocking_rate([3, 4, 6, 7], 1.0, 0.9, 0.0) == pytest.approx(1.35)
    # Real roots: s^2 + 4 s + 1 -> the slow root -2 + sqrt(3).
    assert flocking_rate([1.0], 1.0, 4.0, 0.0) == pytest.approx(2 - math.sqrt(3))
    assert flocking_rate([0.0, 2.0], 1.0, 1.0, 0.0) == 0.0


@pytest.mark.parametrize(
    ("premises", "combined"),
    [
        (None, None),
        ([], None),
        ([None, None], None),
        (["met", None, "met"], "met"),
        (["met", "unknown"], "unknown"),
        (["unknown", "broken", "met"], "broken"),
    ],
)
def test_premises_combine_broken_first_then_met_only_if_all(premises, combined):
    assert combine_premises(premises) == combined


def test_within_the_explicit_steps_margin_a_small_excess_is_open_not_violated():
    t = np.linspace(0.0, 1.0, 11)
    dt = 1e-3
    # The discrete loop contracts by rho = 0.9995 a step (rate 0.5), the continuous by e^-1.
    rates = LinearRates(gain=1.0, k_norm=1.0, drift=0.0, rate=1.0, rho=0.9995, why_none=None)
    S = np.zeros_like(t)
    between = np.exp(-0.75 * t)  # above e^{-t}, below 0.9995^(t / dt)
    verdict, reason, ratio = judge_envelope(t, between, S, rates, dt, 1e-15)
    assert verdict == "open" and "margin" in reason and ratio > 1
    jumped = np.where(t > 0, 2.0, 1.0) * between  # the envelope starts from z(0)
    verdict, reason, _ = judge_envelope(t, jumped, S, rates, dt, 1e-15)
    assert verdict == "violated" and "at t = 0.1 s" in reason
    verdict, reason, ratio = judge_envelope(t, np.exp(-1.5 * t), S, rates, dt, 1e-15)
    assert verdict == "holds" and reason is None and ratio < 1


# ------------------------------------------------------------------- runs


def example(name: str, **simulation):
    sc = parse_scenario(example_text(name))
    return sc.replace(simulation=simulation) if simulation else sc


@pytest.fixture(scope="module")
def paper_run():
    return khop.simulate(example("paper"))


@pytest.fixture(scope="module")
def formation_run():
    return khop.simulate(example("formation"))


def met(result):
    return ["met"] * result.system.network.n


def test_the_paper_run_holds_or_is_open_as_its_premise_says(paper_run):
    v = objective_verdict(paper_run, input_rate_premises=met(paper_run))
    assert isinstance(v, ObjectiveVerdict)
    assert v.kind == "consensus" and v.lambda2_method == "dense"
    assert v.task_lambda2 == pytest.approx(P(4))  # the task graph 3-1-4-2 is a path
    assert v.rate_predicted == pytest.approx(P(4))  # gain 1, no drift
    assert v.envelope == "holds" and 0 < v.envelope_ratio_max <= 1
    assert v.verdict == "holds" and v.reason is None
    # The summary's own premises: holds exactly when they are met, else open, never violated.
    summary = paper_run.summary().objective_verdict
    assert summary.verdict == ("holds" if summary.input_rate_premise == "met" else "open")
    broken = objective_verdict(paper_run, input_rate_premises=["met", "broken", None, "met"])
    assert broken.verdict == "open" and "premise is broken" in broken.reason
    unjudged = objective_verdict(paper_run)
    assert unjudged.verdict == "open" and "not judged" in unjudged.reason


def test_a_formation_cut_short_is_open_not_holds():
    run = khop.simulate(example("formation", T=0.5))
    v = objective_verdict(run, input_rate_premises=met(run))
    assert v.kind == "formation" and v.task_lambda2 == pytest.approx(2.585786437626904)
    assert v.verdict == "open"
    assert "too short" in v.reason and "T = 0.5 s" in v.reason
    assert v.rate_measured is None  # the estimates had barely converged


def test_the_full_formation_holds_and_decays_at_about_the_predicted_rate(formation_run):
    v = objective_verdict(formation_run, input_rate_premises=met(formation_run))
    assert v.verdict == "holds" and v.envelope == "holds"
    # lambda_2 bounds the slowest mode; the fit sees it within a few per cent.
    assert v.rate_measured == pytest.approx(v.rate_predicted, rel=0.05)


def test_on_true_states_a_consensus_path_decays_at_lambda2():
    # gain 1 on the paper's task path: the slowest mode lambda_2(P_4) dominates the fit.
    run = khop.simulate(example("paper"), centralised=True)
    v = objective_verdict(run)
    assert v.rate_predicted == pytest.approx(P(4))
    assert v.rate_measured == pytest.approx(v.rate_predicted, rel=0.1)
    assert v.verdict == "holds"  # true states: Theorem 3's premise is not needed


def test_the_drift_lowers_the_predicted_rate_by_l_f():
    run = khop.simulate(example("nonlinear-consensus"))
    v = objective_verdict(run, input_rate_premises=met(run))
    assert v.rate_predicted == pytest.approx(v.task_lambda2 - 1.0)  # l_f = a = 1
    assert v.verdict == "holds" and v.rate_measured >= v.rate_predicted


def test_a_flock_gets_its_rate_and_both_errors_but_no_envelope():
    run = khop.simulate(example("flocking"))
    v = objective_verdict(run, input_rate_premises=met(run))
    assert v.rate_predicted == pytest.approx(1.35)
    assert v.envelope is None and v.envelope_reason is None and v.envelope_ratio_max is None
    assert v.velocity_error_final < 1e-2 and v.spacing_error_final < 1e-2
    assert v.verdict == "holds"
    short = khop.simulate(example("flocking", T=0.5))
    v = objective_verdict(short, input_rate_premises=met(short))
    assert v.verdict == "open" and "velocity error" in v.reason


def test_without_measured_premises_the_envelope_is_open(formation_run):
    bare = replace_cached(
        formation_run, trajectory=dataclasses.replace(formation_run.trajectory, premises=None)
    )
    v = objective_verdict(bare, input_rate_premises=met(bare))
    assert v.envelope == "open"
    assert v.envelope_reason == "the premises were not measured on this run"
    assert v.verdict == "holds"  # the objective itself converged, premise met
    short = khop.simulate(example("formation", T=0.5))
    short = replace_cached(short, trajectory=dataclasses.replace(short.trajectory, premises=None))
    v = objective_verdict(short, input_rate_premises=met(short))
    assert v.verdict == "open" and "not measured" in v.reason


def test_a_run_that_recorded_some_agents_leaves_the_envelope_open():
    run = khop.simulate(example("formation", T=1.0).replace(output={"agents": [2], "max_bytes": 0}))
    assert run.trajectory.agents is not None
    v = objective_verdict(run, input_rate_premises=met(run))
    assert v.envelope == "open"
    assert v.envelope_reason == "the run recorded only some agents' states"


def _tampered(result, keep_after: float, scale: float = 1.0):
    """The run with the disagreement frozen at its value at ``keep_after`` (times ``scale``)."""
    tr = result.trajectory
    x = np.array(tr.x)
    c = result.system.controller.offsets
    i = int(np.searchsorted(tr.t, keep_after))
    frozen = x[i] - c - (x[i] - c).mean(axis=0)
    x[i:] = c + x[i:].mean(axis=1, keepdims=True) - c.mean(axis=0) + scale * frozen
    tr = dataclasses.replace(tr, x=x, objective_error=result.system.controller.objective_error(x))
    return dataclasses.replace(result, trajectory=tr)


def test_a_disagreement_that_stops_decaying_is_violated(formation_run):
    # Frozen at t = 1 s: the envelope from t = 0 (||v|| large early on) still holds, but
    # restarted after the estimates reached zero it predicts the tolerance well before T.
    stuck = _tampered(formation_run, 1.0)
    v = objective_verdict(stuck, input_rate_premises=met(stuck))
    assert v.envelope == "holds"
    assert v.verdict == "violated" and "reaches it by t =" in v.reason
    unknown = objective_verdict(stuck, input_rate_premises=["unknown"] * 8)
    assert unknown.verdict == "open" and "unknown" in unknown.reason
    # Blown up at t = 1 s: the envelope itself fails.
    grown = _tampered(formation_run, 1.0, scale=1e4)
    v = objective_verdict(grown, input_rate_premises=met(grown))
    assert v.envelope == "violated" and v.verdict == "violated"
    assert "exceeds the envelope" in v.reason and v.envelope_ratio_max > 1


def test_a_disconnected_task_graph_has_no_decay_rate():
    text = example_text("paper").replace(
        "task_edges = [[1, 3], [1, 4], [2, 4]]", "task_edges = [[1, 3], [2, 4]]"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the disconnected task graph's warning is the point
        run = khop.simulate(parse_scenario(text).replace(simulation={"T": 1.0}))
    v = objective_verdict(run, input_rate_premises=met(run))
    assert v.task_lambda2 == 0.0 and v.rate_predicted == 0.0
    assert v.envelope == "open" and "disconnected" in v.envelope_reason
    assert v.verdict == "open" and "no decay rate" in v.reason


def test_a_formation_under_a_drift_has_no_rate():
    text = example_text("formation").replace(
        'model = "single_integrator"', 'model = "sinusoidal"\namplitude = 0.5'
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = khop.simulate(parse_scenario(text).replace(simulation={"T": 1.0}))
    v = objective_verdict(run, input_rate_premises=met(run))
    assert v.rate_predicted is None and "drift" in v.envelope_reason
    assert v.verdict == "open"


def test_a_modelled_channel_is_open_whatever_the_objective_did():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = khop.simulate(example("formation", T=3.0).replace(communication={"noise": 1e-6}))
    v = objective_verdict(run, input_rate_premises=met(run))
    assert v.verdict == "open" and "models a channel" in v.reason
    assert v.envelope == "open"


def test_the_verdict_is_json_ready(paper_run):
    plain = objective_verdict(paper_run, input_rate_premises=met(paper_run)).to_dict()
    assert set(plain) == set(ObjectiveVerdict.__struct_fields__)
    assert all(not isinstance(v, float) or math.isfinite(v) for v in plain.values())


def test_converged_without_a_decay_rate_is_open_not_holds():
    """A drift stronger than g lambda_2 (l_f = 6 > 2.44): set-ISS is not shown, so even a run
    whose error came below the tolerance is no guarantee of Theorem 3."""
    text = example_text("nonlinear-consensus").replace("amplitude = 1.0", "amplitude = 6.0")
    result = khop.simulate(parse_scenario(text))
    v = objective_verdict(result, input_rate_premises=["met"] * 10)
    assert v.rate_predicted is not None and v.rate_predicted <= 0
    assert v.verdict == "open" and "no decay rate" in v.reason


def test_a_larger_gain_scales_the_rate_and_the_envelope():
    """gain 2.5 on the paper's path complement: r = 2.5 lambda_2, ||K|| = 2.5 in the envelope;
    the envelope holds and the measured rate is within 5% of the predicted one."""
    scenario = parse_scenario(example_text("paper")).replace(
        controller={"gain": 2.5},
        observer={"input_bound": "auto", "input_rate_bound": "auto"},
        simulation={"method": "implicit", "T": 8.0},
    )
    result = khop.simulate(scenario)
    v = objective_verdict(result, input_rate_premises=["met"] * 4)
    assert v.rate_predicted == pytest.approx(2.5 * v.task_lambda2, rel=1e-12)
    assert v.envelope == "holds" and v.envelope_ratio_max <= 1.0
    assert v.rate_measured == pytest.approx(v.rate_predicted, rel=0.05)
    assert v.verdict == "holds"


@pytest.mark.parametrize(
    ("engine", "words"),
    [({"name": "deploy", "mode": "async"}, "asynchronously"),
     ({"name": "deploy", "mode": "sync", "outcome": "degraded"}, "lost agents")],
)  # fmt: skip
def test_an_async_or_degraded_deployment_is_open_whatever_the_objective_did(
    paper_run, engine, words
):
    moved = dataclasses.replace(paper_run.trajectory, engine=engine)
    result = dataclasses.replace(paper_run, trajectory=moved)
    v = objective_verdict(result, input_rate_premises=["met"] * 4)
    assert v.verdict == "open" and words in v.reason


def test_a_factorisation_predicted_past_the_budget_is_not_started(monkeypatch):
    """SuperLU cannot be interrupted: a factorisation whose predicted time (n b^2 / BAND_RATE,
    nnz sqrt(n) / FACTOR_RATE) exceeds what is left of the budget is never started."""
    from khop.results import spectrum

    started = []
    monkeypatch.setattr(spectrum, "_lambda2_factored", lambda *a: started.append(a) or 1.0)
    thick = graph([(i, j) for i in range(3000) for j in range(i + 1, min(i + 40, 3000))], 3000)
    value, how = task_lambda2(thick, dense_limit=10, budget_seconds=1e-3)
    assert not started  # 3000 x 39^2 = 4.6e6 floats of work: 0.06 s, past 1 ms
    assert how in ("sparse", "not computed")
    task_lambda2(thick, dense_limit=10, budget_seconds=30.0)
    assert started  # with the time it is the route taken
