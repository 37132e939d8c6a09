"""Scenarios: one description of a run, parsed and validated once into frozen objects.

A scenario comes from a TOML file (:func:`load_scenario`), from TOML text
(:func:`parse_scenario`), from a plain dict (:meth:`Scenario.from_dict`), from
a ``networkx.Graph`` and arrays (:meth:`Scenario.from_graph`), or from the
built-in examples (:func:`builtin_scenario`).  Every path goes through the
same validation, so a bad value gets the same one-line message whichever way
it came in.  The schema is in ``docs/scenario.md``.
"""

from __future__ import annotations

import math
import tomllib
import warnings
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import tomli_w

from khop.controllers import CONTROLLERS, TaskController, make_controller
from khop.design import ObserverDesign, design_observer
from khop.errors import KhopWarning
from khop.dynamics import MODELS, AgentModel, make_model
from khop.errors import KhopInputError, closest
from khop.graph import SCHEMES, Network, PairStructure, pair_structure
from khop.integrate import METHODS, ClosedLoop, LoopState, plant_dt_max
from khop.observer import ObserverGains

__all__ = [
    "Scenario",
    "System",
    "builtin_scenario",
    "example_names",
    "example_text",
    "load_scenario",
    "parse_scenario",
]

# The schema: every table and its keys.  Unknown keys are refused with the
# closest valid name, so a typo never silently falls back to a default.
_TOP = {"name", "description", "seed", "network", "agents", "controller", "observer", "simulation"}
_SCHEMA: dict[str, set[str]] = {
    "network": {"edges", "nodes", "k"},
    "agents": {"dim", "model", "A", "amplitude", "x0"},
    "controller": {"type", "task_edges", "offsets", "gain"},
    "observer": {
        "scheme",
        "G",
        "omega",
        "theta",
        "pi",
        "margin",
        "input_bound",
        "input_rate_bound",
        "xhat0",
        "uhat0",
    },
    "simulation": {"T", "dt", "method", "record_every", "tolerance"},
}


#: The most steps one run may take (T / dt): beyond this a run is almost surely a typo.
MAX_STEPS = 1e9
#: The most memory the recorded samples of one run may take.
MAX_RECORD_BYTES = 4 * 2**30


@dataclass(frozen=True, slots=True)
class ObserverSpec:
    """The ``[observer]`` table, validated; gains stay as given ("auto", number or table)."""

    scheme: str = "khop"
    G: Any = 20.0
    omega: Any = "auto"
    theta: Any = "auto"
    pi: Any = "auto"
    margin: float = 1.05
    input_bound: float = 0.5
    input_rate_bound: float = 1.0
    xhat0: float = 0.0
    uhat0: float = 0.0


@dataclass(frozen=True, slots=True)
class SimulationSpec:
    """The ``[simulation]`` table."""

    T: float = 15.0
    dt: float = 1e-3
    method: str = "euler"
    record_every: int = 10
    tolerance: float = 1e-2


@dataclass(frozen=True, slots=True, eq=False)
class System:
    """A scenario's built parts: pair structure, model, controller, design, closed loop."""

    structure: PairStructure
    model: AgentModel
    controller: TaskController
    design: ObserverDesign
    loop: ClosedLoop
    # Derived values computed on first use (the parts above are frozen, so they stay valid).
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def plant_dt_max(self) -> float:
        """:func:`khop.integrate.plant_dt_max` of this closed loop, computed once."""
        if "plant_dt_max" not in self._cache:
            self._cache["plant_dt_max"] = plant_dt_max(self.loop)
        return self._cache["plant_dt_max"]


