"""The per-agent runtime without processes: the wire format, the plans, ``--engine agents``."""

from __future__ import annotations

import json
import struct
import time

import networkx as nx
import numpy as np
import pytest

import khop
from khop.cli.main import main
from khop.control.agent import communication_load
from khop.engines.deploy.engine import WireCount, simulate_agents
from khop.engines.deploy.node import NodeOptions, _Links
from khop.engines.deploy.plan import agent_plans
from khop.engines.deploy.wire import (
    FIELDS_BYTES,
    HEADER_BYTES,
    TAG_BYTES,
    UNKEYED,
    VERSION,
    Kind,
    WireError,
    decode,
    encode,
)
from khop.engines.local import integrate
from khop.errors import KhopInputError
from khop.network.graph import Network, pair_structure
from khop.results.trajectory import ArrayRecorder, run_length, step_times
from khop.scenario.spec import builtin_scenario, example_names
from khop.system import build_system


# ------------------------------------------------------------------ the wire
def test_header_is_32_bytes_and_tag_16_and_values_travel_bit_for_bit():
    values = np.array([0.1, -0.0, np.pi, 1e-300, -5e300])
    data = encode(Kind.INPUT, 0xDEADBEEF, 3, 7, 12345, 1.5, values)
    assert (FIELDS_BYTES, TAG_BYTES, HEADER_BYTES) == (32, 16, 48)
    assert len(data) == 32 + 8 * len(values) + 16
    packet = decode(data, run=0xDEADBEEF, receiver=7, sender=3)
    assert (packet.kind, packet.sender, packet.receiver, packet.round) == (Kind.INPUT, 3, 7, 12345)
    assert packet.sent_at == 1.5
    assert np.array_equal(packet.values, values) and np.signbit(packet.values[1])


def _with(data: bytes, key=UNKEYED, **fields) -> bytes:
    """``data`` with header ``fields`` changed, tagged again with ``key`` (as a holder of
    the key would: the checks after the tag's)."""
    names = ("version", "kind", "reserved", "run", "sender", "receiver", "round", "sent_at")
    head = dict(zip(names, struct.unpack_from("<BBHIIIQd", data), strict=True))
    head.update(fields)
    body = struct.pack("<BBHIIIQd", *head.values()) + data[FIELDS_BYTES:-TAG_BYTES]
    return body + key.tag(body)


def _retag(body: bytes) -> bytes:
    return body + UNKEYED.tag(body)


@pytest.mark.parametrize(
    ("mangle", "reason"),
    [
        (lambda d: d[:20], "short"),
        (lambda d: _with(d, version=VERSION + 1), "version"),
        (lambda d: _with(d, reserved=1), "reserved"),
        (lambda d: _with(d, run=99), "run"),
        (lambda d: _with(d, receiver=4), "receiver"),
        (lambda d: _with(d, sender=5), "sender"),
        (lambda d: _with(d, kind=200), "kind"),
        (lambda d: _retag(d[:-TAG_BYTES] + b"\x00\x01\x02"), "size"),
        (lambda d: d + b"\x00\x01\x02", "auth"),
    ],
)
def test_a_bad_message_is_refused_with_its_reason(mangle, reason):
    good = encode(Kind.STATE, 7, 1, 2, 0, 0.0, np.ones(2))
    with pytest.raises(WireError) as info:
        decode(mangle(good), run=7, receiver=2, sender=1)
    assert info.value.reason == reason


class _FakeSession:
    """Stands in for a Zenoh session: the publishers keep what they were given."""

    def __init__(self):
        self.put = []

    def declare_publisher(self, key, **kw):
        session = self

        class Pub:
            def put(self, data):
                session.put.append((key, data))

        return Pub()

    def declare_subscriber(self, key, callback):
        return None


