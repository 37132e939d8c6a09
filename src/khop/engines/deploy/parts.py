"""What each deployed agent leaves behind: its samples, its steps, its wire measures, its log.

An agent (``<label>`` below is ``agent-<index>``) appends each recorded
sample to ``<label>.samples`` as it goes (float64: the step, ``x_i`` (N),
``u_i`` (m), its ``xhat`` rows (N each) and its ``uhat`` rows (m each)), so
that an agent killed mid-run leaves every sample it finished; at its end it
writes ``<label>.json`` (counts, losses) and ``<label>.delays`` (float64
link delays, then message ages).  :func:`read_part` reads them back, a
trailing partial record ignored.  At its start it writes ``<label>.meta``
(JSON: its index, label, plan set, sample width and steps), so that parts
collected from several machines can be told to belong to one plan set.
:func:`merge_parts` merges the parts into one run, for ``khop deploy`` and
``khop merge`` (:mod:`khop.engines.deploy.launcher`).

Every step (not only the recorded ones) also goes to ``<label>.steps``, in
the layout of ``.samples``, for the premises measured at every step
(:mod:`khop.results.premises`): ``8 (1 + (1 + eta) (N + m))`` bytes per step per
agent (``eta`` its targets), so a long run's stream is as large as the
record of every step.  It is buffered, and flushed at each recorded sample,
so it always reaches at least as far as ``.samples``; a killed agent loses
only the steps since its last sample.  :func:`read_steps` reads a range of
it back, so the launcher replays a long stream in chunks.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from khop.engines.deploy.plan import AgentPlan
from khop.results.trajectory import step_times

__all__ = [
    "STEPS_BUFFER",
    "AgentPart",
    "PartWriter",
    "RunFacts",
    "common_samples",
    "facts_of_parts",
    "merge_parts",
    "part_meta",
    "premises_of_steps",
    "read_part",
    "read_steps",
    "sample_width",
    "split_rows",
    "steps_written",
]


def sample_width(plan: AgentPlan) -> int:
    """Floats per recorded sample: ``1 + (1 + eta) (N + m)``."""
    return 1 + (1 + len(plan.targets)) * (plan.dim + plan.input_dim)


#: Bytes of ``.steps`` an agent buffers between writes (flushed at each sample too).
STEPS_BUFFER = 1 << 16


def split_rows(rows: np.ndarray, plan: AgentPlan):
    """``x`` (shape (s, N)), ``u`` (s, m), ``xhat`` (s, eta, N) and ``uhat`` (s, eta, m) of
    rows of ``.samples`` or ``.steps`` (shape (s, width); column 0 is the step)."""
    dim, m, eta, s = plan.dim, plan.input_dim, len(plan.targets), len(rows)
    x = rows[:, 1 : 1 + dim]
    u = rows[:, 1 + dim : 1 + dim + m]
    est = rows[:, 1 + dim + m :]
    xhat = est[:, : eta * dim].reshape(s, eta, dim)
    uhat = est[:, eta * dim :].reshape(s, eta, m)
    return x, u, xhat, uhat


def _stem(folder: Path, index: int) -> Path:
    return Path(folder) / f"agent-{index}"


class PartWriter:
    """Appends one agent's steps and samples; writes its measures at the end."""

    def __init__(self, folder: Path, plan: AgentPlan):
        self.stem = _stem(folder, plan.index)
        self._file = open(self.stem.with_suffix(".samples"), "wb", buffering=0)  # noqa: SIM115
        self._steps = open(self.stem.with_suffix(".steps"), "wb", buffering=STEPS_BUFFER)  # noqa: SIM115
        dim, m, eta = plan.dim, plan.input_dim, len(plan.targets)
        self._row = np.empty(sample_width(plan), dtype="<f8")
        self._cut = np.cumsum([1, dim, m, eta * dim])  # where x, u, xhat, uhat end
        meta = {"index": plan.index, "label": plan.label, "plan_set": plan.plan_set.hex(),
                "width": sample_width(plan), "steps_total": plan.steps_total}  # fmt: skip
        self.stem.with_suffix(".meta").write_text(json.dumps(meta, default=str))

    def _fill(self, step: int, x, u, xhat, uhat) -> bytes:
        row, (a, b, c, d) = self._row, self._cut
        row[0], row[a:b], row[b:c] = step, np.ravel(x), np.ravel(u)
        row[c:d], row[d:] = np.ravel(xhat), np.ravel(uhat)
        return row.tobytes()

    def step(self, step: int, x, u, xhat, uhat, *, sample: bool = False) -> None:
        """Step ``step``'s rows to ``.steps``; with ``sample``, to ``.samples`` too."""
        data = self._fill(step, x, u, xhat, uhat)
        self._steps.write(data)  # buffered: a kill may lose the steps since the last sample
        if sample:
            self._steps.flush()  # first: the steps reach as far as the samples
            self._file.write(data)  # unbuffered: a kill loses no sample

    def sample(self, step: int, x, u, xhat, uhat) -> None:
        """A recorded sample alone (not in ``.steps``)."""
        self._file.write(self._fill(step, x, u, xhat, uhat))

    def finish(self, info: dict, delays, ages) -> None:
        """Write the measures (``info`` JSON, the delays and ages) and close."""
        self._file.close()
        self._steps.close()
        both = np.concatenate([np.asarray(delays, dtype="<f8"), np.asarray(ages, dtype="<f8")])
        self.stem.with_suffix(".delays").write_bytes(both.tobytes())
        info = {**info, "delays": len(delays), "ages": len(ages)}
        tmp = self.stem.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(info))
        tmp.replace(self.stem.with_suffix(".json"))


