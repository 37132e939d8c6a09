"""One agent's plan as a file, self-describing and readable from any language.

``khop plan`` writes one per agent, ``khop deploy`` one per agent into its
private folder, and ``khop agent PLAN`` starts from it alone: no scenario,
no system, nothing of the other agents is read, so reading is linear in the
file's size (an agent of a 10^5-agent team reads its own rows only).

Layout (every integer little-endian)::

    offset   size  field
    0        8     magic           b"KHOPPLAN"
    8        4     version         uint32, :data:`VERSION`
    12       4     crc32           uint32, zlib CRC-32 of every byte from offset 32 on
    16       8     header_bytes    uint64, H: the JSON header's length (a multiple of 8)
    24       8     data_bytes      uint64, D: the binary part's length
    32       H     header          UTF-8 JSON (msgspec), padded with spaces
    32 + H   D     binary part     raw little-endian float64 / int64 arrays

Every array of the plan lies in the binary part and is named in the header
by ``{"offset": bytes from the binary part's start, "dtype": "<f8" | "<i8",
"shape": [...]}`` (C order; shape ``[]`` is a scalar), so each float is its
own 8 bytes and comes back bit for bit.  The scalars the header holds as
JSON numbers (``dt``, ``timeout``) are written in their shortest exact
form, which reads back as the same double (``docs/deploy.md`` lists the header's
fields).  The file holds its plan set's secret key: created with mode 0600, written
whole beside its place and renamed into it, refused when others may read it."""

from __future__ import annotations

import os
import secrets
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np

from khop.control.agent import AgentObserver
from khop.control.dynamics import AgentModel
from khop.control.task_terms import FeedbackGains
from khop.control.team import RowModels
from khop.engines.deploy.plan import AgentLaw, AgentPlan, Link
from khop.engines.deploy.plan_checks import check_plan, check_private
from khop.errors import KhopInputError

__all__ = ["FORMAT", "MAGIC", "VERSION", "PlanFile", "RunParams", "read_plan_file", "write_plan"]

MAGIC = b"KHOPPLAN"
VERSION = 1
#: The header's ``format`` field.
FORMAT = "khop agent plan"
PREAMBLE = struct.Struct("<8sIIQQ")  # magic, version, crc32, header bytes, data bytes

Label = int | str


class ArrayRef(msgspec.Struct, frozen=True):
    """An array of the binary part."""  # the header's other structs: docs/deploy.md

    offset: int
    dtype: Literal["<f8", "<i8"]
    shape: list[int]


class NeighbourHead(msgspec.Struct, frozen=True):
    index: int
    label: Label
    endpoint: str | None = None


class LinkHead(msgspec.Struct, frozen=True):
    peer: int
    relay_out: ArrayRef
    relay_in: ArrayRef
    shared: ArrayRef
    shared_rows: ArrayRef


class ModelHead(msgspec.Struct, frozen=True):
    name: str
    A: ArrayRef
    B: ArrayRef | None
    nonlinearity: Literal["sin", "tanh"] | None
    amplitude: ArrayRef


class ModelRows(msgspec.Struct, frozen=True):
    model: int
    rows: ArrayRef | None


class ObserverHead(msgspec.Struct, frozen=True):
    targets: ArrayRef
    omega: ArrayRef
    theta: ArrayRef
    pi: ArrayRef
    G: ArrayRef
    models: list[ModelRows]


class LawHead(msgspec.Struct, frozen=True):
    true_neighbours: ArrayRef
    estimate_rows: ArrayRef
    bias: ArrayRef
    feedback: ArrayRef
    damping: ArrayRef


class RunHead(msgspec.Struct, frozen=True):
    id: int
    mode: Literal["sync", "async"]
    timeout: float
    on_loss: Literal["stop", "continue"]
    scenario: str


