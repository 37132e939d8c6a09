"""Authenticated messages: every message carries an HMAC tag under the plan set's key;
forged, altered, foreign and replayed messages are dropped, counted, never used."""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from khop.engines.deploy.node import NodeOptions, _Links, key, plan_key
from khop.engines.deploy.plan import agent_plans
from khop.engines.deploy.wire import (
    FIELDS_BYTES,
    HEADER,
    TAG_BYTES,
    VERSION,
    Kind,
    WireError,
    WireKey,
    decode,
    encode,
)
from khop.errors import KhopInputError
from khop.scenario.spec import builtin_scenario
from khop.system import build_system

SECRET, PLAN_SET = bytes(range(32)), bytes(range(100, 116))


def _reason(data: bytes, wire_key: WireKey, **where) -> str | None:
    try:
        decode(data, key=wire_key, **where)
    except WireError as exc:
        return exc.reason
    return None


# ---------------------------------------------------------------- the wire
def test_a_keyed_message_travels_bit_for_bit_and_its_tag_is_the_hmac():
    import hashlib
    import hmac

    k = WireKey(SECRET, PLAN_SET)
    values = np.array([0.1, -0.0, np.pi, 1e-300, -5e300, np.nan])
    data = encode(Kind.FULL, 0xDEADBEEF, 3, 7, 2**40, 1.5, values, key=k)
    assert len(data) == FIELDS_BYTES + 8 * len(values) + TAG_BYTES
    assert data[0] == VERSION == 2
    # The tag: HMAC-SHA-256 over plan_set || header || values, cut to 16 bytes.
    want = hmac.new(SECRET, PLAN_SET + data[:-TAG_BYTES], hashlib.sha256).digest()[:TAG_BYTES]
    assert data[-TAG_BYTES:] == want
    packet = decode(data, run=0xDEADBEEF, receiver=7, sender=3, key=k)
    assert (packet.kind, packet.round, packet.sent_at) == (Kind.FULL, 2**40, 1.5)
    assert packet.values.tobytes() == values.tobytes()  # NaN and -0.0 included
    beat = encode(Kind.HEARTBEAT, 1, 0, 1, 4, 2.0, None, key=k)
    assert len(beat) == FIELDS_BYTES + TAG_BYTES
    assert decode(beat, run=1, receiver=1, key=k).values.size == 0


def test_a_flipped_bit_anywhere_is_dropped():
    """Every bit of header, values and tag: the tag fails (``auth``), except in the version
    byte, which is checked first (another version's layout is not this one's)."""
    k = WireKey(SECRET, PLAN_SET)
    data = encode(Kind.INPUT, 9, 1, 2, 17, 3.25, np.arange(5.0), key=k)
    where = {"run": 9, "receiver": 2, "sender": 1}
    assert _reason(data, k, **where) is None
    reasons = {}
    for bit in range(8 * len(data)):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        reasons[bit] = _reason(bytes(flipped), k, **where)
    assert {reasons[b] for b in range(8)} == {"version"}
    assert {reasons[b] for b in range(8, 8 * len(data))} == {"auth"}


def test_a_wrong_key_or_another_plan_set_is_auth():
    mine = WireKey(SECRET, PLAN_SET)
    data = encode(Kind.STATE, 9, 1, 2, 0, 0.0, np.ones(2), key=mine)
    where = {"run": 9, "receiver": 2, "sender": 1}
    assert _reason(data, WireKey(os.urandom(32), PLAN_SET), **where) == "auth"
    assert _reason(data, WireKey(SECRET, bytes(16)), **where) == "auth"  # same secret
    assert _reason(data, WireKey(b"", b""), **where) == "auth"  # unkeyed
    assert _reason(data, mine, **where) is None
    # A truncated tag, a message too short for one:
    assert _reason(data[:-1], mine, **where) == "auth"
    assert _reason(data[: FIELDS_BYTES + TAG_BYTES - 1], mine, **where) == "short"


# ---------------------------------------------------------------- the node
class _Quiet:
    """Stands in for a Zenoh session: publishers that keep nothing, subscribers that get
    nothing (the test feeds the inbox)."""

    def declare_publisher(self, key, **kw):
        class Pub:
            def put(self, data):
                pass

        return Pub()

    def declare_subscriber(self, key, callback):
        return None


@pytest.fixture(scope="module")
def plan():
    pytest.importorskip("zenoh")
    system = build_system(builtin_scenario("paper"))
    return agent_plans(system, [1])[0]  # agent 2 of the path: neighbours 1 and 3


def _links(plan, mode="sync"):
    return _Links(_Quiet(), plan, NodeOptions(run=5, listen=(), connect=(), mode=mode))


def _from(links, kind, round, sent_at=1.0, *, p=0, wire_key=None, values=None):
    """A message from the neighbour at position ``p``, of the size its link carries.

    ``sent_at`` counts seconds from when the links began (a message stamped before
    that is a recording of an earlier run, dropped whatever its tag).
    """
    plan = links.plan
    sent_at = links.since + links.options.timeout + sent_at
    size = plan.links[p].floats(kind, round, plan.dim, plan.input_dim, incoming=True)
    values = np.full(size, float(round)) if values is None else values
    return encode(kind, 5, int(plan.neighbours[p]), plan.index, round, sent_at, values,
                  key=links.key if wire_key is None else wire_key)  # fmt: skip


