"""What the figures of one run read from its Dataset: each array once, each reduction once.

The five figures of :func:`khop.plotting.run.plot_run` share per-agent
arrays: the error norms (the errors figure draws them, the inputs and
estimates figures rank the targets by them), ``target`` (which estimates
are whose), the labels.  A :class:`RunReads` reads each of them once, when
first asked, and reduces each norm once into a :class:`Norms`: the
quantiles over agents, the keys that rank the agents, and the few curves
drawn, after which the full array is let go.  So a run of 10^5 agents is
read, floored and ranked once however many figures use it, and a Dataset
opened lazily from ``results.nc`` reads each variable from the file once.

:func:`khop.plotting.run.plot_run` makes one and hands it to each figure;
a figure drawn on its own makes its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from khop.plotting.bands import _WORST, _bands, _rank_keys, _ranked
from khop.plotting.common import _LEGEND_LIMIT, LOG_FLOOR, _floored

__all__ = ["Norms", "RunReads", "reduce_norms"]


@dataclass(frozen=True)
class Norms:
    """One error norm of every agent (``state_error``, ``input_error``), reduced once.

    Attributes
    ----------
    kept : ndarray of int, shape (m,)
        The agents the errors figure draws: all but those nobody estimates
        (``omega == 0``) whose norm is exactly 0 throughout, a zero by
        construction, not by convergence.
    zeros : bool
        Whether some value of a kept agent is exactly 0 (the figure then
        labels the log floor).
    first, last : ndarray, shape (n_agents,)
        Every agent's norm at the first and the last sample, floored at
        :data:`khop.plotting.common.LOG_FLOOR`: what targets are ranked by.
    mean_log : ndarray, shape (n_agents,)
        Every agent's mean ``log10`` of its floored norm: the ranking's
        tie-break (:func:`khop.plotting.bands._rank_keys`).
    bands : ndarray, shape (5, n_time), or None
        :func:`khop.plotting.bands._bands` of the floored norms of ``kept``;
        None when the agents are few enough (at most
        :data:`khop.plotting.common._LEGEND_LIMIT`) to be drawn one line each.
    line_agents : ndarray of int, shape (w,)
        The agents drawn as lines of their own: every kept one when few,
        else the :data:`khop.plotting.bands._WORST` kept ones with the
        largest final norm, worst first.
    lines : ndarray, shape (n_time, w)
        Their norms, floored.
    """

    kept: np.ndarray
    zeros: bool
    first: np.ndarray
    last: np.ndarray
    mean_log: np.ndarray
    bands: np.ndarray | None
    line_agents: np.ndarray
    lines: np.ndarray

    def worst(self, agents, k: int, *, at: int = -1) -> np.ndarray:
        """Positions in ``agents`` of the ``k`` with the largest norm at sample ``at``.

        The same ranking as :func:`khop.plotting.bands._worst` on the
        columns ``agents`` of the norm, from the keys made at the read.

        Parameters
        ----------
        agents : ndarray of int, shape (m,)
            Agent indices (along ``agent``).
        k : int
        at : {-1, 0}
            The last sample or the first.

        Returns
        -------
        ndarray of int, shape (min(k, m),)
            Worst first.
        """
        agents = np.asarray(agents, dtype=int)
        row = (self.first if at == 0 else self.last)[agents]
        return _ranked(row, self.mean_log[agents], k)


def reduce_norms(values, omega) -> Norms:
    """A :class:`Norms` of one error norm, from one pass over its array.

    Parameters
    ----------
    values : ndarray, shape (n_time, n_agents)
        The norm of every agent at every sample.
    omega : ndarray, shape (n_agents,)
        The agents' gains (0: nobody estimates the agent).

    Returns
    -------
    Norms
    """
    err = np.asarray(values, dtype=float)
    # Whole columns at once: a loop over 10^5 agents cost a second per norm.
    unestimated_zero = np.all(err == 0, axis=0) & (np.asarray(omega) == 0)
    kept = np.flatnonzero(~unestimated_zero)
    floored, zeros = _floored(err[:, kept])
    last, mean_log = _rank_keys(err, -1)
    # Many agents as the figure counts them (all, not only the kept): it then draws bands.
    if err.shape[1] > _LEGEND_LIMIT:
        bands = _bands(floored)
        picked = _ranked(last[kept], mean_log[kept], _WORST)
    else:
        bands, picked = None, np.arange(len(kept))
    return Norms(
        kept=kept,
        zeros=zeros,
        first=np.maximum(err[0], LOG_FLOOR),
        last=last,
        mean_log=mean_log,
        bands=bands,
        line_agents=kept[picked],
        lines=floored[:, picked],
    )


class RunReads:
    """The arrays of one run's Dataset that several figures use, each read at first use.

    Parameters
    ----------
    ds : xarray.Dataset
        A run's Dataset (:data:`khop.plotting.common.REQUIRED`), in memory
        or opened lazily from a file.
    """

    def __init__(self, ds):
        self.ds = ds
        self._memo: dict = {}

    def _once(self, key, make):
        if key not in self._memo:
            self._memo[key] = make()
        return self._memo[key]

    def values(self, name: str) -> np.ndarray:
        """``ds[name].values``, read once: a coordinate or a variable of one sample's size."""
        return self._once(("values", name), lambda: self.ds[name].values)

    def norms(self, name: str) -> Norms:
        """The :class:`Norms` of ``ds[name]`` (``state_error``, ``input_error``), read once."""
        return self._once(
            ("norms", name), lambda: reduce_norms(self.ds[name].values, self.values("omega"))
        )

    def recorded(self) -> tuple[str, np.ndarray, np.ndarray]:
        """The dimension of ``x``'s agents, their labels, and each one's index along ``agent``.

        Every agent (``agent``) or those a partial recording kept
        (``recorded_agent``).

        Returns
        -------
        along : str
        labels : ndarray, shape (m,)
        index : ndarray of int, shape (m,)
        """

        def make():
            along = self.ds["x"].dims[1]
            labels = self.values(along)
            if along == "agent":
                return along, labels, np.arange(len(labels))
            where = {a: i for i, a in enumerate(self.values("agent").tolist())}
            return along, labels, np.array([where[a] for a in labels.tolist()], dtype=int)

        return self._once("recorded", make)

    def estimated(self) -> np.ndarray:
        """Columns of ``x`` whose agent some recorded pair estimates (the targets), shape (m,)."""

        def make():
            target, labels = self.values("target"), self.recorded()[1]
            if target.dtype != object and labels.dtype != object:
                # One sorted look-up of every label: a million pairs in milliseconds.
                return np.flatnonzero(np.isin(labels, target))
            targets = set(target.tolist())  # labels of mixed kinds, which do not sort
            return np.array([i for i, a in enumerate(labels.tolist()) if a in targets], dtype=int)

        return self._once("estimated", make)

    def structure(self):
        """The run's edges and scenario (:func:`~khop.plotting.structure.run_structure`), once."""
        from khop.plotting.structure import run_structure

        return self._once("structure", lambda: run_structure(self.ds))

    def pairs_of(self, label) -> np.ndarray:
        """Positions along ``xhat``'s pair dimension of the estimates of ``label``."""
        return np.flatnonzero(self.values("target") == label)
