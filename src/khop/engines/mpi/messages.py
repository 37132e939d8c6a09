"""The messages of a distributed step: the halo exchange and a recorded sample's gather.

:class:`Exchange` sends each rank the rows its controllers read from this
one (and a failure flag, :mod:`khop.engines.mpi.engine`); :class:`Gather` brings a
recorded sample to rank 0 in the 1-process order; :class:`PremiseGather`
brings each rank's premise measures to rank 0 once, after the steps.
:class:`PlanGather` is the gather of a run built by ranks
(:mod:`khop.engines.mpi.build`): only what the recording plan keeps, and
each rank's agents' error norms, measured over its own blocks.
Buffers are float64 numpy arrays laid out once.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from khop.engines.mpi.partition import LocalPart
from khop.engines.mpi.transport import PeerFailure, Transport
from khop.network.graph import block_of
from khop.network.norms import error_norms
from khop.results.premises import PremiseMeasures

__all__ = ["Exchange", "Gather", "PlanGather", "PremiseGather"]


class Exchange:
    """The halo exchange: one ``alltoallv`` of the controller's remote rows and a flag.

    The controllers read states alone (true ``x_j`` and estimates ``xhat^i_j``),
    so every row is ``dim = N`` floats, whatever the input dimension.

    Called as ``exchange(x, xhat) -> (x_ext, e_ext)`` (see
    :class:`~khop.engines.mpi.partition.LocalPart`); raises :class:`PeerFailure` when
    another rank flagged a failure.  :meth:`signal` sends the flag instead.
    """

    def __init__(self, transport: Transport, part: LocalPart, dim: int):
        self.transport, self.part, self.dim = transport, part, dim
        sizes = [len(a) + len(p) for a, p in zip(part.send_agents, part.send_pairs, strict=True)]
        self.scounts = np.array(sizes, dtype=np.int64) * dim + 1  # + the flag
        sizes = [len(a) + len(p) for a, p in zip(part.recv_agents, part.recv_pairs, strict=True)]
        self.rcounts = np.array(sizes, dtype=np.int64) * dim + 1
        self.send = np.zeros(int(self.scounts.sum()))
        self.recv = np.zeros(int(self.rcounts.sum()))
        self.sflags = np.cumsum(self.scounts) - 1
        self.rflags = np.cumsum(self.rcounts) - 1
        n_halo = sum(len(a) for a in part.recv_agents)
        self.x_ext = np.empty((part.n_own + n_halo, dim))
        self.e_ext = np.empty((len(part.est_own) + sum(len(p) for p in part.recv_pairs), dim))
        self.count = 0

    def __call__(self, x: np.ndarray, xhat: np.ndarray):
        part, dim = self.part, self.dim
        off = 0
        for s in range(part.ranks):
            for rows, source in ((part.send_agents[s], x), (part.send_pairs[s], xhat)):
                size = len(rows) * dim
                np.take(source, rows, axis=0, out=self.send[off : off + size].reshape(-1, dim))
                off += size
            off += 1  # the flag, left at 0
        self._collective()
        if np.any(self.recv[self.rflags]):
            raise PeerFailure
        x_ext, e_ext = self.x_ext, self.e_ext
        x_ext[: part.n_own] = x
        n_est = len(part.est_own)
        np.take(xhat, part.est_own, axis=0, out=e_ext[:n_est])
        off, at_x, at_e = 0, part.n_own, n_est
        for s in range(part.ranks):
            na, ne = len(part.recv_agents[s]) * dim, len(part.recv_pairs[s]) * dim
            x_ext[at_x : at_x + na // dim] = self.recv[off : off + na].reshape(-1, dim)
            e_ext[at_e : at_e + ne // dim] = self.recv[off + na : off + na + ne].reshape(-1, dim)
            off, at_x, at_e = off + na + ne + 1, at_x + na // dim, at_e + ne // dim
        return x_ext, e_ext

    def signal(self, failed: bool) -> bool:
        """An exchange that carries only the flag; whether any rank flagged a failure."""
        self.send[self.sflags] = 1.0 if failed else 0.0
        self._collective()
        self.send[self.sflags] = 0.0
        return bool(np.any(self.recv[self.rflags]))

    def _collective(self) -> None:
        self.transport.alltoallv(self.send, self.scounts, self.recv, self.rcounts)
        self.count += 1


class Gather:
    """A recorded sample's rows gathered to rank 0 and put in the 1-process order.

    Each rank sends its ``x`` (N floats a row), ``u`` (m), ``xhat`` (N) and
    ``uhat`` (m), in that order; ``input_dim`` is ``m`` (default ``N``).
    """

    def __init__(
        self, transport: Transport, membership: np.ndarray, pairs_of, n_pairs, dim,
        input_dim: int | None = None,
    ):  # fmt: skip
        self.transport, self.dim = transport, dim
        self.input_dim = dim if input_dim is None else input_dim
        self.agents = [np.flatnonzero(membership == r) for r in range(transport.size)]
        self.pairs = pairs_of
        width = dim + self.input_dim
        self.counts = np.array(
            [(len(a) + len(p)) * width for a, p in zip(self.agents, self.pairs, strict=True)],
            dtype=np.int64,
        )
        self.shape = (len(membership), n_pairs)
        root = transport.rank == 0
        self.recv = np.empty(int(self.counts.sum())) if root else None

    def __call__(self, x, u, xhat, uhat):
        """``(x, u, xhat, uhat)`` in full on rank 0, shapes (n, N), (n, m), (n_pairs, N) and
        (n_pairs, m); else None."""
        send = np.concatenate([x.ravel(), u.ravel(), xhat.ravel(), uhat.ravel()])
        return self._collective(send)

    def dummy(self) -> None:
        """This rank's share as zeros (a failed rank keeps the sequence of collectives)."""
        self._collective(np.zeros(int(self.counts[self.transport.rank])))

    def _collective(self, send):
        self.transport.gatherv(send, self.recv, self.counts)
        if self.recv is None:
            return None
        (n, n_pairs), dim, m = self.shape, self.dim, self.input_dim
        out = [np.empty((n, dim)), np.empty((n, m))]
        out += [np.empty((n_pairs, dim)), np.empty((n_pairs, m))]
        off = 0
        for agents, pairs in zip(self.agents, self.pairs, strict=True):
            for arr, rows in zip(out, (agents, agents, pairs, pairs), strict=True):
                width = arr.shape[1]
                size = len(rows) * width
                arr[rows] = self.recv[off : off + size].reshape(-1, width)
                off += size
        return tuple(out)


