"""``khop deploy``: one ``khop agent`` process per agent on this machine, merged into one run.

The launcher builds the scenario once, hands each agent its own
:class:`~khop.engines.deploy.plan.AgentPlan` (a file in a private folder: the static
facts the agent would otherwise derive from the scenario itself), picks a
free TCP port on 127.0.0.1 for each, and starts the agents, each linked
only to its neighbours (agent ``i`` listens on its port and connects to the
ports of its lower-numbered neighbours).  It reads their events (progress,
losses) from their stdout, and when they end merges their parts into the
samples of one run, fed to the same recorder as ``khop run``'s, so the
folder (``results.nc`` with ``engine = "deploy"``, ``summary.json``,
figures, report) is the same; the steps every agent wrote (``.steps``,
:mod:`khop.engines.deploy.parts`) are replayed through a premise monitor,
so the premises are measured at every step as on one process.

Every agent is started in its own session with ``PR_SET_PDEATHSIG`` (it
dies with the launcher), and the launcher ends every agent it started
before it returns, fails or is interrupted: no process is left behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from khop.engines.deploy.engine import check_per_agent, gather_sample, wire_summary
from khop.engines.deploy.node import EXIT_LOST, require_zenoh
from khop.engines.deploy.parts import (
    read_part,
    read_steps,
    sample_width,
    split_rows,
    steps_written,
)
from khop.engines.deploy.plan import agent_plans, write_plan
from khop.results.premises import BATCH_BYTES, monitor_for
from khop.results.trajectory import check_run, step_times

__all__ = ["DeployEngine", "DeployOptions", "free_ports"]


def free_ports(count: int) -> list[int]:
    """``count`` TCP ports on 127.0.0.1 that are free now (held together, so all differ)."""
    held = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            held.append(s)
        return [s.getsockname()[1] for s in held]
    finally:
        for s in held:
            s.close()


@dataclass(frozen=True, slots=True)
class DeployOptions:
    """``mode``, ``timeout`` (s), ``on_loss`` and how long agents may take to start (s)."""

    mode: str = "sync"
    timeout: float = 2.0
    on_loss: str = "stop"
    start_timeout: float = 120.0


def _die_with_parent() -> None:  # pragma: no cover - runs in the child
    """Linux: the agent gets SIGKILL if the launcher dies (no orphan is left running)."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


