"""khop: communication-aware multi-agent control with k-hop distributed observers.

Every agent runs a finite-time distributed state observer and input observer
that estimate exactly the agents 2..k hops away from what its 1-hop
neighbours share, and feeds the estimates to its controller (Zaccherini, Liu,
Dimarogonas, "Communication-aware Multi-agent Systems Control Based on k-hop
Distributed Observers", ECC 2025).

Examples
--------
>>> import khop
>>> scenario = khop.builtin_scenario("paper")
>>> khop.analyze(scenario)["agents"][0]["khop"]
[3, 4]
"""

__version__ = "0.1.0"

from khop.design import ObserverDesign, design_observer
from khop.errors import KhopWarning
from khop.dynamics import AgentModel, make_model
from khop.errors import KhopInputError
from khop.graph import Network, PairStructure, khop_sets, pair_structure
from khop.results import SimulationResult, analyze, design, simulate
from khop.scenario import (
    Scenario,
    builtin_scenario,
    example_names,
    load_scenario,
    parse_scenario,
)

__all__ = [
    "AgentModel",
    "KhopInputError",
    "KhopWarning",
    "Network",
    "ObserverDesign",
    "PairStructure",
    "Scenario",
    "SimulationResult",
    "analyze",
    "builtin_scenario",
    "design",
    "design_observer",
    "example_names",
    "khop_sets",
    "load_scenario",
    "make_model",
    "pair_structure",
    "parse_scenario",
    "simulate",
]
