"""What a run will take: its steps, its recorded samples and its memory, known early.

A run's memory is dominated by what grows with its pairs: the estimates, the
innovation terms, the blocks ``M_l`` and their spectra, the Euler kernel's
layout and buffers.  :func:`run_memory` models the peak resident set of a
whole ``khop run`` (set-up, steps, summary, figures) as

    ``BASE + AGENT * n + pairs * (PAIR + PAIR_COMPONENT * (N + m)) + recorded``

with constants measured by ``benchmarks/scale.py --memory`` (see
docs/performance.md), and :func:`check_memory` compares it with what the
machine had for khop when khop started (:func:`machine_memory`), not with
what is left once khop's own arrays are built: those would count twice.
``build_system`` makes the check as soon as the pair count is known, after
the k-hop sets and before anything that grows with the pairs, so that a
network too large for the machine is refused in seconds, not minutes.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from khop.errors import KhopInputError

__all__ = [  # fmt: skip
    "FLOAT_BYTES", "RunEstimate", "pair_count_check", "scenario_estimate", "agent_record_bytes",
    "agent_sample_bytes", "file_values_budget", "measures_bytes", "measures_sample_bytes",
    "MemoryEstimate", "available_memory", "check_memory", "human_bytes", "machine_memory",
    "recorded_bytes", "recorded_steps", "run_length", "run_memory", "sample_count",
]

#: Bytes of one recorded value (float64; labels and indices are not per sample).
FLOAT_BYTES = 8
#: The interpreter, numpy, scipy, matplotlib and khop's own modules, with room for a
#: small run's figures (``benchmarks/scale.py --memory``).
BASE_BYTES = 300 * 2**20
#: Per agent: its state, input, design values, summary row and per-agent measures.
AGENT_BYTES = 2_000
#: Per (estimator, target) pair, whatever the state's width: its innovation terms
#: (about 6.6 at mean degree 8), its block's nonzeros, indices, eigenvalue and pins.
PAIR_BYTES = 300
#: Per pair and per component of ``x`` or ``u``: the estimates, the Euler kernel's
#: buffers and a step's temporaries.
PAIR_COMPONENT_BYTES = 40

#: What a results folder holds per agent besides the recorded samples: its row of
#: verdicts (``summary.json`` or ``agents.csv``) and its design values in ``results.nc``.
WRITTEN_AGENT_BYTES = 1_000
#: The figures and the report of any run.
WRITTEN_BASE_BYTES = 2 * 2**20


@dataclass(frozen=True, slots=True)
class MemoryEstimate:
    """The modelled peak of a run, in bytes: the loop's part and the recorded samples."""

    loop: int
    recorded: int

    @property
    def total(self) -> int:
        return self.loop + self.recorded


def run_memory(n: int, n_pairs: int, dim: int, input_dim: int, recorded: int) -> MemoryEstimate:
    """The modelled peak resident set of a run (see the module's formula).

    Parameters
    ----------
    n, n_pairs : int
        Agents and (estimator, target) pairs.
    dim, input_dim : int
        ``N`` and ``m``.
    recorded : int
        Bytes of the recorded samples the run holds.
    """
    loop = (
        BASE_BYTES
        + AGENT_BYTES * n
        + n_pairs * (PAIR_BYTES + PAIR_COMPONENT_BYTES * (dim + input_dim))
    )
    return MemoryEstimate(loop=int(loop), recorded=int(recorded))


def agent_sample_bytes(
    block_sizes: np.ndarray, dim: int, input_dim: int | None = None
) -> np.ndarray:
    """Bytes one sample of each agent's full arrays takes: ``x_l, u_l`` and its estimates.

    Parameters
    ----------
    block_sizes : ndarray of int, shape (n,)
        ``|K_l|``, the estimators of each agent (:meth:`PairStructure.block_sizes`).
    dim : int
        ``N``.
    input_dim : int, optional
        ``m`` (default ``N``).

    Returns
    -------
    ndarray of int, shape (n,)
        ``(N + m) (1 + |K_l|)`` values of :data:`FLOAT_BYTES` each.
    """
    width = dim + (dim if input_dim is None else input_dim)
    return width * (1 + np.asarray(block_sizes, dtype=np.int64)) * FLOAT_BYTES


