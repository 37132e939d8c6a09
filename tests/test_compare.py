"""khop compare: the k-hop observer beside its predecessor and the centralised reference.

The paper's Remark gives the predecessor's spectrum for agent 2 of the path
(0.17, 3.96) against the k-hop observer's M_2 = [1]; the communication counts
are checked against a hand count on the path and against a literal, set-based
transcription of the accounting rule on random graphs.
"""

from __future__ import annotations

import json

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import khop
from khop.cli.main import main
from khop.control.agent import communication_load
from khop.errors import KhopInputError
from khop.network.graph import Network, pair_structure
from khop.studies.compare import Comparison, compare

PATH = Network.from_edges([[1, 2], [2, 3], [3, 4]])


@pytest.fixture(scope="module")
def paper_short():
    return compare(khop.builtin_scenario("paper").replace(simulation={"T": 2.0}))


@pytest.fixture(scope="module")
def paper_dict(paper_short):
    return paper_short.to_dict()


# ----------------------------------------------------------------- must show
def test_must_show_spectra_of_agent_2(paper_dict):
    pre = paper_dict["schemes"]["predecessor"]["agents"][1]
    kc = paper_dict["schemes"]["khop"]["agents"][1]
    assert pre["label"] == 2 and kc["label"] == 2
    assert round(pre["M_eigmin"], 3) == 0.173
    assert round(pre["M_eigmax"], 3) == 3.956
    assert kc["M_eigmin"] == pytest.approx(1.0, abs=1e-12)
    assert kc["M_eigmax"] == pytest.approx(1.0, abs=1e-12)


def test_must_show_khop_stores_and_sends_less(paper_dict):
    s = paper_dict["schemes"]
    assert s["khop"]["estimates_total"] < s["predecessor"]["estimates_total"]
    assert s["khop"]["floats_per_step_total"] < s["predecessor"]["floats_per_step_total"]
    # Hand counts (N = 2): k-hop pairs (1,3) (1,4) (2,4) (3,1) (4,1) (4,2); the
    # predecessor's balls of radius 3 cover the whole path: 4 x 4 pairs.
    assert s["khop"]["estimates_total"] == 6
    assert s["predecessor"]["estimates_total"] == 16
    assert s["centralised"]["estimates_total"] == 0
    assert s["khop"]["floats_per_step_total"] == 56
    # Every link carries own x, u (4) + x^, u^ of all 4 targets (16): 6 links x 20.
    assert s["predecessor"]["floats_per_step_total"] == 120
    # Centralised: each of the 6 directed task links carries one state (2 floats).
    assert s["centralised"]["floats_per_step_total"] == 12


def test_khop_links_by_hand(paper_dict):
    """Per link on the path 1-2-3-4 with N = 2 (own + relayed + estimates)."""
    expected = {
        (1, 2): (4, 0, 4),  # estimate of 4, which 2 also estimates
        (2, 1): (4, 4, 4),  # relays x_3 (1 estimates 3); estimate of 4
        (2, 3): (4, 4, 0),  # relays x_1 (3 estimates 1)
        (3, 2): (4, 4, 0),  # relays x_4 (2 estimates 4)
        (3, 4): (4, 4, 4),  # relays x_2 (4 estimates 2); estimate of 1
        (4, 3): (4, 0, 4),  # estimate of 1
    }
    got = {}
    for a in paper_dict["schemes"]["khop"]["agents"]:
        for s in a["sends"]:
            got[(a["label"], s["to"])] = (s["own"], s["relayed"], s["estimates"])
            assert s["floats"] == s["own"] + s["relayed"] + s["estimates"]
    assert got == expected
    per_agent = {a["label"]: a["floats_per_step"] for a in paper_dict["schemes"]["khop"]["agents"]}
    assert per_agent == {1: 8, 2: 20, 3: 20, 4: 8}


def test_must_show_final_configuration_gap(paper_short, paper_dict):
    gap = paper_dict["final_configuration_gap"]
    assert gap["reference"] == "centralised"
    xk = paper_short.khop.trajectory.x[-1]
    xc = paper_short.centralised.trajectory.x[-1]
    np.testing.assert_allclose(
        gap["khop"]["max_agent_distance"], np.linalg.norm(xk - xc, axis=1).max()
    )
    shift = np.linalg.norm(xk.mean(axis=0) - xc.mean(axis=0))
    assert gap["khop"]["agreement_shift"] == pytest.approx(shift)
    # The centralised consensus keeps the mean of x0 (L_T is symmetric, so the
    # inputs sum to zero) to round-off; the observer-fed run does not, since its
    # inputs sum to minus the served estimation errors (see test_closed_loop).
    x0_mean = paper_short.khop.system.x0.mean(axis=0)
    np.testing.assert_allclose(xc.mean(axis=0), x0_mean, atol=1e-9)
    assert gap["khop"]["agreement_shift"] > 1e3 * 1e-9


