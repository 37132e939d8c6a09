"""What a run will record, chosen before it starts, and whether that fits in memory.

Every recorded sample keeps the *measures* of all agents (``2 n + 4``
numbers); the full arrays (``x_l, u_l`` and every estimate of ``l``) are
kept for every agent when the whole results file fits in ``[output]
max_bytes``, otherwise for the agents that :func:`plan_recording` picks: the
named ones, then as many others as fit.  :func:`check_recording` refuses a
run that would not fit in the machine's memory, before anything is allocated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from khop.errors import KhopInputError
from khop.results import files
from khop.results.metrics import error_norms
from khop.results.trajectory import (
    agent_sample_bytes,
    measures_sample_bytes,
    run_length,
    step_times,
)

__all__ = ["PRIORITY_AGENTS", "RecordingPlan", "check_recording", "plan_recording"]

#: Without ``[output] agents``, the targets with the largest initial state error
#: that a partial recording keeps first: the ones the estimates figure shows.
PRIORITY_AGENTS = 4

@dataclass(frozen=True, slots=True, eq=False)
class RecordingPlan:
    """Which samples a run records and which agents' full arrays each keeps.

    Attributes
    ----------
    times : ndarray, shape (n_samples,)
        The recorded times.
    steps_total : int
    agents : ndarray of int, shape (m,), or None
        Agents whose ``x, u`` and estimates are kept (sorted); None: all.
    pairs : ndarray of int, shape (p,), or None
        The pairs estimating those agents (sorted); None: all.
    bytes : int
        What the recorded samples take, measures included.
    """

    times: np.ndarray
    steps_total: int
    agents: np.ndarray | None
    pairs: np.ndarray | None
    bytes: int

    @property
    def full(self) -> bool:
        return self.agents is None

    @property
    def samples(self) -> int:
        return len(self.times)


def check_recording(system) -> None:
    """Refuse, before anything is allocated, a run that would not fit in memory.

    The estimate is what the run holds beyond the built system: the
    loop's state and a step's temporaries (about 24 arrays of its size,
    measured for forward Euler), and the recorded samples as
    :func:`khop.results.plan.plan_recording` will choose them under
    ``[output]`` (at most ``max_bytes``, or the named agents' arrays, beside
    every agent's error norms), which a streamed run writes as it goes
    and the summary and the figures read back.  It is compared with the
    machine's available memory (:func:`khop.results.files.available_memory`);
    where that is unknown, nothing is refused.
    """
    sim, st, dim = system.scenario.simulation, system.structure, system.model.dim
    out = system.scenario.output
    n = st.network.n
    samples = len(run_length(sim.T, sim.dt, sim.record_every)[1])
    per_agent = samples * agent_sample_bytes(st.block_sizes(), dim)
    base = samples * measures_sample_bytes(n)
    full = base + int(per_agent.sum())
    index = {lab: i for i, lab in enumerate(st.network.labels)}
    named = int(sum(per_agent[index[lab]] for lab in out.agents or () if lab in index))
    recorded = full if full <= out.max_bytes else min(full, max(out.max_bytes, base + named))
    working = 24 * (n + 2 * st.n_pairs) * dim * 8
    available = files.available_memory()
    if available is None or recorded + working <= available:
        return

    def size(count: int) -> str:  # 1.5 GiB, 230 MiB, 12 KiB
        unit, scale = next((u, s) for u, s in (("GiB", 30), ("MiB", 20), ("KiB", 10))
                           if count >= 2**s or u == "KiB")  # fmt: skip
        return f"{count / 2**scale:.3g} {unit}"

    if working >= available:
        hint = "the network is too large for this machine: fewer agents or a smaller k"
    else:
        every = math.ceil(sim.record_every * recorded / (available - working))
        hint = (
            f"raise [simulation] record_every to at least {every}"
            + (f", or lower [output] max_bytes ({size(out.max_bytes)})" if full > base else "")
            + (", or name fewer [output] agents" if out.agents else "")
        )
    raise KhopInputError(
        f"{system.scenario.source}: the run needs about {size(recorded + working)} of memory "
        f"({size(working)} for the loop, {size(recorded)} for {samples} recorded samples "
        f"of {n} agents) but {size(available)} is available; {hint}"
    )


def plan_recording(system) -> RecordingPlan:
    """What a run of ``system`` records, under its ``[output]`` table.

    All full arrays if the samples fit in ``max_bytes``; else the agents of
    ``[output] agents``, then (while the samples fit) the
    :data:`PRIORITY_AGENTS` targets with the largest initial state error,
    then others in a seeded random order: an unbiased sample of the team
    for the states figure.  At least one agent is kept, so that every figure
    has a state to draw.

    Raises
    ------
    KhopInputError
        If ``[output] agents`` names an agent the graph does not have.
    """
    sim, st = system.scenario.simulation, system.structure
    out = system.scenario.output
    total, at = run_length(sim.T, sim.dt, sim.record_every)
    times = step_times(at, sim.dt)
    n = st.network.n
    per_agent = len(times) * agent_sample_bytes(st.block_sizes(), system.model.dim)
    base = len(times) * measures_sample_bytes(n)
    if base + int(per_agent.sum()) <= out.max_bytes:
        return RecordingPlan(times, total, None, None, base + int(per_agent.sum()))
    named = _named(system, out.agents or ())
    init = system.initial_state()
    err0 = error_norms(st, init.x[None], init.xhat[None])[0]
    targets = np.flatnonzero(st.block_sizes() > 0)
    first = targets[np.argsort(-err0[targets], kind="stable")[:PRIORITY_AGENTS]]
    order = np.concatenate([first, np.random.default_rng(0).permutation(n)])
    order = order[~np.isin(order, named)]
    _, keep = np.unique(order, return_index=True)  # first occurrence of each, in order
    order = order[np.sort(keep)]
    budget = out.max_bytes - base - int(per_agent[named].sum())
    fits = order[np.cumsum(per_agent[order]) <= budget]
    if len(named) + len(fits) == 0:  # at least one agent, so that every figure draws something
        fits = order[:1]
    agents = np.sort(np.concatenate([named, fits]).astype(np.intp))
    if len(agents) == n:
        return RecordingPlan(times, total, None, None, base + int(per_agent.sum()))
    ptr = st.target_ptr
    pairs = np.concatenate([np.arange(ptr[a], ptr[a + 1]) for a in agents] or [[]])
    return RecordingPlan(
        times, total, agents, pairs.astype(np.intp), base + int(per_agent[agents].sum())
    )


def _named(system, labels) -> np.ndarray:
    index = {lab: i for i, lab in enumerate(system.network.labels)}
    missing = [lab for lab in labels if lab not in index]
    if missing:
        raise KhopInputError(
            f"{system.scenario.source}: [output] agents: {missing[0]!r} is not an agent of "
            f"the graph ({system.network.n} agents)"
        )
    return np.array([index[lab] for lab in labels], dtype=np.intp)