@dataclass(frozen=True, slots=True, eq=False)
class Scenario:
    """One run, fully validated.

    Attributes
    ----------
    name, description : str
    seed : int
    network : Network
    k : int
    model : AgentModel
    controller : mapping (read-only)
        ``type``, ``task_edges`` (labels), ``offsets``, ``gain``.
    observer : ObserverSpec
    simulation : SimulationSpec
    x0 : ndarray, shape (n, N)
        Initial states in label order.
    text : str
        The scenario as TOML (the file's own text when it came from one).
    source : str
        Where it came from (a file name), for messages.
    """

    name: str
    description: str
    seed: int
    network: Network
    k: int
    model: AgentModel
    controller: Mapping[str, Any]
    observer: ObserverSpec
    simulation: SimulationSpec
    x0: np.ndarray
    text: str = field(repr=False)
    source: str = field(default="<scenario>", repr=False)

    # ----------------------------------------------------------------- builders
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, text: str | None = None) -> Scenario:
        """Validate a scenario given as nested dicts (the TOML's structure)."""
        return _build(dict(data), text)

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
        offsets=None,
        gain=None,
        observer: Mapping[str, Any] | None = None,
        simulation: Mapping[str, Any] | None = None,
        seed: int = 0,
    ) -> Scenario:
        """Build a scenario in code from a ``networkx.Graph`` and arrays.

        Parameters
        ----------
        graph : networkx.Graph
            Communication graph; node order is the agent order.
        k : int
        task_edges : iterable of (label, label)
        x0 : array_like, shape (n, N), or {"uniform": [lo, hi]}
        controller : {"consensus", "formation", "flocking"}
        model : str
            A name from :data:`khop.dynamics.MODELS`.
        A, offsets : array_like, optional
        dim : int, optional
            ``N``; read from ``x0`` when it is an array, else 2 (4 for a
            double integrator).
        amplitude : float, optional
            Drift amplitude of the nonlinear models.
        gain : float or mapping, optional
            ``[controller] gain`` (a table ``{position, velocity, damping}`` for flocking).
        observer, simulation : mapping, optional
            Keys of the ``[observer]`` and ``[simulation]`` tables.

        Examples
        --------
        >>> import networkx as nx, numpy as np
        >>> sc = Scenario.from_graph(nx.path_graph(4), k=3, task_edges=[(0, 2), (0, 3), (1, 3)],
        ...                          x0=np.arange(8.0).reshape(4, 2))
        >>> sc.network.n
        4
        """
        if isinstance(x0, Mapping):
            x0_value = dict(x0)
            x_dim = dim if dim is not None else (4 if model == "double_integrator" else 2)
        else:
            x0_value = np.asarray(x0, dtype=float).tolist()
            x_dim = np.asarray(x0).shape[-1] if dim is None else dim
        agents: dict[str, Any] = {"dim": int(x_dim), "model": model, "x0": x0_value}
        if A is not None:
            agents["A"] = np.asarray(A, dtype=float).tolist()
        if amplitude is not None:
            agents["amplitude"] = float(amplitude)
        ctrl: dict[str, Any] = {"type": controller, "task_edges": [list(e) for e in task_edges]}
        if offsets is not None:
            ctrl["offsets"] = np.asarray(offsets, dtype=float).tolist()
        if gain is not None:
            ctrl["gain"] = dict(gain) if isinstance(gain, Mapping) else float(gain)
        data = {
            "name": name,
            "seed": seed,
            "network": {
                "edges": [list(e) for e in graph.edges()],
                "nodes": list(graph.nodes()),
                "k": k,
            },
            "agents": agents,
            "controller": ctrl,
            "observer": dict(observer or {}),
            "simulation": dict(simulation or {}),
        }
        return _build(_plain(data), None)

    def replace(self, **tables: Mapping[str, Any]) -> Scenario:
        """A copy with some keys changed, e.g. ``sc.replace(simulation={"dt": 1e-4})``.

        Goes through the same validation as a file.
        """
        data = tomllib.loads(self.text)
        for table, values in tables.items():
            if isinstance(values, Mapping):
                data.setdefault(table, {}).update(_plain(dict(values)))
            else:
                data[table] = _plain(values)
        return _build(data, None, self.source)

    # ----------------------------------------------------------------- build
    def build(self, scheme: str | None = None) -> System:
        """Build the pair structure, design, controller and closed loop.

        Parameters
        ----------
        scheme : {"khop", "predecessor"}, optional
            Override ``observer.scheme``.
        """
        spec = self.observer
        structure = pair_structure(self.network, self.k, scheme or spec.scheme)
        design = design_observer(
            structure,
            self.model,
            spec.G,
            omega=spec.omega,
            theta=spec.theta,
            pi=spec.pi,
            margin=spec.margin,
            input_bound=spec.input_bound,
            input_rate_bound=spec.input_rate_bound,
        )
        controller = make_controller(
            structure,
            self.controller["type"],
            self.controller["task_edges"],
            self.model.dim,
            offsets=self.controller.get("offsets"),
            gain=self.controller.get("gain", 1.0),
        )
        loop = ClosedLoop(
            structure, self.model, controller, ObserverGains.from_design(structure, design)
        )
        return System(structure, self.model, controller, design, loop)

    def initial_state(self, structure: PairStructure) -> LoopState:
        """The run's initial state: ``x0`` and the estimates' starting values."""
        shape = (structure.n_pairs, self.model.dim)
        return LoopState(
            x=self.x0.copy(),
            xhat=np.full(shape, float(self.observer.xhat0)),
            uhat=np.full(shape, float(self.observer.uhat0)),
        )

    def check_step(self, system: System) -> None:
        """Refuse a step that the chosen method cannot take stably, saying what would work.

        Forward Euler must stay below the observers' bound
        (:func:`khop.design.euler_dt_max`); both methods step the plant
        explicitly, so both must stay below the nominal closed loop's bound
        (:func:`khop.integrate.plant_dt_max`).
        """
        sim = self.simulation
        design = system.design
        if sim.method == "euler" and design.euler_dt_max == 0:
            raise KhopInputError(
                f"{self.source}: no explicit-Euler step is stable: some block "
                "A - omega_l lambda_j(M_l) G of the observers' linear part is not Hurwitz "
                "(omega too small for this A); raise omega or use method = 'implicit'"
            )
        if sim.method == "euler" and sim.dt >= design.euler_dt_max:
            raise KhopInputError(
                f"{self.source}: [simulation] dt = {sim.dt:g} is above the explicit-Euler "
                f"stability bound {design.euler_dt_max:.4g} for these gains "
                "(for A = 0 and G = g I: dt * omega_l * lambda_max(M_l) * g < 2); "
                f"use dt <= {_round_down(0.9 * design.euler_dt_max)}, or method = 'implicit', "
                "which has no such bound"
            )
        plant = system.plant_dt_max()
        if sim.dt >= plant:
            raise KhopInputError(
                f"{self.source}: [simulation] dt = {sim.dt:g} is above the stability bound "
                f"{plant:.4g} of the plant's explicit step under its controller; "
                f"use dt <= {_round_down(0.9 * plant)}"
            )

    def check_recording(self, structure: PairStructure) -> None:
        """Refuse a run whose recorded samples would not fit in memory."""
        sim = self.simulation
        samples = round(sim.T / sim.dt) // sim.record_every + 2
        size = samples * 2 * (structure.network.n + structure.n_pairs) * self.model.dim * 8
        if size > MAX_RECORD_BYTES:
            raise KhopInputError(
                f"{self.source}: recording {samples} samples of {structure.n_pairs} pairs needs "
                f"{size / 2**30:.1f} GiB; raise [simulation] record_every to at least "
                f"{int(np.ceil(sim.record_every * size / MAX_RECORD_BYTES))}"
            )

    def to_toml(self) -> str:
        """The scenario as TOML text."""
        return self.text


