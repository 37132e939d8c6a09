"""The report of a large run: the most telling agents, every verdict counted, the rest in a file."""

from __future__ import annotations

import random
import re
import warnings
from types import SimpleNamespace

import pytest

import khop
from khop.plotting.selection import telling_agents
from khop.report.guarantees import REASON_LINES, REPORT_ROWS, verdict_row
from khop.report.run import run_report
from khop.results import files

MANY = f"""
name = "many"
[network]
generator = {{ type = "random_geometric", n = {4 * REPORT_ROWS}, mean_degree = 8, seed = 3 }}
k = 2
[controller]
task = {{ type = "hops", hops = [2], per_agent = 1, seed = 1 }}
[simulation]
T = 0.01
dt = 1e-3
method = "euler"
"""


class Agent(SimpleNamespace):
    """A summary row as the report reads it: by attribute and, as the dict view, by key."""

    def __getitem__(self, key):
        return getattr(self, key)


def _agent(i: int, state: str | None, inp: str | None, **times) -> Agent:
    return Agent(
        label=i,
        estimators=1,
        state_verdict=state,
        input_verdict=inp,
        state_verdict_reason=None if state in (None, "holds") else f"state of {i}: {state}",
        input_verdict_reason=None if inp in (None, "holds") else f"input of {i}: {inp}",
        state_converged_at=times.get("s"),
        input_converged_at=times.get("u"),
    )


def _old_verdict_row(title, observed, side):
    """The summary row as every report gave it before large runs were bounded."""
    counts = {
        v: sum(a[f"{side}_verdict"] == v for a in observed) for v in ("holds", "violated", "open")
    }
    shown = ", ".join(f"{n} {v}" for v, n in counts.items() if n) or "none"
    worst = "violated" if counts["violated"] else ("open" if counts["open"] else "holds")
    reasons = sorted(
        {a[f"{side}_verdict_reason"] for a in observed if a[f"{side}_verdict"] == worst} - {None}
    )
    from khop.report.html import escape, verdict_tag

    why = "".join(f"<br><small>{escape(r)}</small>" for r in reasons)
    return [title, f"{shown} (of {len(observed)})", verdict_tag(worst if observed else None) + why]


def _fakes(n: int, seed: int = 0) -> list[Agent]:
    rng = random.Random(seed)
    verdicts = ["holds", "violated", "open", None]
    return [
        _agent(
            i,
            rng.choice(verdicts),
            rng.choice(verdicts),
            s=rng.choice([None, 0.5, rng.random()]),
            u=rng.choice([None, 0.5, rng.random()]),
        )
        for i in range(n)
    ]


@pytest.mark.parametrize("n", [0, 1, 7, 200])
def test_a_row_of_every_reason_is_as_before(n):
    agents = _fakes(n)
    for side in ("state", "input"):
        assert verdict_row("t", agents, side) == _old_verdict_row("t", agents, side)


def test_a_large_run_counts_every_verdict_and_gives_a_bounded_number_of_reasons():
    agents = _fakes(5000, seed=1)
    listed = agents[:REPORT_ROWS]
    for side in ("state", "input"):
        title, counts, why = verdict_row("t", agents, side, listed=listed, home="agents.csv")
        # The counts are over every agent, as before.
        assert counts == _old_verdict_row("t", agents, side)[1]
        reasons = re.findall(r"<small>(.*?)</small>", why)
        given, more = reasons[:-1], reasons[-1]
        assert 0 < len(given) <= REASON_LINES
        # The listed agents' reasons, of the worst verdict: violated here.
        assert all(r.endswith(": violated") and int(r.split()[2][:-1]) < REPORT_ROWS for r in given)
        everyone = {getattr(a, f"{side}_verdict_reason") for a in agents}
        violated = sum(1 for r in everyone if r and r.endswith("violated"))
        assert more == (
            f"and {violated - len(given):,} more reasons: agents.csv lists every agent&#x27;s"
        )


