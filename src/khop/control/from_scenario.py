"""A scenario's tables as the control layer's arguments: the controller, the design, ``x0``.

What :func:`khop.system.build_system` and an MPI rank's build
(:func:`khop.engines.mpi.build.build_rank`) both derive from a scenario in
the same way, so that both give the same floats.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import msgspec
import numpy as np

from khop.control.controllers import TaskController, make_controller
from khop.control.design import ObserverDesign, design_observer
from khop.control.premises import premise_bounds
from khop.control.team import Team
from khop.errors import KhopInputError
from khop.network.graph import PairStructure
from khop.network.tasks import offsets_of, task_edges_of
from khop.scenario.schema import FlockingGain, OffsetsSpec, Uniform
from khop.scenario.spec import Scenario
from khop.scenario.team_checks import second_order_law

__all__ = [
    "controller_error",
    "controller_of",
    "design_arguments",
    "design_of",
    "guarded_design",
    "initial_states",
    "task_keywords",
]


def controller_of(scenario: Scenario, structure, team: Team, task: dict) -> TaskController:
    """The ``[controller]`` law over ``structure`` (or what stands for it: the pair facts
    of the task edges), ``task`` being :func:`make_controller`'s task keywords."""
    ctrl = scenario.controller
    try:
        return make_controller(
            structure,
            ctrl.type,
            dim=team.dim,
            offsets=_offsets(ctrl, structure.network.n, team.dim),
            gain=_controller_gain(ctrl.gain),
            team=team,
            feedback=_matrices(ctrl.feedback),
            damping=_matrices(ctrl.damping),
            **task,
        )
    except KhopInputError as exc:
        raise controller_error(exc) from None


def controller_error(exc: KhopInputError) -> KhopInputError:
    """A task edge's refusal as ``[controller]``'s (other messages name their key already)."""
    message = str(exc)
    return KhopInputError(f"[controller] {message}" if message.startswith("task edge") else message)


def guarded_design(scenario: Scenario, design: Callable[[], ObserverDesign]) -> ObserverDesign:
    """``design()``, its arithmetic leaving floating point refused in one line."""
    obs = scenario.observer
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        try:
            return design()
        except FloatingPointError as exc:
            raise KhopInputError(
                f"[observer] the design's arithmetic leaves floating point ({exc}): G or a "
                "gain is too large (or too small) to compute the bounds with; "
                f"G = {obs.G!r}, omega = {obs.omega!r}, theta = {obs.theta!r}, pi = {obs.pi!r}"
            ) from None


def design_of(
    structure: PairStructure, team: Team, obs, controller: TaskController, x0: np.ndarray
) -> ObserverDesign:
    """The observer design, the premises' bounds resolved (``"auto"`` derived in the design's
    order: :func:`khop.control.premises.premise_bounds`)."""
    input_bound, input_rate_bound = premise_bounds(structure, team, obs, controller, x0)
    return design_observer(
        structure,
        team,
        **design_arguments(obs),
        input_bound=input_bound,
        input_rate_bound=input_rate_bound,
    )


def design_arguments(obs) -> dict:
    """``design_observer``'s ``G``, gains and margin from ``[observer]``."""
    return {
        "G": _array_or_value(obs.G),
        "omega": _gain(obs.omega),
        "theta": _gain(obs.theta),
        "pi": _gain(obs.pi),
        "margin": obs.margin,
    }


def task_keywords(ctrl, structure: PairStructure) -> dict:
    """``make_controller``'s task keywords: generated index pairs, or the labels given."""
    if ctrl.task is not None:  # hops <= k (checked), so the structure's hop matrix has them
        picked = task_edges_of(structure.network, ctrl.task, structure.hops)
        return {"task_edges": None, "task_index": picked}
    return {"task_edges": [list(e) for e in ctrl.task_edges]}


def _offsets(ctrl, n: int, dim: int) -> np.ndarray | None:
    if ctrl.offsets is None:
        return None
    if isinstance(ctrl.offsets, OffsetsSpec):
        # A flock's offsets are positions only: the first half of the state.
        width = dim // 2 if second_order_law(ctrl.type, ctrl.gain) else dim
        return offsets_of(ctrl.offsets, n, width)
    return np.asarray(ctrl.offsets, dtype=float)


def initial_states(scenario: Scenario, n: int) -> np.ndarray:
    """``x0``: drawn from ``seed`` for ``{uniform = [lo, hi]}``, else the rows given."""
    x0, dim = scenario.agents.x0, scenario.agents.dim
    if isinstance(x0, Uniform):
        lo, hi = x0.uniform
        return np.random.default_rng(scenario.seed).uniform(lo, hi, size=(n, dim))
    return np.asarray(x0, dtype=float).reshape(n, dim)


def _array_or_value(value):
    return np.asarray(value, dtype=float) if isinstance(value, tuple) else value


def _gain(value):
    """A gain spec as :func:`khop.control.design.design_observer` takes it."""
    if isinstance(value, tuple):
        return list(value)
    return dict(value) if isinstance(value, Mapping) else value


def _matrices(spec):
    """``[controller] feedback`` or ``damping``: a matrix for all, or a table {group = matrix}."""
    if spec is None or not isinstance(spec, Mapping):
        return spec
    return dict(spec)


def _controller_gain(gain):
    if gain is None:
        return 1.0
    return msgspec.structs.asdict(gain) if isinstance(gain, FlockingGain) else gain