def test_same_initial_conditions_and_schema(paper_short, paper_dict):
    x0 = paper_short.khop.system.x0
    for result in paper_short.results.values():
        np.testing.assert_array_equal(result.trajectory.x[0], x0)
    assert paper_short.khop.system.structure.scheme == "khop"
    assert paper_short.predecessor.system.structure.scheme == "predecessor"
    assert paper_short.centralised.centralised
    assert set(paper_dict["schemes"]) == {"khop", "predecessor", "centralised"}
    for scheme in paper_dict["schemes"].values():
        for key in ("estimates_total", "floats_per_step_total", "agents", "objective_error_final"):
            assert key in scheme
        for a in scheme["agents"]:
            for key in ("label", "M_eigmin", "M_eigmax", "Tx_bound", "state_converged_at"):
                assert key in a
    for a in paper_dict["schemes"]["predecessor"]["agents"]:
        for key in ("omega", "omega_min", "theta", "theta_min", "pi", "pi_min", "sends"):
            assert key in a
        # Each scheme has its own design: gains follow the predecessor's M_l.
        assert a["omega"] == pytest.approx(1.05 / a["M_eigmin"])
    # Serialisable and NaN-free: json.dumps writes NaN (not JSON) unless told not to.
    json.dumps(paper_dict.to_dict(), allow_nan=False)


def test_plot_returns_the_figures(paper_short):
    figs = paper_short.plot()
    assert set(figs) == {"objective", "spectra", "communication", "convergence"}
    # Objective error: one line per run (plus the tolerance line), log axis.
    ax = figs["objective"].axes[0]
    assert ax.get_yscale() == "log"
    assert {line.get_label() for line in ax.get_lines()} >= {"khop", "predecessor", "centralised"}


def test_save_writes_json_figures_report(paper_short, tmp_path):
    written = paper_short.save(tmp_path / "cmp")
    out = tmp_path / "cmp"
    assert {p.name for p in out.iterdir()} == {"compare.json", "figures", "report.html"}
    assert {p.name for p in (out / "figures").iterdir()} == {
        "objective.png",
        "spectra.png",
        "communication.png",
        "convergence.png",
    }
    assert json.loads((out / "compare.json").read_text()) == json.loads(
        json.dumps(paper_short.to_dict().to_dict())
    )
    assert written["report"] == out / "report.html"
    assert not list(out.rglob("*.part"))


# ----------------------------------------------------------------- accounting
def _literal_load(structure, dim):
    """The rule, written with sets: what i sends to each neighbour j, in floats."""
    net = structure.network
    n = net.n
    nbrs = {i: set(net.neighbors(i).tolist()) for i in range(n)}
    est = {i: set(structure.targets_of(i).tolist()) for i in range(n)}
    out = {}
    for i in range(n):
        for j in nbrs[i]:
            relayed = (
                {m for m in nbrs[i] - {j} if m in est[j]} if structure.scheme == "khop" else set()
            )
            shared = est[i] & est[j]
            out[(i, j)] = 2 * dim * (1 + len(relayed) + len(shared))
    return out


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(3, 9),
    p=st.floats(0.2, 0.9),
    seed=st.integers(0, 10_000),
    k=st.integers(2, 4),
    scheme=st.sampled_from(["khop", "predecessor"]),
)
def test_load_matches_the_literal_rule(n, p, seed, k, scheme):
    g = nx.gnp_random_graph(n, p, seed=seed)
    if not nx.is_connected(g):
        g = nx.path_graph(n)
    structure = pair_structure(Network.from_networkx(g), k, scheme)
    load = communication_load(structure, dim=3)
    got = {
        (int(i), int(j)): int(f)
        for i, j, f in zip(load.sender, load.receiver, load.floats, strict=True)
    }
    assert got == _literal_load(structure, 3)
    # Shared estimates are exactly the neighbour couplings (off-diagonals) of M.
    M = structure.M.toarray()
    assert load.shared_estimates.sum() == np.count_nonzero(M - np.diag(np.diag(M)))
    if scheme == "khop":
        # Every relay is one of the h = |N_j ∩ N_m| pins of Assumption 3.
        assert load.relayed.sum() == structure.pin.sum()
    else:
        assert load.relayed.sum() == 0
    assert load.estimates_total == structure.n_pairs


def test_khop_never_sends_more_than_predecessor_on_a_ring():
    ring = Network.from_networkx(nx.cycle_graph(12))
    for k in (2, 3, 4):
        kc = communication_load(pair_structure(ring, k, "khop"), 2)
        pre = communication_load(pair_structure(ring, k, "predecessor"), 2)
        assert kc.estimates_total < pre.estimates_total
        assert kc.floats_total < pre.floats_total


