"""Self-contained HTML reports of a run and of a comparison.

A report is one file that opens in a browser with no server and no network:
figures are embedded as base64 PNG ``data:`` URIs, the style sheet is inline,
and nothing is fetched (no scripts, fonts or images from elsewhere).  Text
from the scenario is escaped, and ``://`` in it is written as ``&#58;//``:
a URL in a scenario comment still reads the same but is never a live
reference, so "no external URL" can be checked on the raw HTML.

:func:`run_report` reports a :class:`~khop.results.SimulationResult`:
summary, the design table (each gain beside its bound and whether it holds,
each measured convergence time beside its bound ``T_x`` / ``T_u``), figures
and the scenario TOML.  :func:`compare_report` does the same for a
:class:`~khop.comparison.Comparison`.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping
from pathlib import Path

from khop import __version__
from khop.fileio import atomic_write
from khop.plotting import figure_png  # re-exported: the one renderer of figures

__all__ = ["compare_report", "figure_png", "run_report", "write_report"]

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif;
       margin: 2em auto; max-width: 1200px; padding: 0 1em; color: #222; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; }
h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.6em; }
p.meta { color: #555; margin-top: 0; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.5em; text-align: right; }
td { white-space: nowrap; }
div.wide { overflow-x: auto; }
th { background: #f0f0f0; }
td.l, th.l { text-align: left; }
.ok { color: #17692a; font-weight: 600; }
.bad { color: #b00020; font-weight: 600; }
.na { color: #888; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.9em; }
pre { background: #f7f7f7; border: 1px solid #ddd; padding: 0.8em; overflow-x: auto;
      font-size: 0.85em; }
ul.warn li { color: #8a5a00; }
"""


# ------------------------------------------------------------------ pieces
def _esc(value) -> str:
    """Escape text for HTML; ``://`` becomes ``&#58;//`` so no text reads as a live URL."""
    return html.escape(str(value), quote=True).replace("://", "&#58;//")


def _fmt(value, digits: int = 4) -> str:
    if value is None:
        return '<span class="na">&ndash;</span>'
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return _esc(f"{value:.{digits}g}")
    return _esc(value)


def _verdict(holds: bool | None) -> str:
    if holds is None:
        return '<span class="na">n/a</span>'
    return '<span class="ok">holds</span>' if holds else '<span class="bad">fails</span>'


def _bound_holds(value, bound, *, strict: bool) -> bool | None:
    if value is None or bound is None:
        return None
    return value > bound if strict else value >= bound


def _table(header: list[str], rows: list[list[str]], left: int = 1) -> str:
    """An HTML table; cells are already HTML, the first ``left`` columns align left."""

    def cls(k: int) -> str:
        return ' class="l"' if k < left else ""

    head = "".join(f"<th{cls(k)}>{h}</th>" for k, h in enumerate(header))
    body = "".join(
        "<tr>" + "".join(f"<td{cls(k)}>{c}</td>" for k, c in enumerate(r)) + "</tr>" for r in rows
    )
    # Wide tables scroll inside their box rather than widening the page.
    table = f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    return f'<div class="wide">{table}</div>'


def _png_bytes(item) -> bytes:
    if isinstance(item, bytes):
        return item
    if isinstance(item, (str, Path)):
        return Path(item).read_bytes()
    return figure_png(item)


def _figures(figures: Mapping, captions: Mapping[str, str]) -> str:
    out = []
    for name, item in figures.items():
        data = base64.b64encode(_png_bytes(item)).decode("ascii")
        short = str(name).rsplit("/", 1)[-1]
        caption = captions.get(short, short)
        out.append(
            f'<figure><img alt="{_esc(short)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{_esc(caption)}</figcaption></figure>"
        )
    return "\n".join(out) if out else '<p class="na">No figures (skipped).</p>'


def _page(title: str, body: str) -> str:
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_esc(title)}</title><style>{_CSS}</style></head>\n"
        f"<body>\n{body}\n"
        f'<p class="meta">Written by khop {_esc(__version__)}. Self-contained: '
        "figures are embedded, nothing is loaded from elsewhere.</p>\n"
        "</body></html>\n"
    )


