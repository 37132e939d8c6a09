"""Every ``khop`` command's arguments, and the folders the commands write by default.

Building the parser imports nothing numeric (no numpy, scipy, networkx,
xarray or matplotlib): ``khop --help``, ``khop schema`` and ``khop example``
start in a fraction of a second, and the commands that compute import
what they need when they run (:mod:`khop.cli.main`).  The studies' names
and defaults shown in the help come from :mod:`khop.studies.catalogue`, a
run's file names from :mod:`khop.results.folder`: plain data, one place each.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from khop import __version__
from khop.results.folder import ANIMATION_FILE, RESULTS_FILE, SUMMARY_FILE
from khop.studies.catalogue import COMPARE_JSON, DEFAULT_VALUES, DELAY_KEYS, SWEEPS, study_stem

__all__ = [
    "COMPARE_FOLDER",
    "SCHEMA_OUTPUTS",
    "TABLE_AGENTS",
    "build_parser",
    "study_folder",
]

#: Above this many agents a table lists only the agents named with --agents.
TABLE_AGENTS = 100

#: ``khop compare``'s default folder, inside the scenario's run folder ``results/<name>``.
COMPARE_FOLDER = "compare"

#: ``khop schema --output``: the output files whose JSON Schema it prints instead.
SCHEMA_OUTPUTS = {
    "summary": SUMMARY_FILE,
    "compare": COMPARE_JSON,
    "design-from-run": "khop design --from-run --json",
}

#: The help line of each sweep (``khop study <sweep>``), one for each of
#: :data:`~khop.studies.catalogue.SWEEPS`.
_SWEEP_HELP = {
    "delay": "error floors and convergence against the channel's delay ([communication])",
    "loss": "error floors and convergence against the probability of losing a message",
    "noise": "error floors and convergence against the noise on relayed states",
    "disturbance": "error floors and convergence against a disturbance's amplitude",
}


def study_folder(study: str) -> str:
    """``khop study <study>``'s default folder inside the scenario's run folder.

    ``study`` for ``dt``, ``study-<sweep>`` for a sweep: named so that a run
    written again keeps it (:func:`khop.results.folder.names_another_output`).
    """
    return "study" if study == "dt" else f"study-{study}"


def build_parser() -> argparse.ArgumentParser:
    """The ``khop`` command line: every command's arguments, nothing imported to run them."""
    p = argparse.ArgumentParser(
        prog="khop",
        description="k-hop distributed observers for multi-agent control "
        "(Zaccherini, Liu, Dimarogonas, ECC 2025).",
    )
    p.add_argument("--version", action="version", version=f"khop {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_run_and_compare(sub)
    _add_reports(sub)
    _add_studies(sub)
    _add_agent_and_deploy(sub)
    schema = sub.add_parser(
        "schema", help="print the scenario format as a JSON Schema (for editors)"
    )
    schema.add_argument(
        "--output",
        choices=tuple(SCHEMA_OUTPUTS),
        help="print instead the JSON Schema of an output file: "
        + ", ".join(f"{name} ({file})" for name, file in SCHEMA_OUTPUTS.items()),
    )
    ex = sub.add_parser("example", help="print a built-in scenario's TOML, to copy and edit")
    ex.add_argument("name", nargs="?", help="example name ('paper' is the paper's scenario)")
    ex.add_argument("--list", action="store_true", help="list the built-in examples")
    return p


def _scenario_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "scenario",
        nargs="?",
        help="scenario TOML file, or a built-in example's name (default: the paper's scenario)",
    )


