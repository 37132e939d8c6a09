"""``khop deploy``: one ``khop agent`` process per agent on this machine, merged into one run.

The launcher builds the scenario once, picks a free TCP port on 127.0.0.1
for each agent, writes every agent's plan file (:func:`write_plan_set`, as
``khop plan`` does, with the endpoints filled in) into a private folder and
starts ``khop agent PLAN --listen EP --connect EP...`` per agent, each
linked only to its neighbours (agent ``i`` listens on its port and connects
to the ports of its lower-numbered neighbours).  It reads their events (progress,
losses) from their stdout, and when they end merges their parts into the
samples of one run, fed to the same recorder as ``khop run``'s, so the
folder (``results.nc`` with ``engine = "deploy"``, ``summary.json``,
figures, report) is the same; the steps every agent wrote (``.steps``,
:mod:`khop.engines.deploy.parts`) are replayed through a premise monitor,
so the premises are measured at every step as on one process.
:class:`MergeEngine` (``khop merge``) does that merge alone, on parts
collected from agents started anywhere.

Every agent is started in its own session with ``PR_SET_PDEATHSIG`` (it
dies with the launcher), and the launcher ends every agent it started
before it returns, fails or is interrupted: no process is left behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from khop.engines.deploy.engine import check_per_agent
from khop.engines.deploy.node import EXIT_LOST, require_zenoh
from khop.engines.deploy.parts import (
    RunFacts,
    common_samples,
    facts_of_parts,
    merge_parts,
    part_meta,
    read_part,
    sample_width,
)
from khop.engines.deploy.plan import agent_plans
from khop.engines.deploy.plan_file import RunParams, run_of, write_plan
from khop.errors import KhopInputError
from khop.results.result import MIN_PARTIAL_SAMPLES
from khop.results.trajectory import check_run

__all__ = [
    "INDEX_FILE",
    "DeployEngine",
    "DeployOptions",
    "MergeEngine",
    "free_ports",
    "in_a_plan_set",
    "plan_file_names",
    "read_index",
    "write_plan_set",
]

#: The index of a plan set (``khop plan``): its agents, their files and neighbours.
INDEX_FILE = "index.json"
#: A plan file's suffix.
PLAN_SUFFIX = ".plan"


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

    scenario_arg: str  # the scenario as given (the agents read their plan files instead)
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
            self._launch(system, plans, folder)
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
    def _launch(self, system, plans, folder: Path) -> None:
        """Write the plan set into ``folder/plans`` with the endpoints, start one agent each."""
        endpoints = [f"tcp/127.0.0.1:{port}" for port in free_ports(len(plans))]
        run = RunParams(None, self.options.mode, self.options.timeout, self.options.on_loss,
                        system.scenario.name)  # fmt: skip
        files = write_plan_set(system, folder / "plans", run, plans=plans, endpoints=endpoints)
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        for plan in plans:
            connect = [endpoints[j] for j in dialled(plan)]
            cmd = [sys.executable, "-m", "khop", "agent", str(files[plan.index]),
                   "--listen", endpoints[plan.index], "--parts", str(folder),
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
        ready_at = getattr(self, "ready_at", None)  # None: not every agent got ready
        span = None if ready_at is None else max(time.time() - ready_at, 1e-9)
        facts = RunFacts(
            mode=self.options.mode, timeout=self.options.timeout, on_loss=self.options.on_loss,
            outcome=self.outcome, lost=self.lost, failure=getattr(self, "failure", None),
            processes=len(self.processes), rounds=rounds, wall=wall, span=span,
        )  # fmt: skip
        return merge_parts(system, plans, folder, recorder, facts)


# ------------------------------------------------------------------ plan sets
def plan_file_names(labels) -> list[str]:
    """One file name per agent, ``agent-<label>.plan``: the label with every character but
    letters, digits, ``.``, ``_`` and ``-`` made ``_``, and ``-<index>`` added where two would
    meet (case aside)."""
    names, used = [], set()
    for i, label in enumerate(labels):
        stem = "agent-" + re.sub(r"[^A-Za-z0-9._-]", "_", str(label))[:100]
        while stem.lower() in used:
            stem += f"-{i}"
        used.add(stem.lower())
        names.append(stem + PLAN_SUFFIX)
    return names


def in_a_plan_set(name: str) -> bool:
    """Whether ``name`` is an entry of a plan set's folder (a plan file, the index)."""
    return name == INDEX_FILE or name.endswith(PLAN_SUFFIX)


def dialled(plan) -> list[int]:
    """Whom an agent dials: its lower-numbered neighbours (the others dial it)."""
    return [int(j) for j in plan.neighbours if j < plan.index]