def round_down(value: float) -> float | None:
    """``value`` rounded down to two significant digits (0.0125 -> 0.012); None if not > 0."""
    if not math.isfinite(value) or value <= 0:
        return None
    exp = math.floor(math.log10(value)) - 1
    return round(math.floor(value / 10**exp) * 10**exp, max(0, -exp))


def _round_down(value: float) -> str:
    """:func:`round_down` for messages."""
    rounded = round_down(value)
    return f"{value:g}" if rounded is None else f"{rounded:g}"


def _plain(obj):
    """Numpy scalars and tuples to plain TOML-serialisable Python values."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    return obj


# --------------------------------------------------------------------- parsing
def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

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
    """Parse and validate scenario TOML text; messages are prefixed with ``source``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise KhopInputError(f"{source}: malformed TOML: {exc}") from None
    try:
        return _build(data, text, source)
    except KhopInputError as exc:
        raise KhopInputError(f"{source}: {exc}") from None


def example_names() -> dict[str, str]:
    """Built-in scenarios: name -> one-line description, in a stable order."""
    names = {}
    for item in sorted(resources.files("khop.examples").iterdir(), key=lambda p: p.name):
        if item.name.endswith(".toml"):
            data = tomllib.loads(item.read_text(encoding="utf-8"))
            names[item.name[:-5]] = data.get("description", "")
    # The paper's scenario first: it is the default.
    return dict(sorted(names.items(), key=lambda kv: (kv[0] != "paper", kv[0])))


