"""The few collectives a distributed run uses, and how a failure on one rank reaches all.

The engine talks to the other ranks only through a :class:`Transport`:
``alltoallv`` (the halo exchange), ``gatherv`` (a recorded sample to rank
0), ``allgather`` (set-up checkpoints and the final word) and ``bcast``.
:class:`MpiTransport` is the mpi4py one, with numpy buffers (nothing is
pickled in the step loop); the tests run the same engine on threads.

Failures
--------
A rank that fails cannot just stop: the others would wait for it in the
next collective forever.  So every exception on a rank becomes a
:class:`RankFailure` (kind, message, rank), every collective of the step
loop carries a "failed" flag, and all ranks stop at the same collective
and agree on one message (:func:`agree`, :func:`settle`), which rank 0 prints.
"""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from khop.errors import KhopInputError, interruption

__all__ = [
    "EXTRA_HINT",
    "MpiTransport",
    "PeerFailure",
    "RankFailure",
    "StopAsked",
    "Transport",
    "agree",
    "describe",
    "mpi_transport",
    "settle",
]

#: How to get the MPI engine's dependencies.
EXTRA_HINT = "pip install 'khop[mpi]'"


class Transport(Protocol):
    """What the engine needs from MPI (``rank`` and ``size`` plus five collectives)."""

    rank: int
    size: int

    def alltoallv(self, send: np.ndarray, scounts, recv: np.ndarray, rcounts) -> None: ...

    def gatherv(self, send: np.ndarray, recv: np.ndarray | None, counts) -> None: ...

    def allgather(self, obj: Any) -> list: ...

    def bcast(self, array: np.ndarray) -> np.ndarray: ...

    def abort(self, code: int) -> None: ...


class RankFailure(Exception):
    """A failure some rank met, agreed on by every rank.

    Attributes
    ----------
    kind : {"input", "memory", "internal", "interrupted"}
        Bad input (a :class:`~khop.errors.KhopInputError`), out of memory, a
        bug, or a stop asked by a signal (the message is its number).
    message : str
    rank : int
        The lowest rank that failed.
    """

    def __init__(self, kind: str, message: str, rank: int):
        super().__init__(message)
        self.kind, self.message, self.rank = kind, message, rank

    def as_error(self) -> BaseException:
        """What rank 0 raises: a KhopInputError, a MemoryError, a RuntimeError, or for
        a stop the signal's own (``KeyboardInterrupt``, :class:`~khop.errors.Terminated`)."""
        message = self.message if self.rank == 0 else f"{self.message} (MPI rank {self.rank})"
        if self.kind == "input":
            return KhopInputError(message)
        if self.kind == "memory":
            return MemoryError(message)
        if self.kind == "interrupted":  # as one process unwinds for that signal
            return interruption(int(self.message))
        return RuntimeError(message)


class PeerFailure(Exception):
    """Raised inside the step loop when a collective shows that another rank failed."""


class StopAsked(Exception):
    """Raised in rank 0's step loop when a stop was asked (a signal): every rank hears
    it as a failure of kind ``"interrupted"``, whose message is the signal's number."""

    def __init__(self, signum: int):
        super().__init__(str(int(signum)))
        self.signum = int(signum)


def describe(exc: BaseException, rank: int) -> tuple[str, str, int]:
    """``(kind, message, rank)`` of an exception, for :class:`RankFailure`."""
    if isinstance(exc, RankFailure):
        return exc.kind, exc.message, exc.rank
    if isinstance(exc, StopAsked):
        return "interrupted", str(exc.signum), rank
    if isinstance(exc, KhopInputError):
        return "input", str(exc), rank
    if isinstance(exc, MemoryError):
        return "memory", str(exc), rank
    if os.environ.get("KHOP_DEBUG"):
        traceback.print_exception(exc, file=sys.stderr)
    return "internal", f"{type(exc).__name__}: {exc}", rank


def settle(transport: Transport, failure: tuple[str, str, int] | None) -> None:
    """Every rank says whether it failed; raise the lowest rank's failure on all of them."""
    failures = [f for f in transport.allgather(failure) if f is not None]
    if failures:
        raise RankFailure(*min(failures, key=lambda f: f[2]))


def agree(transport: Transport, fn: Callable[[], Any]) -> Any:
    """Run ``fn`` on every rank; if it fails on any, raise that failure on all (a checkpoint)."""
    try:
        value, failure = fn(), None
    except Exception as exc:  # every kind: the other ranks must hear of it
        value, failure = None, describe(exc, transport.rank)
    settle(transport, failure)
    return value


@dataclass(eq=False)
class MpiTransport:
    """:class:`Transport` over an mpi4py communicator, with float64 numpy buffers."""

    comm: Any

    def __post_init__(self):
        from mpi4py import MPI

        self._double = MPI.DOUBLE
        self.rank, self.size = self.comm.Get_rank(), self.comm.Get_size()

    def alltoallv(self, send, scounts, recv, rcounts) -> None:
        sd, rd = _displacements(scounts), _displacements(rcounts)
        self.comm.Alltoallv(
            [send, (scounts, sd), self._double], [recv, (rcounts, rd), self._double]
        )

    def gatherv(self, send, recv, counts) -> None:
        spec = [recv, (counts, _displacements(counts)), self._double] if self.rank == 0 else None
        self.comm.Gatherv([send, self._double], spec, root=0)

    def allgather(self, obj):
        return self.comm.allgather(obj)

    def bcast(self, array: np.ndarray) -> np.ndarray:
        self.comm.Bcast(array, root=0)
        return array

    def abort(self, code: int) -> None:
        self.comm.Abort(code)


def _displacements(counts) -> np.ndarray:
    counts = np.asarray(counts, dtype=np.int64)
    return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)


def mpi_transport(comm=None) -> MpiTransport:
    """The world communicator (MPI starts here), or refuse with how to install mpi4py."""
    try:
        from mpi4py import MPI
    except ImportError:
        raise KhopInputError(
            f"the MPI engine needs mpi4py, which is not installed; {EXTRA_HINT}"
        ) from None
    return MpiTransport(MPI.COMM_WORLD if comm is None else comm)