def _add_run_and_compare(sub) -> None:
    run = sub.add_parser("run", help="simulate a scenario and write results, summary and figures")
    _scenario_arg(run)
    run.add_argument("--out", type=Path, help="output folder (default: results/<scenario name>)")
    run.add_argument("--quiet", "-q", action="store_true", help="no progress bar, no table")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.add_argument(
        "--animate", action="store_true", help=f"also write {ANIMATION_FILE} (2-D positions only)"
    )
    run.add_argument(
        "--engine",
        choices=("local", "mpi", "agents"),
        default="local",
        help="local: this process; mpi: this process is one rank under mpiexec (docs/mpi.md); "
        "agents: every agent through its own update, the reference of 'khop deploy'",
    )
    run.add_argument(
        "--ranks",
        type=int,
        metavar="R",
        help="run on R MPI processes (launches mpiexec -n R; needs khop[mpi])",
    )

    cmp = sub.add_parser(
        "compare",
        help="run the k-hop observer, its predecessor and the centralised reference side by side",
    )
    _scenario_arg(cmp)
    cmp.add_argument(
        "--out",
        type=Path,
        help=f"output folder (default: results/<scenario name>/{COMPARE_FOLDER})",
    )
    cmp.add_argument("--quiet", "-q", action="store_true", help="no progress bar, no table")
    cmp.add_argument(
        "--json", action="store_true", help=f"print {COMPARE_JSON} and the files written"
    )
    cmp.add_argument(
        "--method",
        choices=("implicit", "euler"),
        default="implicit",
        help="time-stepping method of all three runs (default: implicit, which does not "
        "chatter; euler is the paper's)",
    )
    cmp.add_argument(
        "--same-gains",
        action="store_true",
        help="run the predecessor with the k-hop design's gains (the paper's fixed-gain remark)",
    )


def _add_reports(sub) -> None:
    """``design``, ``analyze`` and ``plot``: reports on a scenario, and a run's figures."""

    def agents_arg(parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--agents",
            metavar="LABELS",
            help=f"comma-separated agent labels for the per-agent rows (above {TABLE_AGENTS} "
            "agents the table shows only the distributions over agents unless given; --json "
            "lists every agent)",
        )

    des = sub.add_parser("design", help="observer gains, their bounds and the step-size bound")
    _scenario_arg(des)
    des.add_argument("--json", action="store_true", help="print JSON")
    agents_arg(des)
    des.add_argument(
        "--from-run",
        action="store_true",
        help="design, run the scenario, measure the theorems' premises (sup|u~|, sup|u'|) "
        "and raise the bounds that broke, until every premise is met; prints each round",
    )
    des.add_argument(
        "--rounds", type=int, default=6, metavar="N",
        help="--from-run: at most N runs (default 6)",
    )  # fmt: skip

    ana = sub.add_parser("analyze", help="k-hop neighbourhoods, pairs and the spectra of M_l")
    _scenario_arg(ana)
    ana.add_argument("--json", action="store_true", help="print JSON")
    agents_arg(ana)

    plot = sub.add_parser("plot", help=f"draw the figures of a {RESULTS_FILE} file")
    plot.add_argument("results", type=Path, help=f"a {RESULTS_FILE} written by 'khop run'")
    plot.add_argument("--out", type=Path, help="figure folder (default: figures/ beside the file)")
    plot.add_argument(
        "--agent",
        metavar="LABEL",
        help="the agent whose k-hop set graph.png highlights (default: the one with the most "
        "task edges that need estimates)",
    )


def _add_studies(sub) -> None:
    """``khop study`` and its studies: ``dt`` and the sweeps."""
    study = sub.add_parser(
        "study", help="studies: khop study dt, and delay, loss, noise or disturbance sweeps"
    )
    study_sub = study.add_subparsers(dest="study", required=True, metavar="STUDY")

    def common(p: argparse.ArgumentParser, name: str) -> None:
        p.add_argument("--T", type=float, help="horizon for every run (default: the scenario's)")
        folder = study_folder(name)
        p.add_argument("--out", type=Path, help=f"output folder (default: results/<name>/{folder})")
        p.add_argument("--json", action="store_true",
                       help=f"print {study_stem(name)}.json and the files written")  # fmt: skip
        p.add_argument("--quiet", "-q", action="store_true", help="no progress bar, no table")

    sdt = study_sub.add_parser(
        "dt", help="error floor and wall time against the step size, for both methods"
    )
    _scenario_arg(sdt)
    sdt.add_argument("--dt", type=float, nargs="+", metavar="DT",
                     help="steps to try (default: 1e-4 2e-4 5e-4 1e-3 2e-3 5e-3 1e-2)")  # fmt: skip
    common(sdt, "dt")
    for name in SWEEPS:
        p = study_sub.add_parser(name, help=_SWEEP_HELP[name])
        _scenario_arg(p)
        defaults = " ".join(f"{v:g}" for v in DEFAULT_VALUES[name])
        unit = " (seconds; 5ms, 0.1s also read)" if name == "delay" else ""
        p.add_argument("--values", nargs="+", metavar="V",
                       help=f"values to sweep{unit}, spaces or commas between "
                       f"(default: {defaults})")  # fmt: skip
        if name == "delay":
            p.add_argument("--on", choices=tuple(DELAY_KEYS), default="relay",
                           help="which delays take the value: relay (the 2-hop propagation, the "
                           "paper's question; default), estimate, state, or all")  # fmt: skip
        p.add_argument("--method", nargs="+", choices=("euler", "implicit"),
                       default=["euler", "implicit"], help="methods (default: both)")  # fmt: skip
        common(p, name)


