"""Verdicts a researcher can believe: holds, violated or open, with the reason, everywhere."""

from __future__ import annotations

import json
import math

import pytest

import khop
from khop.cli.main import main
from khop.results.metrics import euler_floor, time_verdict

NAN, INF = math.nan, math.inf


@pytest.mark.parametrize(
    ("measured", "bound", "T", "verdict"),
    [
        (0.3, 236.0, 15.0, "holds"),
        (236.0, 236.0, 300.0, "holds"),  # at the bound: T_x is an upper bound, <= holds
        (240.0, 236.0, 300.0, "violated"),
        (NAN, 10.0, 15.0, "violated"),  # the run lasted past the bound without converging
        (NAN, 15.0, 15.0, "violated"),
        (NAN, 166.6, 15.0, "open"),  # T cannot break a 166 s bound
        (NAN, NAN, 15.0, None),  # nobody estimates this agent
        (NAN, INF, 15.0, None),  # the theorem gives no finite time
    ],
)
def test_time_verdict_literal_cases(measured, bound, T, verdict):
    got, reason = time_verdict(measured, bound, T)
    assert got == verdict
    assert (reason is None) == (verdict in ("holds", None) and not math.isinf(bound))


def test_open_verdict_names_the_euler_floor_when_it_explains_it():
    floor = euler_floor(10.0, 1e-3, 2, 2)
    assert floor == pytest.approx(10.0 * 1e-3 * 2.0)
    verdict, reason = time_verdict(NAN, 166.6, 15.0, floor=floor, tolerance=1e-2, gain="π")
    assert verdict == "open" and reason.startswith("Euler floor ≈ π·dt")
    verdict, reason = time_verdict(NAN, 166.6, 15.0, floor=1e-3, tolerance=1e-2, gain="π")
    assert verdict == "open" and "before the bound" in reason


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """`make demo`: the paper's scenario, written as the CLI writes it."""
    out = tmp_path_factory.mktemp("demo") / "paper-consensus"
    assert main(["run", "--out", str(out), "--quiet"]) == 0
    return out


def test_demo_says_no_fails_for_a_bound_T_cannot_reach(demo):
    summary = json.loads((demo / "summary.json").read_text())
    T = summary["T"]
    for agent in summary["agents"]:
        for side, bound in (("state", "Tx_bound"), ("input", "Tu_bound")):
            verdict = agent[f"{side}_verdict"]
            if agent[bound] is not None and agent[bound] > T:
                assert verdict in ("holds", "open"), (agent["label"], side, verdict)
            if verdict == "open":
                assert agent[f"{side}_verdict_reason"], (agent["label"], side)
    # No true/false verdicts: the old "within_bound: false" said "fails" for open bounds.
    assert not any(key.endswith("within_bound") for a in summary["agents"] for key in a)
    text = (demo / "report.html").read_text()
    assert "fails" not in text and "Euler floor" in text


def test_compare_verdicts_have_reasons():
    sc = khop.builtin_scenario("paper").replace(simulation={"T": 1.0})
    data = khop.compare(sc).to_dict()
    for name in ("khop", "predecessor"):
        for agent in data["schemes"][name]["agents"]:
            for side in ("state", "input"):
                assert agent[f"{side}_verdict"] in ("holds", "violated", "open", None)
                if agent[f"{side}_verdict"] in ("open", "violated"):
                    assert agent[f"{side}_verdict_reason"]


def test_euler_floor_keeps_a_bound_open_however_long_the_run():
    """Lengthening the paper's Euler run past T_u does not turn its floor into "violated"."""
    verdict, reason = time_verdict(NAN, 166.6, 240.0, floor=0.02, tolerance=1e-2, gain="π")
    assert verdict == "open" and reason.startswith("Euler floor")
    # Below the floor's reach, not converging past the bound is a violation.
    assert time_verdict(NAN, 166.6, 240.0, floor=1e-3, tolerance=1e-2)[0] == "violated"


def test_a_time_within_one_recording_interval_of_the_bound_holds():
    assert time_verdict(10.05, 10.0, 15.0, resolution=0.1)[0] == "holds"
    assert time_verdict(10.2, 10.0, 15.0, resolution=0.1)[0] == "violated"


def test_a_subnormal_tolerance_is_refused_by_the_parser():
    with pytest.raises(khop.KhopInputError, match=r"\[simulation\] tolerance = 1e-320"):
        khop.builtin_scenario("paper").replace(simulation={"tolerance": 1e-320})
