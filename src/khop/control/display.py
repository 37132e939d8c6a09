"""The facts an observer design and a built system show in a repr (no arrays).

:class:`~khop.control.design.ObserverDesign` and :class:`khop.system.System`
hold arrays of one value per agent or per pair; their reprs say what a
reader wants at a glance instead (``G``, each gain's range, the Euler step
bound, the pair count), rendered by :mod:`khop.scenario.display`.  Every
fact is a reduction of an array the object already holds (``O(n)``, no
eigen-decomposition beyond ``G``'s ``N x N``), or a value cached by the
object, so that a repr costs milliseconds at 10^5 agents.

The system layer sits above this one: :func:`system_facts` reads a system's
parts by attribute and imports nothing of it.
"""

from __future__ import annotations

import numpy as np

from khop.scenario.display import fmt, html_table, steps_text, text_block

__all__ = [
    "design_facts",
    "design_html",
    "design_repr",
    "structure_facts",
    "system_facts",
    "system_html",
    "system_repr",
]


def _G_text(G: np.ndarray) -> str:
    """``G`` as the scenario gives it: ``g I`` when it is one, else its eigenvalue range."""
    if np.array_equal(G, G[0, 0] * np.eye(G.shape[0])):
        return f"{fmt(float(G[0, 0]))} I"
    eig = np.linalg.eigvalsh(G)
    return f"{G.shape[0]}x{G.shape[1]}, eigenvalues {fmt(float(eig[0]))}..{fmt(float(eig[-1]))}"


def _span(values: np.ndarray, live: np.ndarray) -> str:
    """``min..max`` of a gain over the targets someone estimates (the others' gain is 0)."""
    values = np.asarray(values, dtype=float)[live]
    if values.size == 0:
        return "-"
    lo, hi = float(values.min()), float(values.max())
    return fmt(lo) if lo == hi else f"{fmt(lo)}..{fmt(hi)}"


def design_facts(design) -> list[tuple[str, str]]:
    """What an :class:`~khop.control.design.ObserverDesign` says at a glance."""
    live = np.asarray(design.block_size) > 0
    facts = [
        ("agents", f"{live.size:,}, {int(live.sum()):,} of them estimated"),
        ("G", _G_text(np.asarray(design.G))),
        ("omega", _span(design.omega, live)),
        ("theta", _span(design.theta, live)),
        ("pi", _span(design.pi, live)),
        ("euler_dt_max", fmt(float(design.euler_dt_max))),
        ("G condition", f"{fmt(float(design.g_condition))} (< 0 required)"),
    ]
    if design.warnings:
        facts.append(("warnings", f"{len(design.warnings)}: {design.warnings[0]}"))
    return facts


def design_repr(design) -> str:
    """:meth:`ObserverDesign.__repr__ <khop.control.design.ObserverDesign.__repr__>`."""
    return text_block("ObserverDesign", None, design_facts(design))


def design_html(design) -> str:
    """:meth:`ObserverDesign._repr_html_ <khop.control.design.ObserverDesign._repr_html_>`."""
    return html_table("ObserverDesign", None, design_facts(design))


def structure_facts(system) -> list[tuple[str, str]]:
    """n, k, the scheme and the pair count of a built system (its structure's, not its specs')."""
    s = system.structure
    return [
        ("n", f"{s.network.n:,}"),
        ("k", str(s.k)),
        ("scheme", s.scheme),
        ("pairs", f"{s.n_pairs:,}"),
    ]


def system_facts(system) -> list[tuple[str, str]]:
    """What a :class:`khop.system.System` says at a glance: its structure, model and gains."""
    sc, design = system.scenario, system.design
    sim = sc.simulation
    live = np.asarray(design.block_size) > 0
    bounds = f"observers {fmt(float(design.euler_dt_max))}"
    if "plant_dt_max" in system._cache:  # computed by the build: free to read
        bounds += f", plant {fmt(float(system._cache['plant_dt_max']))}"
    facts = [
        *structure_facts(system),
        ("agents", f"{system.team.name}, N = {system.team.dim}"),
        ("controller", sc.controller.type),
        ("gains", f"omega {_span(design.omega, live)}, theta {_span(design.theta, live)}, "
                  f"pi {_span(design.pi, live)}; G = {_G_text(np.asarray(design.G))}"),
        ("method", steps_text(sim)),
        ("Euler dt bound", bounds),
    ]  # fmt: skip
    if system.warnings:
        facts.append(("warnings", f"{len(system.warnings)}: {system.warnings[0]}"))
    return facts


def system_repr(system) -> str:
    """:meth:`System.__repr__ <khop.system.System.__repr__>`: a few lines, no arrays."""
    return text_block("System", system.scenario.name, system_facts(system))


def system_html(system) -> str:
    """:meth:`System._repr_html_ <khop.system.System._repr_html_>`: a small table."""
    return html_table("System", system.scenario.name, system_facts(system))