@dataclass(frozen=True, slots=True, eq=False)
class AgentPart:
    """One agent's samples and measures as read back.

    Attributes
    ----------
    steps : ndarray of int, shape (s,)
    x : ndarray, shape (s, N)
    u : ndarray, shape (s, m)
    xhat : ndarray, shape (s, eta, N)
    uhat : ndarray, shape (s, eta, m)
    info : dict or None
        None when the agent did not finish (killed).
    delays, ages : ndarray
        Seconds; empty when the agent did not finish.
    """

    steps: np.ndarray
    x: np.ndarray
    u: np.ndarray
    xhat: np.ndarray
    uhat: np.ndarray
    info: dict | None
    delays: np.ndarray
    ages: np.ndarray


def read_part(folder: Path, plan: AgentPlan) -> AgentPart:
    """Read agent ``plan.index``'s part from ``folder`` (what it managed to write)."""
    stem = _stem(folder, plan.index)
    path = stem.with_suffix(".samples")
    raw = np.fromfile(path, dtype="<f8") if path.exists() else np.empty(0)
    width = sample_width(plan)
    rows = raw[: len(raw) // width * width].reshape(-1, width)
    x, u, xhat, uhat = split_rows(rows, plan)
    meta = stem.with_suffix(".json")
    info = json.loads(meta.read_text()) if meta.exists() else None
    delays = ages = np.empty(0)
    if info is not None:
        both = np.fromfile(stem.with_suffix(".delays"), dtype="<f8")
        delays, ages = both[: info["delays"]], both[info["delays"] :]
    return AgentPart(rows[:, 0].astype(np.int64), x, u, xhat, uhat, info, delays, ages)


def part_meta(folder: Path, index: int) -> dict | None:
    """Agent ``index``'s ``.meta`` (index, label, plan set), or None if it has none."""
    path = _stem(folder, index).with_suffix(".meta")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def steps_written(folder: Path, plan: AgentPlan) -> int:
    """How many whole steps agent ``plan.index`` wrote to ``.steps``."""
    path = _stem(folder, plan.index).with_suffix(".steps")
    return path.stat().st_size // (8 * sample_width(plan)) if path.exists() else 0


def read_steps(folder: Path, plan: AgentPlan, start: int, stop: int) -> np.ndarray:
    """Rows ``start:stop`` of agent ``plan.index``'s ``.steps``, shape (rows, width), as float64.

    Only those rows are read (a long stream is replayed chunk by chunk);
    fewer come back where the stream ends sooner.
    """
    width = sample_width(plan)
    path = _stem(folder, plan.index).with_suffix(".steps")
    count = min(stop, steps_written(folder, plan)) - start
    if count <= 0:
        return np.empty((0, width))
    raw = np.fromfile(path, dtype="<f8", count=count * width, offset=8 * width * start)
    return raw.reshape(count, width)


# ------------------------------------------------------------------ merge
@dataclass
class RunFacts:
    """How a deployed run went, for its ``engine`` record (:func:`merge_parts`).

    ``lost`` holds ``{"index", "agent", "round", "noticed_by", "after"}`` per
    lost agent; ``rounds`` each agent's last round; ``wall`` the seconds from
    the launch to the merge and ``span`` those of the rounds (``None``: ``wall``).
    """

    mode: str
    timeout: float
    on_loss: str
    outcome: str = "complete"
    lost: list = field(default_factory=list)
    failure: str | None = None
    processes: int = 0
    rounds: np.ndarray | None = None
    wall: float = 0.0
    span: float | None = None


def facts_of_parts(plans, parts, mode: str, timeout: float, on_loss: str) -> RunFacts:
    """How a run went, from what each agent wrote at its end (nothing: it was killed).

    ``mode`` is the run's unless the parts say; a lost agent's ``after`` is
    the ``timeout`` (the parts do not record the silence each neighbour measured).
    """
    infos = [p.info for p in parts]
    lost: dict[int, dict] = {}
    for plan, info in zip(plans, infos, strict=True):
        for who, rnd in (info or {}).get("lost", {}).items():
            entry = lost.setdefault(int(who), {
                "index": int(who), "agent": plans[int(who)].label, "round": int(rnd),
                "noticed_by": [], "after": float(timeout)})  # fmt: skip
            entry["noticed_by"].append(plan.label)
            entry["round"] = min(entry["round"], int(rnd))
    statuses = [None if i is None else i.get("status") for i in infos]
    failure = None
    if lost:
        outcome = "lost" if on_loss == "stop" else "degraded"
    elif all(s == 0 for s in statuses):
        outcome = "complete"
    elif all(s in (0, 143) for s in statuses):
        outcome = "interrupted"
    else:
        outcome = "failed"
        at = next(i for i, s in enumerate(statuses) if s not in (0, 143))
        how = "left no measures" if statuses[at] is None else f"ended with status {statuses[at]}"
        failure = f"agent {plans[at].label!r} {how}"
    rounds = np.array([i["steps"] if i else (int(p.steps[-1]) if len(p.steps) else 0)
                       for i, p in zip(infos, parts, strict=True)])  # fmt: skip
    modes = {i["mode"] for i in infos if i and "mode" in i}
    walls = [i["wall_time"] for i in infos if i and "wall_time" in i]
    return RunFacts(
        mode=modes.pop() if len(modes) == 1 else mode, timeout=timeout, on_loss=on_loss,
        outcome=outcome, lost=sorted(lost.values(), key=lambda e: e["round"]), failure=failure,
        processes=len(plans), rounds=rounds, wall=max(walls, default=0.0),
    )  # fmt: skip


def merge_parts(system, plans, folder: Path, recorder, facts: RunFacts, *, parts=None):
    """Feed ``recorder`` the samples of one run from the parts in ``folder``; close it.

    A run that stopped keeps the samples every agent reached; a degraded
    one holds each lost agent at its last sample (what its neighbours
    used).  The premises are replayed from the ``.steps`` streams.
    ``parts`` are the parts already read (:func:`read_part`), if they were.
    Returns what ``recorder.close`` returns.
    """
    from khop.engines.deploy.engine import gather_sample

    if parts is None:
        parts = [read_part(folder, plan) for plan in plans]
    record_at = plans[0].record_at
    count, held = common_samples(parts, facts)
    complete = facts.outcome in ("complete", "degraded") and count == len(record_at)
    times = step_times(record_at, system.scenario.simulation.dt)
    n_pairs, dim, m = system.structure.n_pairs, system.team.dim, system.team.input_dim
    for s in range(count):
        rows = []
        for part in parts:
            at = min(s, len(part.steps) - 1)
            rows.append((part.x[at], part.u[at], part.xhat[at], part.uhat[at]))
        recorder.record(s, times[s], *gather_sample(plans, rows, n_pairs, dim, m))
    steps = int(record_at[count - 1]) if count else 0
    recorder.engine_info = _info(plans, parts, facts, steps)
    recorder.premises = premises_of_steps(system, plans, folder, held)
    return recorder.close(steps, facts.wall, complete)


def common_samples(parts, facts: RunFacts) -> tuple[int, set]:
    """The samples a merge records (the fewest any agent wrote, the lost agents of a degraded
    run aside: they are held at their last), and those lost agents' indices."""
    have = np.array([len(p.steps) for p in parts])
    held = {e["index"] for e in facts.lost} if facts.outcome == "degraded" else set()
    alive = [i for i in range(len(parts)) if i not in held]
    return (int(have[alive].min()) if alive else 0), held


def _info(plans, parts, facts: RunFacts, steps: int) -> dict:
    from khop.engines.deploy.engine import wire_summary

    infos = [p.info or {} for p in parts]
    delays = np.concatenate([p.delays for p in parts]) if parts else np.empty(0)
    ages = np.concatenate([p.ages for p in parts]) if parts else np.empty(0)
    stepping = [i.get("wall_time", np.nan) for i in infos]
    rounds = np.zeros(len(plans)) if facts.rounds is None else facts.rounds
    slowest = (
        int(np.argmin(rounds)) if facts.outcome != "complete" else int(np.nanargmax(stepping))
    )
    dropped: Counter = Counter()
    for i in infos:
        dropped.update(i.get("dropped", {}))
    span = max(facts.wall if facts.span is None else facts.span, 1e-9)
    return {
        "name": "deploy",
        "mode": facts.mode,
        "agents": len(plans),
        "processes": facts.processes,
        "outcome": facts.outcome,
        "degraded": facts.outcome == "degraded",
        "lost": [{k: v for k, v in e.items() if k != "index"} for e in facts.lost],
        "failure": facts.failure,
        "timeout": facts.timeout,
        "on_loss": facts.on_loss,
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


def premises_of_steps(system, plans, folder: Path, held: set, *, batch: int | None = None):
    """The premises measured over the steps every agent wrote (``.steps``), or None if none.

    The steps ``0 .. m - 1``, ``m`` the fewest any agent not in ``held``
    wrote, are replayed through a :func:`~khop.results.premises.monitor_for`
    monitor in the 1-process layout (as
    :func:`~khop.engines.deploy.engine.gather_sample` lays out a sample), a
    chunk (of about ``batch`` bytes, default ``BATCH_BYTES``) at a time; an
    agent in ``held`` (lost in a degraded run) is held at its last step, as
    its samples are.
    """
    from khop.results.premises import BATCH_BYTES, monitor_for

    n_pairs, dim, width_u = system.structure.n_pairs, system.team.dim, system.team.input_dim
    have = np.array([steps_written(folder, plan) for plan in plans])
    alive = [i for i in range(len(plans)) if i not in held]
    count = int(have[alive].min()) if alive else 0
    if count == 0 or (held and have[sorted(held)].min() == 0):
        return None  # nothing measured (or a lost agent left no step to hold)
    monitor = monitor_for(system, plans[0].record_at)
    width = sum(sample_width(plan) for plan in plans)
    chunk = int(max(64, (BATCH_BYTES if batch is None else batch) // (8 * width)))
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