def _design_table(design: dict, summary: dict) -> str:
    """Per target: spectrum, each gain beside its bound, each time beside its bound."""

    def pair(value, relation: str, bound, *, strict: bool) -> str:
        holds = _bound_holds(value, bound, strict=strict)
        return f"{_fmt(value)} {relation} {_fmt(bound)} {_verdict(holds)}"

    def timed(measured, bound, holds) -> str:
        return f"{_fmt(measured)} &le; {_fmt(bound)} {_verdict(holds)}"

    rows = []
    for d, s in zip(design["agents"], summary["agents"], strict=True):
        rows.append(
            [
                _fmt(d["label"]),
                _fmt(d["estimators"]),
                _fmt(d["M_eigmin"]),
                _fmt(d["M_eigmax"]),
                pair(d["omega"], "&ge;", d["omega_min"], strict=False),
                pair(d["theta"], "&gt;", d["theta_min"], strict=True),
                pair(d["pi"], "&gt;", d["pi_min"], strict=True),
                timed(s["state_converged_at"], s["Tx_bound"], s["state_within_bound"]),
                timed(s["input_converged_at"], s["Tu_bound"], s["input_within_bound"]),
            ]
        )
    header = [
        "agent l",
        "|K<sub>l</sub>|",
        "&lambda;<sub>min</sub>(M<sub>l</sub>)",
        "&lambda;<sub>max</sub>(M<sub>l</sub>)",
        "&omega;<sub>l</sub> vs bound",
        "&theta;<sub>l</sub> vs bound",
        "&pi;<sub>l</sub> vs bound",
        "x&#771; converged at [s] vs T<sub>x,l</sub>",
        "u&#771; converged at [s] vs T<sub>u,l</sub>",
    ]
    g = design["G"]
    g_text = _fmt(g[0][0]) + " I" if _is_scalar_identity(g) else _esc(g)
    # The explicit-Euler bound concerns only the explicit method.
    dt_ok = (
        (design["euler_dt_max"] is None or design["dt"] < design["euler_dt_max"])
        if design["method"] == "euler"
        else None
    )
    notes = (
        f"<p>G = {g_text}; largest eigenvalue of G<sup>T</sup>A + A<sup>T</sup>G &minus; "
        f"2G<sup>T</sup>G: {_fmt(design['G_condition'])} (&lt; 0 required: "
        f"{_verdict(design['G_condition'] < 0)}). l<sub>f</sub> = {_fmt(design['lipschitz'])}, "
        f"d<sub>&#361;</sub> = {_fmt(design['input_bound'])}, "
        f"d<sub>u&#775;</sub> = {_fmt(design['input_rate_bound'])}. "
        f"Step: dt = {_fmt(design['dt'])} ({_esc(design['method'])}), explicit-Euler bound "
        f"{_fmt(design['euler_dt_max'])}: {_verdict(dt_ok)}. Convergence is measured to the "
        f"tolerance {_fmt(summary['tolerance'])}; &ndash; means not converged by the end "
        "(or no bound).</p>"
    )
    floor_note = ""
    unreached = [
        a["label"]
        for a in summary["agents"]
        if a["Tu_bound"] is not None and a["input_converged_at"] is None
    ] + [
        a["label"]
        for a in summary["agents"]
        if a["Tx_bound"] is not None and a["state_converged_at"] is None
    ]
    if unreached and design["method"] == "euler":
        floor_note = (
            "<p>Forward Euler on the sign terms leaves a chattering floor of order "
            "&theta; dt (state) and &pi; dt (input): an error that stays above the tolerance "
            "here may be that floor rather than a failed theorem. The implicit method "
            '(method = "implicit") removes it; the recommended Euler step is '
            f"{_fmt(design['recommended_dt']['euler'])}.</p>"
        )
    warnings = ""
    if design.get("warnings"):
        items = "".join(f"<li>{_esc(w)}</li>" for w in design["warnings"])
        warnings = f'<ul class="warn">{items}</ul>'
    return _table(header, rows) + notes + floor_note + warnings