def write_plan_set(system, folder: Path, run: RunParams, *, plans=None, endpoints=None) -> dict:
    """Every agent's plan file, from one :func:`agent_plans` call, and :data:`INDEX_FILE`.

    ``run``'s ``run`` ``None`` is the plan set's own id (its first 4 bytes).
    ``endpoints`` (one per agent, optional) fills each plan's ``listen``, its
    neighbours' endpoints and its ``connect`` (its lower-numbered
    neighbours'); without, they are left to ``khop agent --listen
    --connect``.  The folder is written fresh and swapped in
    (:func:`khop.results.folder.write_folder`): an existing one is replaced
    only if it holds nothing but a plan set (``*.plan``, ``index.json``).

    Returns
    -------
    dict
        ``{"index": path, 0: path, 1: path, ...}``: the index, and each agent's plan by index.
    """
    from khop.results.files import write_json
    from khop.results.folder import write_folder

    plans = agent_plans(system) if plans is None else plans
    labels = list(system.network.labels)
    files = plan_file_names(labels)
    run = replace(run, run=run_of(plans[0].plan_set) if run.run is None else run.run)

    def write_all(tmp: Path) -> dict:
        out = {}
        for plan, name in zip(plans, files, strict=True):
            where = {}
            if endpoints is not None:
                where = {"listen": endpoints[plan.index],
                         "connect": [endpoints[j] for j in dialled(plan)],
                         "endpoints": [endpoints[int(j)] for j in plan.neighbours]}  # fmt: skip
            out[plan.index] = write_plan(plan, tmp / name, labels=labels, run=run, **where)
        sc = system.scenario
        index = {
            "format": "khop plan set",
            "version": 1,
            "plan_set": plans[0].plan_set.hex(),
            "run": f"{run.run:08x}",
            "mode": run.mode,
            "timeout": run.timeout,
            "on_loss": run.on_loss,
            "scenario": {"name": sc.name, "source": sc.source, "text": sc.text},
            "agents": [
                {"index": p.index, "label": p.label, "file": name,
                 "neighbours": [labels[int(j)] for j in p.neighbours],
                 "connect": [labels[j] for j in dialled(p)]}
                for p, name in zip(plans, files, strict=True)
            ],  # fmt: skip
        }
        return {"index": write_json(tmp / INDEX_FILE, index), **out}

    return write_folder(folder, write_all, owns=in_a_plan_set)


def read_index(folder: Path) -> dict:
    """The :data:`INDEX_FILE` of a plan set's folder (``khop plan``); one line if it is none."""
    path = Path(folder) / INDEX_FILE
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise KhopInputError(f"cannot read {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise KhopInputError(f"{path} is not JSON: {exc}") from None
    if not isinstance(index, dict) or index.get("format") != "khop plan set":
        raise KhopInputError(f"{path} is not the index of a plan set (khop plan)")
    if index.get("version") != 1:
        raise KhopInputError(f"{path} is a plan set of version {index.get('version')}; "
                             "this khop reads version 1")  # fmt: skip
    return index


# ------------------------------------------------------------------ khop merge
@dataclass
class MergeEngine:
    """The engine of ``khop merge``: the parts in ``parts`` merged as ``khop deploy`` would.

    The system is the one the plans were made from (built from the same
    scenario); ``plan_set`` (hex), when known from the plan set's index, is
    what every part's ``.meta`` must name.  ``mode``, ``timeout`` and
    ``on_loss`` are the run's (the plan set's, or the scenario's ``[deploy]``).
    """

    parts: Path
    mode: str = "sync"
    timeout: float = 2.0
    on_loss: str = "stop"
    plan_set: str | None = None

    name = "deploy"

    def check(self, system) -> None:
        """Refuse a system no agent could run, and parts missing or of another plan set."""
        check_per_agent(system, "khop merge")
        check_run(system)
        folder, labels = Path(self.parts), system.network.labels
        if not folder.is_dir():
            raise KhopInputError(f"parts folder {folder} is not a folder")
        missing = [repr(labels[i]) for i in range(len(labels))
                   if not (folder / f"agent-{i}.samples").exists()]  # fmt: skip
        if missing:
            raise KhopInputError(
                f"{folder} holds no part of agent {', '.join(missing[:8])}"
                f"{', ...' if len(missing) > 8 else ''} (agent-<index>.samples, index from 0)"
            )
        metas = [part_meta(folder, i) for i in range(len(labels))]
        sets = {m.get("plan_set") for m in metas if m is not None}
        if self.plan_set is not None:
            sets.add(self.plan_set)
        if len(sets) > 1:
            raise KhopInputError(f"the parts in {folder} come from {len(sets)} plan sets, not one "
                                 "(agent-<index>.meta; the plan set's index.json)")  # fmt: skip
        self._plans = agent_plans(system)
        for plan, m in zip(self._plans, metas, strict=True):
            want = {"index": plan.index, "label": plan.label, "width": sample_width(plan),
                    "steps_total": plan.steps_total}  # fmt: skip
            if m is not None and {k: m.get(k) for k in want} != want:
                raise KhopInputError(
                    f"{folder}: agent-{plan.index}.meta is not agent {plan.label!r} of "
                    f"{system.scenario.source} (another scenario's part?)"
                )

        self._parts = [read_part(folder, plan) for plan in self._plans]
        self._facts = facts_of_parts(self._plans, self._parts, self.mode, self.timeout,
                                     self.on_loss)  # fmt: skip
        count, held = common_samples(self._parts, self._facts)
        if count < MIN_PARTIAL_SAMPLES or any(len(self._parts[i].steps) == 0 for i in held):
            fewest = min(range(len(labels)), key=lambda i: len(self._parts[i].steps))
            raise KhopInputError(
                f"the parts in {folder} hold {count} samples every agent reached (agent "
                f"{labels[fewest]!r} wrote {len(self._parts[fewest].steps)}): nothing to merge"
            )

    def run(self, system, recorder, progress):
        return merge_parts(system, self._plans, self.parts, recorder, self._facts,
                           parts=self._parts)  # fmt: skip