def _old_telling_agents(agents, limit):
    rank = {"violated": 0, "open": 1, "holds": 2, None: 3}
    if len(agents) <= limit:
        return list(range(len(agents)))

    def key(i):
        a = agents[i]
        verdict = min(rank[a.state_verdict], rank[a.input_verdict])
        times = [a.state_converged_at, a.input_converged_at]
        latest = max((t if t is not None else float("inf")) for t in times)
        return (verdict, -latest, i)

    live = [i for i, a in enumerate(agents) if a.estimators]
    return sorted(sorted(live, key=key)[:limit])


@pytest.mark.parametrize("n, limit", [(10, 30), (31, 30), (3000, 30), (3000, 1)])
def test_the_telling_agents_are_as_a_full_sort_picks_them(n, limit):
    agents = _fakes(n, seed=n)
    for a in agents[::7]:
        a.estimators = 0  # nobody estimates these: never telling
    summary = SimpleNamespace(agents=agents)
    assert telling_agents(summary, limit) == _old_telling_agents(agents, limit)


@pytest.fixture(scope="module")
def many_run():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", khop.KhopWarning)  # a disconnected graph, maybe
        return khop.simulate(khop.parse_scenario(MANY))


def _section(html: str, start: str, end: str) -> str:
    return html[html.index(start) : html.index(end)]


def test_the_report_of_many_agents_lists_the_bound_and_counts_them_all(many_run, monkeypatch):
    summary = many_run.summary()
    agents = summary.agents
    observed = [a for a in agents if a.estimators]
    assert len(observed) > REPORT_ROWS
    html = run_report(many_run, figures={}, summary=summary)
    for start, end in (
        ("<h2>Design and guarantees</h2>", "<h2>The theorems"),
        ("<h2>The theorems", "<h2>Figures</h2>"),
    ):
        table = _section(html, start, end)
        assert table.count("<tr>") - 1 == REPORT_ROWS  # the header's row, then the listed
        assert f"{REPORT_ROWS} of {len(observed)} targets ({len(agents)} agents)" in table
        assert "summary.json lists all" in table
    facts = _section(html, "<h2>Summary</h2>", "<h2>Design and guarantees</h2>")
    for side in ("state", "input"):
        row = re.search(rf"{side} observers against.*?</tr>", facts).group()
        counts = {v: sum(getattr(a, f"{side}_verdict") == v for a in observed)
                  for v in ("holds", "violated", "open")}  # fmt: skip
        words = ", ".join(f"{n} {v}" for v, n in counts.items() if n)
        assert f"{words} (of {len(observed)})" in row
        reasons = re.findall(r"<small>(.*?)</small>", row)
        assert len([r for r in reasons if not r.startswith("and ")]) <= REASON_LINES
        # Every agent's reason is its own: unbounded, the row would give them all.
        every = re.findall(r"<small>", _old_verdict_row("x", observed, side)[2])
        assert len(every) > REASON_LINES
        assert f"and {len(every) - REASON_LINES:,} more reasons" in row


def test_the_report_names_agents_csv_when_the_rows_go_there(many_run, monkeypatch):
    monkeypatch.setattr(files, "SUMMARY_MAX_BYTES", 1000)
    html = run_report(many_run, figures={})
    assert "agents.csv beside summary.json lists all" in html


def test_a_report_of_few_agents_lists_every_reason():
    run = khop.simulate(khop.builtin_scenario("paper").replace(simulation={"T": 0.3}))
    summary = run.summary()
    html = run_report(run, figures={}, summary=summary)
    observed = [a for a in summary.agents if a.estimators]
    for side in ("state", "input"):
        want = _old_verdict_row("x", observed, side)
        assert want[1] in html and want[2] in html
    assert "lists all" not in html


def test_listed_agents_without_the_worst_verdict_fall_back_to_the_first_reasons():
    agents = [_agent(i, "violated", "holds") for i in range(50)]
    listed = [_agent(100, "holds", "holds")]  # listed, but with nothing violated
    _, counts, why = verdict_row("t", agents, "state", listed=listed, home="agents.csv")
    assert counts == "50 violated (of 50)"
    reasons = re.findall(r"<small>(.*?)</small>", why)
    first = sorted(f"state of {i}: violated" for i in range(50))[:REASON_LINES]
    assert reasons[:-1] == first
    assert (
        reasons[-1] == f"and {50 - REASON_LINES} more reasons: agents.csv lists every agent&#x27;s"
    )