class Header(msgspec.Struct, frozen=True):
    format: str
    version: int
    index: int
    label: Label
    n: int
    dim: int
    input_dim: int
    dt: float
    steps_total: int
    record_at: ArrayRef
    listen: str | None
    connect: list[str]
    neighbours: list[NeighbourHead]
    links: list[LinkHead]
    models: list[ModelHead]
    model: int
    observer: ObserverHead
    law: LawHead
    x0: ArrayRef
    xhat0: ArrayRef
    uhat0: ArrayRef
    pair_rows: ArrayRef
    run: RunHead
    plan_set: str
    secret: str


@dataclass(frozen=True, slots=True)
class RunParams:
    """How the agents of a plan set run: the run id (``None``: the plan set's first 4 bytes),
    ``mode``, ``timeout`` (s), ``on_loss``, and the scenario's name (parts' default folder)."""

    run: int | None = None
    mode: str = "sync"
    timeout: float = 2.0
    on_loss: str = "stop"
    scenario: str = "scenario"


@dataclass(frozen=True, slots=True)
class PlanFile:
    """What a plan file holds: the plan, the run, and the endpoints (``None``: to be given).

    ``neighbour_labels`` and ``neighbour_endpoints`` follow ``plan.neighbours``.
    """

    plan: AgentPlan
    run: RunParams
    listen: str | None = None
    connect: tuple[str, ...] = ()
    neighbour_labels: tuple = ()
    neighbour_endpoints: tuple = ()


def run_of(plan_set: bytes) -> int:
    """The default run id of a plan set: its first 4 bytes, little-endian."""
    return int.from_bytes(bytes(plan_set)[:4].ljust(4, b"\0"), "little")


# ------------------------------------------------------------------ writing
class _Binary:
    """The binary part as it is laid out: each array appended, its reference returned."""

    def __init__(self):
        self.chunks: list[bytes] = []
        self.size = 0

    def add(self, value, kind: str) -> ArrayRef:
        a = np.asarray(value)
        dtype = np.dtype("<f8" if kind == "f" else "<i8")
        if not np.can_cast(a.dtype, dtype, "safe"):
            raise ValueError(f"a plan array of dtype {a.dtype} cannot be written as {dtype}")
        data = np.ascontiguousarray(a, dtype=dtype).tobytes()
        ref = ArrayRef(self.size, dtype.str, list(a.shape))
        self.chunks.append(data)
        self.size += len(data)
        return ref


def _label(value) -> Label:
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, str):
        return value
    raise ValueError(f"agent label {value!r} ({type(value).__name__}) is neither int nor str")


def _model_table(plan: AgentPlan) -> tuple[list[AgentModel], dict[int, int]]:
    """The distinct models of the plan (its own, its targets'), by identity, and their places."""
    models: list[AgentModel] = []
    at: dict[int, int] = {}
    for model in [plan.model, *(m for m, _ in plan.observer.models.parts)]:
        if id(model) not in at:
            at[id(model)] = len(models)
            models.append(model)
    return models, at


