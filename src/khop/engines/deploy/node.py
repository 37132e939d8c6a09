"""``khop agent``: one agent as one process, talking to its 1-hop neighbours over Zenoh.

The agent holds its :class:`~khop.engines.deploy.plan.AgentPlan` and an
:class:`~khop.engines.deploy.runtime.AgentRuntime`, opens a Zenoh session in peer
mode (TCP on the endpoints it is given; multicast and gossip scouting off,
so it links only to the peers it is told of), publishes on
``khop/<run>/<self>/<neighbour>`` for each neighbour and subscribes only to
``khop/<run>/<neighbour>/<self>``.

* Synchronous mode: a round waits for every neighbour's ``STATE``, then
  every neighbour's ``INPUT`` (:mod:`khop.engines.deploy.plan`).
* Asynchronous mode: after one synchronous round 0 (every agent starts from
  its neighbours' true initial values), each agent steps on its own clock
  every ``dt`` with the last values each neighbour sent (a zero-order hold).

While it waits, an agent sends a ``HEARTBEAT`` every quarter of the
timeout, so a neighbour that is waiting too is never taken for a lost one.
A neighbour that sends nothing at all for ``timeout`` seconds is lost: the
agent prints a ``lost`` event and, with ``on_loss = "stop"``, ends (exit
:data:`EXIT_LOST`); with ``"continue"`` it goes on with that neighbour's
last values.  Every message is checked (:func:`khop.engines.deploy.wire.decode`:
its tag under the plan set's key, then its fields; and the link's expected
size); a bad one is dropped and counted, never used.

Replays.  An authentic message sent again (by anyone who recorded it) would
pass the tag, and asynchronous mode uses the newest value it holds, so each
agent keeps, per neighbour and kind, the newest round it accepted and drops
(as ``"replay"``) a ``STATE``, ``INPUT`` or ``FULL`` message whose round is
not newer; in synchronous mode one older than the round being gathered is
dropped too (``"late"``: it can no longer be used).  A message may be ahead
(a neighbour's ``STATE`` of the next round while this agent still gathers
``INPUT``): only a holder of the key can make one.  A ``HEARTBEAT`` repeats its
round while its sender waits, so it is held to its ``sent_at`` instead, which
each sender makes strictly increasing: a replayed heartbeat (not newer than
the last accepted) is dropped, and cannot keep a silent neighbour alive.
The drop counts go to the part's ``dropped`` (hence the run's summary,
``engine.wire.dropped``) and to the ``done`` event.

Events go to stdout, one JSON object a line (``ready``, ``progress``,
``lost``, ``done``), for the launcher; every step's rows (for the premises),
the samples and the measures go to the part files
(:mod:`khop.engines.deploy.parts`).
"""

from __future__ import annotations

import json
import math
import queue
import sys
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from khop.engines.deploy.parts import PartWriter
from khop.engines.deploy.plan import AgentPlan
from khop.engines.deploy.runtime import AgentRuntime
from khop.engines.deploy.wire import Kind, WireError, WireKey, decode, encode
from khop.errors import KhopInputError

__all__ = [
    "EXIT_LOST",
    "NeighbourLost",
    "NodeOptions",
    "key",
    "require_zenoh",
    "run_node",
    "zenoh_config",
]

#: Exit status of an agent that stopped because a neighbour fell silent.
EXIT_LOST = 3
#: Seconds between progress events.
PROGRESS_EVERY = 0.25


def require_zenoh() -> None:
    """Refuse, naming the package, when eclipse-zenoh is not installed."""
    import importlib.util

    if importlib.util.find_spec("zenoh") is None:
        raise KhopInputError(
            "khop deploy and khop agent need eclipse-zenoh, which is not installed; "
            "pip install 'khop[deploy]'"
        )


def key(run: int, sender: int, receiver: int) -> str:
    """The Zenoh key expression of the link ``sender -> receiver`` in run ``run``."""
    return f"khop/{run:08x}/{sender}/{receiver}"


