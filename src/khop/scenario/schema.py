"""The scenario schema: the frozen typed specs of every table, and its messages.

Each table of a scenario file is a frozen ``msgspec`` struct whose fields
carry their description; the same tree gives the JSON Schema that editors
use (``khop schema``), the type checks of :mod:`khop.scenario.spec`, and the words of
its messages (``[network] k = 2.5 is not an integer (the hop radius, an
integer >= 2)``).  Like :mod:`khop.scenario.spec`, it imports no numerics.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta, Struct

__all__ = [
    "CONTROLLER_NAMES",
    "METHOD_NAMES",
    "MODEL_NAMES",
    "SCHEME_NAMES",
    "AgentsSpec",
    "GroupSpec",
    "ControllerSpec",
    "FlockingGain",
    "COMPONENT_NAMES",
    "GENERATOR_NAMES",
    "GeneratorSpec",
    "MAX_OUTPUT_BYTES",
    "NetworkSpec",
    "OffsetsSpec",
    "TaskSpec",
    "ObserverSpec",
    "OutputSpec",
    "DeploySpec",
    "ScenarioSpec",
    "SimulationSpec",
    "Uniform",
    "CHANNEL_KEYS",
    "CommunicationSpec",
    "DISTURBANCE_TYPES",
    "DisturbanceSpec",
    "TABLES",
    "json_schema",
]

# Names the numeric layers implement; tests check that each list equals its
# registry (khop.control.dynamics.MODELS, ...), which this layer cannot import.
MODEL_NAMES = ("single_integrator", "double_integrator", "linear", "sinusoidal", "saturated")
CONTROLLER_NAMES = ("consensus", "formation", "flocking", "linear")
SCHEME_NAMES = ("khop", "predecessor")
METHOD_NAMES = ("euler", "implicit")

Label = int | str
Edge = tuple[Label, Label]
Matrix = tuple[tuple[float, ...], ...]


def _described(kind, text: str, **constraints):
    return Annotated[kind, Meta(description=text, **constraints)]


def _optional(kind, text: str, **constraints):
    """An optional field with constraints on its value (msgspec puts them inside the union)."""
    return Annotated[Annotated[kind, Meta(**constraints)] | None, Meta(description=text)]


def _bound(text: str):
    """A premise's bound: a number >= 0, a table {label = number >= 0}, or ``"auto"``."""
    value = Annotated[float, Meta(ge=0)]
    return Annotated[value | dict[str, value] | Literal["auto"], Meta(description=text)]


def _named(text: str, names: tuple[str, ...]):
    # khop.scenario.spec checks the name with a "did you mean"; the schema lists the names.
    return Annotated[
        str,
        Meta(
            description=f"{text}: one of {', '.join(names)}",
            extra_json_schema={"enum": list(names)},
        ),
    ]