class PlanGather:
    """A recorded sample as the recording plan keeps it, gathered to rank 0.

    Each rank sends its agents' ``x`` and ``u``, the estimates ``xhat, uhat``
    of the recorded pairs it holds, and its agents' error norms
    ``||x~_l||, ||u~_l||`` (each a sum over ``l``'s block, which the rank
    holds whole: the floats of one process).  Rank 0 gets ``(x, u, xhat,
    uhat, (state_error, input_error))``: ``x, u`` of every agent, the
    estimates of the ``recorded`` pairs in their order, the norms of every
    agent; what :meth:`khop.results.recording.SampleRecorder.record` takes.
    The arrays are reused from sample to sample (a recorder copies what it
    keeps); with :attr:`into` set (``into() -> (xhat, uhat)``, the recorder's
    own rows for the next sample) the estimates are unpacked there.

    Parameters
    ----------
    transport : Transport
    part : LocalPart
        This rank's (its pairs' global indices ascending, its loop's structure).
    membership : ndarray of int, shape (n,)
    pair_ptr : ndarray of int, shape (n + 1,)
        The run's block bounds.
    recorded : ndarray of int
        The recorded pairs' global indices, ascending (every pair for a full plan).
    dim, input_dim : int
    kernel : {"numpy", "numba"}
        The norms' path (:func:`khop.network.norms.error_norms`).
    """

    def __init__(self, transport, part, membership, pair_ptr, recorded, dim, input_dim, kernel):
        self.transport, self.part, self.kernel = transport, part, kernel
        self.dim, self.input_dim = dim, input_dim
        ranks = transport.size
        owner = membership[block_of(pair_ptr, recorded)]
        self.mine = np.searchsorted(part.pairs, recorded[owner == transport.rank])
        agents = np.bincount(membership, minlength=ranks)
        held = np.bincount(owner, minlength=ranks)
        held[0] = 0  # rank 0 puts its own recorded estimates in place: they are not sent
        width = dim + input_dim
        self.counts = ((agents + held) * width + 2 * agents).astype(np.int64)
        self.n, self.n_recorded = len(membership), len(recorded)
        # Laid out once: a sample is written into these, never concatenated anew.
        self.send = np.empty(int(self.counts[transport.rank]))
        self.into = None  # rank 0: a callable giving where the recorded estimates go
        root = transport.rank == 0
        self.recv = np.empty(int(self.counts.sum())) if root else None
        if root:  # where each rank's rows go
            self.agents_of = [np.flatnonzero(membership == r) for r in range(ranks)]
            self.recorded_of = [np.flatnonzero(owner == r) for r in range(ranks)]
            self.own_recorded, self.recorded_of[0] = self.recorded_of[0], self.recorded_of[0][:0]
            n = self.n
            self.out = [np.empty((n, dim)), np.empty((n, input_dim))]
            self.norms = (np.empty(n), np.empty(n))

    def __call__(self, x, u, xhat, uhat):
        structure = self.part.loop.structure
        state_error = error_norms(structure, x[None], xhat[None], kernel=self.kernel)[0]
        input_error = error_norms(structure, u[None], uhat[None], kernel=self.kernel)[0]
        off, send = 0, self.send
        mine = self.mine if self.recv is None else self.mine[:0]  # rank 0's: in place, below
        for value, rows in ((x, None), (u, None), (xhat, mine), (uhat, mine),
                            (state_error, None), (input_error, None)):  # fmt: skip
            count = (len(value) if rows is None else len(rows)) * int(np.prod(value.shape[1:]))
            into = send[off : off + count].reshape((-1, *value.shape[1:]))
            if rows is None:
                into[...] = value
            else:
                np.take(value, rows, axis=0, out=into)
            off += count
        return self._collective(send, (xhat, uhat))

    def dummy(self) -> None:
        """This rank's share as zeros (a failed rank keeps the sequence of collectives)."""
        self.send[:] = 0.0
        self.transport.gatherv(self.send, self.recv, self.counts)  # nothing is unpacked

    def _collective(self, send, own):
        self.transport.gatherv(send, self.recv, self.counts)
        if self.recv is None:
            return None
        q, dim, m = self.n_recorded, self.dim, self.input_dim
        # The recorded estimates go straight where the recorder keeps them, if it says where.
        xhat, uhat = (
            self.into() if self.into is not None else (np.empty((q, dim)), np.empty((q, m)))
        )
        out = [self.out[0], self.out[1], xhat, uhat]
        off = 0
        for agents, held in zip(self.agents_of, self.recorded_of, strict=True):
            for arr, rows in zip([*out, *self.norms], (agents, agents, held, held, agents, agents),
                                 strict=True):  # fmt: skip
                size = int(np.prod(arr.shape[1:], dtype=np.int64)) * len(rows)
                arr[rows] = self.recv[off : off + size].reshape((len(rows), *arr.shape[1:]))
                off += size
        for arr, local in zip((xhat, uhat), own, strict=True):  # rank 0's own, not sent
            arr[self.own_recorded] = np.take(local, self.mine, axis=0)
        return (*out, self.norms)