def test_the_agent_drops_and_counts_malformed_or_foreign_messages():
    pytest.importorskip("zenoh")
    system = build_system(builtin_scenario("paper"))
    plan = agent_plans(system, [1])[0]  # agent 2 of the path: neighbours 1 and 3
    links = _Links(_FakeSession(), plan, NodeOptions(run=5, listen=(), connect=()))
    now = time.time()  # stamped in this run: an older stamp is an earlier run's (a replay)
    good = encode(Kind.STATE, 5, 0, 1, 0, now, np.ones(plan.dim), key=links.key)
    bad = [
        _with(good, links.key, version=9),  # wrong version
        _with(good, links.key, run=6),  # another run
        _with(good[:-TAG_BYTES] + b"\x00" * 8 + good[-TAG_BYTES:], links.key),  # a float too many
        b"\x01garbage",
        _with(good, links.key, sender=2),  # the Zenoh key says agent 0 sent it
        encode(Kind.STATE, 5, 0, 1, 0, now, np.ones(plan.dim)),  # not the plan set's key
    ]
    for data in bad:
        links.inbox.put((0, data, 1.0))
        assert links.receive(0.0)
    assert dict(links.dropped) == {
        "version": 1, "run": 1, "size": 1, "short": 1, "sender": 1, "auth": 1
    }  # fmt: skip
    assert not links.pending and np.isnan(links.heard).all()
    links.inbox.put((0, good, 2.0))
    links.receive(0.0)
    assert list(links.pending) == [(Kind.STATE, 0, 0)] and links.heard[0] == 2.0


# ----------------------------------------------------------------- the plans
def _graphs():
    rng = np.random.default_rng(3)
    for c in range(8):
        n = int(rng.integers(5, 16))
        g = nx.connected_watts_strogatz_graph(n, 4, 0.5, seed=int(rng.integers(1 << 30)))
        yield c, g, int(rng.integers(2, 5)), ("khop", "predecessor")[c % 2]


@pytest.mark.parametrize(("case", "graph", "k", "scheme"), list(_graphs()))
def test_a_round_carries_exactly_the_floats_compare_counts(case, graph, k, scheme):
    """Two exchanges per round carry 2N (1 + relays + estimates) per link, as
    :func:`khop.control.agent.communication_load` counts; each link's two ends agree."""
    from khop.scenario.spec import Scenario

    network = Network.from_networkx(graph)
    st = pair_structure(network, k, scheme)
    far = [(int(a), int(b)) for a, b in zip(st.estimator, st.target, strict=True) if a < b][:3]
    far = far or [tuple(next(iter(graph.edges)))]  # a complete graph: a 1-hop task edge
    x0 = np.random.default_rng(case).uniform(-1, 1, size=(network.n, 2))
    scenario = Scenario.from_graph(
        graph, k=k, task_edges=far, x0=x0, observer={"scheme": scheme},
        simulation={"T": 0.01, "dt": 1e-3},
    )  # fmt: skip
    system = build_system(scenario)
    plans = agent_plans(system)
    load = communication_load(system.structure, 2)
    assert sum(p.round_floats() for p in plans) == load.floats_total
    for plan in plans:
        for link in plan.links:
            other = plans[link.peer].links[plans[link.peer].position(plan.index)]
            assert other.peer == plan.index
            assert np.array_equal(plan.neighbours[link.relay_out], other.relay_in)
            assert np.array_equal(link.shared, other.shared)
            for kind in (Kind.STATE, Kind.INPUT, Kind.FULL):
                for r in (0, 1):
                    assert link.floats(kind, r, 2) == other.floats(kind, r, 2, incoming=True)


# ------------------------------------------------------- the agents engine
def _both(system):
    sim = system.scenario.simulation
    total, rec = run_length(sim.T, sim.dt, sim.record_every)
    want = integrate(system.loop, system.initial_state(), sim.T, sim.dt,
                     record_every=sim.record_every)  # fmt: skip
    n, pairs, dim = system.network.n, system.structure.n_pairs, system.model.dim
    wire = WireCount(n)
    got = simulate_agents(
        system, ArrayRecorder(step_times(rec, sim.dt), n, pairs, dim, total), wire=wire
    )
    return want, got, wire


@pytest.mark.parametrize("name", sorted(example_names()))
def test_every_agent_on_its_own_equals_the_vectorised_run(name):
    """Bit for bit, flocking's matrix gain included (applied row by row, not by BLAS)."""
    system = build_system(builtin_scenario(name)).with_simulation(method="euler", T=1.0)
    want, got, wire = _both(system)
    for field in ("x", "u", "xhat", "uhat"):
        a, b = getattr(want, field), getattr(got, field)
        assert np.array_equal(a, b), field
    assert got.engine["name"] == "agents"
    # Every byte is a header (and tag) or a float: 48 per message, 8 per value.
    plans = agent_plans(system)
    floats = sum(
        link.floats(Kind.STATE, r, system.model.dim) + link.floats(Kind.INPUT, r, system.model.dim)
        for plan in plans for link in plan.links for r in range(got.steps)
    ) + sum(link.floats(Kind.STATE, got.steps, system.model.dim)
            for plan in plans for link in plan.links)  # fmt: skip
    messages = int(wire.sent_messages.sum())
    assert int(wire.sent_bytes.sum()) == HEADER_BYTES * messages + 8 * floats
    assert int(wire.sent_floats.sum()) == floats
    assert got.engine["wire"]["bytes_equal_8_floats_plus_headers"]
    assert messages == sum(len(p.links) for p in plans) * (2 * got.steps + 1)