def _is_scalar_identity(g) -> bool:
    return all(
        (v == g[0][0]) if r == c else (v == 0) for r, row in enumerate(g) for c, v in enumerate(row)
    )


def _scenario_section(scenario) -> str:
    return f"<h2>Scenario</h2><pre>{_esc(scenario.text)}</pre>"


# ------------------------------------------------------------------ reports
#: Captions of the figures of a run and of a comparison.
_CAPTIONS = {
    "states": "Agent states over time, one panel per component.",
    "errors": "Norms of the state and input estimation errors of each target (log axis).",
    "inputs": "True inputs (solid) and their estimates (dashed).",
    "objective": "Objective error over time (log axis).",
    "spectra": "Extreme eigenvalues of each target's M_l, k-hop beside predecessor.",
    "communication": "Estimates stored and floats sent per step, per agent.",
    "convergence": "Measured state-observer convergence time beside Theorem 1's bound.",
}


def run_report(result, figures: Mapping | None = None) -> str:
    """The HTML report of one run.

    Parameters
    ----------
    result : SimulationResult
    figures : mapping of name to Figure, PNG bytes or PNG path, optional
        Figures to embed; by default ``result.plot()``.  Pass ``{}`` for none.

    Returns
    -------
    str
        A complete HTML document that references nothing outside itself.
    """
    from khop.summaries import design_report

    sc = result.scenario
    summary = result.summary()
    des = design_report(result.system)
    if figures is None:
        figures = result.plot()
    agents = summary["agents"]
    observed = [a for a in agents if a["estimators"]]
    state_ok = all(a["state_within_bound"] for a in observed)
    input_ok = all(a["input_within_bound"] for a in observed)
    obj_ok = summary["objective_error_final"] < summary["tolerance"]
    facts = _table(
        ["", "value", ""],
        [
            [
                f"{_esc(summary['objective'])} error",
                f"{_fmt(summary['objective_error_initial'])} &rarr; "
                f"{_fmt(summary['objective_error_final'])}",
                f"below tolerance: {_verdict(obj_ok)}",
            ],
            [
                "objective converged at [s]",
                _fmt(summary["objective_converged_at"]),
                "",
            ],
            [
                "state observers within T<sub>x</sub>",
                f"{sum(bool(a['state_within_bound']) for a in observed)} of {len(observed)}",
                _verdict(state_ok if observed else None),
            ],
            [
                "input observers within T<sub>u</sub>",
                f"{sum(bool(a['input_within_bound']) for a in observed)} of {len(observed)}",
                _verdict(input_ok if observed else None),
            ],
            ["steps (wall time)", f"{summary['steps']} ({summary['wall_time']:.2f} s)", ""],
        ],
    )
    meta = (
        f"{_esc(sc.description)}<br>scheme {_esc(summary['scheme'])}, controller fed by "
        f"{_esc(summary['controller_feed'])}; n = {sc.network.n}, k = {sc.k}, "
        f"model {_esc(result.system.model.name)} (N = {result.system.model.dim}), "
        f"{_esc(summary['method'])} "
        f"dt = {_fmt(summary['dt'])}, T = {_fmt(summary['T'])}"
    )
    body = "\n".join(
        [
            f"<h1>khop run: {_esc(sc.name)}</h1>",
            f'<p class="meta">{meta}</p>',
            "<h2>Summary</h2>",
            facts,
            "<h2>Design and guarantees</h2>",
            "<p>Per target l: gains beside the lower bounds of Lemma 3 and Theorems 1 and 2, "
            "and the measured convergence times beside the bounds T<sub>x,l</sub>, "
            "T<sub>u,l</sub> computed from this run's initial errors.</p>",
            _design_table(des, summary),
            "<h2>Figures</h2>",
            _figures(figures, _CAPTIONS),
            _scenario_section(sc),
        ]
    )
    return _page(f"khop run: {sc.name}", body)


