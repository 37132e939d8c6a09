"""The generated team the benchmarks time: a random geometric graph, k = 3, consensus.

Shared by ``benchmarks/deploy.py`` and ``benchmarks/channel.py``, so that
their teams differ only where a parameter says so.
"""

from __future__ import annotations

TEAM = """name = "{name}"
[network]
generator = {{ type = "random_geometric", n = {n}, mean_degree = {mean_degree}, \
seed = {seed}, component = "largest" }}
k = 3
[controller]
task = {{ type = "hops", hops = [2, 3], per_agent = 2, seed = 1 }}
[simulation]
T = {T}
dt = 1e-3
record_every = 10
"""


def team_scenario(name: str, n: int, T: float, *, mean_degree: float, seed: int) -> str:
    """The TOML of a team of about ``n`` agents (its largest component) run for ``T`` s.

    Consensus with two partners 2 and 3 hops away per agent, forward Euler at
    ``dt = 1e-3``, every 10th step recorded.
    """
    return TEAM.format(name=name, n=n, T=T, mean_degree=mean_degree, seed=seed)
