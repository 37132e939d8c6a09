"""``khop run --engine agents``: every agent stepped through its own update, in one process.

The reference a deployment is held to bit for bit: the same
:class:`~khop.engines.deploy.runtime.AgentRuntime` per agent and the same bytes
(:mod:`khop.engines.deploy.wire`) as ``khop deploy``, moved by a loop instead of
middleware.  It is also the way to debug a change to the protocol without
processes.  Its samples feed a recorder as :func:`khop.engines.local.integrate`
does, so the results folder is ``khop run``'s, and every round's ``x, u, xhat,
uhat`` (gathered after the states are in, where ``u`` is the round's input,
the point the local engine measures at) feed a
:class:`~khop.results.premises.PremiseMonitor`, so the premises are the local
engine's bit for bit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from khop.engines.deploy.plan import AgentPlan, agent_plans
from khop.engines.deploy.runtime import AgentRuntime
from khop.engines.deploy.wire import HEADER_BYTES, Kind, WireError, WireKey, decode, encode
from khop.engines.local import diverged
from khop.errors import KhopInputError
from khop.results.premises import monitor_for
from khop.results.trajectory import check_run, step_times
from khop.stepping.perturbed import require_ideal

__all__ = [
    "AgentsEngine",
    "WireCount",
    "gather_sample",
    "check_per_agent",
    "simulate_agents",
    "spread",
    "wire_summary",
]


def check_per_agent(system, what: str) -> None:
    """Refuse what the per-agent update cannot run: the implicit method (the update is
    the paper's forward Euler) and a modelled channel or disturbance
    (:func:`khop.stepping.perturbed.require_ideal`)."""
    require_ideal(system, what)
    if system.scenario.simulation.method != "euler":
        raise KhopInputError(
            f"{system.scenario.source}: {what} steps each agent's own forward-Euler update; "
            f"method = {system.scenario.simulation.method!r} solves each target's block jointly, "
            'which no single agent can; set [simulation] method = "euler"'
        )


class WireCount:
    """Messages, bytes and floats each agent sent, measured on the bytes themselves."""

    def __init__(self, n: int):
        self.sent_messages = np.zeros(n, dtype=np.int64)
        self.sent_bytes = np.zeros(n, dtype=np.int64)
        self.sent_floats = np.zeros(n, dtype=np.int64)

    def to_dict(self, steps: int, plans: list[AgentPlan]) -> dict:
        """:func:`wire_summary` of these counts."""
        return wire_summary(plans, steps, self.sent_messages, self.sent_bytes, self.sent_floats)


def wire_summary(
    plans: list[AgentPlan],
    steps: int,
    messages,
    sent_bytes,
    floats,
    *,
    heartbeats: int = 0,
    dropped: dict | None = None,
) -> dict:
    """What went on the wire, for ``summary.json``: totals, and per agent per round beside
    the floats the plans send (the counts of ``khop compare``).

    Parameters
    ----------
    plans : list of AgentPlan
    steps : int
        Rounds (or asynchronous steps) taken.
    messages, sent_bytes, floats : array_like of int, shape (n,)
        What each agent sent (data messages, not heartbeats).
    heartbeats : int
    dropped : dict, optional
        Messages dropped by the receivers, by reason.
    """
    messages, sent_bytes, floats = (
        np.asarray(v, dtype=float) for v in (messages, sent_bytes, floats)
    )
    per = max(steps, 1)
    return {
        "header_bytes": HEADER_BYTES,
        "messages_sent": int(messages.sum()),
        "bytes_sent": int(sent_bytes.sum()),
        "floats_sent": int(floats.sum()),
        # Every byte is a header or a float: the payload is the values alone.
        "bytes_equal_8_floats_plus_headers": bool(
            sent_bytes.sum() == 8 * floats.sum() + HEADER_BYTES * messages.sum()
        ),
        "heartbeats": int(heartbeats),
        "per_agent_per_round": {
            "messages": spread(messages / per),
            "bytes": spread(sent_bytes / per),
            "floats": spread([p.round_floats() for p in plans]),
        },
        "dropped": dict(dropped or {}),
    }


def spread(values) -> dict:
    """``{"min", "median", "max"}`` of ``values`` (None each when empty)."""
    v = np.asarray(values, dtype=float)
    if not len(v):
        return {"min": None, "median": None, "max": None}
    return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}


def gather_sample(plans, rows, n_pairs: int, dim: int, input_dim: int | None = None):
    """Full ``x, u, xhat, uhat`` of one sample from each agent's ``(x, u, xhat, uhat)`` rows.

    ``dim`` is ``N`` (the width of ``x`` and ``xhat``), ``input_dim`` is ``m``
    (of ``u`` and ``uhat``; default ``N``).
    """
    n, m = len(plans), dim if input_dim is None else input_dim
    x, u = np.empty((n, dim)), np.empty((n, m))
    xhat, uhat = np.empty((n_pairs, dim)), np.empty((n_pairs, m))
    for plan, (xi, ui, xh, uh) in zip(plans, rows, strict=True):
        x[plan.index], u[plan.index] = xi, ui
        xhat[plan.pair_rows], uhat[plan.pair_rows] = xh, uh
    return x, u, xhat, uhat


def simulate_agents(system, recorder, progress=None, *, wire: WireCount | None = None):
    """Step every agent's runtime in synchronous rounds and feed ``recorder`` each sample.

    Parameters
    ----------
    system : System
        Built and checked, ``method = "euler"``.
    recorder : khop.results.trajectory.Recorder
    progress : callable, optional
        ``progress(done, total)``.
    wire : WireCount, optional
        Filled with the messages and bytes moved.

    Returns
    -------
    What ``recorder.close`` returns; ``recorder.premises`` is set first (every
    round measured, :mod:`khop.results.premises`), also when the run stops early.
    """
    check_per_agent(system, "the agents engine")
    plans = agent_plans(system)
    agents = [AgentRuntime(p) for p in plans]
    position = [{int(j): p for p, j in enumerate(plan.neighbours)} for plan in plans]
    wire = WireCount(len(plans)) if wire is None else wire
    total, record_at = plans[0].steps_total, plans[0].record_at
    times = step_times(record_at, system.scenario.simulation.dt)
    n_pairs, dim, m = system.structure.n_pairs, system.team.dim, system.team.input_dim
    monitor = monitor_for(system, record_at)

    # Signed and checked as a deployment's are, with the plan set's own key.
    key = WireKey(plans[0].secret, plans[0].plan_set)

    def exchange(kind: Kind, r: int) -> None:
        for plan, agent in zip(plans, agents, strict=True):
            values = agent.state_values(r) if kind == Kind.STATE else agent.input_values(r)
            for link, out in zip(plan.links, values, strict=True):
                data = encode(kind, 0, plan.index, link.peer, r, 0.0, out, key=key)
                wire.sent_messages[plan.index] += 1
                wire.sent_bytes[plan.index] += len(data)
                wire.sent_floats[plan.index] += out.size
                try:
                    packet = decode(data, run=0, receiver=link.peer, sender=plan.index, key=key)
                except WireError as exc:  # the encoder and decoder disagree: a bug
                    raise AssertionError(f"the agents engine made a bad message: {exc}") from exc
                agents[link.peer].take(kind, position[link.peer][plan.index], r, packet.values)

    done, next_rec = 0, 0
    report_every = max(1, total // 200)
    start = time.perf_counter()

    def close(complete: bool):
        recorder.engine_info = {"name": "agents", "wire": wire.to_dict(done, plans)}
        recorder.premises = monitor.finish()
        return recorder.close(done, time.perf_counter() - start, complete)

    try:
        with np.errstate(over="raise", invalid="raise", divide="raise"):
            for r in range(total + 1):
                exchange(Kind.STATE, r)
                for agent in agents:
                    agent.after_states(r)
                # Every round: the premises are measured at every step, as on one process.
                rows = [(a.x, a.u, a.xhat, a.uhat) for a in agents]
                sample = gather_sample(plans, rows, n_pairs, dim, m)
                monitor.update(r, *sample)
                if r == record_at[next_rec]:
                    recorder.record(next_rec, times[next_rec], *sample)
                    next_rec += 1
                if r == total:
                    break
                exchange(Kind.INPUT, r)
                for agent in agents:
                    agent.after_inputs(r)
                done = r + 1
                if progress is not None and done % report_every == 0:
                    progress(done, total)
    except BaseException as exc:
        try:
            close(False)
        except Exception:
            pass
        if isinstance(exc, FloatingPointError):
            raise diverged(exc, done, system.scenario.simulation.dt) from None
        raise
    if progress is not None:
        progress(total, total)
    return close(True)


@dataclass(frozen=True, slots=True)
class AgentsEngine:
    """Every agent stepped through its own update (its plan, runtime and wire), in this process.

    The reference a deployment equals bit for bit; forward Euler on an ideal channel only.
    """

    name: str = "agents"

    def check(self, system) -> None:
        check_per_agent(system, "the agents engine")
        check_run(system)

    def run(self, system, recorder, progress=None):
        return simulate_agents(system, recorder, progress)
