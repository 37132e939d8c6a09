"""The parts of ``summary.json`` that say what a run models and which engine made it.

``modelled`` (a channel, disturbances: :class:`Modelled`) and ``engine``
(:class:`EngineInfo`: its name, and for ``agents``, ``mpi`` and ``deploy``
what it measured of itself: ranks, wire counts, delays, lost agents), as
frozen ``msgspec`` structs (:class:`~khop.results.contract_base.Contract`)
whose fields carry their description; :class:`khop.results.contracts.RunSummary`
holds them.  msgspec only, no numerics; docs/results.md describes every key.
"""

from __future__ import annotations

from typing import Literal

from msgspec import UNSET

from khop.results.contract_base import Contract, Distribution, Label, Seconds, described, maybe

__all__ = [
    "Channel",
    "DisturbanceTerm",
    "EngineInfo",
    "LostAgent",
    "Modelled",
    "PerRound",
    "Quantiles",
    "WireSummary",
]


class Channel(Contract, frozen=True, kw_only=True):
    """The ``[communication]`` keys a run set (those at zero are absent), and its seed."""

    relay_delay: maybe(Seconds | tuple[Seconds, Seconds], "s, or [lo, hi] drawn per message") = (
        UNSET
    )
    estimate_delay: maybe(Seconds | tuple[Seconds, Seconds], "s, or [lo, hi]") = UNSET
    state_delay: maybe(Seconds | tuple[Seconds, Seconds], "s, or [lo, hi]") = UNSET
    loss: maybe(float, "probability that a message is lost") = UNSET
    noise: maybe(float, "std of the Gaussian noise on relayed true states") = UNSET
    seed: described(int, "seeds the delays drawn, the losses and the noise")


class DisturbanceTerm(Contract, frozen=True, kw_only=True):
    """One ``[agents] disturbance`` table."""

    type: described(str, "constant, sinusoid, noise or step")
    amplitude: described(tuple[float, ...], "a, one number per component (length N)")
    agents: described(int, "how many agents it acts on")


class Modelled(Contract, frozen=True, kw_only=True):
    """What a run models beyond the paper's world (a channel, a disturbance)."""

    communication: described(Channel | None, "the channel; null for the perfect one")
    disturbance: described(tuple[DisturbanceTerm, ...] | None, "the disturbances; null if none")


class Quantiles(Contract, frozen=True, kw_only=True):
    """Median, 99th percentile and maximum of measured seconds (null each when none)."""

    median: described(Seconds | None, "s")
    p99: described(Seconds | None, "s")
    max: described(Seconds | None, "s")
    count: described(int, "how many were measured")


class PerRound(Contract, frozen=True, kw_only=True):
    """What each agent sent per round, over agents."""

    messages: described(Distribution, "data messages per agent per round")
    bytes: described(Distribution, "bytes per agent per round")
    floats: described(Distribution, "floats each agent's plan sends per round")


class WireSummary(Contract, frozen=True, kw_only=True):
    """What went on the wire (the agents and deploy engines)."""

    header_bytes: described(int, "bytes of each message besides its floats: header and tag")
    messages_sent: described(int, "data messages sent, every agent together")
    bytes_sent: described(int, "bytes sent")
    floats_sent: described(int, "floats sent")
    bytes_equal_8_floats_plus_headers: described(
        bool, "whether every byte is a header or an 8-byte float"
    )
    heartbeats: described(int, "heartbeat messages (deploy's liveness checks)")
    per_agent_per_round: described(PerRound, "per agent per round, over agents")
    dropped: described(dict[str, int], "messages the receivers dropped, by reason")


class LostAgent(Contract, frozen=True, kw_only=True):
    """An agent a deploy run lost."""

    agent: described(Label, "its label")
    round: described(int, "the round at which it fell silent")
    noticed_by: described(tuple[Label, ...], "the neighbours that noticed")
    after: described(Seconds, "how long it had been silent when noticed, s")


class EngineInfo(Contract, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The engine that made the run and its own measures (keys present for that engine only)."""

    name: described(Literal["local", "agents", "mpi", "deploy"], "the engine")
    ranks: maybe(int, "mpi: MPI processes") = UNSET
    setup_s: maybe(Seconds, "local: the set-up's wall time (build_system), s") = UNSET
    rank_setup_s: maybe(
        tuple[Seconds, ...], "mpi: each rank's set-up (its share's build and its part's layout), s"
    ) = UNSET
    rank_pairs: maybe(tuple[int, ...], "mpi: the pairs each rank built and steps") = UNSET
    mode: maybe(Literal["sync", "async"], "deploy: rounds in lock-step, or not") = UNSET
    agents: maybe(int, "deploy: agents run") = UNSET
    processes: maybe(int, "deploy: processes launched") = UNSET
    outcome: maybe(
        Literal["complete", "degraded", "lost", "interrupted", "failed"], "deploy: how it ended"
    ) = UNSET
    degraded: maybe(bool, "deploy: agents were lost and the others went on") = UNSET
    lost: maybe(tuple[LostAgent, ...], "deploy: the agents lost") = UNSET
    failure: maybe(str | None, "deploy: why an agent failed; null if none did") = UNSET
    timeout: maybe(Seconds, "deploy: silence after which a neighbour counts as lost, s") = UNSET
    on_loss: maybe(str, "deploy: what the others do on a loss (stop or continue)") = UNSET
    rounds_per_second: maybe(float, "deploy: rounds per wall-clock second") = UNSET
    slowest_agent: maybe(Label, "deploy: the agent that stepped slowest") = UNSET
    wire: maybe(WireSummary, "agents, deploy: what went on the wire") = UNSET
    link_delay_s: maybe(Quantiles, "deploy: measured delay of a message on a link") = UNSET
    message_age_s: maybe(
        Quantiles | None, "deploy: age of the values used (async); null in sync mode"
    ) = UNSET