def test_cli_engine_agents_writes_the_same_folder_marked_agents(tmp_path):
    import xarray as xr

    scenario = tmp_path / "short.toml"
    text = (builtin_scenario("paper").text).replace("T = 15.0", "T = 0.5")
    scenario.write_text(text)
    assert main(["run", str(scenario), "--out", str(tmp_path / "a"), "-q", "--no-figures",
                 "--engine", "agents"]) == 0  # fmt: skip
    assert main(["run", str(scenario), "--out", str(tmp_path / "v"), "-q", "--no-figures"]) == 0
    with (
        xr.open_dataset(tmp_path / "a" / "results.nc") as a,
        xr.open_dataset(tmp_path / "v" / "results.nc") as v,
    ):
        assert a.attrs["engine"] == "agents" and v.attrs["engine"] == "local"
        for name in ("x", "u", "xhat", "uhat"):
            assert np.array_equal(a[name].values, v[name].values)
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["engine"]["wire"]["header_bytes"] == HEADER_BYTES


def test_engine_agents_refuses_the_implicit_method(tmp_path, capsys):
    assert main(["run", "formation", "--out", str(tmp_path / "f"), "--engine", "agents"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "implicit" in err[0] and "euler" in err[0]
    assert not (tmp_path / "f").exists()


def test_simulate_engine_agents_equals_khop_run_engine_agents_bit_for_bit(tmp_path):
    # One way into every engine: the API and the CLI reach the same one.
    import xarray as xr

    scenario = khop.builtin_scenario("paper").replace(simulation={"T": 0.5})
    api = khop.simulate(scenario, engine="agents").to_xarray()
    path = tmp_path / "paper.toml"
    path.write_text(khop.scenario.spec.example_text("paper").replace("T = 15.0", "T = 0.5"))
    assert main(["run", str(path), "--engine", "agents", "--out", str(tmp_path / "o"),
                 "--no-figures", "--quiet"]) == 0  # fmt: skip
    with xr.open_dataset(tmp_path / "o" / "results.nc") as cli:
        assert cli.attrs["engine"] == "agents"
        for name in ("x", "u", "xhat", "uhat"):
            assert np.array_equal(api[name].values, cli[name].values), name
    local = khop.simulate(scenario).to_xarray()
    assert np.array_equal(api["xhat"].values, local["xhat"].values)


def test_engines_by_name_and_their_refusals():
    from khop.engines.run import ENGINES, Engine, engine_named

    assert set(ENGINES) == {"local", "agents"}
    for name in ENGINES:
        engine = engine_named(name)
        assert isinstance(engine, Engine) and engine.name == name
    for name, hint in (("mpi", "--ranks"), ("deploy", "khop deploy"), ("gpu", "valid: local")):
        with pytest.raises(KhopInputError, match=hint):
            engine_named(name)
    with pytest.raises(KhopInputError, match="centralised"):
        khop.simulate(khop.builtin_scenario("paper"), engine="agents", centralised=True)


def test_a_khop_run_checks_its_step_and_memory_once(tmp_path, monkeypatch):
    from khop import system as system_module
    from khop.results import trajectory

    calls = {"step": 0, "recording": 0}
    check_step, check_recording = system_module.System.check_step, trajectory.check_recording

    def counted_step(self):
        calls["step"] += 1
        return check_step(self)

    def counted_recording(system):
        calls["recording"] += 1
        return check_recording(system)

    monkeypatch.setattr(system_module.System, "check_step", counted_step)
    monkeypatch.setattr(trajectory, "check_recording", counted_recording)
    path = tmp_path / "paper.toml"
    path.write_text(khop.scenario.spec.example_text("paper").replace("T = 15.0", "T = 0.2"))
    for engine in ("local", "agents"):
        calls.update(step=0, recording=0)
        out = tmp_path / engine
        argv = ["run", str(path), "--engine", engine, "--out", str(out), "--no-figures", "--quiet"]
        assert main(argv) == 0
        assert calls == {"step": 1, "recording": 1}, engine