#: Per recorded agent and pair, once per file: the agent's label, and each pair's index,
#: estimator and target along ``recorded_pair`` (int64).
COORD_BYTES = 8


def agent_record_bytes(
    block_sizes: np.ndarray, dim: int, input_dim: int | None, samples: int
) -> np.ndarray:
    """Bytes each agent's full arrays take in a results file of ``samples`` samples.

    Its samples (:func:`agent_sample_bytes`) and, once, the coordinates that
    name them: its label and, per estimate of it, the pair's index,
    estimator and target, ``(1 + 3 |K_l|)`` values of :data:`COORD_BYTES`.
    With few samples the coordinates weigh as much as a sample or two.

    Returns
    -------
    ndarray of int, shape (n,)
    """
    sizes = np.asarray(block_sizes, dtype=np.int64)
    coords = (1 + 3 * sizes) * COORD_BYTES
    return samples * agent_sample_bytes(sizes, dim, input_dim) + coords


#: Per agent, once per file: its label and its six design values (``omega, theta, pi``
#: and their bounds), whatever else the file records.
AGENT_FILE_VALUES = 7


#: What a NetCDF (HDF5) file spends beyond its values: a fixed header; per variable its
#: chunk index (a share of the values, 3%); and the padding of each series' last chunk,
#: which HDF5 stores whole: at most one chunk (4 MiB, ``khop.results.files``) for each of
#: the six large series, or a tenth of a small file.
FILE_HEADER_BYTES = 64 * 2**10
FILE_SLACK = 0.03
FILE_PADDING_BYTES = 6 * 4 * 2**20