def encode_plan(plan: AgentPlan, *, labels=None, run: RunParams | None = None,
                listen: str | None = None, connect=(), endpoints=None) -> bytes:  # fmt: skip
    """The bytes of ``plan``'s file.

    ``labels`` maps an agent index to its label (default: the index), for
    the neighbours; ``endpoints`` gives each neighbour's (in
    ``plan.neighbours`` order; default none).
    """
    run = run or RunParams()
    rid = run_of(plan.plan_set) if run.run is None else int(run.run)
    if not np.isfinite([plan.dt, run.timeout]).all():  # JSON numbers: finite ones only
        raise ValueError(f"dt = {plan.dt}, timeout = {run.timeout}: not for a plan file")
    b = _Binary()
    models, at = _model_table(plan)
    obs, law = plan.observer, plan.law
    endpoints = [None] * len(plan.neighbours) if endpoints is None else list(endpoints)
    head = Header(
        format=FORMAT,
        version=VERSION,
        index=int(plan.index),
        label=_label(plan.label),
        n=int(plan.n),
        dim=int(plan.dim),
        input_dim=int(plan.input_dim),
        dt=float(plan.dt),
        steps_total=int(plan.steps_total),
        record_at=b.add(plan.record_at, "i"),
        listen=listen,
        connect=[str(e) for e in connect],
        neighbours=[
            NeighbourHead(int(j), _label(j if labels is None else labels[int(j)]), e)
            for j, e in zip(plan.neighbours, endpoints, strict=True)
        ],
        links=[
            LinkHead(int(k.peer), b.add(k.relay_out, "i"), b.add(k.relay_in, "i"),
                     b.add(k.shared, "i"), b.add(k.shared_rows, "i"))
            for k in plan.links
        ],  # fmt: skip
        models=[
            ModelHead(m.name, b.add(m.A, "f"), None if m.B is None else b.add(m.B, "f"),
                      m.nonlinearity, b.add(m.amplitude, "f"))
            for m in models
        ],  # fmt: skip
        model=at[id(plan.model)],
        observer=ObserverHead(
            b.add(obs.targets, "i"), b.add(obs.omega, "f"), b.add(obs.theta, "f"),
            b.add(obs.pi, "f"), b.add(obs.G, "f"),
            [ModelRows(at[id(m)], None if rows is None else b.add(rows, "i"))
             for m, rows in obs.models.parts],
        ),  # fmt: skip
        law=LawHead(
            b.add(law.true_neighbours, "i"), b.add(law.estimate_rows, "i"), b.add(law.bias, "f"),
            b.add(law.gains.feedback, "f"), b.add(law.gains.damping, "f"),
        ),  # fmt: skip
        x0=b.add(plan.x0, "f"),
        xhat0=b.add(plan.xhat0, "f"),
        uhat0=b.add(plan.uhat0, "f"),
        pair_rows=b.add(plan.pair_rows, "i"),
        run=RunHead(rid, run.mode, float(run.timeout), run.on_loss, str(run.scenario)),
        plan_set=bytes(plan.plan_set).hex(),
        secret=bytes(plan.secret).hex(),
    )
    text = msgspec.json.encode(head)
    text += b" " * (-len(text) % 8)  # the binary part starts 8-aligned
    body = text + b"".join(b.chunks)
    crc = zlib.crc32(body)
    return PREAMBLE.pack(MAGIC, VERSION, crc, len(text), b.size) + body


def write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (a temporary file beside it, then a rename), with
    mode 0600 from the start: a plan holds its set's secret key."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.part")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        try:
            os.fchmod(fd, 0o600)  # whatever the umask
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_plan(plan: AgentPlan, path: Path, **where) -> Path:
    """Write ``plan``'s file to ``path`` (see :func:`encode_plan` for ``where``); returns it."""
    write_private(Path(path), encode_plan(plan, **where))
    return Path(path)


# ------------------------------------------------------------------ reading
def read_plan_file(path: Path) -> PlanFile:
    """Read the plan file at ``path``.

    Raises
    ------
    KhopInputError
        One line: a file that cannot be read, is not a plan (its magic), is of another
        format version, is truncated or corrupt, or is readable by others.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise KhopInputError(f"cannot read plan {path}: {exc.strerror or exc}") from None
    read = decode_plan(data, str(path))
    check_private(path)  # it holds the secret: refused when others may read it
    return read


def decode_plan(data: bytes, source: str = "<plan>") -> PlanFile:
    """The :class:`PlanFile` of a plan file's bytes (``source`` names it in messages)."""
    if data[: len(MAGIC)] != MAGIC[: len(data)] or not data:
        raise KhopInputError(
            f"{source} is not a khop agent plan (it does not start with {MAGIC.decode()}); "
            "'khop plan SCENARIO --out DIR' writes plans, and 'khop agent SCENARIO --id LABEL' "
            "starts an agent from a scenario"
        )
    if len(data) < PREAMBLE.size:
        raise KhopInputError(f"{source} is a truncated plan: {len(data)} bytes")
    _, version, crc, h, d = PREAMBLE.unpack_from(data)
    if version != VERSION:
        raise KhopInputError(
            f"{source} is a plan of format version {version}; this khop reads version {VERSION}"
        )
    want = PREAMBLE.size + h + d
    if len(data) != want:
        what = "truncated" if len(data) < want else "corrupt"
        raise KhopInputError(
            f"{source} is a {what} plan: {len(data)} bytes, its preamble says {want}"
        )
    if zlib.crc32(memoryview(data)[PREAMBLE.size :]) != crc:
        raise KhopInputError(f"{source} is a corrupt plan: its CRC-32 does not match")
    try:
        head = msgspec.json.decode(data[PREAMBLE.size : PREAMBLE.size + h], type=Header)
        if head.format != FORMAT or head.version != VERSION:
            raise ValueError(f"format {head.format!r} version {head.version}")
        read = _rebuild(head, bytearray(data[PREAMBLE.size + h :]))
        check_plan(read.plan)
        return read
    except (msgspec.DecodeError, ValueError, IndexError, TypeError) as exc:
        raise KhopInputError(f"{source} is not a valid plan: {exc}") from None