def zenoh_config(listen: list[str], connect: list[str]):
    """A peer-mode Zenoh config: these endpoints only, no scouting, fast reconnects."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # A neighbour started a moment later is reached within 0.2 s, not seconds.
    conf.insert_json5(
        "connect/retry",
        '{"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 1.5}',
    )
    return conf


@dataclass(frozen=True, slots=True)
class NodeOptions:
    """How the agent runs: ``mode`` ("sync" or "async"), ``timeout`` and ``start_timeout``
    (seconds), ``on_loss`` ("stop" or "continue"), the run id and the endpoints."""

    run: int
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    mode: str = "sync"
    timeout: float = 2.0
    start_timeout: float = 60.0
    on_loss: str = "stop"


class NeighbourLost(Exception):
    """A neighbour fell silent with ``on_loss = "stop"``."""


def _event(**fields) -> None:
    print(json.dumps(fields), flush=True)


class _Links:
    """The agent's Zenoh publishers, its inbox, and what it heard from whom and when."""

    def __init__(self, session, plan: AgentPlan, options: NodeOptions):
        import zenoh

        self.plan, self.options = plan, options
        self.key = plan_key(plan)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.pending: dict = {}  # (kind, round, position) -> (values, sent_at)
        self.heard = np.full(len(plan.neighbours), np.nan)  # last time anything came
        self.lost: dict[int, int] = {}  # position -> round it was noticed in
        self.dropped: Counter = Counter()
        # Replays: the newest round accepted per (position, kind), the newest heartbeat's
        # sent_at per position, the round being gathered (sync), this agent's last sent_at.
        self.newest: dict[tuple[int, Kind], int] = {}
        self.beat_at = np.full(len(plan.neighbours), -np.inf)
        self.floor = 0
        # A plan set may be started again: a message stamped before this process began,
        # less one timeout for clocks that differ between hosts, is a recording of an
        # earlier run of the same plans, not this run's.
        self.since = time.time() - options.timeout
        self.stamp = 0.0
        self.delays: list[float] = []
        self.counts = Counter()
        self.pubs = []
        self.subs = []
        for p, j in enumerate(plan.neighbours):
            # Reliable and blocking: a synchronous round must not lose a message to
            # congestion (Zenoh's default drops), and express: sent at once, not batched.
            self.pubs.append(session.declare_publisher(
                key(options.run, plan.index, int(j)), express=True,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE))  # fmt: skip
            self.subs.append(
                session.declare_subscriber(
                    key(options.run, int(j), plan.index),
                    lambda sample, p=p: self.inbox.put((p, sample.payload.to_bytes(), time.time())),
                )
            )
        self.last_sent = 0.0

    def send(self, kind: Kind, round: int, values: list[np.ndarray] | None) -> None:
        now = time.time()
        # Strictly increasing, even if the clock steps back: a receiver tells a
        # replayed heartbeat by it.
        self.stamp = max(now, math.nextafter(self.stamp, math.inf))
        for p, (link, pub) in enumerate(zip(self.plan.links, self.pubs, strict=True)):
            data = encode(kind, self.options.run, self.plan.index, link.peer, round, self.stamp,
                          None if values is None else values[p], key=self.key)  # fmt: skip
            pub.put(data)
            name = "heartbeat" if kind == Kind.HEARTBEAT else "sent"
            self.counts[f"{name}_messages"] += 1
            self.counts[f"{name}_bytes"] += len(data)
            if values is not None:
                self.counts["sent_floats"] += values[p].size
        self.last_sent = now

    def receive(self, wait: float) -> bool:
        """Take one message off the inbox (waiting up to ``wait`` s); False if none came."""
        try:
            p, data, at = self.inbox.get(timeout=max(wait, 0.0))
        except queue.Empty:
            return False
        plan = self.plan
        try:
            packet = decode(data, run=self.options.run, receiver=plan.index,
                            sender=int(plan.neighbours[p]), key=self.key)  # fmt: skip
            expected = plan.links[p].floats(
                packet.kind, packet.round, plan.dim, plan.input_dim, incoming=True
            )
            if len(packet.values) != expected:
                raise WireError("size", f"{len(packet.values)} floats, the link carries {expected}")
            self._fresh(p, packet)
        except WireError as exc:
            self.dropped[exc.reason] += 1
            return True
        self.heard[p] = at
        self.delays.append(at - packet.sent_at)
        self.counts["received_messages"] += 1
        self.counts["received_bytes"] += len(data)
        if packet.kind != Kind.HEARTBEAT:
            self.pending[(packet.kind, packet.round, p)] = (packet.values, packet.sent_at)
        return True

    def _fresh(self, p: int, packet) -> None:
        """Accept ``packet`` from position ``p`` as new, or raise ``replay`` (or ``late``)."""
        if packet.sent_at < self.since:
            raise WireError("replay", f"sent at {packet.sent_at}, before this run began")
        if packet.kind == Kind.HEARTBEAT:
            if not packet.sent_at > self.beat_at[p]:
                raise WireError("replay", f"a heartbeat sent at {packet.sent_at}, not newer")
            self.beat_at[p] = packet.sent_at
            return
        newest = self.newest.get((p, packet.kind), -1)
        if packet.round <= newest:
            raise WireError("replay", f"{packet.kind.name} of round {packet.round}, "
                                      f"round {newest} was accepted")  # fmt: skip
        if self.options.mode == "sync" and packet.round < self.floor:
            raise WireError("late", f"round {packet.round}, gathering round {self.floor}")
        self.newest[(p, packet.kind)] = packet.round

    def check_silence(self, round: int) -> None:
        """Mark (or, with ``on_loss = "stop"``, raise for) neighbours silent past the timeout."""
        now = time.time()
        for p, j in enumerate(self.plan.neighbours):
            if p in self.lost or not now - self.heard[p] > self.options.timeout:
                continue
            self.lost[p] = round
            silent = now - self.heard[p]
            _event(event="lost", agent=self.plan.index, neighbour=int(j), round=round,
                   silent=round_to(silent))  # fmt: skip
            if self.options.on_loss == "stop":
                raise NeighbourLost(f"neighbour {int(j)} silent for {silent:.2f} s")

    def gather(self, kind: Kind, round: int, take) -> None:
        """Wait until every live neighbour's ``kind`` message of ``round`` is in, handing each
        to ``take(kind, position, round, values)``."""
        beat = self.options.timeout / 4
        self.floor = round
        needed = {p for p in range(len(self.plan.neighbours)) if p not in self.lost}
        while True:
            for p in list(needed):
                got = self.pending.pop((kind, round, p), None)
                if got is not None:
                    take(kind, p, round, got[0])
                    needed.discard(p)
            needed -= set(self.lost)
            if not needed:
                return
            if time.time() - self.last_sent >= beat:
                self.send(Kind.HEARTBEAT, round, None)
            self.receive(beat)
            self.check_silence(round)