def _add_agent_and_deploy(sub) -> None:
    """``agent``, ``plan``, ``merge`` and ``deploy`` (:mod:`khop.cli.deploy`); options left
    unset fall back to the plan's, or the scenario's ``[deploy]`` table."""

    def runtime_options(p: argparse.ArgumentParser, plan: bool = False) -> None:
        where = "the plan's, or with --id the scenario's" if plan else "the scenario's"
        p.add_argument("--mode", choices=("sync", "async"),
                       help="sync: rounds; async: each agent on its own clock "
                       f"(default: {where} [deploy] mode)")  # fmt: skip
        p.add_argument("--timeout", type=float, metavar="S",
                       help="seconds of silence after which a neighbour is lost "
                       f"(default: {where} [deploy] timeout)")  # fmt: skip
        p.add_argument("--on-loss", choices=("stop", "continue"),
                       help="what the others do when an agent is lost "
                       f"(default: {where} [deploy] on_loss)")  # fmt: skip

    agent = sub.add_parser(
        "agent", help="run one agent as this process, over Zenoh, with its 1-hop neighbours"
    )
    agent.add_argument("scenario", nargs="?", metavar="PLAN",
                       help="the agent's plan file (khop plan); with --id, a scenario TOML "
                       "file or a built-in example's name (default: the paper's)")  # fmt: skip
    agent.add_argument("--id", metavar="LABEL",
                       help="start agent LABEL of the scenario (built here), not a plan")
    agent.add_argument("--listen", metavar="ENDPOINT",
                       help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7441 (default: the "
                       "plan's, else tcp/127.0.0.1:0)")  # fmt: skip
    agent.add_argument("--connect", nargs="+", metavar="ENDPOINT", default=None,
                       help="neighbours' endpoints to dial (default: the plan's)")  # fmt: skip
    agent.add_argument("--parts", type=Path, help="folder for its samples and measures "
                       "(default: results/<scenario name>/agents)")  # fmt: skip
    agent.add_argument("--run", metavar="HEX", help="run id shared by the agents "
                       "(default: the plan's; with --id, from the scenario's text)")  # fmt: skip
    runtime_options(agent, plan=True)
    agent.add_argument("--start-timeout", type=float, default=120.0, help=argparse.SUPPRESS)

    plan = sub.add_parser(
        "plan", help="write every agent's plan file, for khop agent PLAN on any machine"
    )
    _scenario_arg(plan)
    plan.add_argument("--out", type=Path, required=True,
                      help="folder for the plan files and index.json (new, or a previous plan "
                      "set's, which is replaced)")  # fmt: skip
    runtime_options(plan)
    plan.add_argument("--quiet", "-q", action="store_true", help="print nothing")

    merge = sub.add_parser(
        "merge", help="merge the agents' part files into a results folder, as khop deploy does"
    )
    merge.add_argument("parts", type=Path, help="folder of the agents' parts (agent-<index>.*)")
    merge.add_argument("--scenario", metavar="SCENARIO",
                       help="the scenario the plans were made from (default: the one in "
                       "--plans' index.json)")  # fmt: skip
    merge.add_argument("--plans", type=Path, metavar="DIR",
                       help="the plan set's folder (khop plan --out; default: PARTS, if it holds "
                       "index.json)")  # fmt: skip
    merge.add_argument("--out", type=Path, help="output folder (default: results/<scenario name>)")
    merge.add_argument("--quiet", "-q", action="store_true", help="no table")
    merge.add_argument("--json", action="store_true", help="print the summary as JSON")
    merge.add_argument("--no-figures", action="store_true", help="skip the PNG figures")

    dep = sub.add_parser(
        "deploy", help="run every agent as its own process over Zenoh on this machine"
    )
    _scenario_arg(dep)
    dep.add_argument("--out", type=Path, help="output folder (default: results/<scenario name>)")
    runtime_options(dep)
    dep.add_argument("--quiet", "-q", action="store_true", help="no progress bar, no table")
    dep.add_argument("--json", action="store_true", help="print the summary as JSON")
    dep.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
