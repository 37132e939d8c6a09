"""Scenario files: TOML or dicts in, frozen typed specs out, with no numerics.

A scenario comes from a TOML file (:func:`load_scenario`), from TOML text
(:func:`parse_scenario`), from a plain dict (:meth:`Scenario.from_dict`), from
a ``networkx.Graph`` and arrays (:meth:`Scenario.from_graph`), or from the
built-in examples (:func:`builtin_scenario`).  Every path goes through the
same checks, so a bad value gets the same one-line message, naming its table
and key, whichever way it came in.

This layer checks what can be checked without numerics: keys, types, names,
ranges and shapes.  What needs the maths (a connected graph, ``G`` against
the paper's condition, a task edge within k hops, a stable step) is checked
once, where it is computed, when :func:`khop.system.build_system` builds the
run.  It imports neither numpy, scipy nor networkx, so ``khop schema`` and
``khop example`` start fast and an editor's schema check costs nothing.

The schema is the :class:`ScenarioSpec` tree of ``msgspec`` structs: each
field carries its description, which both the JSON Schema (``khop schema``)
and the error messages use.  The format is documented in ``docs/scenario.md``.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import msgspec
import tomli_w

from khop.errors import KhopInputError, closest
from khop.scenario import by_label as by_label_rows
from khop.scenario.checks import check_values, network_source
from khop.scenario.messages import check_finite, check_keys, validation_message
from khop.scenario.schema import (
    TABLES,
    AgentsSpec,
    CommunicationSpec,
    ControllerSpec,
    DeploySpec,
    NetworkSpec,
    ObserverSpec,
    OutputSpec,
    ScenarioSpec,
    SimulationSpec,
)
from khop.scenario.state_space import model_dim, model_groups

__all__ = [
    "Scenario",
    "builtin_scenario",
    "example_names",
    "example_text",
    "load_scenario",
    "parse_scenario",
]


@dataclass(frozen=True, slots=True, eq=False)
class Scenario:
    """One run, checked: the specs of each table plus where it came from.

    Attributes
    ----------
    name, description : str
    seed : int
    network : NetworkSpec
    agents : AgentsSpec
    controller : ControllerSpec
    observer : ObserverSpec
    simulation : SimulationSpec
    output : OutputSpec
        What a run records (``[output]``).
    deploy : DeploySpec
        How ``khop deploy`` runs it (``[deploy]``).
    communication : CommunicationSpec
        The channel between neighbours (``[communication]``; all zero: perfect).
    text : str
        The scenario as TOML (the file's own text when it came from one).
    source : str
        Where it came from (a file name), for messages.
    """

    name: str
    description: str
    seed: int
    network: NetworkSpec
    agents: AgentsSpec
    controller: ControllerSpec
    observer: ObserverSpec
    simulation: SimulationSpec
    text: str = field(repr=False)
    source: str = field(default="<scenario>", repr=False)
    output: OutputSpec = field(default_factory=OutputSpec)
    deploy: DeploySpec = field(default_factory=DeploySpec)
    communication: CommunicationSpec = field(default_factory=CommunicationSpec)

    @property
    def k(self) -> int:
        """The hop radius."""
        return self.network.k

    def __repr__(self) -> str:
        # A few lines of facts: the default would print every spec, x0's rows included.
        from khop.scenario.display import scenario_repr

        return scenario_repr(self)

    def _repr_html_(self) -> str:
        """A small table of the scenario's facts, for notebooks."""
        from khop.scenario.display import scenario_html

        return scenario_html(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, text: str | None = None) -> Scenario:
        """Check a scenario given as nested dicts (the TOML's structure)."""
        return _build(_plain(dict(data)), text)

    @classmethod
    def from_graph(
        cls,
        graph,
        *,
        k: int,
        task_edges,
        x0,
        name: str = "scenario",
        controller: str = "consensus",
        model: str = "single_integrator",
        A=None,
        dim: int | None = None,
        amplitude: float | None = None,
        models=None,
        B=None,
        offsets=None,
        gain=None,
        feedback=None,
        damping=None,
        observer: Mapping[str, Any] | None = None,
        simulation: Mapping[str, Any] | None = None,
        communication: Mapping[str, Any] | None = None,
        disturbance: Mapping[str, Any] | Sequence[Mapping[str, Any]] | None = None,
        seed: int = 0,
    ) -> Scenario:
        """Build a scenario in code from a ``networkx.Graph`` and arrays.

        Parameters
        ----------
        graph : networkx.Graph
            Communication graph, undirected; node order is the agent order.
            Labels other than integers and strings (the tuples of
            ``nx.grid_2d_graph``, say) become their ``str()``, ``(0, 1)`` ->
            ``"(0, 1)"``, everywhere: in ``task_edges`` and gain tables given
            with the original labels too, and in the results.
        k : int
        task_edges : iterable of (label, label)
        x0 : array_like, shape (n, N), or {"uniform": [lo, hi]}
        controller : {"consensus", "formation", "flocking"}
        model : str
            A name from :data:`MODEL_NAMES`.
        A, offsets : array_like, optional
        dim : int, optional
            ``N``; read from ``x0`` when it is an array, else from the first of
            ``models``, else 2 (4 for a double integrator).
        amplitude : float or sequence of float, optional
            Drift amplitude of the nonlinear models (one, or one per component).
        models : mapping of label to model, or sequence of models, optional
            Each agent's own model (agents it omits take ``model``): a
            ``control.StateSpace`` (anything with ``.A``, ``.B`` and a
            continuous ``.dt``; ``.C`` and ``.D`` are ignored) or a
            :class:`khop.control.dynamics.AgentModel`.  Agents sharing one
            model object form one ``[[agents.group]]``
            (:mod:`khop.scenario.state_space`).
        B : array_like, shape (N, m), optional
            The input matrix of ``model`` (default ``I``).
        gain : float or mapping, optional
            ``[controller] gain`` (a table ``{position, velocity, damping}`` for flocking or a
            second-order formation).
        feedback, damping : array_like of shape (m, N), or mapping of group name to one
            ``K_i`` and ``D_i`` of ``controller = "linear"`` (groups of ``models`` are named
            ``group 1``, ``group 2``, ... in first-use order).
        observer, simulation, communication : mapping, optional
            Keys of the ``[observer]``, ``[simulation]`` and ``[communication]`` tables.
        disturbance : mapping or sequence of mappings, optional
            ``[agents] disturbance``: ``{"type": ..., "amplitude": ..., ...}``
            (its ``agents`` given with the graph's labels).

        Examples
        --------
        >>> import networkx as nx, numpy as np
        >>> sc = Scenario.from_graph(nx.path_graph(4), k=3, task_edges=[(0, 2), (0, 3), (1, 3)],
        ...                          x0=np.arange(8.0).reshape(4, 2))
        >>> sc.network.n
        4
        """
        if getattr(graph, "is_directed", lambda: False)():
            raise KhopInputError(
                "Scenario.from_graph: the graph is directed; khop's communication graph is "
                "undirected (neighbours talk both ways): pass graph.to_undirected()"
            )
        key = _label_keys(list(graph.nodes()))
        task_edges = [[key.get(a, a), key.get(b, b)] for a, b in task_edges]
        observer = {
            name: {str(key.get(lab, lab)): v for lab, v in value.items()}
            if isinstance(value, Mapping)
            else value
            for name, value in (observer or {}).items()
        }
        if isinstance(x0, Mapping):
            x0_value: Any = dict(x0)
            x_dim = dim if dim is not None else (4 if model == "double_integrator" else 2)
            if dim is None and models is not None:  # N from the agents' own models
                x_dim = model_dim(models) or x_dim
        else:
            x0_value = _plain(x0)
            rows = x0_value if isinstance(x0_value, list) else []
            first = rows[0] if rows and isinstance(rows[0], list) else []
            x_dim = dim if dim is not None else len(first)
        agents: dict[str, Any] = {"dim": x_dim, "model": model, "x0": x0_value}
        if A is not None:
            agents["A"] = A
        if amplitude is not None:
            agents["amplitude"] = amplitude
        if B is not None:
            agents["B"] = B
        if models is not None:
            agents["group"] = model_groups(models, list(graph.nodes()), key)
            covered = sum(len(g["agents"]) for g in agents["group"])
            if covered == graph.number_of_nodes() and model == "single_integrator":
                del agents["model"]  # every agent has its own: no default model for the rest
        if disturbance is not None:
            agents["disturbance"] = _relabelled(disturbance, key)
        ctrl: dict[str, Any] = {"type": controller, "task_edges": task_edges}
        if offsets is not None:
            ctrl["offsets"] = offsets
        if gain is not None:
            ctrl["gain"] = dict(gain) if isinstance(gain, Mapping) else gain
        for which, value in (("feedback", feedback), ("damping", damping)):
            if value is not None:
                ctrl[which] = dict(value) if isinstance(value, Mapping) else value
        data = {
            "name": name,
            "seed": seed,
            "network": {
                "edges": [[key[a], key[b]] for a, b in graph.edges()],
                "nodes": [key[v] for v in graph.nodes()],
                "k": k,
            },
            "agents": agents,
            "controller": ctrl,
            "observer": observer,
            "simulation": dict(simulation or {}),
            "communication": dict(communication or {}),
        }
        return _build(_plain(data), None)

    def replace(self, **tables: Mapping[str, Any]) -> Scenario:
        """A copy with some keys changed, e.g. ``sc.replace(simulation={"dt": 1e-4})``.

        Goes through the same checks as a file.
        """
        data = tomllib.loads(self.text)
        for table, values in tables.items():
            if isinstance(values, Mapping):
                data.setdefault(table, {}).update(_plain(dict(values)))
            else:
                data[table] = _plain(values)
        try:
            return _build(data, None, self.source)
        except KhopInputError as exc:
            raise exc.within(self.source) from None

    def to_toml(self) -> str:
        """The scenario as TOML text."""
        return self.text


def _relabelled(disturbance, key: dict):
    """A disturbance table (or list of them) with its ``agents`` in the scenario's labels."""
    if not isinstance(disturbance, Mapping):
        return [_relabelled(d, key) for d in disturbance]
    table = dict(disturbance)
    if isinstance(table.get("agents"), (list, tuple)):
        table["agents"] = [key.get(a, a) for a in table["agents"]]
    return table


def _label_keys(nodes: list) -> dict:
    """Each node label -> the label a scenario stores: itself if an int or str, else str()."""
    key = {}
    for v in nodes:
        plain = v.item() if hasattr(v, "item") else v  # numpy integers
        storable = isinstance(plain, (int, str)) and not isinstance(plain, bool)
        key[v] = plain if storable else str(v)
    if len(set(key.values())) < len(key):
        clash = [v for v in nodes if list(key.values()).count(key[v]) > 1][:2]
        raise KhopInputError(
            f"Scenario.from_graph: labels {clash[0]!r} and {clash[1]!r} are the same once "
            "written as text; relabel the graph (nx.convert_node_labels_to_integers)"
        )
    return key


# --------------------------------------------------------------------- reading
def load_scenario(path: str | Path) -> Scenario:
    """Read and check a scenario file.

    Raises
    ------
    KhopInputError
        For a missing or unreadable file, malformed TOML (with the line), or
        any invalid value; the message starts with the file name.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # tolerate a byte-order mark
    except FileNotFoundError:
        raise KhopInputError(f"{path}: scenario file not found") from None
    except IsADirectoryError:
        raise KhopInputError(f"{path}: is a folder, not a scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise KhopInputError(f"{path}: cannot read scenario file ({exc})") from None
    return parse_scenario(text, source=str(path))


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    """Parse and check scenario TOML text; messages are prefixed with ``source``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise KhopInputError(f"{source}: malformed TOML: {exc}") from None
    try:
        return _build(data, text, source)
    except KhopInputError as exc:
        raise exc.within(source) from None


def example_names() -> dict[str, str]:
    """Built-in scenarios: name -> one-line description, the paper's first."""
    names = {}
    for item in sorted(resources.files("khop.scenario.examples").iterdir(), key=lambda p: p.name):
        if item.name.endswith(".toml"):
            data = tomllib.loads(item.read_text(encoding="utf-8"))
            names[item.name[:-5]] = data.get("description", "")
    return dict(sorted(names.items(), key=lambda kv: (kv[0] != "paper", kv[0])))


def example_text(name: str) -> str:
    """The TOML text of a built-in scenario."""
    names = example_names()
    if name not in names:
        raise KhopInputError(
            f"no built-in example {name!r}{closest(name, names)}; "
            f"'khop example --list' lists: {', '.join(names)}"
        )
    examples = resources.files("khop.scenario.examples")
    return examples.joinpath(f"{name}.toml").read_text(encoding="utf-8")


def builtin_scenario(name: str = "paper") -> Scenario:
    """A built-in scenario; ``"paper"`` is the paper's simulation."""
    return parse_scenario(example_text(name), source=f"example '{name}'")


# --------------------------------------------------------------------- checks
def _plain(obj):
    """Arrays, numpy scalars and tuples to plain TOML-serialisable Python values.

    Duck-typed on ``tolist`` so that this layer needs no numpy.
    """
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):
        return _plain(obj.tolist())
    return obj


def _build(data: dict, text: str | None, source: str = "<scenario>") -> Scenario:
    for table in TABLES:
        if table in data and not isinstance(data[table], Mapping):
            raise KhopInputError(f"[{table}] must be a table, got {type(data[table]).__name__}")
    # Rows given by label wait for the labels: the schema reads the rest first.
    rest, by_label = by_label_rows.split(data)
    check_keys(rest, ScenarioSpec, [])
    check_finite(data, [])
    try:
        spec = msgspec.convert(rest, ScenarioSpec)
    except msgspec.ValidationError as exc:
        raise KhopInputError(validation_message(exc, rest)) from None
    spec = msgspec.structs.replace(spec, network=network_source(spec.network, source))
    spec = by_label_rows.resolve(spec, by_label)
    check_values(spec)
    return Scenario(
        name=spec.name,
        description=spec.description,
        seed=spec.seed,
        network=spec.network,
        agents=spec.agents,
        controller=spec.controller,
        observer=spec.observer,
        simulation=spec.simulation,
        output=spec.output,
        deploy=spec.deploy,
        communication=spec.communication,
        text=text if text is not None else tomli_w.dumps(data),
        source=source,
    )