def plan_key(plan: AgentPlan) -> WireKey:
    """The key of ``plan``'s plan set; refuses a plan without a secret (no message could
    be authenticated)."""
    secret, plan_set = getattr(plan, "secret", b""), getattr(plan, "plan_set", b"")
    if len(secret) < 16 or len(plan_set) < 16:
        raise KhopInputError(
            f"agent {plan.label!r}: its plan holds no secret key (or no plan-set id), so its "
            "messages cannot be authenticated; make the plans again (agent_plans)"
        )
    return WireKey(secret, plan_set)


def round_to(x: float) -> float:
    return float(f"{x:.4g}")


def start(links: _Links, options: NodeOptions) -> None:
    """Heartbeat until every neighbour has been heard (its subscriptions are then in place)."""
    begin = time.time()
    while np.isnan(links.heard).any():
        if time.time() - begin > options.start_timeout:
            missing = [int(j) for j, h in zip(links.plan.neighbours, links.heard, strict=True)
                       if np.isnan(h)]  # fmt: skip
            raise NeighbourLost(
                f"never heard from neighbours {missing} in {options.start_timeout} s"
            )
        links.send(Kind.HEARTBEAT, 0, None)
        deadline = time.time() + 0.05
        while time.time() < deadline and links.receive(deadline - time.time()):
            pass