# ----------------------------------------------------------------- errors, CLI
def test_refused_run_names_the_scheme():
    """dt = 5e-3 is stable for the k-hop gains but above the predecessor's Euler bound."""
    sc = khop.builtin_scenario("paper").replace(simulation={"T": 0.05, "dt": 5e-3})
    khop.simulate(sc)  # the k-hop run alone is fine
    with pytest.raises(KhopInputError, match="predecessor"):
        compare(sc, method="euler")
    compare(sc)  # the implicit method has no observer step bound


def _short_file(tmp_path, T="0.5"):
    path = tmp_path / "short.toml"
    path.write_text(khop.scenario.spec.example_text("paper").replace("T = 15.0", f"T = {T}"))
    return path


def test_cli_compare_json(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", str(_short_file(tmp_path)), "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["schemes"]) == {"khop", "predecessor", "centralised"}
    assert report["T"] == 0.5
    assert (out / "compare.json").is_file() and (out / "report.html").is_file()


def test_cli_compare_table_and_default_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["compare", str(_short_file(tmp_path))]) == 0
    printed = capsys.readouterr().out
    assert "predecessor" in printed and "agreement point shifted by" in printed
    assert (tmp_path / "results" / "paper-consensus" / "compare" / "compare.json").is_file()


def test_cli_compare_bad_step_exits_2(tmp_path, capsys):
    path = tmp_path / "fast.toml"
    text = khop.scenario.spec.example_text("paper").replace("T = 15.0", "T = 0.05")
    path.write_text(text.replace("dt = 1e-3", "dt = 5e-3"))
    out = tmp_path / "cmp"
    assert main(["compare", str(path), "--out", str(out), "--quiet", "--method", "euler"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("khop: error: ") and "predecessor" in err[0]
    assert not (out / "compare.json").exists()


def test_comparison_is_frozen(paper_short):
    with pytest.raises(AttributeError):
        paper_short.khop = None  # type: ignore[misc]
    assert isinstance(paper_short, Comparison)


def test_same_gains_runs_the_predecessor_with_the_khop_design():
    """The paper's Remark compares the schemes at fixed gains: there the predecessor's
    smaller lmin and larger lmax leave its time bounds inapplicable."""
    sc = khop.builtin_scenario("paper").replace(simulation={"T": 2.0})
    with pytest.warns(khop.KhopWarning, match="below its bound"):
        cmp = compare(sc, same_gains=True)
    d = cmp.to_dict()
    assert d["gains"].startswith("the k-hop design's")
    kh, pre = cmp.khop.system.design, cmp.predecessor.system.design
    np.testing.assert_allclose(pre.theta, kh.theta)
    np.testing.assert_allclose(pre.pi, kh.pi)
    assert all(a["Tx_bound"] is None for a in d["schemes"]["predecessor"]["agents"])
    assert all(a["Tx_bound"] is not None for a in d["schemes"]["khop"]["agents"])


def test_compare_flocking_converges_for_both_schemes_under_the_default_method():
    """Under Euler the predecessor's larger gains chattered above the tolerance; the
    implicit default judges the schemes, not the discretisation, and shows the price."""
    sc = khop.builtin_scenario("flocking").replace(simulation={"T": 2.0, "method": "euler"})
    comparison = compare(sc)  # method="implicit" by default, whatever the scenario says
    data = comparison.to_dict()
    assert data["method"] == "implicit"
    khop_s, pre = data["schemes"]["khop"], data["schemes"]["predecessor"]
    for s in (khop_s, pre):
        assert s["state_converged_max"] is not None and s["input_converged_max"] is not None
    # Faster, but with larger gains, more estimates and more floats.
    assert pre["state_converged_max"] < khop_s["state_converged_max"]
    assert all(pre["gain_max"][g] > khop_s["gain_max"][g] for g in ("omega", "theta", "pi"))
    assert pre["estimates_total"] > khop_s["estimates_total"]
    assert pre["floats_per_step_total"] > khop_s["floats_per_step_total"]
    from khop.report.run import compare_report

    html = compare_report(comparison, figures={})
    assert "max &omega; / &theta; / &pi;" in html and "slowest input observer" in html


def test_compare_takes_a_built_system_and_reuses_it(monkeypatch):
    import khop.studies.compare as module

    sc = khop.builtin_scenario("paper").replace(simulation={"T": 0.3})
    system = khop.build_system(sc)
    built = []
    real = module.build_system
    monkeypatch.setattr(module, "build_system", lambda s, **kw: built.append(kw) or real(s, **kw))
    from_system = compare(system)
    assert built == [{"scheme": "predecessor"}]  # the khop system was reused, not rebuilt
    from_scenario = compare(sc)
    a, b = from_system.to_dict(), from_scenario.to_dict()
    for name in ("khop", "predecessor"):
        assert a["schemes"][name]["estimates_total"] == b["schemes"][name]["estimates_total"]
    assert np.array_equal(from_system.khop.to_xarray().xhat, from_scenario.khop.to_xarray().xhat)
    with pytest.raises(TypeError):
        compare(sc, None)  # progress is a keyword
