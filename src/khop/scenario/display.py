"""Short reprs for a terminal and a notebook: a titled list of facts, as text or an HTML table.

Every object a notebook shows (a :class:`~khop.scenario.spec.Scenario`, a
system, its observer design, a run's result) describes itself as a few
``(name, value)`` facts; this module renders them.  The default dataclass
repr would print every array of a run (tens of kilobytes for the paper's four
agents), so these renderings bound every value's length: a repr stays a few
lines, its HTML under :data:`MAX_HTML` characters, whatever the scenario.

It sits in the lowest layer that shows anything, and imports no numerics,
so that the scenario's repr costs no numpy and every layer above can use it.
"""

from __future__ import annotations

import html
from collections.abc import Sequence

__all__ = [
    "MAX_HTML",
    "MAX_VALUE",
    "Facts",
    "fmt",
    "html_table",
    "scenario_facts",
    "scenario_html",
    "scenario_repr",
    "steps_text",
    "text_block",
]

#: The most characters one value shows (names and descriptions are cut with an ellipsis).
MAX_VALUE = 96

#: An HTML rendering stays under this many characters.
MAX_HTML = 2000

#: ``(name, value)`` pairs, in the order shown.
Facts = Sequence[tuple[str, str]]


def fmt(value: float | None) -> str:
    """A number in four significant digits (``-`` for none), as the CLI's tables show it."""
    return "-" if value is None else f"{value:.4g}"


def steps_text(sim) -> str:
    """How a run steps, from its ``[simulation]``: ``euler, dt = 0.001 s, T = 15 s``."""
    return f"{sim.method}, dt = {sim.dt:g} s, T = {sim.T:g} s"


def _cut(text: str, limit: int = MAX_VALUE) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


def text_block(kind: str, title: str | None, facts: Facts) -> str:
    """``kind 'title'`` (``kind`` alone without a title) then one ``name: value`` line per fact.

    Examples
    --------
    >>> print(text_block("Scenario", "demo", [("n", "4")]))
    Scenario 'demo'
      n: 4
    """
    head = kind if title is None else f"{kind} {_cut(title)!r}"
    return "\n".join([head, *(f"  {name}: {_cut(value)}" for name, value in facts)])


def _escaped(text: str, limit: int) -> str:
    """``text`` escaped for HTML in at most ``limit`` characters.

    Cut before escaping, so that no entity is split; where the entities
    (``&lt;``, ...) make it longer, cut the text shorter until it fits.
    """
    keep = limit
    while True:
        out = html.escape(_cut(text, keep))
        if len(out) <= limit or keep == 1:
            return out
        keep = max(1, keep - (len(out) - limit))


def html_table(kind: str, title: str | None, facts: Facts) -> str:
    """The facts as a small HTML table: escaped, no CSS or script beyond inline alignment.

    Each value is cut so that the whole stays under :data:`MAX_HTML`
    characters, whatever the names hold (a name is text a user typed).
    """
    named = "" if title is None else f" <b>{_escaped(title, MAX_VALUE)}</b>"
    head = f'<table><caption style="text-align:left">{html.escape(kind)}{named}</caption>'
    rows = [
        f'<tr><th style="text-align:left">{html.escape(name)}</th>'
        f'<td style="text-align:left">{_escaped(value, MAX_VALUE)}</td></tr>'
        for name, value in facts
    ]
    # The callers give about ten facts; should one give more, the last are dropped.
    out, room = head, MAX_HTML - len(head) - len("</table>")
    for row in rows:
        if len(row) > room:
            break
        out, room = out + row, room - len(row)
    return out + "</table>"


def scenario_facts(scenario) -> list[tuple[str, str]]:
    """What a :class:`~khop.scenario.spec.Scenario` says at a glance: its specs, no arrays.

    Reads the specs only (no graph is built), so it is as quick for 10^5 agents
    listed in ``edges`` as for four.
    """
    net, sim = scenario.network, scenario.simulation
    if net.generator is not None:
        graph = f"{net.generator.type} (generated)"
    elif net.edges_file is not None:
        graph = f"{len(net.edges or ())} edges from {net.edges_file}"
    else:
        graph = f"{len(net.edges or ())} edges"
    agents = scenario.agents
    model = agents.model_name if not agents.group else f"{len(agents.group)} group(s)"
    facts = [
        ("description", scenario.description),
        ("n", str(net.n)),
        ("k", str(net.k)),
        ("network", graph),
        ("agents", f"{model}, N = {agents.dim}"),
        ("controller", scenario.controller.type),
        ("scheme", scenario.observer.scheme),
        ("method", steps_text(sim)),
        ("tolerance", f"{sim.tolerance:g}"),
        ("source", scenario.source),
    ]
    return [(name, value) for name, value in facts if value]


def scenario_repr(scenario) -> str:
    """:meth:`Scenario.__repr__ <khop.scenario.spec.Scenario.__repr__>`: a few lines, no arrays."""
    return text_block("Scenario", scenario.name, scenario_facts(scenario))


def scenario_html(scenario) -> str:
    """:meth:`Scenario._repr_html_ <khop.scenario.spec.Scenario._repr_html_>`: a small table."""
    return html_table("Scenario", scenario.name, scenario_facts(scenario))
