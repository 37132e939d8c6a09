"""The theorems' premises, measured at every step, and the verdicts that carry them.

Oracles: the paper's law at t = 0 in closed form (``u_i(0) = -|N^T_i| x_i(0)``
where every task partner is estimated from ``xhat(0) = 0``), a ramp whose
rate is known, the Lemma's ``T_u + T_x`` recomputed from its formula, and the
invariant that a bound whose premise broke never reads *holds*.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import khop
from khop.control.premises import auto_input_bound, state_box
from khop.results.contracts import PREMISE_NAMES
from khop.results.premise_verdicts import judge_premise
from khop.results.premises import PREMISES, PremiseMeasures, PremiseMonitor
from khop.scenario.spec import builtin_scenario


@pytest.fixture(scope="module")
def paper():
    return khop.simulate(builtin_scenario("paper").replace(simulation={"T": 2.0}))


def test_premise_names_agree():
    assert PREMISES == PREMISE_NAMES


# ------------------------------------------------------------------ the monitor
def _monitor(n=3, pairs_of=(0, 1, 1, 2), dim=2, dt=0.01, steps=40, box=None, weights=None):
    target = np.asarray(pairs_of)
    ptr = np.searchsorted(target, np.arange(n + 1))
    return PremiseMonitor(target, ptr, dim, dt, np.arange(0, steps + 1, 10), box=box,
                          weights=weights)  # fmt: skip


@pytest.mark.parametrize("steps", [5, 300, 1000])  # within one batch, and across batches
def test_a_ramp_has_its_slope_as_rate(steps):
    dt, n, dim = 0.01, 3, 2
    slope = np.array([[3.0, -4.0], [0.0, 0.5], [1.0, 1.0]])
    mon = _monitor(steps=steps, dt=dt)
    x = np.zeros((n, dim))
    xhat = np.zeros((4, dim))
    for k in range(steps + 1):
        u = slope * (k * dt)  # ||u_l|| grows: its largest error is at the last step
        mon.update(k, x, u, xhat, xhat)
    got = mon.finish()
    np.testing.assert_allclose(got.input_rate_sup, np.linalg.norm(slope, axis=1), rtol=1e-9)
    # ||u~_l|| = ||u_l - 0|| stacked over l's pairs; largest at the last step.
    final = slope * (steps * dt)
    blocks = np.array([1, 2, 1])
    np.testing.assert_allclose(
        got.input_error_sup, np.sqrt(blocks) * np.linalg.norm(final, axis=1), rtol=1e-12
    )
    assert got.steps == steps
    assert np.all(got.input_error_sup_step == steps)


def test_the_step_of_a_peak_and_the_box():
    dt, steps = 0.1, 20
    mon = _monitor(steps=steps, dt=dt, box=(np.array([-1.0, -1.0]), np.array([1.0, 1.0])))
    for k in range(steps + 1):
        x = np.zeros((3, 2))
        xhat = np.zeros((4, 2))
        if k == 7:
            x[2, 0] = 1.5  # agent 2 leaves the box by 0.5
            xhat[1, 1] = -3.0  # an estimate of agent 1 by 2
        u = np.zeros((3, 2))
        if k == 12:
            u[0] = [0.3, 0.4]  # a jump of 0.5 up and down: rate 5 at steps 12 and 13
        mon.update(k, x, u, xhat, np.zeros((4, 2)))
    got = mon.finish()
    np.testing.assert_allclose(got.box_excess, [0.0, 2.0, 0.5])
    assert got.box_excess_step[1] == 7 and got.box_excess_step[2] == 7
    assert got.input_rate_sup[0] == pytest.approx(5.0) and got.input_rate_sup_step[0] == 12
    assert got.input_rate_sup[1] == 0.0


def test_disturbance_bound_per_interval_and_combined():
    weights = np.array([1.0, 2.0, 0.0])
    mon = _monitor(steps=20, weights=weights)
    for k in range(21):
        xhat = np.zeros((4, 2))
        xhat[0, 0] = k  # ||x~_0|| = k: its square weighs 1
        mon.update(k, np.zeros((3, 2)), np.zeros((3, 2)), xhat, np.zeros((4, 2)))
    got = mon.finish()
    # Intervals (-inf, 0], (0, 10], (10, 20]: the largest sqrt(1 * k^2) in each.
    np.testing.assert_allclose(got.disturbance_interval, [0.0, 10.0, 20.0])
    np.testing.assert_allclose(got.disturbance_sup(), [0.0, 10.0, 20.0])
    # Two parts (ranks): one holds agents 0 and 2, the other agent 1; the run's bound on
    # ||v|| is the root of the summed squares.
    def part(idx):
        fields = {name: getattr(got, name)[idx] for name in PremiseMeasures.PER_AGENT}
        return dataclasses.replace(got, **fields)

    parts = [(np.array([0, 2]), part([0, 2])), (np.array([1]), part([1]))]
    both = PremiseMeasures.combine(parts, 3)
    np.testing.assert_allclose(both.disturbance_interval, np.sqrt(2) * got.disturbance_interval)
    for name in PremiseMeasures.PER_AGENT:
        np.testing.assert_array_equal(getattr(both, name), getattr(got, name))


@pytest.mark.parametrize(
    ("measured", "bound", "allowance", "expected"),
    [
        (1.0, 1.0, 0.0, "met"),
        (1.0 + 1e-12, 1.0, 0.0, "met"),  # round-off
        (1.0 + 1e-6, 1.0, 0.0, "broken"),
        (1.5, 1.0, 0.6, "unknown"),
        (1.7, 1.0, 0.6, "broken"),
        (None, 1.0, 0.0, "unknown"),
        (float("nan"), 1.0, 0.0, "unknown"),
        (3.0, float("nan"), 0.0, None),
    ],
)
def test_judge_premise(measured, bound, allowance, expected):
    assert judge_premise(measured, bound, allowance=allowance) == expected


# ------------------------------------------------------- the paper's scenario
def test_paper_input_error_at_t0_in_closed_form(paper):
    """Every task partner is estimated and xhat(0) = uhat(0) = 0, so u_i(0) = -|N^T_i| x_i(0)
    and ||u~_l(0)|| = sqrt(|K_l|) |N^T_l| ||x_l(0)||."""
    system = paper.system
    x0 = system.x0
    degree = np.zeros(4)
    for a, b in [(1, 3), (1, 4), (2, 4)]:
        degree[a - 1] += 1
        degree[b - 1] += 1
    sizes = system.structure.block_sizes()
    expected = np.sqrt(sizes) * degree * np.linalg.norm(x0, axis=1)
    rows = paper.summary().agents
    np.testing.assert_allclose([a.input_error_initial for a in rows], expected, rtol=1e-12)
    # The supremum over every step is at least the value at t = 0 ...
    assert all(a.input_error_sup >= e * (1 - 1e-12) for a, e in zip(rows, expected, strict=True))
    # ... and for agent 1 it is reached there: the premise flips at exactly that value.
    first = rows[0]
    assert first.input_error_sup_at == 0.0
    assert first.input_error_sup == pytest.approx(expected[0], rel=1e-12)


@pytest.mark.parametrize(("factor", "expected"), [(1 + 1e-6, "met"), (1 - 1e-6, "broken")])
def test_theorem1_premise_flips_at_the_threshold(paper, factor, expected):
    """Agent 1's sup ||u~_1|| is its value at t = 0, 2 sqrt(2) ||x_1(0)||: a bound just
    above it is met, just below broken."""
    x0 = paper.system.x0
    threshold = 2 * math.sqrt(2) * float(np.linalg.norm(x0[0]))
    # The other agents keep the default bound: the gains that feed u_1 stay as they were.
    scenario = builtin_scenario("paper").replace(
        simulation={"T": 2.0}, observer={"input_bound": {"1": threshold * factor}}
    )
    row = khop.simulate(scenario).summary().agents[0]
    assert row.input_bound == pytest.approx(threshold * factor, rel=1e-15)
    assert row.theorem1_premise == expected


def test_no_bound_whose_premise_broke_reads_holds(paper):
    rows = paper.summary().agents
    assert any(a.theorem1_premise == "broken" for a in rows)
    for a in rows:
        if a.theorem1_premise == "broken" and a.state_bound == "Tx":
            assert a.state_verdict != "holds"
            assert "not a guarantee" in a.state_verdict_reason
            assert f"sup‖ũ_{a.label}‖" in a.state_verdict_reason
        if a.theorem2_premise == "broken":
            assert a.input_verdict != "holds"
            assert f"sup‖u̇_{a.label}‖" in a.input_verdict_reason


def test_txu_bound_is_the_lemmas_formula():
    """Theorem 2's premise met (input_rate_bound above what is measured), Theorem 1's broken:
    the state is judged against t_s + lmax lmax(G) / (theta lmin lmin(G)) ||x~_l(t_s)||,
    t_s the first sample at or after T_u,l once u~_l is zero (the Lemma's u~ = 0)."""
    scenario = builtin_scenario("paper").replace(
        observer={"input_rate_bound": 400.0}, simulation={"method": "implicit", "T": 15.0}
    )
    result = khop.simulate(scenario)
    rows = result.summary().agents
    d = result.system.design
    g = np.linalg.eigvalsh(d.G)
    t, ex = result.trajectory.t, result.state_errors()
    for i, a in enumerate(rows):
        assert a.theorem1_premise == "broken" and a.theorem2_premise == "met"
        assert a.state_bound == "Txu"
        # From the first sample at or after T_u,l and the time u~_l is zero for good.
        s = int(np.searchsorted(t, max(a.Tu_bound, a.input_zero_at)))
        expected = t[s] + d.eig_max[i] * g[-1] / (d.theta[i] * d.eig_min[i] * g[0]) * ex[s, i]
        assert a.Txu_bound == pytest.approx(expected, rel=1e-12)
        assert a.state_verdict == ("holds" if a.state_converged_at <= a.Txu_bound else "violated")


# ------------------------------------------------------------- the auto bounds
def test_auto_input_bound_formula(paper):
    system = paper.system
    init = system.initial_state()
    u0 = system.loop.input(init.x, init.xhat)
    got = auto_input_bound(system.structure, u0, init.uhat, floor=0.0)
    st = system.structure
    for ell in range(4):
        block = st.block(ell)
        err = np.linalg.norm(u0[st.target[block]] - init.uhat[block])
        assert got[ell] == pytest.approx(math.sqrt(st.eig_max[ell] / st.eig_min[ell]) * err)


def test_auto_bounds_are_met_under_the_implicit_method():
    scenario = builtin_scenario("paper").replace(
        observer={"input_bound": "auto", "input_rate_bound": "auto"},
        simulation={"method": "implicit"},
    )
    result = khop.simulate(scenario)
    summary = result.summary()
    for a in summary.agents:
        assert a.input_bound >= a.input_error_initial  # d_utilde >= ||u~_l(0)||
        assert a.theorem1_premise == "met" and a.theorem2_premise == "met", a.label
        assert a.box_premise == "met"
        assert a.state_verdict == "holds" and a.input_verdict == "holds"
    assert summary.premises.theorem1.broken == 0 and summary.premises.theorem2.broken == 0
    report = khop.design_report(result.system)
    assert report.input_bound_auto and report.input_rate_bound_auto


def test_the_box_holds_x0_and_the_estimates():
    x0 = np.array([[0.0, 1.0], [2.0, -1.0]])
    xhat0 = np.zeros((1, 2))
    lo, hi = state_box(x0, xhat0)
    np.testing.assert_array_equal(lo, [0.0, -1.0])
    np.testing.assert_array_equal(hi, [2.0, 1.0])
    offsets = np.array([[0.0, 0.0], [3.0, 0.0]])
    lo, hi = state_box(x0, xhat0, offsets)
    # z = x - c = [[0, 1], [-1, -1]]; z + c spans [-1, 3] x [-1, 1].
    np.testing.assert_array_equal(lo, [-1.0, -1.0])
    np.testing.assert_array_equal(hi, [3.0, 1.0])


@pytest.mark.parametrize("kernel", ["numba", "python"])
def test_the_one_pass_kernel_agrees_with_the_batches(kernel, monkeypatch):
    """premise_pass (compiled, or as plain Python) measures what the numpy batches do."""
    from khop.results import premise_kernel as module
    from khop.results import premises

    if kernel == "numba":
        pytest.importorskip("numba")
    else:  # the same function uncompiled: the tests see its lines run
        monkeypatch.setattr(premises, "compiled_pass", lambda: module.premise_pass)
    rng = np.random.default_rng(3)
    n, dim, steps = 5, 2, 300
    target = np.array([0, 0, 1, 2, 2, 2, 4])
    ptr = np.searchsorted(target, np.arange(n + 1))
    box = (np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    args = (target, ptr, dim, 0.01, np.arange(0, steps + 1, 7))
    both = [
        PremiseMonitor(*args, box=box, weights=np.arange(n, dtype=float), kernel=k)
        for k in ("numpy", "numba")
    ]
    for k in range(steps + 1):
        x, u = rng.normal(size=(n, dim)), rng.normal(size=(n, dim))
        xhat, uhat = rng.normal(size=(7, dim)), rng.normal(size=(7, dim))
        for mon in both:
            mon.update(k, x, u, xhat, uhat)
    a, b = (mon.finish() for mon in both)
    for name in PremiseMeasures.PER_AGENT:
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-13, err_msg=name)
    np.testing.assert_allclose(a.disturbance_interval, b.disturbance_interval, rtol=1e-13)
    assert a.steps == b.steps == steps


def test_txu_needs_the_input_error_at_zero_which_euler_never_reaches():
    """Under Euler u~_l chatters on its floor: the Lemma's u~_l = 0 after T_u,l never holds on
    the run, so a state whose Theorem 1 premise broke is open, never a plain holds."""
    scenario = builtin_scenario("paper").replace(
        observer={"input_bound": "auto", "input_rate_bound": "auto"}, simulation={"T": 3.0}
    )
    rows = khop.simulate(scenario).summary().agents
    combined = [a for a in rows if a.state_bound == "Txu"]
    assert combined, "auto bounds under Euler: the input floor breaks Theorem 1's premise"
    for a in combined:
        assert a.input_zero_at is None and a.Txu_bound is None
        assert a.state_verdict == "open"
        assert "needs u~_l = 0" in a.state_verdict_reason


def test_a_running_supremum_is_unbounded_from_the_first_unmeasured_interval_on():
    from khop.results.premises import running_sup

    got = running_sup(np.array([1.0, 3.0, 2.0, np.nan, 0.5, 9.0]))
    np.testing.assert_array_equal(got[:3], [1.0, 3.0, 3.0])
    assert np.isnan(got[3:]).all()  # not 3.0, 3.0, 9.0: a gap bounds nothing after it
