"""A scenario's specs built into the objects a run needs, once.

:func:`build_system` turns a checked :class:`~khop.scenario.spec.Scenario` into a
:class:`System`: the network, the pair structure, the agent model, the
controller, the observer design and the closed loop, plus the initial states.
Everything that needs numerics to check (a connected graph, ``G`` against the
paper's condition, a task edge within k hops) is checked here, where it is
computed, and its message names the scenario and the table.

Nothing in a system depends on the ``[simulation]`` table, so
:func:`khop.simulate`, :func:`khop.compare` and
:func:`khop.studies.dt.study_dt` build one system per observer scheme and reuse it
across methods and steps (:meth:`System.with_simulation`); only the closed
loop depends on ``[communication]`` and ``[agents] disturbance``, so the
robustness studies derive one system per value (:meth:`System.with_perturbations`).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from khop.control.controllers import TaskController
from khop.control.design import ObserverDesign
from khop.control.dynamics import AgentModel
from khop.control.from_scenario import (
    controller_of,
    design_of,
    guarded_design,
    initial_states,
    task_keywords,
)
from khop.control.observer import ObserverGains
from khop.control.stability import NominalSpectrum, nominal_spectrum, plant_dt_max, round_down
from khop.control.team import Team
from khop.control.team_spec import team_from_spec
from khop.errors import KhopInputError, KhopWarning
from khop.network.generators import generated_network
from khop.network.graph import Network, PairStructure, pair_structure
from khop.network.pairs import PhaseClock
from khop.scenario.spec import Scenario
from khop.stepping.budget import RunEstimate, machine_memory, pair_count_check
from khop.stepping.heap import release_free_memory
from khop.stepping.methods import ClosedLoop, LoopState
from khop.stepping.perturbed import perturbations_of

__all__ = [
    "System",
    "build_system",
    "check_plant",
    "initial_loop_state",
    "network_of",
    "replace_cached",
    "warn_beyond_diameter",
]


def replace_cached(obj, **changes):
    """``dataclasses.replace(obj, **changes)``, keeping ``obj``'s ``_cache`` of derived values.

    For the frozen classes that compute values from their parts on first use
    and keep them in a ``_cache`` dict (:class:`System`, a simulation
    result).  The caller vouches that ``changes`` leave every cached value
    valid: say why where it is called.
    """
    new = dataclasses.replace(obj, **changes)
    new._cache.update(obj._cache)
    return new


@dataclass(frozen=True, slots=True, eq=False)
class System:
    """A scenario's built parts.

    Attributes
    ----------
    scenario : Scenario
        The scenario it was built from (its ``[simulation]`` table may be
        swapped with :meth:`with_simulation`; nothing here depends on it).
    structure : PairStructure
        The pair structure of the scheme it was built for; ``structure.network``
        is the communication graph.
    team : Team
        Every agent's model (one group for the paper's identical agents).
    controller : TaskController
    design : ObserverDesign
    loop : ClosedLoop
    x0 : ndarray, shape (n, N)
        Initial states in agent order (drawn once from the scenario's seed).
    setup_seconds : tuple of (str, float)
        Wall time of each set-up phase of :func:`build_system`, in order.
    warnings : tuple of str
        The :class:`~khop.errors.KhopWarning` messages of the build (a gain
        below its bound, a disconnected task graph, ...), for the summary.
    """

    scenario: Scenario
    structure: PairStructure
    team: Team
    controller: TaskController
    design: ObserverDesign
    loop: ClosedLoop
    x0: np.ndarray
    warnings: tuple[str, ...] = ()
    setup_seconds: tuple[tuple[str, float], ...] = ()
    # Derived values computed on first use (the parts above are frozen, so they stay valid).
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    @property
    def network(self) -> Network:
        """The communication graph."""
        return self.structure.network

    @property
    def model(self) -> AgentModel:
        """The agents' one model (:attr:`team` ``.model``; a mixed team has several)."""
        return self.team.model

    def __repr__(self) -> str:
        # A few lines of facts: the default would print x0 and every part's arrays.
        from khop.control.display import system_repr

        return system_repr(self)

    def _repr_html_(self) -> str:
        """A small table of the structure, model and gains, for notebooks."""
        from khop.control.display import system_html

        return system_html(self)

    def nominal_spectrum(self) -> NominalSpectrum:
        """:func:`khop.control.stability.nominal_spectrum` of this closed loop, computed once."""
        if "spectrum" not in self._cache:
            self._cache["spectrum"] = nominal_spectrum(self.loop)
        return self._cache["spectrum"]

    def plant_dt_max(self) -> float:
        """:func:`khop.control.stability.plant_dt_max` of this closed loop, computed once."""
        if "plant_dt_max" not in self._cache:
            self._cache["plant_dt_max"] = plant_dt_max(self.loop, self.nominal_spectrum())
        return self._cache["plant_dt_max"]

    def with_simulation(self, **changes: Any) -> System:
        """The same built system with some ``[simulation]`` keys changed (checked as in a file).

        Examples
        --------
        >>> import khop
        >>> system = khop.build_system(khop.builtin_scenario("paper"))
        >>> system.with_simulation(method="implicit", T=1.0).scenario.simulation.method
        'implicit'
        """
        scenario = self.scenario.replace(simulation=changes)
        # The plant's bound and the spectrum do not depend on [simulation].
        return replace_cached(self, scenario=scenario)

    def with_perturbations(
        self, *, communication: Mapping[str, Any] | None = None, disturbance: Any = None
    ) -> System:
        """The same built system with a changed channel or disturbance (checked as in a file).

        Only the closed loop's ``communication`` and ``disturbance`` are
        rebuilt: nothing else built depends on them.

        Parameters
        ----------
        communication : mapping, optional
            ``[communication]`` keys to change, e.g. ``{"relay_delay": 0.01}``.
        disturbance : table or list of tables, optional
            The new ``[agents] disturbance`` (``[]`` for none); None keeps it.

        Examples
        --------
        >>> import khop
        >>> system = khop.build_system(khop.builtin_scenario("paper"))
        >>> system.with_perturbations(communication={"loss": 0.1}).loop.perturbed
        True
        """
        changes: dict[str, Any] = {}
        if communication is not None:
            changes["communication"] = dict(communication)
        if disturbance is not None:
            changes["agents"] = {"disturbance": disturbance}
        scenario = self.scenario.replace(**changes)
        perturbations = perturbations_of(scenario, self.network.labels, self.team.dim)
        loop = dataclasses.replace(self.loop, **perturbations)
        # The plant's bound and the spectrum are the nominal loop's, channel and d aside.
        return replace_cached(self, scenario=scenario, loop=loop)

    def initial_state(self) -> LoopState:
        """The run's initial state: ``x0`` and the estimates' starting values."""
        return initial_loop_state(self.scenario, self.team, self.x0.copy(), self.structure.n_pairs)

    def initial_view(self) -> LoopState:
        """:meth:`initial_state` for reading: its estimates as read-only broadcast views.

        The same values, without ``n_pairs x N`` arrays: what the design report,
        the recording plan and the premises read at ``t = 0``.
        """
        return initial_loop_state(
            self.scenario, self.team, self.x0, self.structure.n_pairs, view=True
        )

    def check_step(self) -> None:
        """Refuse a step that the chosen method cannot take stably, saying what would work.

        Forward Euler must stay below the observers' bound
        (:func:`khop.control.design.euler_dt_max`); both methods step the plant
        explicitly, so both must stay below the nominal closed loop's bound
        (:func:`khop.control.stability.plant_dt_max`).
        """
        try:
            self._check_step()
        except KhopInputError as exc:
            raise exc.within(self.scenario.source) from None

    def _check_step(self) -> None:
        sim, design = self.scenario.simulation, self.design
        if sim.method == "euler" and design.euler_dt_max == 0:
            raise KhopInputError(
                "no explicit-Euler step is stable: some block "
                "A - omega_l lambda_j(M_l) G of the observers' linear part is not Hurwitz "
                "(omega too small for this A); raise omega or use method = 'implicit'"
            )
        if sim.method == "euler" and sim.dt >= design.euler_dt_max:
            raise KhopInputError(
                f"[simulation] dt = {sim.dt:g} is above the explicit-Euler "
                f"stability bound {design.euler_dt_max:.4g} for these gains "
                "(for A = 0 and G = g I: dt * omega_l * lambda_max(M_l) * g < 2); "
                f"use dt <= {_rounded(0.9 * design.euler_dt_max)}, or method = 'implicit', "
                "which has no such bound"
            )
        plant = self.plant_dt_max()
        if sim.dt >= plant:
            raise KhopInputError(
                f"[simulation] dt = {sim.dt:g} is above the stability bound "
                f"{plant:.4g} of the plant's explicit step under its controller; "
                f"use dt <= {_rounded(0.9 * plant)}"
            )


def initial_loop_state(scenario, team, x, n_pairs: int, *, view: bool = False) -> LoopState:
    """``x`` and ``n_pairs`` estimates at ``[observer] xhat0`` and ``uhat0``: arrays, or
    read-only broadcast views (``view``)."""
    spec = scenario.observer
    def make(value, shape):
        return np.broadcast_to(value, shape) if view else np.full(shape, value)

    return LoopState(
        x=x,
        xhat=make(float(spec.xhat0), (n_pairs, team.dim)),
        uhat=make(float(spec.uhat0), (n_pairs, team.input_dim)),
    )


def build_system(
    scenario: Scenario,
    *,
    scheme: str | None = None,
    phase: Callable[[str], None] | None = None,
    estimate: Callable[[RunEstimate], None] | None = None,
) -> System:
    """Build the network, pair structure, model, controller, design and closed loop.

    Parameters
    ----------
    scenario : Scenario
    scheme : {"khop", "predecessor"}, optional
        Override ``[observer] scheme``.
    phase : callable, optional
        Called as ``phase(name)`` when each set-up phase starts (the network,
        the k-hop sets, the innovation terms, the spectra of ``M_l``, the
        design, the controller, the plant's step bound), for progress
        displays; the phases' wall times are kept in ``System.setup_seconds``.
    estimate : callable, optional
        Called as ``estimate(RunEstimate)`` once the pair count is known, before
        anything that grows with the pairs (:func:`khop.stepping.budget.scenario_estimate`).

    Raises
    ------
    KhopInputError
        What the specs alone could not rule out: a disconnected graph, a task
        edge beyond k hops, ``G`` failing the paper's condition, a gain below
        zero, a run too large for the machine's memory (refused as soon as the
        pair count is known).  The message starts with the scenario's source.
    """
    machine_memory()  # what the machine had when khop started, before any of its arrays
    clock = PhaseClock(phase)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", KhopWarning)
            system = _build(scenario, scheme, clock, estimate)
    except KhopInputError as exc:
        raise exc.within(scenario.source) from None
    messages = []
    for w in caught:  # pass each on, and keep the build's own for the summary
        if issubclass(w.category, KhopWarning):
            messages.append(str(w.message))
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    release_free_memory()  # the set-up's temporaries, before the run's arrays
    # The plant's bound, computed once during the build, stays.
    return replace_cached(system, warnings=tuple(messages), setup_seconds=clock.finish())


def _build(scenario: Scenario, scheme: str | None, phase, estimate) -> System:
    net, obs = scenario.network, scenario.observer
    phase("network")
    network = network_of(scenario)
    team = team_from_spec(scenario.agents, network.labels)
    on_pairs = pair_count_check(
        scenario, network.n, team.dim, team.input_dim, estimate, len(network.edges)
    )
    structure = pair_structure(network, net.k, scheme or obs.scheme, phase=phase, on_pairs=on_pairs)
    warn_beyond_diameter(int(structure.hops.data.max(initial=0)), network.n, net.k)
    phase("controller")
    controller = controller_of(
        scenario, structure, team, task_keywords(scenario.controller, structure)
    )
    x0 = initial_states(scenario, network.n)
    phase("observer design")
    design = guarded_design(scenario, lambda: design_of(structure, team, obs, controller, x0))
    loop = ClosedLoop(
        structure,
        team,
        controller,
        ObserverGains.from_design(structure, design),
        **perturbations_of(scenario, network.labels, team.dim),
    )
    system = System(
        scenario=scenario,
        structure=structure,
        team=team,
        controller=controller,
        design=design,
        loop=loop,
        x0=x0,
    )
    phase("plant step bound")
    check_plant(system)
    return system


def network_of(scenario: Scenario) -> Network:
    """The scenario's communication graph: generated, or from its edges."""
    net = scenario.network
    if net.generator is not None:
        return generated_network(net.generator)
    try:
        return Network.from_edges(list(net.edges), nodes=net.nodes)
    except KhopInputError as exc:
        raise KhopInputError(f"[network] {exc}") from None


def warn_beyond_diameter(farthest: int, n: int, k: int) -> None:
    """Say so where ``k`` exceeds the graph's diameter (``farthest``: the largest hop found)."""
    if n > 1 and farthest < k:
        warnings.warn(
            f"k = {k} is larger than the graph's diameter {farthest}: the hops beyond "
            f"{farthest} add nothing (each agent already reaches every other within "
            f"{farthest}); k = {farthest} gives the same observers",
            KhopWarning,
            stacklevel=3,
        )


def check_plant(system: System) -> None:
    """Compute the plant's step bound (kept in the system) and warn if the nominal loop grows."""
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        try:
            growing = system.nominal_spectrum().growing()
            system.plant_dt_max()
        except FloatingPointError as exc:
            raise KhopInputError(
                f"[controller] the nominal closed loop's arithmetic leaves floating point "
                f"({exc}): the controller gain or A is too large (or too small); "
                f"gain = {system.scenario.controller.gain!r}"
            ) from None
    if growing.size:
        # The observers cannot help: even true states everywhere diverge.
        warnings.warn(
            f"the nominal closed loop (the controller on true states) is unstable: "
            f"{growing.size} eigenvalue(s) with positive real part, the largest "
            f"{_complex(growing[0])}; the objective cannot be reached (raise the task "
            "graph's connectivity or the controller gain above A's growth)",
            KhopWarning,
            stacklevel=3,
        )


def _complex(mu: complex) -> str:
    return f"{mu.real:.4g}" if abs(mu.imag) <= 1e-12 * abs(mu) else f"{mu.real:.4g}{mu.imag:+.4g}j"


def _rounded(value: float) -> str:
    """:func:`round_down` for messages."""
    rounded = round_down(value)
    return f"{value:g}" if rounded is None else f"{rounded:g}"