def file_values_budget(max_bytes: int) -> int:
    """The bytes of values a results file may hold so that the file stays under ``max_bytes``."""
    padding = min(FILE_PADDING_BYTES, max_bytes // 10)
    return max(0, int(max_bytes * (1 - FILE_SLACK)) - FILE_HEADER_BYTES - padding)


def measures_bytes(n: int, samples: int, dim: int = 0, edges: int = 0) -> int:
    """Bytes a results file holds for all ``n`` agents whatever else it keeps: per sample
    the measures (:func:`measures_sample_bytes`); once each agent's label, design values
    (:data:`AGENT_FILE_VALUES`) and final state (``dim``), and two indices per edge."""
    once = n * (AGENT_FILE_VALUES + dim) * FLOAT_BYTES + 2 * edges * COORD_BYTES
    return samples * measures_sample_bytes(n) + once


def measures_sample_bytes(n: int) -> int:
    """Bytes of what every sample records for all ``n`` agents, whatever else it keeps.

    The time, the state and input error norm of each agent, the objective
    error and the largest state and input magnitudes: ``2 n + 4`` values.
    """
    return (2 * n + 4) * FLOAT_BYTES


def recorded_bytes(measures: int, arrays: int, named: int, max_bytes: int) -> int:
    """Bytes of the samples a run records under ``[output] max_bytes``.

    Parameters
    ----------
    measures : int
        Every sample's measures of all agents (always recorded).
    arrays : int
        Every agent's full arrays over the samples.
    named : int
        The full arrays of the agents ``[output] agents`` names, kept whatever
        ``max_bytes`` says.
    max_bytes : int

    Returns
    -------
    int
        Everything where it fits in the file's values budget
        (:func:`file_values_budget`, the limit
        :func:`khop.results.trajectory.plan_recording` fills); otherwise that
        budget (filled with a sample of agents), or more where the named agents need it.
    """
    full, limit = measures + arrays, file_values_budget(max_bytes)
    return full if full <= limit else min(full, max(limit, measures + named))


def run_length(T: float, dt: float, record_every: int) -> tuple[int, np.ndarray]:
    """The steps a run takes, ``round(T / dt)`` (at least 1), and the recorded ones."""
    total = max(1, int(round(T / dt)))
    return total, recorded_steps(total, record_every)


def recorded_steps(total: int, record_every: int) -> np.ndarray:
    """Indices of the recorded steps: every ``record_every``-th, plus the last one."""
    at = np.arange(0, total + 1, record_every)
    return at if at[-1] == total else np.append(at, total)


def available_memory() -> int | None:
    """Bytes of memory the machine can give a new allocation now, or None if unknown.

    Linux's ``MemAvailable`` (free memory plus the caches it can drop); where
    there is no ``/proc/meminfo``, the free physical pages (an underestimate
    on systems that cache much).
    """
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _resident_bytes() -> int:
    """This process's resident set now (0 where ``/proc`` cannot say)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


_AT_START: list[int | None] = []


def machine_memory() -> int | None:
    """What the machine had for khop when khop started: ``MemAvailable`` plus its own RSS.

    Read once, at the first call (``build_system`` makes it before anything
    is built), and the same value after: khop's own arrays are part of what
    a run's estimate counts, so they must not also be taken from what the
    machine has.  None where the machine cannot say.
    """
    if not _AT_START:
        available = available_memory()
        _AT_START.append(None if available is None else available + _resident_bytes())
    return _AT_START[0]


def human_bytes(count: int) -> str:
    """``1.5 GiB``, ``230 MiB``, ``12 KiB``: three significant digits."""
    unit, scale = next((u, s) for u, s in (("GiB", 30), ("MiB", 20), ("KiB", 10))
                       if count >= 2**s or u == "KiB")  # fmt: skip
    return f"{count / 2**scale:.3g} {unit}"


def check_memory(
    source: str | None, estimate: MemoryEstimate, *, n: int, steps: int, record_every: int,
    recorded_for: Callable[[int], int], max_bytes: int | None = None, named: bool = False,
) -> None:  # fmt: skip
    """Refuse a run whose modelled peak exceeds what the machine had for khop.

    Parameters
    ----------
    source : str or None
        The scenario's source, which the message starts with (None: the
        caller prefixes it, as ``build_system`` does).
    estimate : MemoryEstimate
    n, steps, record_every : int
        Agents, the run's steps and ``[simulation] record_every``.
    recorded_for : callable
        ``recorded_for(samples)``: the recorded bytes of a run of that many
        samples, for the hint's ``record_every`` (the smallest that fits).
    max_bytes : int, optional
        ``[output] max_bytes``, named in the hint where lowering it would help.
    named : bool
        Whether ``[output] agents`` names agents (the hint says "name fewer").

    Raises
    ------
    KhopInputError
        With the estimate, its parts, what the machine had and what to change.
    """
    machine = machine_memory()
    if machine is None or estimate.total <= machine:
        return
    loop, recorded = estimate.loop, estimate.recorded
    every = _every_that_fits(steps, record_every, machine - loop, recorded_for)
    if loop >= machine:
        hint = "the network is too large for this machine: fewer agents or a smaller k"
    elif every is None:  # even two samples do not fit: what each sample keeps must shrink
        hint = (
            f"lower [output] max_bytes below {human_bytes(machine - loop)}"
            + (", name fewer [output] agents" if named else "")
            + " and raise [simulation] record_every"
        )
    else:
        hint = (
            f"raise [simulation] record_every to at least {every}"
            + (f", or lower [output] max_bytes ({human_bytes(max_bytes)})" if max_bytes else "")
            + (", or name fewer [output] agents" if named else "")
        )
    prefix = "" if source is None else f"{source}: "
    samples = sample_count(steps, record_every)
    raise KhopInputError(
        f"{prefix}the run needs about {human_bytes(estimate.total)} of memory "
        f"({human_bytes(loop)} for the network and the loop, {human_bytes(recorded)} for "
        f"{samples} recorded samples of {n} agents) but the machine had "
        f"{human_bytes(machine)} for khop when it started; {hint}"
    )


def sample_count(steps: int, record_every: int) -> int:
    """``len(recorded_steps(steps, record_every))``, without building the steps."""
    return steps // record_every + 1 + (1 if steps % record_every else 0)


def _every_that_fits(steps: int, record_every: int, room: int, recorded_for) -> int | None:
    """The smallest ``record_every`` above the given one whose samples fit in ``room`` bytes.

    The recorded bytes fall as ``record_every`` grows (fewer samples); None
    where even two samples (the first and the last) do not fit.
    """
    lo, hi = record_every, max(steps, record_every + 1)
    if room <= 0 or recorded_for(sample_count(steps, hi)) > room:
        return None
    while hi - lo > 1:  # recorded_for(lo) does not fit, recorded_for(hi) does
        mid = (lo + hi) // 2
        if recorded_for(sample_count(steps, mid)) <= room:
            hi = mid
        else:
            lo = mid
    return hi


@dataclass(frozen=True, slots=True)
class RunEstimate:
    """What a run will take, known from its pair count (:func:`scenario_estimate`).

    Attributes
    ----------
    n, n_pairs, samples : int
    memory : MemoryEstimate
        The modelled peak resident set.
    written : int
        About how many bytes its results folder takes.
    machine : int or None
        What the machine had for khop when khop started (:func:`machine_memory`).
    """

    n: int
    n_pairs: int
    samples: int
    memory: MemoryEstimate
    written: int
    machine: int | None

    def line(self) -> str:
        """One line for the terminal: the memory needed and had, the bytes to write."""
        had = "" if self.machine is None else f" of {human_bytes(self.machine)}"
        return (
            f"{self.n} agents, {self.n_pairs} pairs: about {human_bytes(self.memory.total)} "
            f"of memory{had}; writes about {human_bytes(self.written)}"
        )


def scenario_estimate(
    scenario, n: int, n_pairs: int, dim: int, input_dim: int, edges: int = 0
) -> RunEstimate:
    """A run's memory and output from its pair count alone, before anything pair-sized.

    The recorded samples as ``[output]`` will choose them, the named agents'
    arrays left out (their blocks are not known yet; the check after the
    build, :func:`khop.results.trajectory.check_recording`, counts them).
    """
    sim = scenario.simulation
    samples = len(run_length(sim.T, sim.dt, sim.record_every)[1])
    recorded = _scenario_recorded(scenario, n, n_pairs, dim, input_dim, edges)(samples)
    return RunEstimate(
        n=n,
        n_pairs=n_pairs,
        samples=samples,
        memory=run_memory(n, n_pairs, dim, input_dim, recorded),
        written=recorded + WRITTEN_AGENT_BYTES * n + WRITTEN_BASE_BYTES,
        machine=machine_memory(),
    )


def _scenario_recorded(scenario, n, n_pairs, dim, input_dim, edges) -> Callable[[int], int]:
    """``recorded_for(samples)`` from the pair count: every agent's arrays as one sum."""
    max_bytes = scenario.output.max_bytes

    def recorded_for(samples: int) -> int:
        arrays = samples * (dim + input_dim) * (n + n_pairs) * FLOAT_BYTES
        arrays += (n + 3 * n_pairs) * COORD_BYTES  # as agent_record_bytes counts them
        return recorded_bytes(measures_bytes(n, samples, dim, edges), arrays, 0, max_bytes)

    return recorded_for


def pair_count_check(
    scenario, n: int, dim: int, input_dim: int, report: Callable[[RunEstimate], None] | None,
    edges: int = 0,
) -> Callable[[int], None]:  # fmt: skip
    """``pair_structure``'s ``on_pairs``: estimate the run, say it, and refuse it if too large
    (``edges``: the communication graph's, which the results file lists).

    Raises
    ------
    KhopInputError
        From the returned callable, where the estimate exceeds what the
        machine had for khop (:func:`check_memory`).
    """

    def on_pairs(n_pairs: int) -> None:
        estimate = scenario_estimate(scenario, n, n_pairs, dim, input_dim, edges)
        sim = scenario.simulation
        check_memory(
            None,  # build_system names the source
            estimate.memory,
            n=n,
            steps=run_length(sim.T, sim.dt, sim.record_every)[0],
            record_every=sim.record_every,
            recorded_for=_scenario_recorded(scenario, n, n_pairs, dim, input_dim, edges),
            max_bytes=scenario.output.max_bytes,
            named=bool(scenario.output.agents),
        )
        if report is not None:  # a refusal says its numbers itself, in its one line
            report(estimate)

    return on_pairs
