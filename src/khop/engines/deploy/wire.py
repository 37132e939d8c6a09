"""The bytes one agent sends another: a 32-byte header, float64 values, a 16-byte tag.

Layout (little-endian, :data:`HEADER`, then the values, then the tag)::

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
    32+8v   16    tag          (:data:`TAG_BYTES`: HMAC-SHA-256, truncated, see below)

Both ends know from the scenario (the paper's Assumption 2) which agents a
message relays and which targets it carries estimates of, so the payload is
the values alone: a message of ``v`` floats costs exactly
``HEADER_BYTES + 8 v`` = ``48 + 8 v`` bytes (:data:`HEADER_BYTES` counts
every byte that is not a value: the 32 of :data:`HEADER` before them and
the tag after).  A state is ``N`` floats and an input ``m`` (the team's input
dimension; ``m = N`` without an input matrix): the receiver knows both, and
the link's size for each kind (:meth:`khop.engines.deploy.plan.Link.floats`).
Raw float64 bytes (not text, not a schema'd encoding) keep every value bit
for bit, so a deployed run can equal the in-process reference exactly.

The tag
-------
``tag = HMAC-SHA-256(secret, plan_set || header || values)[:16]``
(:class:`WireKey`), keyed by the plan set's shared ``secret``
(:attr:`~khop.engines.deploy.plan.AgentPlan.secret`, 32 random bytes).  The
plan set's id (16 bytes) is authenticated but does not travel: both ends
hold it, so a message of another plan set fails exactly as a forged one
does, and the header keeps its layout (the reserved bytes stay zero: two of
them could not name a plan set safely, 1 in 65,536 would collide, and the
tag must be checked anyway).  16 bytes (128 bits, RFC 4868's truncation)
make a forgery a 2^-128 guess and cost half of a full tag on every message.

:func:`decode` checks everything a receiver can check before using a
value (length, version, tag, run, addressee, sender, kind, size); a message
that fails is dropped and counted under the reason :class:`WireError` gives.
The tag is checked right after the version (which says the layout), so a
message counted under any later reason came from a holder of the key.
Replays (an authentic message sent again) pass :func:`decode`: the receiver
drops those (:mod:`khop.engines.deploy.node`).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct
from dataclasses import dataclass

import numpy as np

__all__ = [
    "FIELDS_BYTES",
    "HEADER",
    "HEADER_BYTES",
    "TAG_BYTES",
    "UNKEYED",
    "VERSION",
    "Kind",
    "Packet",
    "WireError",
    "WireKey",
    "decode",
    "encode",
]

#: 2: the 16-byte tag after the values (1 had none).
VERSION = 2
HEADER = struct.Struct("<BBHIIIQd")
#: The header's fields, ahead of the values.
FIELDS_BYTES = HEADER.size  # 32
#: The tag after the values.
TAG_BYTES = 16
#: Every byte of a message that is not a value (header and tag): ``len = HEADER_BYTES + 8 v``.
HEADER_BYTES = FIELDS_BYTES + TAG_BYTES  # 48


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


class WireKey:
    """What signs and checks the messages of one plan set: its ``secret`` and its id.

    ``tag(data)`` is ``HMAC-SHA-256(secret, plan_set || data)`` cut to
    :data:`TAG_BYTES`; the keyed state after ``plan_set`` is computed once, each
    message copies it (about 2 us a message).
    """

    __slots__ = ("_keyed",)

    def __init__(self, secret: bytes, plan_set: bytes):
        self._keyed = hmac.new(bytes(secret), bytes(plan_set), hashlib.sha256)

    def tag(self, data) -> bytes:
        """The tag of ``data`` (the header and the values)."""
        mac = self._keyed.copy()
        mac.update(data)
        return mac.digest()[:TAG_BYTES]


#: The key of no plan set (an empty secret): the default of :func:`encode` and
#: :func:`decode`, for tests; every engine signs with its plan set's key, and a deployed
#: agent refuses a plan without a secret.
UNKEYED = WireKey(b"", b"")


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
    kind: Kind, run: int, sender: int, receiver: int, round: int, sent_at: float, values,
    *, key: WireKey = UNKEYED,
) -> bytes:  # fmt: skip
    """The message's bytes: :data:`HEADER`, ``values`` as float64 (any shape, flattened),
    then the tag ``key`` gives them."""
    body = HEADER.pack(VERSION, int(kind), 0, run, sender, receiver, round, sent_at)
    if values is not None:
        body += np.ascontiguousarray(values, dtype="<f8").tobytes()
    return body + key.tag(body)


def decode(
    data: bytes, *, run: int, receiver: int, sender: int | None = None,
    key: WireKey = UNKEYED,
) -> Packet:  # fmt: skip
    """Check and unpack a message addressed to ``receiver`` in run ``run``.

    Parameters
    ----------
    data : bytes
    run, receiver : int
        What the message must say.
    sender : int, optional
        The sender the Zenoh key it came on names (then the header must agree).
    key : WireKey
        The plan set's (the sender's must be the same).

    Raises
    ------
    WireError
        With ``reason`` one of ``"short"``, ``"version"``, ``"auth"`` (the tag is
        not the key's: forged, altered, or of another plan set), ``"reserved"``,
        ``"run"``, ``"receiver"``, ``"sender"``, ``"kind"``, ``"size"``.
    """
    if len(data) < HEADER_BYTES:
        raise WireError("short", f"{len(data)} bytes, header and tag are {HEADER_BYTES}")
    version, kind, reserved, run_id, src, dst, rnd, sent_at = HEADER.unpack_from(data)
    if version != VERSION:
        raise WireError("version", f"version {version}, this is {VERSION}")
    end = len(data) - TAG_BYTES
    view = memoryview(data)
    if not hmac.compare_digest(key.tag(view[:end]), view[end:]):
        raise WireError("auth", "the tag is not the plan set's")
    if reserved:
        raise WireError("reserved", f"reserved field {reserved}")
    if run_id != run:
        raise WireError("run", f"run {run_id:08x}, this is {run:08x}")
    if dst != receiver:
        raise WireError("receiver", f"addressed to {dst}")
    if sender is not None and src != sender:
        raise WireError("sender", f"header says {src}, the Zenoh key {sender}")
    try:
        kind = Kind(kind)
    except ValueError:
        raise WireError("kind", f"kind {kind}") from None
    body = end - FIELDS_BYTES
    if body % 8:
        raise WireError("size", f"{body} bytes of values is not a whole number of floats")
    values = np.frombuffer(data, dtype="<f8", offset=FIELDS_BYTES, count=body // 8)
    return Packet(kind, run_id, src, dst, rnd, sent_at, values)
