"""Rank 0's record of a run that the ranks built each their share of.

:func:`output_system` is the :class:`~khop.system.System` that rank 0's output
reads: the run's O(n) parts whole and, of the pairs, only their index (each
pair's estimator and target, gathered by :func:`gather_estimators`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from khop.control.observer import ObserverGains
from khop.network.graph import PairStructure
from khop.network.pairs import InnovationTerms
from khop.stepping.methods import ClosedLoop
from khop.stepping.perturbed import perturbations_of
from khop.system import System, check_plant

__all__ = ["gather_estimators", "output_system"]


def output_system(scenario, own, estimator, pair_ptr, team, controller, design, x0) -> System:
    """Rank 0's :class:`System`: the run's O(n) parts whole, and the pair index gathered.

    Its structure holds each pair's estimator and target (what the reports
    and the recording plan read) and the blocks' extreme eigenvalues, but no
    operator (``M``, the innovation terms, the hop matrix, ``pair_of``, the
    spectra are empty): it describes the run, the ranks step it.  The
    plant's step bound is computed here, once.
    """
    n = own.network.n
    target = np.repeat(np.arange(n, dtype=estimator.dtype), np.diff(pair_ptr))
    empty_int = np.zeros(0, dtype=np.intp)
    index = PairStructure(
        network=own.network,
        k=own.k,
        scheme=own.scheme,
        hops=sp.csr_array((n, n), dtype=np.int8),
        estimator=estimator,
        target=target,
        target_ptr=pair_ptr,
        pin=np.zeros(0),
        M=sp.csr_array((0, 0)),
        eig_min=design.eig_min,
        eig_max=design.eig_max,
        eigenvalues=np.zeros(0),
        pair_of=sp.csr_array((n, n), dtype=np.intp),
        terms=InnovationTerms(empty_int, empty_int, empty_int, empty_int, np.zeros(1, np.intp)),
    )
    index._cache["index_only"] = True  # no engine steps it (check_run says so)
    gains = ObserverGains(G=design.G, omega=design.omega, theta=design.theta, pi=design.pi)
    loop = ClosedLoop(
        index, team, controller, gains, **perturbations_of(scenario, own.network.labels, team.dim)
    )
    system = System(
        scenario=scenario, structure=index, team=team, controller=controller, design=design,
        loop=loop, x0=x0,
    )  # fmt: skip
    check_plant(system)
    return system


def gather_estimators(transport, send, membership, pair_ptr) -> np.ndarray | None:
    """Every pair's estimator (``send``: this rank's, as floats), in the run's pair order,
    on rank 0 (None elsewhere)."""
    counts = np.bincount(membership, weights=np.diff(pair_ptr), minlength=transport.size)
    root = transport.rank == 0
    received = np.empty(int(pair_ptr[-1])) if root else None
    transport.gatherv(send, received, counts.astype(np.int64))
    if not root:
        return None
    # Half the bytes where agents' indices fit (all but 2^31 agents and more).
    narrow = np.int32 if len(membership) < 2**31 else np.intp
    estimator, off = np.empty(int(pair_ptr[-1]), dtype=narrow), 0
    for r, count in enumerate(counts.astype(np.int64)):
        at = np.flatnonzero(membership == r)
        estimator[_ranges(pair_ptr[at], pair_ptr[at + 1])] = received[off : off + count]
        off += count
    return estimator


def _ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The indices ``lo[0]:hi[0], lo[1]:hi[1], ...`` in one array."""
    length = hi - lo
    return np.repeat(lo - np.cumsum(length) + length, length) + np.arange(int(length.sum()))