def _arrays(data: bytearray):
    """``arr(ref)``: the array ``ref`` names, a view of ``data`` (checked to lie within it)."""

    def arr(ref: ArrayRef) -> np.ndarray:
        count = 1
        for s in ref.shape:
            if s < 0:
                raise ValueError(f"array shape {ref.shape}")
            count *= s
        if ref.offset < 0 or ref.offset % 8 or ref.offset + 8 * count > len(data):
            raise ValueError(f"array at {ref.offset} of {count} items outside the binary part")
        return np.frombuffer(data, ref.dtype, count, ref.offset).reshape(ref.shape)

    return arr


def _rebuild(head: Header, data: bytearray) -> PlanFile:
    arr = _arrays(data)
    models = [
        AgentModel(
            name=m.name,
            A=arr(m.A),
            nonlinearity=m.nonlinearity,
            amplitude=float(a[()]) if (a := arr(m.amplitude)).ndim == 0 else a,
            B=None if m.B is None else arr(m.B),
        )
        for m in head.models
    ]

    def model(i: int) -> AgentModel:  # a negative index is no model either
        return models[i] if i >= 0 else models[len(models)]

    o, law = head.observer, head.law
    neighbours = np.array([j.index for j in head.neighbours], dtype=np.int64)
    links = tuple(
        Link(k.peer, arr(k.relay_out), arr(k.relay_in), arr(k.shared), arr(k.shared_rows))
        for k in head.links
    )
    if [k.peer for k in links] != neighbours.tolist():
        raise ValueError("its links are not one per neighbour, in order")
    plan = AgentPlan(
        index=head.index,
        label=head.label,
        n=head.n,
        dim=head.dim,
        input_dim=head.input_dim,
        dt=head.dt,
        steps_total=head.steps_total,
        record_at=arr(head.record_at),
        neighbours=neighbours,
        links=links,
        observer=AgentObserver(
            index=head.index, targets=arr(o.targets), omega=arr(o.omega), theta=arr(o.theta),
            pi=arr(o.pi), G=arr(o.G),
            models=RowModels(tuple((model(p.model), None if p.rows is None else arr(p.rows))
                                   for p in o.models)),
        ),  # fmt: skip
        law=AgentLaw(
            true_neighbours=arr(law.true_neighbours),
            estimate_rows=arr(law.estimate_rows),
            bias=arr(law.bias),
            gains=FeedbackGains(feedback=arr(law.feedback), damping=arr(law.damping)),
        ),
        model=model(head.model),
        x0=arr(head.x0),
        xhat0=arr(head.xhat0),
        uhat0=arr(head.uhat0),
        pair_rows=arr(head.pair_rows),
        plan_set=bytes.fromhex(head.plan_set),
        secret=bytes.fromhex(head.secret),
    )
    if not 0 <= head.run.id < 2**32:
        raise ValueError(f"run id {head.run.id} does not fit in 32 bits")
    r = head.run
    return PlanFile(
        plan=plan,
        run=RunParams(r.id, r.mode, r.timeout, r.on_loss, r.scenario),
        listen=head.listen,
        connect=tuple(head.connect),
        neighbour_labels=tuple(j.label for j in head.neighbours),
        neighbour_endpoints=tuple(j.endpoint for j in head.neighbours),
    )