def example_text(name: str) -> str:
    """The TOML text of a built-in scenario."""
    names = example_names()
    if name not in names:
        raise KhopInputError(
            f"no built-in example {name!r}{closest(name, names)}; "
            f"'khop example --list' lists: {', '.join(names)}"
        )
    return resources.files("khop.examples").joinpath(f"{name}.toml").read_text(encoding="utf-8")


def builtin_scenario(name: str = "paper") -> Scenario:
    """A built-in scenario; ``"paper"`` is the paper's simulation."""
    return parse_scenario(example_text(name), source=f"example '{name}'")


def _check_keys(table: Mapping, valid: set[str], where: str) -> None:
    for key in table:
        if key not in valid:
            raise KhopInputError(
                f"unknown key {where}{key!r}{closest(key, valid)}; valid keys: "
                f"{', '.join(sorted(valid))}"
            )


def _check_finite(obj, where: str) -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise KhopInputError(f"{where} is {obj}; NaN and infinity are not allowed")
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            _check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_finite(v, f"{where}[{i}]")


def _table(data: Mapping, name: str) -> dict:
    value = data.get(name, {})
    if not isinstance(value, Mapping):
        raise KhopInputError(f"[{name}] must be a table, got {type(value).__name__}")
    _check_keys(value, _SCHEMA[name], f"[{name}] ")
    return dict(value)


def _positive(value, where: str, *, integer: bool = False) -> float:
    kind = "a positive integer" if integer else "a positive number"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise KhopInputError(f"{where} = {value!r} is not {kind}")
    if integer and not isinstance(value, int):
        raise KhopInputError(f"{where} = {value!r} is not {kind}")
    if not value > 0:
        raise KhopInputError(f"{where} = {value!r} is not {kind}; it must be > 0")
    return value