class PremiseGather:
    """Each rank's :class:`~khop.results.premises.PremiseMeasures` gathered to rank 0 and combined.

    One ``gatherv`` of ``2 + 10 n_own + n_samples`` floats per rank: a flag
    (1: measured), the last step measured, the per-agent fields
    (:attr:`PremiseMeasures.PER_AGENT`; the steps exact as float64) and the
    rank's ``disturbance_interval``.  A rank with nothing to send (its
    monitor failed, or it never ran the steps) sends the flag at 0, and
    rank 0 gets None: the premises were not measured everywhere.
    """

    def __init__(self, transport: Transport, membership: np.ndarray, n_samples: int):
        self.transport, self.n, self.n_samples = transport, len(membership), int(n_samples)
        self.agents = [np.flatnonzero(membership == r) for r in range(transport.size)]
        fields = len(PremiseMeasures.PER_AGENT)
        self.counts = np.array(
            [2 + fields * len(a) + self.n_samples for a in self.agents], dtype=np.int64
        )
        self.recv = np.empty(int(self.counts.sum())) if transport.rank == 0 else None

    def __call__(self, measures: PremiseMeasures | None) -> PremiseMeasures | None:
        """Send this rank's measures (None: none); the run's on rank 0, None elsewhere."""
        send = np.zeros(int(self.counts[self.transport.rank]))
        if measures is not None:
            try:
                send[0], send[1] = 1.0, measures.steps
                values = [getattr(measures, name) for name in PremiseMeasures.PER_AGENT]
                n_own = len(self.agents[self.transport.rank])
                send[2 : 2 + len(values) * n_own] = np.concatenate(values) if n_own else []
                send[2 + len(values) * n_own :] = measures.disturbance_interval
            except Exception:  # whatever went wrong, the collective is joined: flag 0
                send[:] = 0.0
        self.transport.gatherv(send, self.recv, self.counts)
        if self.recv is None:
            return None
        parts, off, width = [], 0, len(PremiseMeasures.PER_AGENT)
        for agents, count in zip(self.agents, self.counts, strict=True):
            block, off = self.recv[off : off + count], off + count
            if block[0] != 1.0:
                return None
            fields, n_own = {}, len(agents)
            for i, name in enumerate(PremiseMeasures.PER_AGENT):
                value = block[2 + i * n_own : 2 + (i + 1) * n_own]
                fields[name] = value.astype(np.int64) if name.endswith("_step") else value.copy()
            fields["disturbance_interval"] = block[2 + width * n_own :].copy()
            parts.append((agents, PremiseMeasures(steps=int(block[1]), **fields)))
        live = [part for agents, part in parts if len(agents)]
        if len(live) == 1:  # one rank holds every agent: its measures, bit for bit
            return dataclasses.replace(live[0], steps=min(p.steps for _, p in parts))
        return PremiseMeasures.combine(parts, self.n)