@dataclass
class DeployEngine:
    """The engine of ``khop deploy`` (:class:`khop.engines.run.Engine`): launch, watch, merge.

    After the run, ``outcome`` says how it ended: ``"complete"``, ``"degraded"``
    (agents were lost and the others went on) or ``"lost"`` (stopped), and
    ``lost`` lists ``{"agent", "round", "noticed_by", "after"}`` per lost agent.
    """

    scenario_arg: str
    options: DeployOptions
    on_event: object = None  # callable(dict) for each agent event, or None
    outcome: str = "complete"
    lost: list = field(default_factory=list)
    processes: list = field(default_factory=list)

    name = "deploy"

    def check(self, system) -> None:
        """Refuse what the agents cannot run, and what no run can (see ``Engine.check``)."""
        check_per_agent(system, "khop deploy")
        require_zenoh()
        check_run(system)

    def run(self, system, recorder, progress):
        """Launch the agents, follow them, merge their parts into ``recorder``."""
        plans = agent_plans(system)
        folder = Path(tempfile.mkdtemp(prefix="khop-deploy-"))
        began = time.time()
        rounds = np.zeros(len(plans), dtype=np.int64)
        try:
            self._launch(plans, folder)
            self._watch(plans, progress, rounds)
            return self._merge(system, plans, folder, recorder, rounds, time.time() - began)
        except BaseException:  # Ctrl-C, SIGTERM: end the agents, keep what they wrote
            self.stop_all()
            if self.outcome == "complete":
                self.outcome = "interrupted"
            with contextlib.suppress(Exception):
                self._merge(system, plans, folder, recorder, rounds, time.time() - began)
            raise
        finally:
            self.stop_all()
            if not os.environ.get("KHOP_DEPLOY_KEEP"):  # keep the parts and logs to debug
                shutil.rmtree(folder, ignore_errors=True)

    # ------------------------------------------------------------ launch
    def _launch(self, plans, folder: Path) -> None:
        ports = free_ports(len(plans))
        run = int.from_bytes(os.urandom(4), "little")
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        for plan in plans:
            path = folder / f"plan-{plan.index}.pickle"
            write_plan(plan, path)
            connect = [f"tcp/127.0.0.1:{ports[j]}" for j in plan.neighbours if j < plan.index]
            cmd = [sys.executable, "-m", "khop", "agent", self.scenario_arg,
                   "--id", str(plan.label), "--plan", str(path), "--run", f"{run:08x}",
                   "--listen", f"tcp/127.0.0.1:{ports[plan.index]}",
                   "--mode", self.options.mode, "--timeout", repr(self.options.timeout),
                   "--on-loss", self.options.on_loss, "--parts", str(folder),
                   "--start-timeout", repr(self.options.start_timeout)]  # fmt: skip
            if connect:
                cmd += ["--connect", *connect]
            log = open(folder / f"agent-{plan.index}.log", "wb")  # noqa: SIM115
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log,
                                    stdin=subprocess.DEVNULL, start_new_session=True,
                                    preexec_fn=_die_with_parent)  # fmt: skip
            log.close()
            self.processes.append(proc)
            threading.Thread(target=self._read, args=(plan.index, proc), daemon=True).start()

    def _read(self, index: int, proc) -> None:
        for line in proc.stdout:
            with contextlib.suppress(ValueError):
                self.events.put(json.loads(line))
        self.events.put({"event": "exit", "agent": index})

    # ------------------------------------------------------------- watch
    def _watch(self, plans, progress, rounds: np.ndarray) -> None:
        """Follow the agents until all have exited, keeping each one's last round in ``rounds``.

        An agent that dies is reported by its neighbours within the timeout
        (as it would be on robots, where no launcher watches); only if none
        does within twice that is the run ended as failed.
        """
        n, total = len(plans), plans[0].steps_total
        exited = np.zeros(n, dtype=bool)
        self.ready_at = None
        ready = 0
        died: dict[int, tuple[float, int]] = {}  # agent -> (when, status), unexplained
        while not exited.all():
            if died and not self.lost and self.outcome != "failed":
                agent, (when, code) = next(iter(died.items()))
                if time.time() - when > 2 * self.options.timeout + 1.0:
                    self.outcome = "failed"
                    self.failure = f"agent {plans[agent].label!r} exited with status {code}"
                    self.stop_all()
            try:
                ev = self.events.get(timeout=0.2)
            except queue.Empty:
                continue
            if self.on_event is not None:
                self.on_event(ev)
            kind, agent = ev.get("event"), int(ev.get("agent", -1))
            if kind == "ready":
                ready += 1
                if ready == n:
                    self.ready_at = time.time()
            elif kind == "progress":
                rounds[agent] = max(rounds[agent], int(ev["round"]))
                if progress is not None:
                    progress(int(rounds.min()), total)
            elif kind == "lost":
                self._note_loss(plans, ev)
                if self.options.on_loss == "stop":
                    self.stop_all()
            elif kind == "exit":
                exited[agent] = True
                code = self.processes[agent].wait()
                if code == 0:
                    rounds[agent] = total
                elif code != EXIT_LOST and not self.lost:  # not a loss it reported
                    died[agent] = (time.time(), code)

    def _note_loss(self, plans, ev) -> None:
        who = int(ev["neighbour"])
        for entry in self.lost:
            if entry["index"] == who:
                entry["noticed_by"].append(plans[int(ev["agent"])].label)
                return
        self.lost.append(
            {"index": who, "agent": plans[who].label, "round": int(ev["round"]),
             "noticed_by": [plans[int(ev["agent"])].label], "after": float(ev["silent"])}
        )  # fmt: skip
        self.outcome = "lost" if self.options.on_loss == "stop" else "degraded"

    def stop_all(self) -> None:
        """SIGTERM every agent still running, then SIGKILL what is left after 3 s."""
        for proc in self.processes:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.terminate()
        deadline = time.time() + 3.0
        for proc in self.processes:
            try:
                proc.wait(timeout=max(0.0, deadline - time.time()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()

    # ------------------------------------------------------------- merge
    def _merge(self, system, plans, folder, recorder, rounds, wall):
        parts = [read_part(folder, plan) for plan in plans]
        record_at = plans[0].record_at
        have = np.array([len(p.steps) for p in parts])
        held = {e["index"] for e in self.lost} if self.outcome == "degraded" else set()
        # A run that stopped keeps the samples every agent reached; a degraded one
        # holds each lost agent at its last sample (what its neighbours used).
        alive = [i for i in range(len(plans)) if i not in held]
        count = int(have[alive].min()) if alive else 0
        complete = self.outcome in ("complete", "degraded") and count == len(record_at)
        times = step_times(record_at, system.scenario.simulation.dt)
        n_pairs, dim, m = system.structure.n_pairs, system.team.dim, system.team.input_dim
        for s in range(count):
            rows = []
            for part in parts:
                at = min(s, len(part.steps) - 1)
                rows.append((part.x[at], part.u[at], part.xhat[at], part.uhat[at]))
            recorder.record(s, times[s], *gather_sample(plans, rows, n_pairs, dim, m))
        steps = int(record_at[count - 1]) if count else 0
        recorder.engine_info = self._info(plans, parts, rounds, wall, steps)
        recorder.premises = _premises(system, plans, folder, held)
        return recorder.close(steps, wall, complete)

    def _info(self, plans, parts, rounds, wall, steps) -> dict:
        infos = [p.info or {} for p in parts]
        delays = np.concatenate([p.delays for p in parts]) if parts else np.empty(0)
        ages = np.concatenate([p.ages for p in parts]) if parts else np.empty(0)
        stepping = [i.get("wall_time", np.nan) for i in infos]
        slowest = (
            int(np.argmin(rounds)) if self.outcome != "complete" else int(np.nanargmax(stepping))
        )
        dropped: Counter = Counter()
        for i in infos:
            dropped.update(i.get("dropped", {}))
        span = wall if self.ready_at is None else max(time.time() - self.ready_at, 1e-9)
        return {
            "name": "deploy",
            "mode": self.options.mode,
            "agents": len(plans),
            "processes": len(self.processes),
            "outcome": self.outcome,
            "degraded": self.outcome == "degraded",
            "lost": [{k: v for k, v in e.items() if k != "index"} for e in self.lost],
            "failure": getattr(self, "failure", None),
            "timeout": self.options.timeout,
            "on_loss": self.options.on_loss,
            "rounds_per_second": float(steps / span) if steps else 0.0,
            "slowest_agent": plans[slowest].label,
            "wire": wire_summary(
                plans,
                steps,
                *(
                    [i.get(name, 0) for i in infos]
                    for name in ("sent_messages", "sent_bytes", "sent_floats")
                ),
                heartbeats=sum(i.get("heartbeat_messages", 0) for i in infos),
                dropped=dropped,
            ),
            "link_delay_s": _quantiles(delays),
            "message_age_s": _quantiles(ages) if len(ages) else None,
        }


def _premises(system, plans, folder: Path, held: set):
    """The premises measured over the steps every agent wrote (``.steps``), or None if none.

    The steps ``0 .. m - 1``, ``m`` the fewest any agent not in ``held``
    wrote, are replayed through a :func:`~khop.results.premises.monitor_for`
    monitor in the 1-process layout (as :func:`gather_sample` lays out a
    sample), a chunk at a time; an agent in ``held`` (lost in a degraded
    run) is held at its last step, as its samples are.
    """
    n_pairs, dim, width_u = system.structure.n_pairs, system.team.dim, system.team.input_dim
    have = np.array([steps_written(folder, plan) for plan in plans])
    alive = [i for i in range(len(plans)) if i not in held]
    count = int(have[alive].min()) if alive else 0
    if count == 0 or (held and have[sorted(held)].min() == 0):
        return None  # nothing measured (or a lost agent left no step to hold)
    monitor = monitor_for(system, plans[0].record_at)
    width = sum(sample_width(plan) for plan in plans)
    chunk = int(max(64, BATCH_BYTES // (8 * width)))
    n = len(plans)
    for start in range(0, count, chunk):
        stop = min(start + chunk, count)
        m = stop - start
        x, u = np.empty((m, n, dim)), np.empty((m, n, width_u))
        xhat, uhat = np.empty((m, n_pairs, dim)), np.empty((m, n_pairs, width_u))
        for plan, written in zip(plans, have, strict=True):
            if stop <= written:
                rows = read_steps(folder, plan, start, stop)
            else:  # a lost agent past its last step: hold its last row
                last = int(written) - 1
                rows = read_steps(folder, plan, min(start, last), stop)
                rows = rows[np.minimum(np.arange(start, stop), last) - min(start, last)]
            px, pu, pxhat, puhat = split_rows(rows, plan)
            x[:, plan.index], u[:, plan.index] = px, pu
            xhat[:, plan.pair_rows], uhat[:, plan.pair_rows] = pxhat, puhat
        for j in range(m):
            monitor.update(start + j, x[j], u[j], xhat[j], uhat[j])
    return monitor.finish()


def _quantiles(values) -> dict:
    v = np.asarray(values, dtype=float)
    if not len(v):
        return {"median": None, "p99": None, "max": None, "count": 0}
    return {
        "median": float(np.median(v)),
        "p99": float(np.quantile(v, 0.99)),
        "max": float(v.max()),
        "count": int(len(v)),
    }
