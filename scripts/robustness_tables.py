"""Markdown tables of robustness sweeps, from the ``study_<name>.json`` files they wrote.

    python scripts/robustness_tables.py results/paper-consensus/study-delay/study_delay.json ...

Prints, per file, one table (method, value, both floors, agents reaching
the tolerance, the last agent's convergence time, the final objective error)
and each method's findings, as docs/robustness.md shows them.  The JSON is
what ``khop study`` measured; nothing is re-run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _num(v) -> str:
    if v is None:
        return "never"
    if v == 0:
        return "0"
    return f"{v:.3g}"


def table(data: dict) -> str:
    unit = " [ms]" if data["parameter"] == "delay" else ""
    scale = 1e3 if data["parameter"] == "delay" else 1.0
    lines = [
        f"| method | {data['parameter']}{unit} | state floor | input floor | state reached | "
        "last state [s] | input reached | objective |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in data["runs"]:
        if r["status"] != "ok":
            lines.append(f"| {r['method']} | {r['value'] * scale:g} | {r['status']} |||||||")
            continue
        lines.append(
            f"| {r['method']} | {r['value'] * scale:g} | {_num(r['state_floor'])} | "
            f"{_num(r['input_floor'])} | {r['state_reached']}/{r['agents']} | "
            f"{_num(r['state_reach_time'])} | {r['input_reached']}/{r['agents']} | "
            f"{_num(r['objective_error_final'])} |"
        )
    for method, found in data["findings"].items():
        parts = []
        for error in ("state", "input"):
            fit = found[f"{error}_slope"]
            breaks = found[f"{error}_breaks_at"]
            parts.append(
                f"{error} slope {'-' if fit is None else format(fit['slope'], '.2f')}"
                + ("" if fit is None else f" ({fit['from']:g} to {fit['to']:g})")
                + f", breaks at {'-' if breaks is None else format(breaks, 'g')}"
            )
        lines.append(f"\n{method}: " + "; ".join(parts))
    return "\n".join(lines)


def main(paths: list[str]) -> None:
    for path in paths:
        data = json.loads(Path(path).read_text())
        on = f", on {data['on']}" if data.get("on") else ""
        print(f"### {data['scenario']}: {data['parameter']}{on}, T = {data['T']:g} s\n")
        print(table(data) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