def _nonneg(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise KhopInputError(f"{where} = {value!r} is not a number")
    if value < 0:
        raise KhopInputError(f"{where} = {value!r} is negative; it must be >= 0")
    return float(value)


def _edge_list(value, where: str) -> list[tuple[Hashable, Hashable]]:
    if not isinstance(value, list) or not all(isinstance(e, list) for e in value):
        raise KhopInputError(f"{where} must be a list of [label, label] pairs")
    for e in value:
        if len(e) != 2:
            raise KhopInputError(f"{where} entry {e!r} is not a pair of labels")
        if not all(_is_label(v) for v in e):
            raise KhopInputError(f"{where} entry {e!r}: labels are integers or strings")
    return [tuple(e) for e in value]


def _is_label(v) -> bool:
    return isinstance(v, (int, str)) and not isinstance(v, bool)


def _matrix(value, shape: tuple[int, int], where: str, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise KhopInputError(f"{where} is not a numeric table of {what}") from None
    if arr.shape != shape:
        raise KhopInputError(f"{where} has shape {arr.shape}, expected {shape}: {what}")
    return arr


def _initial(value, n: int, dim: int, rng: np.random.Generator, where: str) -> np.ndarray:
    """``x0``: a table ``{uniform = [lo, hi]}`` (seeded), or one row per agent."""
    if isinstance(value, Mapping):
        _check_keys(value, {"uniform"}, f"{where}.")
        bounds = value.get("uniform")
        if (
            not isinstance(bounds, list)
            or len(bounds) != 2
            or not all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in bounds)
            or not bounds[0] < bounds[1]
        ):
            raise KhopInputError(f"{where}.uniform must be [lo, hi] with lo < hi, got {bounds!r}")
        return rng.uniform(bounds[0], bounds[1], size=(n, dim))
    return _matrix(value, (n, dim), where, f"one row of {dim} numbers per agent ({n} agents)")


def _gain_spec(value, where: str):
    if isinstance(value, str) or isinstance(value, Mapping):
        return dict(value) if isinstance(value, Mapping) else value
    if isinstance(value, bool) or not isinstance(value, (int, float, list)):
        raise KhopInputError(
            f"{where} = {value!r}; give 'auto', a number or a table {{label = value}}"
        )
    return value


def _build(data: dict, text: str | None, source: str = "<scenario>") -> Scenario:
    _check_finite(data, "")
    _check_keys(data, _TOP, "")
    name = data.get("name", "scenario")
    if (
        not isinstance(name, str)
        or not name
        or any(c in name for c in "/\\\0")
        or name in (".", "..")
    ):
        raise KhopInputError(f"name = {name!r} is not a usable name (non-empty, no slashes)")
    description = data.get("description", "")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise KhopInputError(f"seed = {seed!r} is not a non-negative integer")
    rng = np.random.default_rng(seed)

    net_t = _table(data, "network")
    if "edges" not in net_t:
        raise KhopInputError("[network] edges is missing; give the communication edges")
    edges = _edge_list(net_t["edges"], "[network] edges")
    nodes = net_t.get("nodes")
    if nodes is not None:
        if not isinstance(nodes, list) or not all(_is_label(v) for v in nodes):
            raise KhopInputError("[network] nodes must be a list of labels (integers or strings)")
    if "k" not in net_t:
        raise KhopInputError("[network] k is missing; give the hop radius k >= 2")
    k = net_t["k"]
    if isinstance(k, bool) or not isinstance(k, int):
        raise KhopInputError(f"[network] k = {k!r} is not an integer; k is the hop radius, >= 2")
    if k < 2:
        raise KhopInputError(f"[network] k = {k} is below 2; the observers need k >= 2")
    try:
        network = Network.from_edges(edges, nodes=nodes)
    except KhopInputError as exc:
        raise KhopInputError(f"[network] {exc}") from None
    n = network.n

    ag = _table(data, "agents")
    dim = ag.get("dim", 2)
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
        raise KhopInputError(f"[agents] dim = {dim!r} is not a positive integer")
    model_name = ag.get("model", "single_integrator")
    if not isinstance(model_name, str):
        raise KhopInputError(
            f"[agents] model = {model_name!r} is not a name; valid: {', '.join(MODELS)}"
        )
    A = None
    if "A" in ag:
        A = _matrix(ag["A"], (dim, dim), "[agents] A", f"a {dim} x {dim} matrix for dim = {dim}")
    amplitude = ag.get("amplitude")
    if amplitude is not None:
        amplitude = _nonneg(amplitude, "[agents] amplitude")
    try:
        model = make_model(model_name, dim, A=A, amplitude=amplitude)
    except KhopInputError as exc:
        raise KhopInputError(str(exc)) from None
    x0 = _initial(ag.get("x0", {"uniform": [-5.0, 5.0]}), n, dim, rng, "[agents] x0")

    ct = _table(data, "controller")
    kind = ct.get("type", "consensus")
    if not isinstance(kind, str) or kind not in CONTROLLERS:
        raise KhopInputError(
            f"[controller] type = {kind!r}{closest(str(kind), CONTROLLERS)}; "
            f"valid: {', '.join(CONTROLLERS)}"
        )
    if "task_edges" not in ct:
        raise KhopInputError("[controller] task_edges is missing; give the task graph's edges")
    controller = {
        "type": kind,
        "task_edges": _edge_list(ct["task_edges"], "[controller] task_edges"),
    }
    if kind == "flocking" and model.name != "double_integrator":
        raise KhopInputError(
            f"[controller] type = 'flocking' needs [agents] model = 'double_integrator' "
            f"(x = [position, velocity]), got {model.name!r}"
        )
    if "offsets" in ct:
        # A flock's offsets are positions only: the first half of the state.
        width = dim // 2 if kind == "flocking" else dim
        controller["offsets"] = _matrix(
            ct["offsets"],
            (n, width),
            "[controller] offsets",
            f"one row of {width} {'positions ' if kind == 'flocking' else ''}per agent",
        )
    if "gain" in ct:
        if kind == "flocking" and isinstance(ct["gain"], Mapping):
            # {position = k_p, velocity = k_v, damping = k_d}: make_controller checks it
            # when the scenario is built below.
            controller["gain"] = dict(ct["gain"])
        else:
            controller["gain"] = _positive(ct["gain"], "[controller] gain")

    ob = _table(data, "observer")
    scheme = ob.get("scheme", "khop")
    if not isinstance(scheme, str) or scheme not in SCHEMES:
        raise KhopInputError(
            f"[observer] scheme = {scheme!r}{closest(str(scheme), SCHEMES)}; "
            f"valid: {', '.join(SCHEMES)}"
        )
    G = ob.get("G", 20.0)
    if isinstance(G, list):
        G = _matrix(G, (dim, dim), "[observer] G", f"a symmetric {dim} x {dim} matrix")
    elif isinstance(G, bool) or not isinstance(G, (int, float, str)):
        raise KhopInputError(
            f"[observer] G = {G!r}; give a number g (G = g I), a {dim} x {dim} matrix or 'auto'"
        )
    observer = ObserverSpec(
        scheme=scheme,
        G=G,
        omega=_gain_spec(ob.get("omega", "auto"), "[observer] omega"),
        theta=_gain_spec(ob.get("theta", "auto"), "[observer] theta"),
        pi=_gain_spec(ob.get("pi", "auto"), "[observer] pi"),
        margin=_nonneg(ob.get("margin", 1.05), "[observer] margin"),
        input_bound=_nonneg(ob.get("input_bound", 0.5), "[observer] input_bound"),
        input_rate_bound=_nonneg(ob.get("input_rate_bound", 1.0), "[observer] input_rate_bound"),
        xhat0=_number(ob.get("xhat0", 0.0), "[observer] xhat0"),
        uhat0=_number(ob.get("uhat0", 0.0), "[observer] uhat0"),
    )

    sm = _table(data, "simulation")
    method = sm.get("method", "euler")
    if not isinstance(method, str) or method not in METHODS:
        raise KhopInputError(
            f"[simulation] method = {method!r}{closest(str(method), METHODS)}; "
            f"valid: {', '.join(METHODS)}"
        )
    simulation = SimulationSpec(
        T=float(_positive(sm.get("T", 15.0), "[simulation] T")),
        dt=float(_positive(sm.get("dt", 1e-3), "[simulation] dt")),
        method=method,
        record_every=int(
            _positive(sm.get("record_every", 10), "[simulation] record_every", integer=True)
        ),
        tolerance=float(_positive(sm.get("tolerance", 1e-2), "[simulation] tolerance")),
    )
    if simulation.dt > simulation.T:
        raise KhopInputError(
            f"[simulation] dt = {simulation.dt:g} is longer than T = {simulation.T:g}"
        )
    steps = simulation.T / simulation.dt
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        below, above = max(1, math.floor(steps)), math.ceil(steps)
        raise KhopInputError(
            f"[simulation] T = {simulation.T:g} is not a whole number of steps dt = "
            f"{simulation.dt:g} ({steps:.4g} steps); use T = {below * simulation.dt:g} or "
            f"{above * simulation.dt:g}, or a dt that divides T"
        )
    if steps > MAX_STEPS:
        raise KhopInputError(
            f"[simulation] T = {simulation.T:g} with dt = {simulation.dt:g} is {steps:.3g} steps, "
            f"more than khop runs ({MAX_STEPS:.0e}); "
            "shorten T or lengthen dt"
        )

    scenario = Scenario(
        name=name,
        description=str(description),
        seed=seed,
        network=network,
        k=k,
        model=model,
        controller=MappingProxyType(controller),  # read-only: the dataclass is frozen
        observer=observer,
        simulation=simulation,
        x0=x0,
        text=text if text is not None else tomli_w.dumps(_plain(data)),
        source=source,
    )
    # Build once now so that every error (G, gains, task edges) surfaces at
    # load time; gain warnings are left to the build that is used.
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", KhopWarning)
            scenario.build()
    except KhopInputError as exc:
        message = str(exc)
        if message.startswith("task edge"):
            message = f"[controller] {message}"
        raise KhopInputError(message) from None
    return scenario


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise KhopInputError(f"{where} = {value!r} is not a number")
    return float(value)