def _feed(links, *messages, p=0, at=1.0):
    for data in messages:
        links.inbox.put((p, data, at))
        assert links.receive(0.0)


def test_an_older_round_after_a_newer_one_is_a_replay(plan):
    links = _links(plan, mode="async")
    _feed(links, _from(links, Kind.FULL, 7), _from(links, Kind.FULL, 3))
    assert dict(links.dropped) == {"replay": 1} and list(links.pending) == [(Kind.FULL, 7, 0)]
    _feed(links, _from(links, Kind.FULL, 7))  # the same round again: a replay too
    _feed(links, _from(links, Kind.STATE, 0))  # another kind: its own newest
    _feed(links, _from(links, Kind.FULL, 3, p=1), p=1)  # another sender: its own newest
    assert dict(links.dropped) == {"replay": 2}
    assert set(links.pending) == {(Kind.FULL, 7, 0), (Kind.STATE, 0, 0), (Kind.FULL, 3, 1)}
    assert links.newest == {(0, Kind.FULL): 7, (0, Kind.STATE): 0, (1, Kind.FULL): 3}
    # The values held are the first accepted, not a replay's (which can carry no other).
    assert np.all(links.pending[(Kind.FULL, 7, 0)][0] == 7.0)


def test_sync_drops_a_round_older_than_the_one_gathered_and_takes_one_ahead(plan):
    links = _links(plan)
    links.floor = 4  # gathering round 4
    _feed(links, _from(links, Kind.STATE, 3), _from(links, Kind.STATE, 5))
    assert dict(links.dropped) == {"late": 1} and list(links.pending) == [(Kind.STATE, 5, 0)]


def test_a_replayed_heartbeat_is_dropped_and_keeps_no_one_alive(plan):
    links = _links(plan)
    _feed(links, _from(links, Kind.HEARTBEAT, 0, sent_at=10.0), at=10.0)
    _feed(links, _from(links, Kind.HEARTBEAT, 0, sent_at=10.0), at=50.0)  # the same again
    _feed(links, _from(links, Kind.HEARTBEAT, 0, sent_at=9.0), at=60.0)  # an older one
    assert dict(links.dropped) == {"replay": 2} and links.heard[0] == 10.0
    _feed(links, _from(links, Kind.HEARTBEAT, 0, sent_at=11.0), at=70.0)  # the next one
    assert links.heard[0] == 70.0 and not links.pending


def test_a_forged_message_is_dropped_counted_and_never_heard(plan):
    """Right run, header and size, another key: ``auth``, before anything else is noted;
    the same bytes tagged with the plan set's key are taken (so only the tag differs)."""
    links = _links(plan)
    forger = WireKey(os.urandom(32), plan.plan_set)
    forged = [_from(links, kind, r, 1.0 + r + 10 * kind, wire_key=forger)
              for kind in Kind for r in (0, 1, 2)]  # fmt: skip
    _feed(links, *forged)
    assert dict(links.dropped) == {"auth": len(forged)}
    assert not links.pending and not links.newest and np.isnan(links.heard).all()
    retagged = [d[:-TAG_BYTES] + links.key.tag(d[:-TAG_BYTES]) for d in forged]
    _feed(links, *retagged)
    assert dict(links.dropped) == {"auth": len(forged)} and links.heard[0] == 1.0
    assert len(links.pending) == 3 * 3  # every kind with values, every round


def test_the_sender_stamps_strictly_increasing_and_tags_with_the_plan_key(plan):
    sent = []

    class Recording(_Quiet):
        def declare_publisher(self, key, **kw):
            class Pub:
                def put(self, data):
                    sent.append(data)

            return Pub()

    links = _Links(Recording(), plan, NodeOptions(run=5, listen=(), connect=()))
    for _ in range(50):
        links.send(Kind.HEARTBEAT, 0, None)
    stamps = [HEADER.unpack_from(d)[7] for d in sent[:: len(plan.neighbours)]]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    peer = int(plan.neighbours[0])
    assert decode(sent[0], run=5, receiver=peer, key=plan_key(plan)).kind == Kind.HEARTBEAT


def test_an_agent_refuses_a_plan_without_a_secret(plan):
    from dataclasses import replace

    with pytest.raises(KhopInputError, match="no secret"):
        _links(replace(plan, secret=b""))


# ------------------------------------------------ a foreign publisher, end to end
PAPER = builtin_scenario("paper").text


