"""The theorems' premises, measured at every step of a run.

Theorem 1's bound on ``T_x,l`` rests on ``||K[u~_l]|| <= d_utilde,l``,
Theorem 2's on ``T_u,l`` on ``||K[u'_l]|| <= d_udot,l``; the case study's
input bound and khop's ``input_rate_bound = "auto"`` rest on the states and
their estimates staying in a box.  A run can say whether these held: a
:class:`PremiseMonitor` is handed every step's ``x, u, xhat, uhat`` (not only
the recorded samples: a premise broken between two samples is broken) and
keeps, per agent ``l``,

* ``sup_t ||u~_l(t)||``, the stacked norm over ``l``'s estimators, as
  ``input_error`` is measured (:func:`khop.network.norms.error_norms`), and
  the same for ``x~_l``;
* ``sup_k ||u_l(k) - u_l(k-1)|| / dt``: ``u'_l`` from the step-to-step
  change of ``u_l`` (a mean over each step, so below ``sup ||u'_l||`` for a
  continuous input; forward Euler's chattering adds its own excess,
  :func:`khop.control.premises.euler_rate_excess`);
* ``sup_t ||u_l(t)||``;
* how far ``x_l`` or an estimate of it left the box, ``sup_t max_c
  dist(z_c, [lo_c, hi_c])``;
* per recorded interval, the largest bound ``||v(t)||`` on what the
  estimation errors feed the controllers (:meth:`PremiseMonitor.__init__`,
  ``weights``): the input of the objective's set-ISS estimate.

Steps are buffered and measured in batches, so that a small run pays a few
copies per step, not a dozen numpy calls; a batch holds at most
:data:`BATCH_BYTES`, so a large run measures each step as it comes.
:mod:`khop.results.premise_verdicts` judges the measures against the design's bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.control.premises import disturbance_weights, state_box
from khop.results.premise_kernel import compiled_pass, monitor_kernel

__all__ = [
    "BATCH_BYTES",
    "SUPREMA",
    "PREMISE_RTOL",
    "PREMISES",
    "PremiseMeasures",
    "PremiseMonitor",
    "monitor_for",
    "running_sup",
    "premise_box",
]

#: What a run says of a premise: held at every step (``met``), failed at some
#: step (``broken``), or could not be told (``unknown``: not measured, or
#: within forward Euler's stated excess).
PREMISES = ("met", "broken", "unknown")

#: A measured value counts as within its bound up to this relative round-off.
PREMISE_RTOL = 1e-9

#: At most this many bytes of buffered steps (``x, u, xhat, uhat``) between batches.
BATCH_BYTES = 4 << 20
#: At most this many steps in one batch.
BATCH_STEPS = 256


def running_sup(intervals: np.ndarray) -> np.ndarray:
    """``max(intervals[:s + 1])`` per sample ``s``, shape (n_samples,).

    NaN from the first unmeasured interval on: a supremum that skipped an
    interval would bound nothing.
    """
    values = np.maximum.accumulate(np.nan_to_num(intervals, nan=-np.inf))
    return np.where(np.maximum.accumulate(np.isnan(intervals)), np.nan, values)


@dataclass(frozen=True, slots=True, eq=False)
class PremiseMeasures:
    """What a :class:`PremiseMonitor` measured, per agent (shape (n,)) unless said.

    ``*_step`` arrays give the step ``k`` (time ``k dt``) of each supremum, -1
    where none was measured.  ``box_excess`` is NaN without a box.

    Attributes
    ----------
    steps : int
        The last step measured (the run's steps taken); -1 if none.
    state_error_sup, state_error_sup_step, input_error_sup, input_error_sup_step
    input_rate_sup, input_rate_sup_step
        ``sup ||u_l(k) - u_l(k-1)|| / dt`` (0 before any step).
    input_sup, input_sup_step
    box_excess, box_excess_step
    disturbance_interval : ndarray, shape (n_samples,)
        The largest ``||v||`` bound over the steps of each recorded interval
        ``(record_at[s-1], record_at[s]]`` (NaN past the last step measured).
    """

    steps: int
    state_error_sup: np.ndarray
    state_error_sup_step: np.ndarray
    input_error_sup: np.ndarray
    input_error_sup_step: np.ndarray
    input_rate_sup: np.ndarray
    input_rate_sup_step: np.ndarray
    input_sup: np.ndarray
    input_sup_step: np.ndarray
    box_excess: np.ndarray
    box_excess_step: np.ndarray
    disturbance_interval: np.ndarray

    #: The per-agent fields, in order (:meth:`combine` and the MPI gather use it).
    PER_AGENT = (
        "state_error_sup",
        "state_error_sup_step",
        "input_error_sup",
        "input_error_sup_step",
        "input_rate_sup",
        "input_rate_sup_step",
        "input_sup",
        "input_sup_step",
        "box_excess",
        "box_excess_step",
    )

    def disturbance_sup(self) -> np.ndarray:
        """``sup_{tau <= t_s} ||v(tau)||`` bound at each recorded sample, shape (n_samples,)."""
        return running_sup(self.disturbance_interval)

    @classmethod
    def combine(cls, parts, n: int) -> PremiseMeasures:
        """One run's measures from disjoint parts (MPI ranks).

        Parameters
        ----------
        parts : sequence of (ndarray of int, PremiseMeasures)
            Each part's global agent indices and its measures over them.
        n : int

        Each part's ``disturbance_interval`` bounds its own agents' share of
        ``||v||^2``; the run's is the root of their sum (a bound on the
        per-step sum, since a sum of maxima bounds the maximum of sums).
        """
        out = {}
        for name in cls.PER_AGENT:
            step = name.endswith("_step")
            out[name] = np.full(n, -1 if step else np.nan, dtype=np.int64 if step else float)
        if len(parts) == 1 and len(parts[0][0]) == n:
            return parts[0][1]  # one part holds everyone: as measured, not squared and rooted
        squares = None
        for agents, part in parts:
            for name in cls.PER_AGENT:
                out[name][agents] = getattr(part, name)
            share = part.disturbance_interval**2
            squares = share if squares is None else squares + share
        return cls(
            steps=min(p.steps for _, p in parts),
            disturbance_interval=np.sqrt(squares),
            **out,
        )


#: The suprema a monitor keeps, in the rows of its arrays (and of :func:`premise_pass`'s).
SUPREMA = ("state_error", "input_error", "input_rate", "input", "box_excess")


class PremiseMonitor:
    """Measures the premises at every step it is handed (module docstring).

    Parameters
    ----------
    target : ndarray of int, shape (n_pairs,)
        Each pair's target, grouped by target (:class:`~khop.network.graph.PairStructure`).
    target_ptr : ndarray of int, shape (n + 1,)
        Target ``l``'s pairs are ``target_ptr[l]:target_ptr[l + 1]``.
    dim : int
        ``N``, the states' dimension.
    dt : float
    record_at : ndarray of int, shape (n_samples,)
        The recorded steps, for the per-interval ``||v||`` bound.
    box : (ndarray, ndarray) of shape (N,), optional
        ``lo, hi``: the box the states and estimates should stay in.
    weights : ndarray, shape (n,), optional
        ``c_l``: ``||v||^2 <= sum_l c_l ||x~_l||^2`` bounds what the estimates
        feed the controllers (:func:`khop.control.premises.disturbance_weights`);
        None measures no ``||v||``.
    kernel : {"numpy", "numba"}, optional
        ``numba`` measures each step in one compiled pass (:func:`premise_pass`),
        ``numpy`` in batches; by default :func:`monitor_kernel`.
    input_dim : int, optional
        ``m``, the inputs' dimension (default ``N``).
    """

    def __init__(
        self, target, target_ptr, dim, dt, record_at, *, box=None, weights=None, kernel=None,
        input_dim=None,
    ):
        self.target = np.asarray(target, dtype=np.intp)
        self.ptr = np.asarray(target_ptr, dtype=np.int64)
        n, p = len(self.ptr) - 1, len(self.target)
        self.n, self.dim, self.dt = n, dim, float(dt)
        self.record_at = np.asarray(record_at, dtype=np.int64)
        self.box = None if box is None else tuple(np.asarray(b, dtype=float) for b in box)
        self.weights = np.zeros(n) if weights is None else np.asarray(weights, dtype=float)
        self.measures_v = weights is not None
        steps = int(self.record_at[-1]) if len(self.record_at) else 0
        self.kernel = monitor_kernel(p, steps) if kernel is None else kernel
        self.best = np.zeros((len(SUPREMA), n))
        if self.box is None:
            self.best[SUPREMA.index("box_excess")] = np.nan
        self.at = np.full((len(SUPREMA), n), -1, dtype=np.int64)
        self.interval = np.full(len(self.record_at), np.nan)
        self.last_step = -1
        self.fill = 0
        width = dim if input_dim is None else int(input_dim)
        self._previous_u = np.zeros((n, width))
        self._has_previous = False
        if self.kernel == "numba":
            self._pass = compiled_pass()
            self._slot = 0  # the recorded interval the current step falls in
            self._lo, self._hi = self.box if self.box is not None else (np.zeros(dim),) * 2
            return
        per_step = (n + p) * (dim + width) * 8
        self.capacity = int(max(1, min(BATCH_STEPS, BATCH_BYTES // max(per_step, 1))))
        c = self.capacity
        self._x, self._u = np.empty((c, n, dim)), np.empty((c, n, width))
        self._xhat, self._uhat = np.empty((c, p, dim)), np.empty((c, p, width))
        self._k = np.empty(c, dtype=np.int64)
        # Nonempty blocks, for per-target sums over pairs (reduceat needs them).
        self._live = np.flatnonzero(np.diff(self.ptr) > 0)
        self._starts = self.ptr[self._live]

    def update(self, k: int, x, u, xhat, uhat) -> None:
        """Step ``k``'s arrays (``x`` (n, N), ``u`` (n, m), ``xhat`` (n_pairs, N), ``uhat``
        (n_pairs, m)).

        Read now (numba) or copied (numpy): the caller may reuse its buffers.
        Steps must come in order.
        """
        if self.kernel == "numba":
            v2 = self._pass(
                k, x, u, xhat, uhat, self.ptr, self._previous_u, self._has_previous,
                self._lo, self._hi, self.box is not None, self.weights, self.dt,
                self.best, self.at,
            )  # fmt: skip
            self._has_previous = True
            if self.measures_v:
                # Steps come in order: the interval (record_at[s-1], record_at[s]] of step k
                # only moves on, no search per step.
                slot, ends = self._slot, self.record_at
                while slot < len(ends) and ends[slot] < k:
                    slot += 1
                self._slot = slot
                if slot < len(self.interval) and not v2**0.5 <= self.interval[slot]:
                    self.interval[slot] = v2**0.5
            self.last_step = k
            return
        i = self.fill
        self._x[i], self._u[i], self._xhat[i], self._uhat[i] = x, u, xhat, uhat
        self._k[i] = k
        self.fill = i + 1
        if self.fill == self.capacity:
            self.flush()

    def flush(self) -> None:
        """Measure the buffered steps (the numpy kernel)."""
        m = self.fill
        if m == 0:
            return
        self.fill = 0
        # A measure may leave floating point where the run does not (an error near 1e154
        # squared): it is then infinite, not the run's divergence.
        with np.errstate(over="ignore", invalid="ignore"):
            self._measure(m)

    def _measure(self, m: int) -> None:
        steps = self._k[:m]
        x, u, xhat, uhat = self._x[:m], self._u[:m], self._xhat[:m], self._uhat[:m]
        # Component by component on (m, n_pairs) slices: numpy reduces a short last axis
        # slowly, and summing d_0^2 + d_1^2 + ... in order is what premise_pass does.
        state2 = self._per_target_sum(_squares(xhat, x, self.target))
        input2 = self._per_target_sum(_squares(uhat, u, self.target))
        # The first step measured has no change before it: it is compared with itself.
        before = self._previous_u if self._has_previous else u[0]
        previous = np.concatenate([before[None], u[:-1]])
        values = {
            "state_error": np.sqrt(state2),
            "input_error": np.sqrt(input2),
            "input_rate": np.sqrt(_squares(u, previous)) / self.dt,
            "input": np.sqrt(_squares(u)),
        }
        self._previous_u[:] = u[-1]
        self._has_previous = True
        if self.box is not None:
            lo, hi = self.box
            outside = np.maximum(_outside(x, lo, hi), 0.0)
            if len(self._live):
                blocks = np.maximum.reduceat(_outside(xhat, lo, hi), self._starts, axis=1)
                outside[:, self._live] = np.maximum(outside[:, self._live], blocks)
            values["box_excess"] = outside
        for name, value in values.items():
            self._keep(SUPREMA.index(name), value, steps)
        if self.measures_v:
            v = np.sqrt(state2 @ self.weights)
            # Each step's bound into its recorded interval (record_at[s-1], record_at[s]].
            slot = np.searchsorted(self.record_at, steps)
            valid = slot < len(self.interval)
            current = np.nan_to_num(self.interval, nan=-np.inf)
            np.maximum.at(current, slot[valid], v[valid])
            self.interval = np.where(np.isneginf(current), np.nan, current)
        self.last_step = int(steps[-1])

    def _per_target_sum(self, per_pair: np.ndarray) -> np.ndarray:
        """(m, n_pairs) -> (m, n): each target's sum over its pairs (0 for nobody's)."""
        out = np.zeros((per_pair.shape[0], self.n))
        if len(self._live):
            out[:, self._live] = np.add.reduceat(per_pair, self._starts, axis=1)
        return out

    def _keep(self, row: int, values: np.ndarray, steps: np.ndarray) -> None:
        best, at = self.best[row], self.at[row]
        first = np.argmax(values, axis=0)
        peak = values[first, np.arange(self.n)]
        grew = peak > best
        best[grew], at[grew] = peak[grew], steps[first[grew]]

    def finish(self) -> PremiseMeasures:
        """Measure what is buffered and return the measures so far."""
        if self.kernel != "numba":
            self.flush()
        fields = {}
        for row, name in enumerate(SUPREMA):
            key = name if name == "box_excess" else f"{name}_sup"
            fields[key], fields[f"{key}_step"] = self.best[row].copy(), self.at[row].copy()
        return PremiseMeasures(
            steps=self.last_step, disturbance_interval=self.interval.copy(), **fields
        )


def _squares(a: np.ndarray, b: np.ndarray | None = None, rows=None) -> np.ndarray:
    """``sum_c (a[..., c] - b[:, rows, c])^2`` in component order, shape ``a.shape[:-1]``.

    ``b`` defaults to zero; ``rows`` gathers ``b``'s rows (each pair's target).
    """
    out = None
    for c in range(a.shape[-1]):
        d = a[..., c] if b is None else a[..., c] - (b[..., c] if rows is None else b[:, rows, c])
        d = d * d
        out = d if out is None else np.add(out, d, out=out)
    return out


def _outside(z: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``max_c max(lo_c - z_c, z_c - hi_c)``: how far each row lies outside the box."""
    out = None
    for c in range(z.shape[-1]):
        part = np.maximum(lo[c] - z[..., c], z[..., c] - hi[c])
        out = part if out is None else np.maximum(out, part, out=out)
    return out


def premise_box(system) -> tuple[np.ndarray, np.ndarray]:
    """The box of a system's run (:func:`khop.control.premises.state_box` of its initial state)."""
    init = system.initial_view()
    # Every estimate starts at the same value: one row of them spans the same box.
    return state_box(init.x, init.xhat[:1], system.controller.offsets)


def monitor_for(system, record_at: np.ndarray, *, part=None) -> PremiseMonitor:
    """The monitor of a run of ``system``: every agent and pair, or one part's.

    Parameters
    ----------
    system : System
    record_at : ndarray of int
        The recorded steps.
    part : (PairStructure, ndarray of int), optional
        A share of the run (an MPI rank's): its local pair structure, whose
        targets are the local agents, and their global indices.  Its
        measures cover those agents (:meth:`PremiseMeasures.combine`).
    """
    weights = disturbance_weights(system.controller, system.structure)
    structure = system.structure
    if part is not None:
        structure, agents = part
        weights = weights[np.asarray(agents)]
    return PremiseMonitor(
        structure.target,
        structure.target_ptr,
        system.team.dim,
        system.scenario.simulation.dt,
        record_at,
        box=premise_box(system),
        weights=weights,
        input_dim=system.team.input_dim,
    )
