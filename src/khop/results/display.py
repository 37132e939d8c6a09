"""A run's repr: its structure, how far it got, its final errors and its verdicts.

:meth:`SimulationResult.__repr__ <khop.results.result.SimulationResult.__repr__>`
and ``_repr_html_`` delegate here, rendered by :mod:`khop.scenario.display`.
A repr must cost nothing a user would notice, at any size: the facts are
the trajectory's last sample (one row per measure, read from the file for a
streamed run) and the summary's verdict counts, which are shown when the
summary is cached, or computed here only for a run small enough
(:data:`SUMMARY_IN_REPR_AGENTS`, :data:`SUMMARY_IN_REPR_VALUES`) that its
summary costs milliseconds; a larger run's repr says how to ask for them.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from khop.control.display import structure_facts
from khop.scenario.display import fmt, html_table, steps_text, text_block

__all__ = [
    "SUMMARY_IN_REPR_AGENTS",
    "SUMMARY_IN_REPR_VALUES",
    "result_facts",
    "result_html",
    "result_repr",
]

#: A repr computes the summary (for its verdicts) only of a run of at most this many
#: agents: up to 2,000 the summary solves the task graph's spectrum densely, and a
#: ring of 2,000 took 17 s on a busy two-core machine; 200 agents and 1,001 samples
#: took 0.23 s there, the paper's run 30 ms.
SUMMARY_IN_REPR_AGENTS = 200

#: ... and of at most this many recorded values per measure (agents x samples).
SUMMARY_IN_REPR_VALUES = 1_000_000


def _last(result, name: str) -> np.ndarray | None:
    """The last recorded sample of a measure, without reading the others."""
    values = getattr(result.trajectory, name)
    if values is None:  # a trajectory of full arrays: measured on first use, if yet
        measures = result._cache.get("measures")
        return None if measures is None else np.asarray(measures[name][-1])
    return np.asarray(values[-1]) if len(values) else None


def _max(row: np.ndarray | None) -> float | None:
    return None if row is None or row.size == 0 else float(np.max(row))


def _summary(result):
    """The run's summary if it is cached or cheap to make; else None (a repr never waits)."""
    if "summary" in result._cache:
        return result._cache["summary"]
    n = result.system.network.n
    if n > SUMMARY_IN_REPR_AGENTS or n * len(result.trajectory.t) > SUMMARY_IN_REPR_VALUES:
        return None
    try:
        return result.summary()  # cached from now on: a later summary() is free
    except Exception:  # noqa: BLE001 - a repr must show something; summary() says what failed
        return None


def _counts(agents, side: str) -> str:
    # Attributes, not a["..."] (which converts each value): 10^5 agents here.
    counts = Counter(getattr(a, f"{side}_verdict") for a in agents)
    listed = ", ".join(f"{n:,} {v}" for v, n in sorted(counts.items(), key=_order) if v)
    return listed or "none judged"


def _order(item) -> int:
    order = ("holds", "violated", "open")
    return order.index(item[0]) if item[0] in order else len(order)


def _premise(counts) -> str:
    return f"{counts.met:,} met, {counts.broken:,} broken, {counts.unknown:,} unknown"


def result_facts(result) -> list[tuple[str, str]]:
    """What a :class:`~khop.results.result.SimulationResult` says at a glance."""
    tr, sim = result.trajectory, result.scenario.simulation
    samples = len(tr.t)
    total = tr.steps_total if tr.steps_total is not None else tr.steps
    reached = f", to t = {float(tr.t[-1]):g} s" if samples and not tr.complete else ""
    facts = [
        *structure_facts(result.system),
        ("controllers read", "true states (centralised)" if result.centralised else "observers"),
        ("method", steps_text(sim)),
        (
            "complete",
            f"{tr.complete}: {tr.steps:,} of {total:,} steps{reached}, {samples:,} samples, "
            f"{tr.wall_time:.3g} s",
        ),
    ]
    state, inputs = _max(_last(result, "state_error")), _max(_last(result, "input_error"))
    objective = _max(_last(result, "objective_error"))
    facts.append((
        "final errors",
        f"state {fmt(state)}, input {fmt(inputs)} (largest over agents), objective "
        f"{fmt(objective)}; tolerance {sim.tolerance:g}",
    ))  # fmt: skip
    summary = _summary(result)
    if summary is None:
        facts.append(("verdicts", "not computed yet: result.summary() judges them"))
        return facts
    facts += [
        ("Tx verdicts", _counts(summary.agents, "state")),
        ("Tu verdicts", _counts(summary.agents, "input")),
        ("objective", summary.objective_verdict.verdict),
        (
            "premises",
            f"Theorem 1: {_premise(summary.premises.theorem1)}; "
            f"Theorem 2: {_premise(summary.premises.theorem2)}",
        ),
    ]
    if summary.modelled is not None:  # the theorems' bounds are no guarantee there
        facts.append(("modelled", "beyond the paper's world: every verdict is open"))
    return facts


def result_repr(result) -> str:
    """:meth:`SimulationResult.__repr__ <khop.results.result.SimulationResult.__repr__>`."""
    return text_block("SimulationResult", result.scenario.name, result_facts(result))


def result_html(result) -> str:
    """:meth:`SimulationResult._repr_html_ <khop.results.result.SimulationResult._repr_html_>`."""
    return html_table("SimulationResult", result.scenario.name, result_facts(result))