def _listening(launcher: int) -> list[str]:
    """The ``--listen`` endpoints of the ``khop agent`` processes ``launcher`` started."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            parent = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            words = [w.decode() for w in (entry / "cmdline").read_bytes().split(b"\0")]
        except (OSError, UnicodeDecodeError, IndexError, ValueError):
            continue
        if parent == launcher and "agent" in words and "--listen" in words:
            found.append(words[words.index("--listen") + 1])
    return found


def test_a_foreign_publisher_without_the_secret_is_dropped_and_changes_no_float(tmp_path):
    """``khop deploy`` of the paper scenario while a Zenoh peer in this process, linked to
    every agent, publishes well-formed messages (the run's id, the agents' keys, the right
    kinds, rounds and sizes) tagged with a random key, and replays the agents' own messages
    verbatim: all are dropped (``auth``, ``replay``), counted in the summary, and
    results.nc equals a run without it bit for bit."""
    zenoh = pytest.importorskip("zenoh")
    import xarray as xr

    from khop.engines.deploy.node import zenoh_config

    path = tmp_path / "s.toml"
    path.write_text(PAPER.replace("T = 15.0", "T = 3.0"))
    plans = agent_plans(build_system(builtin_scenario("paper")))  # the links' sizes only
    cmd = [sys.executable, "-m", "khop", "deploy", str(path), "--no-figures", "-q"]
    # A generous timeout: this process competes with the agents for the CPUs.
    launcher = subprocess.Popen(
        [*cmd, "--out", str(tmp_path / "d"), "--timeout", "20"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    forger = WireKey(os.urandom(32), os.urandom(16))
    heard: queue.SimpleQueue = queue.SimpleQueue()
    session = None
    forged = replayed = 0
    runs, sent = set(), set()
    try:
        deadline = time.time() + 60
        ports: list[str] = []
        while len(ports) < len(plans) and time.time() < deadline and launcher.poll() is None:
            time.sleep(0.02)
            ports = _listening(launcher.pid)
        assert len(ports) == len(plans), "the agents never started"
        assert all(p.startswith("tcp/127.0.0.1:") for p in ports)
        session = zenoh.open(zenoh_config([], sorted(ports)))
        # The run's id as the agents' own messages carry it (in the clear, as the key does).
        sub = session.declare_subscriber(  # noqa: F841 - held while the run goes on
            "khop/**", lambda sample: heard.put(sample.payload.to_bytes())
        )
        pubs: dict = {}
        while launcher.poll() is None:
            try:
                data = heard.get(timeout=0.05)
            except queue.Empty:
                continue
            if data[-TAG_BYTES:] == forger.tag(data[:-TAG_BYTES]) or data in sent:
                continue  # this session hears its own puts too
            _, kind, _, run, src, dst, rnd, _ = HEADER.unpack_from(data)
            runs.add(run)
            kind = Kind(kind)
            if (src, dst) not in pubs:
                pubs[(src, dst)] = session.declare_publisher(key(run, src, dst))
            link = plans[dst].links[plans[dst].position(src)]
            for r in (rnd, rnd + 1):  # this round (raced) and the next (ahead of it)
                size = link.floats(kind, r, plans[dst].dim, plans[dst].input_dim, incoming=True)
                values = np.full(size, 1e3) if size else None
                fake = encode(kind, run, src, dst, r, time.time(), values, key=forger)
                # Well formed: only the key is not the plan set's.
                decode(fake, run=run, receiver=dst, sender=src, key=forger)
                pubs[(src, dst)].put(fake)
                forged += 1
            if kind != Kind.HEARTBEAT and rnd % 4 == 0:
                pubs[(src, dst)].put(data)  # the agent's own message, again
                sent.add(data)
                replayed += 1
        out, err = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        if session is not None:
            session.close()
    assert launcher.returncode == 0, err
    assert len(runs) == 1 and forged > 100 and replayed > 10
    ref = subprocess.run([*cmd, "--out", str(tmp_path / "ref")], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert ref.returncode == 0, ref.stderr
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    dropped = summary["engine"]["wire"]["dropped"]
    assert set(dropped) == {"auth", "replay"}, dropped
    assert 0 < dropped["auth"] <= forged and 0 < dropped["replay"] <= replayed
    assert summary["engine"]["outcome"] == "complete"
    assert not json.loads((tmp_path / "ref" / "summary.json").read_text())["engine"]["wire"][
        "dropped"
    ]
    with (
        xr.open_dataset(tmp_path / "d" / "results.nc") as d,
        xr.open_dataset(tmp_path / "ref" / "results.nc") as r,
    ):
        assert d.attrs["complete"] == 1 and r.attrs["complete"] == 1
        for name in ("x", "u", "xhat", "uhat"):
            assert d[name].values.tobytes() == r[name].values.tobytes(), name


def test_a_recording_of_an_earlier_run_is_dropped(plan):
    """The same plans started again: a message stamped before these links began (less the
    timeout's allowance for clocks) is from an earlier run, whatever its tag."""
    links = _links(plan)
    stale = links.options.timeout + 1.0
    _feed(links, _from(links, Kind.HEARTBEAT, 0, sent_at=-stale), _from(links, Kind.FULL, 9,
                                                                      sent_at=-stale))
    assert dict(links.dropped) == {"replay": 2} and np.isnan(links.heard[0]) and not links.pending