def run_node(plan: AgentPlan, options: NodeOptions, parts) -> int:
    """Run agent ``plan.index`` to the end of the run; returns its exit status.

    ``parts`` is the folder of its part files.  Status 0: the run completed;
    :data:`EXIT_LOST`: a neighbour fell silent and ``on_loss = "stop"``.
    """
    require_zenoh()
    import zenoh

    plan_key(plan)  # refuse a plan without a key before opening anything
    runtime = AgentRuntime(plan)
    writer = PartWriter(parts, plan)
    ages: list[float] = []
    status, reason = 0, "complete"
    began = time.time()
    done = 0
    try:
        session = zenoh.open(zenoh_config(list(options.listen), list(options.connect)))
    except Exception as exc:
        raise KhopInputError(f"agent {plan.label!r}: cannot open its endpoints: {exc}") from None
    links = _Links(session, plan, options)
    try:
        start(links, options)
        _event(event="ready", agent=plan.index, after=round_to(time.time() - began))
        stepper = _sync_rounds if options.mode == "sync" else _async_steps
        for step in stepper(runtime, links, writer, ages):
            done = step
    except NeighbourLost as exc:
        status, reason = EXIT_LOST, str(exc)
    except (KeyboardInterrupt, SystemExit) as exc:
        status, reason = 143, f"stopped ({type(exc).__name__})"
    finally:
        info = {
            "agent": plan.index,
            "mode": options.mode,
            "status": status,
            "reason": reason,
            "steps": done,
            "wall_time": time.time() - began,
            "lost": {str(int(plan.neighbours[p])): r for p, r in links.lost.items()},
            "dropped": dict(links.dropped),
            **links.counts,
        }
        writer.finish(info, links.delays, ages)
        session.close()
    _event(event="done", agent=plan.index, status=status, dropped=dict(links.dropped))
    return status


def _sync_rounds(runtime: AgentRuntime, links: _Links, writer: PartWriter, ages):
    """The synchronous rounds; yields the steps done."""
    plan = runtime.plan
    record = set(plan.record_at.tolist())
    last_event = 0.0
    for r in range(plan.steps_total + 1):
        links.send(Kind.STATE, r, runtime.state_values(r))
        links.gather(Kind.STATE, r, runtime.take)
        runtime.after_states(r)
        # Every round to the steps stream (the premises), the recorded ones to the samples too.
        writer.step(r, runtime.x, runtime.u, runtime.xhat, runtime.uhat, sample=r in record)
        if r == plan.steps_total:
            yield r
            return
        links.send(Kind.INPUT, r, runtime.input_values(r))
        links.gather(Kind.INPUT, r, runtime.take)
        runtime.after_inputs(r)
        if time.time() - last_event > PROGRESS_EVERY:
            last_event = time.time()
            _event(event="progress", agent=plan.index, round=r + 1)
        yield r + 1


def _async_steps(runtime: AgentRuntime, links: _Links, writer: PartWriter, ages):
    """Round 0 synchronously, then one step per ``dt`` of this agent's clock; yields steps."""
    plan = runtime.plan
    links.send(Kind.STATE, 0, runtime.state_values(0))
    links.gather(Kind.STATE, 0, runtime.take)
    runtime.control()
    links.send(Kind.INPUT, 0, runtime.input_values(0))
    links.gather(Kind.INPUT, 0, runtime.take)
    record = set(plan.record_at.tolist())
    held = np.full(len(plan.neighbours), time.time())  # send time of the values held
    newest = np.full(len(plan.neighbours), -1)
    clock = time.perf_counter()
    last_event = 0.0
    for k in range(plan.steps_total + 1):
        while links.receive(0.0):  # everything that has arrived
            pass
        for (kind, rnd, p), (values, sent_at) in links.pending.items():
            if kind == Kind.FULL and rnd > newest[p]:  # hold the newest of each neighbour
                runtime.take(Kind.FULL, p, rnd, values)
                newest[p], held[p] = rnd, sent_at
        links.pending.clear()
        links.check_silence(k)
        runtime.control()
        now = time.time()
        ages.extend((now - held).tolist())
        links.send(Kind.FULL, k, runtime.full_values())
        writer.step(k, runtime.x, runtime.u, runtime.xhat, runtime.uhat, sample=k in record)
        if k == plan.steps_total:
            yield k
            return
        runtime.advance()
        if time.time() - last_event > PROGRESS_EVERY:
            last_event = time.time()
            _event(event="progress", agent=plan.index, round=k + 1)
        clock += plan.dt
        pause = clock - time.perf_counter()
        if pause > 0:
            time.sleep(pause)
        yield k + 1


def main_entry(plan: AgentPlan, options: NodeOptions, parts) -> int:
    """What ``khop agent`` calls: run, then exit status (SIGTERM ends the run cleanly)."""
    import signal

    def stop(signum, frame):
        raise SystemExit(143)

    signal.signal(signal.SIGTERM, stop)
    try:
        return run_node(plan, options, parts)
    finally:
        sys.stdout.flush()
