"""The lines the CLI prints under its tables: what the numbers mean, each thing once.

A large run's agents share a few kinds of reason for their verdicts that
differ only in their numbers (each agent's own Euler floor, its own bound).
:func:`verdict_lines` groups every agent's reasons by their text with the
numbers taken out (:func:`reason_template`) and gives each group one line,
its varying numbers as ranges, so that 30 or 30,000 agents give a few lines.
:func:`compare_method` says which method a comparison ran, and why.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from khop.cli.terminal import short

if TYPE_CHECKING:
    from khop.studies.contracts import ComparisonReport

__all__ = [
    "BOUND_NAMES",
    "VERDICT_LINES",
    "VERDICT_ORDER",
    "compare_method",
    "design_round_line",
    "judged_bound",
    "objective_line",
    "premise_lines",
    "reason_template",
    "state_verdict_text",
    "verdict_lines",
]

#: At most this many lines of verdict reasons under a run table.
VERDICT_LINES = 10

#: The bound a ``<prefix>_verdict_reason`` speaks of; another prefix names itself.
BOUND_NAMES = {"state": "Tx", "input": "Tu"}

#: Verdict lines in this order (the worst first); a verdict not named here comes last.
#: ``broken`` and ``unknown`` are the premises' (:data:`khop.results.premises.PREMISES`).
VERDICT_ORDER = {"violated": 0, "broken": 0, "open": 1, "unknown": 1}

#: A number in a reason: ``0.11``, ``8.7e-07``, ``235.6``, ``-3``, ``1e-3``.  Not one
#: that is part of a word or label (``x2``, ``T_1``), nor a hyphen's digits (``k-2``):
#: no letter, digit, ``_``, ``.`` or ``-`` before it, no letter or digit after.
_NUMBER = re.compile(r"(?<![\w.\-])-?(?:\d+(?:\.\d+)?|\.\d+)(?:[eE][-+]?\d+)?(?!\w|\.\d)")
#: :data:`_NUMBER` as the one group of a pattern, for ``split`` to keep the numbers.
_NUMBER_GROUP = re.compile(f"({_NUMBER.pattern})")


def reason_template(text: str, label=None) -> tuple[str, tuple[str, ...]]:
    """A reason with its numbers taken out: what agents with the same kind of reason share.

    Parameters
    ----------
    text : str
        A verdict's reason, e.g. ``"converged at 2.31 s, after the bound 1.2 s"``.
    label : int or str, optional
        The agent whose reason it is: where the reason names it as a
        subscript (``ũ_3``), it reads ``ũ_l``, as every agent's does.

    Returns
    -------
    template : str
        ``text`` with each number replaced by ``{}`` (and its own braces
        doubled), so that ``template.format(*numbers)`` gives ``text`` back
        (with ``_l`` for ``label``'s subscripts).
    numbers : tuple of str
        The numbers, as written in ``text`` (``"2.31"``, ``"8.7e-07"``).
    """
    if label is not None:
        text = _subscript_as_l(text, str(label))
    # One pass: with its one group, the split alternates text between and the numbers.
    parts = _NUMBER_GROUP.split(text)
    pieces = parts[::2]
    if "{" in text or "}" in text:
        pieces = [p.replace("{", "{{").replace("}", "}}") for p in pieces]
    return "{}".join(pieces), tuple(parts[1::2])


def _subscript_as_l(text: str, label: str) -> str:
    """``text`` with each ``_<label>`` not followed by a word character read as ``_l``.

    What ``re.sub(rf"_{re.escape(label)}(?!\\w)", "_l", text)`` does, without
    compiling a pattern per agent: 10^5 labels overflow ``re``'s cache, and
    compiling each cost 0.1 ms, most of a large run's table.
    """
    needle = "_" + label
    if needle not in text:
        return text
    pieces, start, search = [], 0, 0
    while (at := text.find(needle, search)) >= 0:
        end = at + len(needle)
        if end < len(text) and (text[end].isalnum() or text[end] == "_"):  # \w follows
            search = at + 1  # as re.sub: the next match may start inside this one
        else:
            pieces.append(text[start:at] + "_l")
            start = search = end
    pieces.append(text[start:])
    return "".join(pieces)


def verdict_lines(agents, limit: int = VERDICT_LINES) -> list[str]:
    """Why bounds are open or violated, one line per kind of reason over ``agents``.

    Every ``<prefix>_verdict_reason`` key of the rows counts (with its
    verdict, ``<prefix>_verdict``; the bound named by :data:`BOUND_NAMES`, or
    the prefix).  Reasons with the same verdict and :func:`reason_template`
    (the agent's own label as a subscript read as ``_l``) make one line,
    ``Tx open ×12 (agents 3, 11, ...): <reason>``, in which a number that
    varies over the group is its range ``lo–hi``.  Violated first, then
    open, then the others, the larger groups first; at most ``limit``
    lines, and one more saying how many kinds were left out.

    Parameters
    ----------
    agents : sequence of AgentSummary or dict
        Rows of a run summary (``summary.agents``), or dicts with their keys.
    limit : int

    Returns
    -------
    list of str
    """
    groups: dict[tuple, list] = {}  # (bound, verdict, template) -> [labels, numbers per row]
    for key in _reason_keys(agents):
        prefix = key.removesuffix("_verdict_reason")
        bound = BOUND_NAMES.get(prefix, prefix)
        for a in agents:
            why = a.get(key)
            if not why:
                continue
            template, numbers = reason_template(why, a.get("label"))
            group = groups.setdefault((bound, a.get(f"{prefix}_verdict"), template), [[], []])
            group[0].append(a.get("label"))
            group[1].append(numbers)
    ordered = sorted(
        groups.items(), key=lambda g: (VERDICT_ORDER.get(g[0][1], 2), -len(g[1][0]))
    )  # stable: equal ones keep the order of the keys, then of the agents
    lines = []
    for (bound, verdict, template), (labels, numbers) in ordered[:limit]:
        who = f"agent {labels[0]}" if len(labels) == 1 else f"agents {short(labels)}"
        reason = template.format(*(_range(column) for column in zip(*numbers, strict=True)))
        said = "no verdict" if verdict is None else verdict  # no finite bound to judge
        lines.append(f"{bound} {said} ×{len(labels)} ({who}): {reason}")
    if len(ordered) > limit:
        lines.append(
            f"… and {len(ordered) - limit} more kinds of verdict; summary.json lists each agent's"
        )
    return lines


def _reason_keys(agents) -> list[str]:
    """The ``*_verdict_reason`` keys of ``agents``, in the rows' order of keys."""
    keys: dict[str, None] = {}
    kinds = set()
    for a in agents:
        # A struct row's possible keys are its type's (read once per type); a dict's its own.
        fields = getattr(type(a), "__struct_fields__", None)
        if fields is not None:
            if type(a) in kinds:
                continue
            kinds.add(type(a))
        else:
            fields = a.keys()
        keys.update((k, None) for k in fields if k.endswith("_verdict_reason"))
    return list(keys)


def _range(texts: tuple[str, ...]) -> str:
    """One number of a group's reasons: once if the same in all, else ``lo–hi``."""
    lo, hi = min(texts, key=float), max(texts, key=float)
    return texts[0] if float(lo) == float(hi) else f"{lo}–{hi}"


def compare_method(report: ComparisonReport) -> str:
    """The method a comparison ran, and whether and why it is not the scenario's.

    ``khop compare`` runs implicit by default whatever the scenario says;
    the report's ``scenario_method`` says what the scenario said (a report
    without it, only the method run).
    """
    used, own = report["method"], report.get("scenario_method")
    if own is None:
        return f"method: {used}"
    if own == used:
        return f"method: {used} (as the scenario)"
    why = (
        "compare runs implicit so that exact convergence times are comparable"
        if used == "implicit"
        else f"compare was asked for {used}"
    )
    return f"method: {used} (the scenario says {own}; {why})"


def premise_lines(premises) -> list[str]:
    """The theorems' premises over every agent: one line each, with the worst breach."""
    names = {
        "theorem1": "Theorem 1's premise sup‖ũ_l‖ ≤ d_ũ",
        "theorem2": "Theorem 2's premise sup‖u̇_l‖ ≤ d_u̇",
        "box": "the box (states and estimates within x(0)'s hull)",
    }
    if premises["measured"] != "every step":
        return ["premises: not measured on this run (every one unknown)"]
    lines = []
    for key, name in names.items():
        c = premises[key]
        counted = ", ".join(f"{c[v]:,} {v}" for v in ("met", "broken", "unknown") if c[v])
        worst = premises[f"{key}_worst"]
        breach = ""
        if worst is not None:
            bound = "" if key == "box" else f" > {worst['bound']:.3g}"
            value = "overflowed" if worst["measured"] is None else f"{worst['measured']:.3g}"
            breach = f"; worst agent {worst['label']}: {value}{bound} at t = {worst['at']:g}"
        lines.append(f"{name}: {counted or 'no agent'}{breach}")
    return lines


def objective_line(summary) -> str:
    """The objective's verdict, with lambda_2 and the rates, in one line."""
    o = summary["objective_verdict"]
    facts = []
    if o["task_lambda2"] is not None:
        facts.append(f"λ2 = {o['task_lambda2']:.3g}")
    if o["rate_predicted"] is not None:
        measured = "-" if o["rate_measured"] is None else f"{o['rate_measured']:.3g}"
        facts.append(f"rate {o['rate_predicted']:.3g} predicted, {measured} measured")
    if o["envelope"] is not None:
        facts.append(f"set-ISS envelope {o['envelope']}")
    why = f": {o['reason']}" if o["reason"] else ""
    return (
        f"{summary['objective']} error: {summary['objective_error_initial']:.4g} -> "
        f"{summary['objective_error_final']:.4g}, objective {o['verdict']}{why}"
        + (f" ({'; '.join(facts)})" if facts else "")
    )


def design_round_line(r) -> str:
    """One round of ``khop design --from-run``: the bounds it designed with, what it measured."""

    def g(v):
        return "-" if v is None else f"{v:.3g}"

    def counts(c):
        return f"{c['met']} met, {c['broken']} broken, {c['unknown']} unknown"

    floors = ""
    if r["input_euler_floor_max"] is not None:
        floors = (
            f"; Euler floors x~ {g(r['state_euler_floor_max'])}, u~ {g(r['input_euler_floor_max'])}"
        )
    return (
        f"round {r['round']}: d_ũ ≤ {g(r['input_bound_max'])} (θ ≤ {g(r['theta_max'])}), "
        f"d_u̇ ≤ {g(r['input_rate_bound_max'])} (π ≤ {g(r['pi_max'])}); measured sup‖ũ‖ "
        f"{g(r['input_error_sup_max'])}, sup‖u̇‖ {g(r['input_rate_sup_max'])}; Theorem 1: "
        f"{counts(r['theorem1'])}; Theorem 2: {counts(r['theorem2'])}{floors}"
    )


def judged_bound(a) -> str | float | None:
    """The state bound a row's verdict judged: ``Tx_bound``, or the Lemma's ``Txu_bound``."""
    if a.get("state_bound") != "Txu":
        return a["Tx_bound"]
    return None if a["Txu_bound"] is None else f"{a['Txu_bound']:.4g} (Txu)"


def state_verdict_text(a) -> str | None:
    """A row's state verdict, marked when it judges the Lemma's T_u + T_x."""
    verdict = a["state_verdict"]
    return verdict if verdict is None or a.get("state_bound") != "Txu" else f"{verdict} (Txu)"
