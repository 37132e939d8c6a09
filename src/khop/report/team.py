"""The report's table of the team: each group's agents, model, ``A``, ``B`` and drift."""

from __future__ import annotations

import numpy as np

from khop.report.html import escape, html_table, number
from khop.results.summaries import label

__all__ = ["team_table"]


def _matrix(M: np.ndarray) -> str:
    """A small matrix as rows ``[a, b; c, d]``, numbers to four significant digits."""
    return "[" + "; ".join(", ".join(f"{v:.4g}" for v in row) for row in M) + "]"


def team_table(system) -> str:
    """One row per group of a mixed team (or a team whose inputs act through ``B``).

    Returns ``""`` for the paper's team, one model with ``B = I``: the run's
    header already names that model.
    """
    team = system.team
    if team.is_homogeneous and not team.has_input_matrix:
        return ""
    labels = system.network.labels
    rows = []
    for g, (name, model) in enumerate(zip(team.names, team.models, strict=True)):
        members = team.members(g)
        shown = ", ".join(str(label(labels[i])) for i in members[:12])
        drift = "none"
        if model.nonlinearity:
            amp = np.broadcast_to(model.amplitude, (model.dim,))
            drift = f"a {model.nonlinearity}(x), a = {_matrix(amp[None])}"
        rows.append(
            [
                escape(name),
                escape(shown + (", ..." if len(members) > 12 else "")),
                escape(model.name),
                escape(_matrix(model.A)),
                escape(_matrix(model.input_matrix)),
                number(model.input_gain),
                escape(drift),
                number(model.lipschitz),
            ]
        )
    header = ["group", "agents", "model", "A", "B", "&sigma;<sub>max</sub>(B)", "drift f",
              "l<sub>f</sub>"]  # fmt: skip
    return (
        f"<h2>The team</h2><p>x<sub>i</sub>' = f<sub>i</sub>(x<sub>i</sub>) + A<sub>i</sub> "
        f"x<sub>i</sub> + B<sub>i</sub> u<sub>i</sub>, N = {team.dim}, m = {team.input_dim}; "
        "each observer estimates an agent with that agent's own model.</p>"
        + html_table(header, rows, left=3)
    )
