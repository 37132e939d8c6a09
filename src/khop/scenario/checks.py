"""The checks of a scenario that its types alone cannot say, without numerics.

:mod:`khop.scenario.schema`'s types check each value on its own; these check values
against each other: names against the registries, matrices against ``dim``
and the number of agents, ``T`` against ``dt``, the graph given one way, and
labels that would collide once written as text.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import msgspec

from khop.errors import KhopInputError, closest
from khop.scenario.edgefile import read_edges
from khop.scenario.messages import check_shape
from khop.scenario.schema import (
    CONTROLLER_NAMES,
    DISTURBANCE_TYPES,
    METHOD_NAMES,
    SCHEME_NAMES,
    AgentsSpec,
    CommunicationSpec,
    DisturbanceSpec,
    NetworkSpec,
    ScenarioSpec,
    SimulationSpec,
    Uniform,
)
from khop.scenario.team_checks import check_team, second_order_law

__all__ = ["MAX_STEPS", "check_values", "delay_steps", "network_source"]

#: The most steps one run may take (T / dt): beyond this a run is almost surely a typo.
MAX_STEPS = 1e9


def _check_name(value: str, names: tuple[str, ...], where: str) -> None:
    if value not in names:
        raise KhopInputError(
            f"{where} = {value!r}{closest(value, names)}; valid: {', '.join(names)}"
        )


def check_values(spec: ScenarioSpec) -> None:
    """What the types alone cannot say: names, shapes against dim and n, whole steps."""
    name = spec.name
    if not name or any(c in name for c in "/\\\0") or name in (".", ".."):
        raise KhopInputError(f"name = {name!r} is not a usable name (non-empty, no slashes)")
    n, agents, ctrl, obs, sim = (
        spec.network.n,
        spec.agents,
        spec.controller,
        spec.observer,
        spec.simulation,
    )
    dim = agents.dim
    seen: dict[str, Any] = {}
    for lab in spec.network.labels:  # results store labels as text (NetCDF, JSON keys)
        if str(lab) in seen and seen[str(lab)] != lab:
            raise KhopInputError(
                f"[network] labels {seen[str(lab)]!r} and {lab!r} are the same once written "
                "as text; relabel the agents (e.g. nx.convert_node_labels_to_integers)"
            )
        seen[str(lab)] = lab
    _check_name(ctrl.type, CONTROLLER_NAMES, "[controller] type")
    _check_name(obs.scheme, SCHEME_NAMES, "[observer] scheme")
    _check_name(sim.method, METHOD_NAMES, "[simulation] method")
    _check_name(spec.deploy.mode, ("sync", "async"), "[deploy] mode")
    _check_name(spec.deploy.on_loss, ("stop", "continue"), "[deploy] on_loss")
    gen = spec.network.generator
    if gen is not None and gen.component == "largest":
        per_agent = [
            name
            for name, value in (("[agents] x0", agents.x0), ("[controller] offsets", ctrl.offsets))
            if isinstance(value, tuple)
        ]
        if per_agent:
            raise KhopInputError(
                f"{per_agent[0]} is given per agent, but with generator component = 'largest' "
                "the number of agents is known only once the graph is generated; give "
                "x0 = { uniform = [lo, hi] } and offsets = { shape = ... }"
            )
    if isinstance(agents.x0, Uniform):
        lo, hi = agents.x0.uniform
        if not lo < hi:
            raise KhopInputError(
                f"[agents] x0.uniform must be [lo, hi] with lo < hi, got {[lo, hi]}"
            )
    else:
        check_shape(
            agents.x0, (n, dim), "[agents] x0", f"one row of {dim} numbers per agent ({n} agents)"
        )
    check_team(agents, ctrl, None if spec.network.generator is not None else spec.network.labels)
    if (ctrl.task_edges is None) == (ctrl.task is None):
        raise KhopInputError(
            "[controller] give the task graph one way: task_edges = [[a, b], ...] or "
            "task = { type = 'hops', hops = [...], per_agent = m }"
        )
    if ctrl.task is not None:
        bad = [h for h in ctrl.task.hops if not 1 <= h <= spec.network.k]
        if bad or not ctrl.task.hops:
            raise KhopInputError(
                f"[controller] task.hops = {list(ctrl.task.hops)}: each must be 1..k = "
                f"{spec.network.k} (a partner farther than k hops cannot be estimated)"
            )
    if isinstance(ctrl.offsets, tuple):
        # A flock's offsets are positions only: the first half of the state.
        second_order = second_order_law(ctrl.type, ctrl.gain)
        width = dim // 2 if second_order else dim
        positions = "positions " if second_order else ""
        check_shape(
            ctrl.offsets,
            (n, width),
            "[controller] offsets",
            f"one row of {width} {positions}per agent",
        )
    if isinstance(obs.G, tuple):
        check_shape(obs.G, (dim, dim), "[observer] G", f"a symmetric {dim} x {dim} matrix")
    _check_steps(sim)
    _check_agents(spec.output.agents or (), spec.network, "[output] agents")
    _check_disturbances(agents, spec.network)
    _check_communication(spec.communication, sim)


def delay_steps(value: float, dt: float) -> int | None:
    """``value / dt`` when it is a whole number of steps (to 1e-9 relative), else None.

    Zero steps only for a value of exactly zero: a delay of 1e-12 s is no
    channel and no whole step either.
    """
    steps = value / dt
    whole = round(steps)
    if whole == 0 and value != 0:
        return None
    return whole if abs(steps - whole) <= 1e-9 * max(1.0, steps) else None


def _check_communication(comm: CommunicationSpec, sim: SimulationSpec) -> None:
    """Every delay, fixed or each end of ``{uniform = [lo, hi]}``: >= 0, at most T, and
    whole steps."""
    dt = sim.dt
    for key in ("relay_delay", "estimate_delay", "state_delay"):
        value = getattr(comm, key)
        ends = value.uniform if isinstance(value, Uniform) else (value,)
        where = f"[communication] {key}" + (".uniform" if isinstance(value, Uniform) else "")
        for end in ends:
            if end < 0:
                raise KhopInputError(f"{where} = {end:g} is negative; a delay is >= 0 seconds")
            if end > sim.T:
                raise KhopInputError(
                    f"{where} = {end:g} s is longer than the run ([simulation] T = {sim.T:g} s): "
                    "no message would arrive"
                )
            if delay_steps(end, dt) is None:
                steps = end / dt
                raise KhopInputError(
                    f"{where} = {end:g} s is not a whole number of steps dt = {dt:g} "
                    f"({steps:.4g} steps); use {math.floor(steps) * dt:g} or "
                    f"{math.ceil(steps) * dt:g}"
                )
        if isinstance(value, Uniform) and not value.uniform[0] < value.uniform[1]:
            raise KhopInputError(f"{where} must be [lo, hi] with lo < hi, got {list(ends)}")


def _check_disturbances(agents: AgentsSpec, net: NetworkSpec) -> None:
    """Each disturbance: its amplitude one number or ``dim`` of them, its agents known."""
    given = agents.disturbance
    tables = () if given is None else (given,) if isinstance(given, DisturbanceSpec) else given
    for i, d in enumerate(tables):
        where = "[agents] disturbance" + (
            f"[{i}]" if not isinstance(given, DisturbanceSpec) else ""
        )
        _check_name(d.type, DISTURBANCE_TYPES, f"{where}.type")
        if isinstance(d.amplitude, tuple) and len(d.amplitude) != agents.dim:
            raise KhopInputError(
                f"{where}.amplitude has {len(d.amplitude)} numbers, expected one or dim = "
                f"{agents.dim} (one per component)"
            )
        if d.agents is not None and not d.agents:
            raise KhopInputError(f"{where}.agents = [] names no agent; leave it out for all")
        _check_agents(d.agents or (), net, f"{where}.agents")
        amplitudes = d.amplitude if isinstance(d.amplitude, tuple) else (d.amplitude,)
        if d.type == "noise" and min(amplitudes) < 0:
            raise KhopInputError(f"{where}.amplitude of a noise is its std: it must be >= 0")
        # A key another shape reads is a mistake, not something to ignore.
        for key, default, shape in (("frequency", 1.0, "sinusoid"), ("at", 0.0, "step"),
                                    ("seed", 0, "noise")):  # fmt: skip
            if getattr(d, key) != default and d.type != shape:
                raise KhopInputError(
                    f"{where}.{key} is for type = {shape!r}; a {d.type!r} disturbance has none"
                )


def _check_agents(named, net: NetworkSpec, where: str) -> None:
    """Agents named by a table (``where``): each an agent of the graph, once."""
    seen = set()
    for lab in named:
        if lab in seen:
            raise KhopInputError(f"{where} names {lab!r} twice")
        seen.add(lab)
    if net.generator is not None:
        # Agents 0..n-1; 'largest' renumbers, so the build checks the exact range.
        n = net.generator.n
        bad = [lab for lab in named if not (isinstance(lab, int) and 0 <= lab < n)]
        if bad:
            raise KhopInputError(
                f"{where}: {bad[0]!r} is not an agent of the generated graph "
                f"(agents are 0..{n - 1})"
            )
    elif net.edges is not None:
        labels = set(net.labels)
        bad = [lab for lab in named if lab not in labels]
        if bad:
            near = closest(str(bad[0]), map(str, labels))
            raise KhopInputError(f"{where}: {bad[0]!r} is not an agent of [network]{near}")


def network_source(net: NetworkSpec, source: str) -> NetworkSpec:
    """Check that the graph is given one way, and read ``edges_file`` into ``edges``."""
    given = [
        name for name in ("edges", "generator", "edges_file") if getattr(net, name) is not None
    ]
    if len(given) != 1:
        raise KhopInputError(
            "[network] give the graph one way: edges = [[a, b], ...], "
            "generator = { type = ..., n = ... } or edges_file = 'path'"
            + (f"; got {' and '.join(given)}" if given else "")
        )
    if net.generator is not None and net.nodes is not None:
        raise KhopInputError("[network] nodes cannot be given with a generator (agents are 0..n-1)")
    if net.edges_file is None:
        return net
    path = Path(net.edges_file)
    if not path.is_absolute() and Path(source).is_file():
        path = Path(source).parent / path  # relative to the scenario file
    return msgspec.structs.replace(net, edges=read_edges(path))


def _check_steps(sim: SimulationSpec) -> None:
    if sim.dt > sim.T:
        raise KhopInputError(f"[simulation] dt = {sim.dt:g} is longer than T = {sim.T:g}")
    steps = sim.T / sim.dt
    if steps > MAX_STEPS:
        raise KhopInputError(
            f"[simulation] T = {sim.T:g} with dt = {sim.dt:g} is {steps:.3g} steps, "
            f"more than khop runs ({MAX_STEPS:.0e}); shorten T or lengthen dt"
        )
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        below, above = max(1, math.floor(steps)), math.ceil(steps)
        raise KhopInputError(
            f"[simulation] T = {sim.T:g} is not a whole number of steps dt = "
            f"{sim.dt:g} ({steps:.4g} steps); use T = {below * sim.dt:g} or "
            f"{above * sim.dt:g}, or a dt that divides T"
        )
