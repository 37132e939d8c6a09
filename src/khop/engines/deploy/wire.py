"""The bytes one agent sends another: a 32-byte header, then float64 values.

Layout (little-endian, :data:`HEADER`)::

    offset  size  field
    0       1     version      (:data:`VERSION`; any other value is dropped)
    1       1     kind         (:class:`Kind`)
    2       2     reserved     (zero)
    4       4     run          (the run's id: messages of another run are dropped)
    8       4     sender       (agent index)
    12      4     receiver     (agent index)
    16      8     round        (the sender's round or step)
    24      8     sent_at      (the sender's clock at sending, seconds since the epoch)
    32      8 v   v float64 values, in the order of :mod:`khop.engines.deploy.plan`

Both ends know from the scenario (the paper's Assumption 2) which agents a
message relays and which targets it carries estimates of, so the payload is
the values alone: a message of ``v`` floats costs exactly ``32 + 8 v``
bytes.  A state is ``N`` floats and an input ``m`` (the team's input
dimension; ``m = N`` without an input matrix): the receiver knows both, and
the link's size for each kind (:meth:`khop.engines.deploy.plan.Link.floats`).
Raw float64 bytes (not text, not a schema'd encoding) keep every value bit
for bit, so a deployed run can equal the in-process reference exactly.

:func:`decode` checks everything a receiver can check before using a
value (length, version, run, addressee, sender, kind, size); a message that
fails is dropped and counted under the reason :class:`WireError` gives.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import numpy as np

__all__ = ["HEADER", "HEADER_BYTES", "VERSION", "Kind", "Packet", "WireError", "decode", "encode"]

VERSION = 1
HEADER = struct.Struct("<BBHIIIQd")
HEADER_BYTES = HEADER.size  # 32


class Kind(enum.IntEnum):
    """What a message is.

    In synchronous mode a round is two exchanges (``STATE``, then
    ``INPUT``); in asynchronous mode each step sends one ``FULL`` message.
    ``HEARTBEAT`` carries no values: a waiting agent sends it so that its
    neighbours can tell waiting from silence.
    """

    STATE = 1
    INPUT = 2
    FULL = 3
    HEARTBEAT = 4


class WireError(ValueError):
    """A message that cannot be used; ``reason`` is the counter it is dropped under."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class Packet:
    """A decoded message: header fields and the values, shape (v,)."""

    kind: Kind
    run: int
    sender: int
    receiver: int
    round: int
    sent_at: float
    values: np.ndarray


def encode(
    kind: Kind, run: int, sender: int, receiver: int, round: int, sent_at: float, values
) -> bytes:
    """The message's bytes: :data:`HEADER`, then ``values`` as float64 (any shape, flattened)."""
    head = HEADER.pack(VERSION, int(kind), 0, run, sender, receiver, round, sent_at)
    if values is None:
        return head
    return head + np.ascontiguousarray(values, dtype="<f8").tobytes()


def decode(data: bytes, *, run: int, receiver: int, sender: int | None = None) -> Packet:
    """Check and unpack a message addressed to ``receiver`` in run ``run``.

    Parameters
    ----------
    data : bytes
    run, receiver : int
        What the message must say.
    sender : int, optional
        The sender the key it came on names (then the header must agree).

    Raises
    ------
    WireError
        With ``reason`` one of ``"short"``, ``"version"``, ``"reserved"``,
        ``"run"``, ``"receiver"``, ``"sender"``, ``"kind"``, ``"size"``.
    """
    if len(data) < HEADER_BYTES:
        raise WireError("short", f"{len(data)} bytes, a header is {HEADER_BYTES}")
    version, kind, reserved, run_id, src, dst, rnd, sent_at = HEADER.unpack_from(data)
    if version != VERSION:
        raise WireError("version", f"version {version}, this is {VERSION}")
    if reserved:
        raise WireError("reserved", f"reserved field {reserved}")
    if run_id != run:
        raise WireError("run", f"run {run_id:08x}, this is {run:08x}")
    if dst != receiver:
        raise WireError("receiver", f"addressed to {dst}")
    if sender is not None and src != sender:
        raise WireError("sender", f"header says {src}, key says {sender}")
    try:
        kind = Kind(kind)
    except ValueError:
        raise WireError("kind", f"kind {kind}") from None
    body = len(data) - HEADER_BYTES
    if body % 8:
        raise WireError("size", f"{body} bytes of values is not a whole number of floats")
    values = np.frombuffer(data, dtype="<f8", offset=HEADER_BYTES)
    return Packet(kind, run_id, src, dst, rnd, sent_at, values)
