"""What each deployed agent leaves behind: its samples, its steps, its wire measures, its log.

An agent appends each recorded sample to ``<label>.samples`` as it goes
(float64: the step, ``x_i`` (N), ``u_i`` (m), its ``xhat`` rows (N each) and its
``uhat`` rows (m each)), so
that an agent killed mid-run leaves every sample it finished; at its end it
writes ``<label>.json`` (counts, losses) and ``<label>.delays`` (float64
link delays, then message ages).  :func:`read_part` reads them back, a
trailing partial record ignored.  The launcher (:mod:`khop.engines.deploy.launcher`)
merges the parts into one run.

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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khop.engines.deploy.plan import AgentPlan

__all__ = [
    "STEPS_BUFFER",
    "AgentPart",
    "PartWriter",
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
