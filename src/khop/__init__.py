"""khop: communication-aware multi-agent control with k-hop distributed observers.

Every agent runs a finite-time distributed state observer and input observer
that estimate exactly the agents 2..k hops away from what its 1-hop
neighbours share, and feeds the estimates to its controller (Zaccherini, Liu,
Dimarogonas, "Communication-aware Multi-agent Systems Control Based on k-hop
Distributed Observers", ECC 2025).

The names below are loaded on first use, so that ``import khop`` and the
config layer (:mod:`khop.config`) start without numpy.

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
    "AgentModel": "khop.dynamics",
    "Comparison": "khop.comparison",
    "DtStudy": "khop.study",
    "KhopInputError": "khop.errors",
    "KhopWarning": "khop.errors",
    "Network": "khop.graph",
    "ObserverDesign": "khop.design",
    "PairStructure": "khop.graph",
    "Scenario": "khop.config",
    "SimulationResult": "khop.results",
    "System": "khop.system",
    "analyze_report": "khop.summaries",
    "build_system": "khop.system",
    "builtin_scenario": "khop.config",
    "compare": "khop.comparison",
    "design_observer": "khop.design",
    "design_report": "khop.summaries",
    "example_names": "khop.config",
    "json_schema": "khop.schema",
    "khop_sets": "khop.graph",
    "load_scenario": "khop.config",
    "make_model": "khop.dynamics",
    "pair_structure": "khop.graph",
    "parse_scenario": "khop.config",
    "run_to_folder": "khop.run_folder",
    "simulate": "khop.results",
    "study_dt": "khop.study",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        if not name.startswith("_") and importlib.util.find_spec(f"khop.{name}") is not None:
            return importlib.import_module(f"khop.{name}")  # a submodule, e.g. khop.config
        raise AttributeError(f"module 'khop' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


if TYPE_CHECKING:  # for type checkers and editors: the eager imports
    from khop.comparison import Comparison, compare
    from khop.config import (
        Scenario,
        builtin_scenario,
        example_names,
        load_scenario,
        parse_scenario,
    )
    from khop.design import ObserverDesign, design_observer
    from khop.dynamics import AgentModel, make_model
    from khop.errors import KhopInputError, KhopWarning
    from khop.graph import Network, PairStructure, khop_sets, pair_structure
    from khop.results import SimulationResult, simulate
    from khop.run_folder import run_to_folder
    from khop.schema import json_schema
    from khop.study import DtStudy, study_dt
    from khop.summaries import analyze_report, design_report
    from khop.system import System, build_system