class _Spec(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Base of the specs: frozen, keyword-only, unknown keys refused."""


class Uniform(_Spec, kw_only=True):
    """``x0 = { uniform = [lo, hi] }``: initial states drawn uniformly, seeded."""

    uniform: _described(tuple[float, float], "[lo, hi] with lo < hi")


class FlockingGain(_Spec, kw_only=True):
    """A flocking controller's gains ``k_p, k_v, k_d``."""

    position: _described(float, "k_p, > 0", gt=0) = 1.0
    velocity: _described(float, "k_v, > 0", gt=0) = 1.0
    damping: _described(float, "k_d, >= 0", ge=0) = 0.0


COMPONENT_NAMES = ("all", "largest")
GENERATOR_NAMES = ("random_geometric", "grid", "ring", "erdos_renyi", "small_world", "path", "star")


class GeneratorSpec(_Spec, kw_only=True):
    """``[network] generator = {...}``: a generated communication graph, agents ``0..n-1``."""

    type: _named("the graph family", GENERATOR_NAMES)
    n: _described(int, "the number of agents, >= 2", ge=2)
    seed: _described(int, "seeds the random families, a non-negative integer", ge=0) = 0
    radius: _optional(float, "random_geometric: connection radius in the unit square", gt=0) = None
    mean_degree: _optional(float, "random_geometric: the radius giving this mean degree", gt=0) = (
        None
    )
    p: _optional(
        float, "erdos_renyi: edge probability; small_world: rewiring probability", ge=0, le=1
    ) = None
    degree: _optional(int, "small_world: each agent's neighbours on the ring, even, >= 2", ge=2) = (
        None
    )
    rows: _optional(int, "grid: rows (columns = n / rows)", ge=1) = None
    component: _named(
        "'all' refuses a disconnected graph; 'largest' keeps its largest connected "
        "component, renumbered 0..m-1",
        COMPONENT_NAMES,
    ) = "all"


class NetworkSpec(_Spec, kw_only=True):
    """``[network]``: the communication graph (one of three ways) and the hop radius."""

    k: _described(int, "the hop radius, an integer >= 2", ge=2)
    edges: _described(tuple[Edge, ...] | None, "undirected communication edges [label, label]") = (
        None
    )
    generator: _described(
        GeneratorSpec | None, "a generated graph, { type = ..., n = ..., seed = ... }"
    ) = None
    edges_file: _described(
        str | None,
        "a file of edges, one 'label label' per line (whitespace or CSV, # comments, "
        "networkx edgelist), relative to the scenario file",
    ) = None
    nodes: _described(tuple[Label, ...] | None, "agent order (default: order in edges)") = None

    @property
    def labels(self) -> tuple[Label, ...]:
        """Agent labels in agent order: ``nodes``, ``0..n-1`` for a generator, else first
        appearance in ``edges``."""
        if self.nodes is not None:
            return self.nodes
        if self.generator is not None:
            return tuple(range(self.generator.n))
        return tuple(dict.fromkeys(v for edge in self.edges or () for v in edge))

    @property
    def n(self) -> int:
        """Number of agents."""
        return len(self.labels)


DISTURBANCE_TYPES = ("constant", "sinusoid", "noise", "step")


class DisturbanceSpec(_Spec, kw_only=True):
    """``[agents] disturbance = {...}``: an unknown input ``d_i(t)`` on some agents' plants."""

    type: _named(
        "constant: a; sinusoid: a sin(2 pi f t); noise: Gaussian of std a, drawn each step; "
        "step: 0 before t = at, a from then on",
        DISTURBANCE_TYPES,
    )
    amplitude: _described(
        float | tuple[float, ...], "a: one number for every component, or one per component"
    )
    frequency: _described(float, "f in Hz (sinusoid), >= 0", ge=0) = 1.0
    at: _described(float, "when a step begins, in seconds (step), >= 0", ge=0) = 0.0
    seed: _described(int, "seeds the noise, a non-negative integer", ge=0) = 0
    agents: _described(tuple[Label, ...] | None, "the agents it acts on (default: all)") = None


Amplitude = Annotated[
    float | tuple[float, ...] | None,
    Meta(
        description="drift amplitude a of the nonlinear models (l_f = max |a|): one number, "
        "or one per component (negative for a drag, 0 where the drift does not act)"
    ),
]


class GroupSpec(_Spec, kw_only=True):
    """``[[agents.group]]``: agents that share a model (any key left out is the top level's)."""

    name: _described(str | None, "the group's name, in reports (default 'group 1', ...)") = None
    agents: _described(tuple[Label, ...], "the agents in the group, by label")
    model: _optional(str, "the group's model, one of " + ", ".join(MODEL_NAMES)) = None
    A: _described(Matrix | None, "N x N matrix of x' = f(x) + A x + B u") = None
    B: _described(Matrix | None, "N x m input matrix, full column rank (default I)") = None
    amplitude: Amplitude = None


class AgentsSpec(_Spec, kw_only=True):
    """``[agents]``: the agents' model(s) and initial states."""

    dim: _described(int, "N, the state dimension, an integer 1..1000", gt=0, le=1000) = 2
    model: _optional(
        str,
        "the agent model, one of " + ", ".join(MODEL_NAMES) + " (default single_integrator; "
        "with groups, the model of the agents in none, if given)",
    ) = None
    A: _described(Matrix | None, "N x N matrix of x' = f(x) + A x + B u") = None
    B: _described(Matrix | None, "N x m input matrix, full column rank (default I)") = None
    amplitude: Amplitude = None
    group: _described(
        tuple[GroupSpec, ...] | None,
        "[[agents.group]] tables: groups of agents with their own model, A, B, amplitude",
    ) = None
    x0: _described(Matrix | Uniform, "one row of N numbers per agent, or {uniform = [lo, hi]}") = (
        msgspec.field(default_factory=lambda: Uniform(uniform=(-5.0, 5.0)))
    )
    disturbance: _described(
        DisturbanceSpec | tuple[DisturbanceSpec, ...] | None,
        "d_i(t) added to the plant, x' = f(x) + A x + B u + d: a table {type = ...}, or a list "
        "of them (summed); the observers know nothing of it",
    ) = None

    @property
    def model_name(self) -> str:
        """The top-level model, ``single_integrator`` when none is given."""
        return "single_integrator" if self.model is None else self.model


class TaskSpec(_Spec, kw_only=True):
    """``[controller] task = {...}``: a generated task graph, for networks too large to list."""

    type: _named("how partners are chosen", ("hops",))
    hops: _described(tuple[int, ...], "hop distances a partner may be at, each 1..k")
    per_agent: _described(int, "partners each agent picks (it may get more from others)", ge=1)
    seed: _described(int, "seeds the choice, a non-negative integer", ge=0) = 0


class OffsetsSpec(_Spec, kw_only=True):
    """``[controller] offsets = {...}``: generated formation offsets, agent i at place i."""

    shape: _named("the formation", ("lattice", "circle", "random"))
    spacing: _described(
        float, "lattice spacing; circle: neighbour distance; random: box side", gt=0
    ) = 1.0
    seed: _described(int, "seeds 'random', a non-negative integer", ge=0) = 0


class ControllerSpec(_Spec, kw_only=True):
    """``[controller]``: the task-graph law."""

    type: _named("the objective", CONTROLLER_NAMES) = "consensus"
    task_edges: _described(
        tuple[Edge, ...] | None, "the task graph's edges, each at most k hops"
    ) = None
    task: _described(TaskSpec | None, "a generated task graph, instead of task_edges") = None
    offsets: _described(
        Matrix | OffsetsSpec | None,
        "formation or flocking offsets: one row per agent, or {shape = ...}",
    ) = None
    gain: _described(
        float | FlockingGain | None,
        "controller gain, > 0; a table {position, velocity, damping} for flocking or a "
        "second-order formation",
    ) = None
    feedback: _described(
        Matrix | dict[str, Matrix] | None,
        "type = 'linear': K_i, an m x N matrix for every agent or a table {group = matrix}",
    ) = None
    damping: _described(
        Matrix | dict[str, Matrix] | None,
        "type = 'linear': D_i, an m x N matrix or a table {group = matrix} (default 0)",
    ) = None


Gain = _described(
    str | float | tuple[float, ...] | dict[str, float],
    "'auto', a number, one number per agent, or a table {label = value}",
)


class ObserverSpec(_Spec, kw_only=True):
    """``[observer]``: the scheme, ``G`` and the gains (as given: "auto", number or table)."""

    scheme: _named("the observer scheme", SCHEME_NAMES) = "khop"
    G: _described(float | str | Matrix, "g (G = g I), an N x N SPD matrix, or 'auto'") = 20.0
    omega: Gain = "auto"
    theta: Gain = "auto"
    pi: Gain = "auto"
    margin: _described(float, "auto gain = margin x its strict lower bound, >= 1", ge=1) = 1.05
    input_bound: _bound(
        "d_utilde in theta's bound (Theorem 1's premise ||u~_l|| <= d_utilde): a number "
        ">= 0, one per agent as a table {label = value}, or 'auto' (sqrt(kappa(M_l)) "
        "||u~_l(0)||)"
    ) = 0.5
    input_rate_bound: _bound(
        "d_udot in pi's bound (Theorem 2's premise ||u'_l|| <= d_udot): a number >= 0, a "
        "table {label = value}, or 'auto' (from the law, the state box, omega and theta)"
    ) = 1.0
    xhat0: _described(float, "starting value of every state estimate") = 0.0
    uhat0: _described(float, "starting value of every input estimate") = 0.0


class SimulationSpec(_Spec, kw_only=True):
    """``[simulation]``: horizon, step, method, recording, tolerance."""

    T: _described(float, "horizon in seconds, > 0, a whole number of steps", gt=0) = 15.0
    dt: _described(float, "step in seconds, > 0", gt=0) = 1e-3
    method: _named("the time-stepping method", METHOD_NAMES) = "euler"
    record_every: _described(int, "record every m-th step, a positive integer", gt=0) = 10
    tolerance: _described(
        float, "error below which an observer counts as converged, >= 1e-300", ge=1e-300
    ) = 1e-2


#: The default of ``[output] max_bytes``: 256 MiB, what a laptop writes, keeps and reads back
#: at ease, whatever n: the full arrays of a sample of agents beside every agent's norms.
MAX_OUTPUT_BYTES = 2**28


class OutputSpec(_Spec, kw_only=True):
    """``[output]``: what a run records beyond the error norms, which it always records.

    Every recorded sample keeps each agent's state and input estimation-error
    norms and the objective error.  The full arrays (``x, u`` of an agent and
    every estimate *of* it, ``xhat, uhat``) are kept for every agent when the
    whole results file fits in ``max_bytes``; otherwise for the ``agents``
    named here and then for as many others as still fit.
    """

    agents: _described(
        tuple[Label, ...] | None,
        "agents whose x, u and estimates are recorded in full, whatever max_bytes says",
    ) = None
    max_bytes: _described(
        int,
        "the results file's budget in bytes; above it, full arrays are kept only for the "
        "named agents and as many more as fit (default 256 MiB)",
        ge=0,
    ) = MAX_OUTPUT_BYTES


class DeploySpec(_Spec, kw_only=True):
    """``[deploy]``: how ``khop deploy`` runs the agents as processes (docs/deploy.md)."""

    mode: _named("sync: rounds; async: each agent on its own clock", ("sync", "async")) = "sync"
    timeout: _described(float, "seconds of silence after which a neighbour is lost", gt=0) = 2.0
    on_loss: _named("when a neighbour is lost", ("stop", "continue")) = "stop"


def _delay(text: str):
    return Annotated[
        Annotated[float, Meta(ge=0)] | Uniform,
        Meta(
            description=f"{text}: seconds, >= 0 and a whole number of steps, or "
            "{uniform = [lo, hi]} drawn per message"
        ),
    ]


class CommunicationSpec(_Spec, kw_only=True):
    """``[communication]``: the channel between neighbours; all zero is the paper's perfect one.

    A relayed value (the 2-hop propagation) is ``state_delay + relay_delay``
    old when it arrives: its first hop as any neighbour's value, plus what the
    relay adds (docs/design-notes.md, "The channel").
    """

    relay_delay: _delay("delay the relay adds to relayed true states and inputs") = 0.0
    estimate_delay: _delay("delay on neighbours' estimates") = 0.0
    state_delay: _delay(
        "delay on 1-hop neighbours' own states and inputs, as the controller uses them and "
        "as they are relayed"
    ) = 0.0
    loss: _described(
        float,
        "probability that a message is lost, in [0, 1); the receiver holds the last value "
        "it received",
        ge=0,
        lt=1,
    ) = 0.0
    noise: _described(float, "std of Gaussian noise on relayed true states, >= 0", ge=0) = 0.0
    seed: _described(int, "seeds the delays drawn, the losses and the noise", ge=0) = 0

    @property
    def perfect(self) -> bool:
        """Whether every key is at its default: no delay, loss or noise (the paper's channel)."""
        return all(getattr(self, key) == 0.0 for key in CHANNEL_KEYS)


#: The ``[communication]`` keys that perturb the channel (all but ``seed``).
CHANNEL_KEYS = ("relay_delay", "estimate_delay", "state_delay", "loss", "noise")


class ScenarioSpec(_Spec, kw_only=True):
    """A khop scenario: one run, as a TOML file describes it."""

    name: _described(str, "names the default output folder results/<name>") = "scenario"
    description: _described(str, "one line for 'khop example --list'") = ""
    seed: _described(int, "seeds x0 = {uniform = ...}, a non-negative integer", ge=0) = 0
    network: NetworkSpec
    agents: AgentsSpec = msgspec.field(default_factory=AgentsSpec)
    controller: ControllerSpec
    observer: ObserverSpec = msgspec.field(default_factory=ObserverSpec)
    simulation: SimulationSpec = msgspec.field(default_factory=SimulationSpec)
    output: OutputSpec = msgspec.field(default_factory=OutputSpec)
    deploy: DeploySpec = msgspec.field(default_factory=DeploySpec)
    communication: CommunicationSpec = msgspec.field(default_factory=CommunicationSpec)


def json_schema() -> dict:
    """The scenario format as a JSON Schema, for editors that validate and complete TOML."""
    schema = msgspec.json.schema(ScenarioSpec)
    # Rows by label (khop.scenario.by_label) are read apart from the schema's structs.
    for spec, key in (("AgentsSpec", "x0"), ("ControllerSpec", "offsets")):
        field = schema["$defs"][spec]["properties"][key]
        field["anyOf"].append(
            {
                "type": "object",
                "description": "one row per agent, by label (integer labels as text keys)",
                "additionalProperties": {"type": "array", "items": {"type": "number"}},
            }
        )
        field["description"] += ", or {label = row, ...}"
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "khop scenario"
    return schema


TABLES = (
    "network",
    "agents",
    "controller",
    "observer",
    "simulation",
    "output",
    "deploy",
    "communication",
)
