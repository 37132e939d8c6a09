"""khop: communication-aware multi-agent control with k-hop distributed observers.

Every agent runs a finite-time distributed state observer and input observer
that estimate exactly the agents 2..k hops away from what its 1-hop
neighbours share, and feeds the estimates to its controller (Zaccherini, Liu,
Dimarogonas, "Communication-aware Multi-agent Systems Control Based on k-hop
Distributed Observers", ECC 2025).

The names below are loaded on first use, so that ``import khop`` and the
config layer (:mod:`khop.scenario.spec`) start without numpy.

Examples
--------
>>> import khop
>>> scenario = khop.builtin_scenario("paper")
>>> khop.analyze_report(scenario)["agents"][0]["khop"]
[3, 4]
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# Public name -> the module that defines it.
_EXPORTS = {
    "AgentModel": "khop.control.dynamics",
    "Comparison": "khop.studies.compare",
    "DtStudy": "khop.studies.dt",
    "Engine": "khop.engines.run",
    "KhopInputError": "khop.errors",
    "KhopWarning": "khop.errors",
    "Network": "khop.network.graph",
    "ObserverDesign": "khop.control.design",
    "PairStructure": "khop.network.graph",
    "Scenario": "khop.scenario.spec",
    "SimulationResult": "khop.results.result",
    "System": "khop.system",
    "Team": "khop.control.team",
    "analyze_report": "khop.results.summaries",
    "build_system": "khop.system",
    "builtin_scenario": "khop.scenario.spec",
    "compare": "khop.studies.compare",
    "design_observer": "khop.control.design",
    "design_report": "khop.results.summaries",
    "example_names": "khop.scenario.spec",
    "json_schema": "khop.scenario.schema",
    "khop_sets": "khop.network.graph",
    "load_scenario": "khop.scenario.spec",
    "make_model": "khop.control.dynamics",
    "pair_structure": "khop.network.graph",
    "parse_scenario": "khop.scenario.spec",
    "run_to_folder": "khop.engines.run",
    "simulate": "khop.engines.run",
    "study_dt": "khop.studies.dt",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        if not name.startswith("_") and importlib.util.find_spec(f"khop.{name}") is not None:
            return importlib.import_module(f"khop.{name}")  # a submodule, e.g. khop.scenario.spec
        raise AttributeError(f"module 'khop' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:  # for type checkers and editors: the eager imports
    from khop.control.design import ObserverDesign, design_observer
    from khop.control.dynamics import AgentModel, make_model
    from khop.engines.run import Engine, run_to_folder, simulate
    from khop.errors import KhopInputError, KhopWarning
    from khop.network.graph import Network, PairStructure, khop_sets, pair_structure
    from khop.results.result import SimulationResult
    from khop.results.summaries import analyze_report, design_report
    from khop.scenario.schema import json_schema
    from khop.scenario.spec import (
        Scenario,
        builtin_scenario,
        example_names,
        load_scenario,
        parse_scenario,
    )
    from khop.studies.compare import Comparison, compare
    from khop.studies.dt import DtStudy, study_dt
    from khop.system import System, build_system
