"""The messages of a distributed step: the halo exchange and a recorded sample's gather.

:class:`Exchange` sends each rank the rows its controllers read from this
one (and a failure flag, :mod:`khop.engines.mpi.engine`); :class:`Gather` brings a
recorded sample to rank 0 in the 1-process order.  Buffers are float64
numpy arrays laid out once.
"""

from __future__ import annotations

import numpy as np

from khop.engines.mpi.partition import LocalPart
from khop.engines.mpi.transport import PeerFailure, Transport

__all__ = ["Exchange", "Gather"]


class Exchange:
    """The halo exchange: one ``alltoallv`` of the controller's remote rows and a flag.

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
    """A recorded sample's rows gathered to rank 0 and put in the 1-process order."""

    def __init__(self, transport: Transport, membership: np.ndarray, pairs_of, n_pairs, dim):
        self.transport, self.dim = transport, dim
        self.agents = [np.flatnonzero(membership == r) for r in range(transport.size)]
        self.pairs = pairs_of
        self.counts = np.array(
            [2 * (len(a) + len(p)) * dim for a, p in zip(self.agents, self.pairs, strict=True)],
            dtype=np.int64,
        )
        self.shape = (len(membership), n_pairs)
        root = transport.rank == 0
        self.recv = np.empty(int(self.counts.sum())) if root else None

    def __call__(self, x, u, xhat, uhat):
        """``(x, u, xhat, uhat)`` in full on rank 0, shapes (n, N) and (n_pairs, N); else None."""
        send = np.concatenate([x.ravel(), u.ravel(), xhat.ravel(), uhat.ravel()])
        return self._collective(send)

    def dummy(self) -> None:
        """This rank's share as zeros (a failed rank keeps the sequence of collectives)."""
        self._collective(np.zeros(int(self.counts[self.transport.rank])))

    def _collective(self, send):
        self.transport.gatherv(send, self.recv, self.counts)
        if self.recv is None:
            return None
        (n, n_pairs), dim = self.shape, self.dim
        out = [np.empty((n, dim)), np.empty((n, dim))]
        out += [np.empty((n_pairs, dim)), np.empty((n_pairs, dim))]
        off = 0
        for agents, pairs in zip(self.agents, self.pairs, strict=True):
            for arr, rows in zip(out, (agents, agents, pairs, pairs), strict=True):
                size = len(rows) * dim
                arr[rows] = self.recv[off : off + size].reshape(-1, dim)
                off += size
        return tuple(out)