def compare_report(comparison, figures: Mapping | None = None) -> str:
    """The HTML report of a comparison of the two schemes and the centralised reference.

    Parameters
    ----------
    comparison : Comparison
    figures : mapping of name to Figure, PNG bytes or PNG path, optional
        By default ``comparison.plot()``; ``{}`` for none.

    Returns
    -------
    str
    """
    from khop.summaries import design_report

    sc = comparison.scenario
    model = comparison.khop.system.model
    data = comparison.to_dict()
    if figures is None:
        figures = comparison.plot()
    schemes = data["schemes"]
    overview = _table(
        [
            "run",
            "controller fed by",
            "estimates stored",
            "floats sent per step",
            "objective error (T)",
            "objective conv. at [s]",
            "slowest state observer [s]",
        ],
        [
            [
                _esc(name),
                _esc(s["controller_feed"]),
                _fmt(s["estimates_total"]),
                _fmt(s["floats_per_step_total"]),
                _fmt(s["objective_error_final"]),
                _fmt(s["objective_converged_at"]),
                _fmt(s.get("state_converged_max")),
            ]
            for name, s in schemes.items()
        ],
        left=2,
    )
    gap = data["final_configuration_gap"]
    gap_rows = [
        [
            _esc(name),
            _fmt(gap[name]["max_agent_distance"]),
            _fmt(gap[name]["mean_distance"]),
        ]
        for name in ("khop", "predecessor")
    ]
    gap_table = _table(
        [
            "run",
            "max<sub>i</sub> &#8214;x<sub>i</sub>(T) &minus; x<sub>i</sub><sup>c</sup>(T)&#8214;",
            "distance between final means"
            + (" (agreement-point shift)" if sc.controller.type == "consensus" else ""),
        ],
        gap_rows,
    )
    comm_rows = []
    for k, label in enumerate(a["label"] for a in schemes["khop"]["agents"]):
        row = [_fmt(label)]
        for name in ("khop", "predecessor", "centralised"):
            a = schemes[name]["agents"][k]
            sends = ", ".join(f"{_esc(s['to'])}: {s['floats']}" for s in a["sends"])
            row += [_fmt(a["estimates_stored"]), _fmt(a["floats_per_step"]), sends or "&ndash;"]
        comm_rows.append(row)
    comm_table = _table(
        ["agent"]
        + [
            f"{name} {col}"
            for name in ("khop", "predecessor", "centralised")
            for col in ("estimates", "floats/step", "to neighbour: floats")
        ],
        comm_rows,
    )
    designs = []
    for name in ("khop", "predecessor"):
        result = getattr(comparison, name)
        designs.append(f"<h3>{_esc(name)}</h3>")
        designs.append(_design_table(design_report(result.system), result.summary()))
    meta = (
        f"{_esc(sc.description)}<br>n = {sc.network.n}, k = {sc.k}, model "
        f"{_esc(model.name)} (N = {model.dim}), {_esc(sc.controller.type)}, "
        f"{_esc(sc.simulation.method)} dt = {_fmt(sc.simulation.dt)}, "
        f"T = {_fmt(sc.simulation.T)}; all three runs start from the same initial conditions"
    )
    body = "\n".join(
        [
            f"<h1>khop compare: {_esc(sc.name)}</h1>",
            f'<p class="meta">{meta}</p>',
            "<h2>Overview</h2>",
            overview,
            "<h2>Final configuration against the centralised reference</h2>",
            gap_table,
            "<h2>Memory and communication</h2>",
            f"<p>{_esc(data['communication_rule'])}</p>",
            comm_table,
            "<h2>Design and guarantees, per scheme</h2>",
            *designs,
            "<h2>Figures</h2>",
            _figures(figures, _CAPTIONS),
            _scenario_section(sc),
        ]
    )
    return _page(f"khop compare: {sc.name}", body)


def write_report(text: str, path: str | Path) -> Path:
    """Write a report atomically; returns the path."""
    path = Path(path)
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
    return path
