"""What each deployed agent leaves behind: its samples, its wire measures, its log.

An agent appends each recorded sample to ``<label>.samples`` as it goes
(float64: the step, ``x_i``, ``u_i``, its ``xhat`` and ``uhat`` rows), so
that an agent killed mid-run leaves every sample it finished; at its end it
writes ``<label>.json`` (counts, losses) and ``<label>.delays`` (float64
link delays, then message ages).  :func:`read_part` reads them back, a
trailing partial record ignored.  The launcher (:mod:`khop.engines.deploy.launcher`)
merges the parts into one run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from khop.engines.deploy.plan import AgentPlan

__all__ = ["AgentPart", "PartWriter", "read_part", "sample_width"]


def sample_width(plan: AgentPlan) -> int:
    """Floats per recorded sample: ``1 + 2 N + 2 eta N``."""
    return 1 + 2 * plan.dim + 2 * len(plan.targets) * plan.dim


def _stem(folder: Path, index: int) -> Path:
    return Path(folder) / f"agent-{index}"


class PartWriter:
    """Appends one agent's samples; writes its measures at the end."""

    def __init__(self, folder: Path, plan: AgentPlan):
        self.stem = _stem(folder, plan.index)
        self._file = open(self.stem.with_suffix(".samples"), "wb", buffering=0)  # noqa: SIM115

    def sample(self, step: int, x, u, xhat, uhat) -> None:
        row = np.concatenate([[float(step)], x, u, np.ravel(xhat), np.ravel(uhat)])
        self._file.write(row.astype("<f8").tobytes())  # unbuffered: a kill loses no sample

    def finish(self, info: dict, delays, ages) -> None:
        """Write the measures (``info`` JSON, the delays and ages) and close."""
        self._file.close()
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
    x, u : ndarray, shape (s, N)
    xhat, uhat : ndarray, shape (s, eta, N)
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
    width, dim, eta = sample_width(plan), plan.dim, len(plan.targets)
    rows = raw[: len(raw) // width * width].reshape(-1, width)
    x = rows[:, 1 : 1 + dim]
    u = rows[:, 1 + dim : 1 + 2 * dim]
    est = rows[:, 1 + 2 * dim :]
    xhat = est[:, : eta * dim].reshape(len(rows), eta, dim)
    uhat = est[:, eta * dim :].reshape(len(rows), eta, dim)
    meta = stem.with_suffix(".json")
    info = json.loads(meta.read_text()) if meta.exists() else None
    delays = ages = np.empty(0)
    if info is not None:
        both = np.fromfile(stem.with_suffix(".delays"), dtype="<f8")
        delays, ages = both[: info["delays"]], both[info["delays"] :]
    return AgentPart(rows[:, 0].astype(np.int64), x, u, xhat, uhat, info, delays, ages)
