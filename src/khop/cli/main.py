"""The ``khop`` command: a thin layer over the public API.

Parses arguments, calls the public API (:mod:`khop.scenario.spec`,
:mod:`khop.system`, :mod:`khop.results.result`, :mod:`khop.results.summaries`,
:mod:`khop.studies.compare`, :mod:`khop.studies.dt`, :mod:`khop.report.run`), prints tables
(:mod:`khop.cli.terminal`) or JSON and writes files.  No maths lives here.  Bad input of any kind
ends in one line on stderr, ``khop: error: ...``, and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import warnings
from pathlib import Path

from khop import __version__
from khop.errors import KhopInputError, KhopWarning

EXIT_BAD_INPUT = 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="khop",
        description="k-hop distributed observers for multi-agent control "
        "(Zaccherini, Liu, Dimarogonas, ECC 2025).",
    )
    p.add_argument("--version", action="version", version=f"khop {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def agents_arg(parser) -> None:
        parser.add_argument(
            "--agents",
            metavar="LABELS",
            help=f"comma-separated agent labels for the per-agent rows (above {TABLE_AGENTS} "
            "agents the table shows only the distributions over agents unless given; --json "
            "lists every agent)",
        )

    def scenario_arg(sp):
        sp.add_argument(
            "scenario",
            nargs="?",
            help="scenario TOML file, or a built-in example's name (default: the paper's scenario)",
        )

    run = sub.add_parser("run", help="simulate a scenario and write results, summary and figures")
    scenario_arg(run)
    run.add_argument("--out", type=Path, help="output folder (default: results/<scenario name>)")
    run.add_argument("--quiet", "-q", action="store_true", help="no progress bar, no table")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.add_argument(
        "--animate", action="store_true", help="also write animation.gif (2-D positions only)"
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
    scenario_arg(cmp)
    cmp.add_argument(
        "--out", type=Path, help="output folder (default: results/<scenario name>/compare)"
    )
    cmp.add_argument("--quiet", "-q", action="store_true", help="no progress bar, no table")
    cmp.add_argument("--json", action="store_true", help="print compare.json and the files written")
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

    des = sub.add_parser("design", help="observer gains, their bounds and the step-size bound")
    scenario_arg(des)
    des.add_argument("--json", action="store_true", help="print JSON")
    agents_arg(des)

    ana = sub.add_parser("analyze", help="k-hop neighbourhoods, pairs and the spectra of M_l")
    scenario_arg(ana)
    ana.add_argument("--json", action="store_true", help="print JSON")
    agents_arg(ana)

    plot = sub.add_parser("plot", help="draw the figures of a results.nc file")
    plot.add_argument("results", type=Path, help="a results.nc written by 'khop run'")
    plot.add_argument("--out", type=Path, help="figure folder (default: figures/ beside the file)")

    from khop.cli.study import add_study_parsers

    add_study_parsers(sub, scenario_arg)

    from khop.cli.deploy import add_parsers

    add_parsers(sub, scenario_arg)

    sub.add_parser("schema", help="print the scenario format as a JSON Schema (for editors)")

    ex = sub.add_parser("example", help="print a built-in scenario's TOML, to copy and edit")
    ex.add_argument("name", nargs="?", help="example name ('paper' is the paper's scenario)")
    ex.add_argument("--list", action="store_true", help="list the built-in examples")
    return p


# ----------------------------------------------------------------- commands
def _load(path: str | None):
    """A scenario file; a built-in example's name when no such file exists; else the paper's."""
    from khop.errors import closest
    from khop.scenario.spec import builtin_scenario, example_names, load_scenario

    if path is None:
        return builtin_scenario("paper")
    names = example_names()
    if not Path(path).exists():
        if path in names:
            return builtin_scenario(path)
        if Path(path).suffix == "" and "/" not in path:  # meant as an example's name
            raise KhopInputError(
                f"{path}: no scenario file or built-in example of that name"
                f"{closest(path, names)}; 'khop example --list' lists: {', '.join(names)}"
            )
    return load_scenario(path)


def _build(scenario, args):
    """The scenario's system, with its step and recording checked: refused before any file.

    On a terminal the set-up phase in progress is shown once set-up takes a
    moment (10^5 agents take some seconds), unless ``--quiet`` or ``--json``.
    """
    from khop.cli.terminal import SetupProgress
    from khop.results.plan import check_recording
    from khop.system import build_system

    with SetupProgress(enabled=_shows_progress(args), label=scenario.name) as phase:
        system = build_system(scenario, phase=phase)
    if getattr(args, "animate", False):
        from khop.plotting.animation import position_components

        position_components(system.model)  # refuse before any work, on every engine
    system.check_step()
    check_recording(system)
    return system


def _output_folder(args, scenario, sub: str | None = None) -> Path:
    """``--out`` or ``results/<scenario name>[/sub]``, checked before any work.

    Nothing is created here: the folder appears, complete, when the results do.
    """
    from khop.results.files import check_output_folder

    out = args.out
    if out is None:
        out = Path("results") / scenario.name
        out = out / sub if sub else out
    check_output_folder(out)
    return out


def _progress_for(args, label: str):
    """A progress bar on a terminal, unless ``--quiet`` or ``--json``."""
    from khop.cli.terminal import Progress

    return Progress(enabled=_shows_progress(args), label=label)


def _shows_progress(args) -> bool:
    return (
        not getattr(args, "quiet", False)
        and not getattr(args, "json", False)
        and sys.stderr.isatty()
    )


def _cmd_run(args) -> int:
    from khop.cli.terminal import print_run_table
    from khop.engines.run import run_to_folder

    if args.engine == "mpi" or args.ranks is not None:  # on several processes: khop.engines.mpi
        from khop.cli.mpi import run_command

        return run_command(args, _hooks(args))
    scenario = _load(args.scenario)
    system = _build(scenario, args)
    engine = None
    if args.engine == "agents":
        from khop.engines.deploy.engine import check_per_agent, simulate_agents

        check_per_agent(system, "--engine agents")
        engine = simulate_agents
    out = _output_folder(args, scenario)
    with _progress_for(args, scenario.name) as progress:
        # Streamed into the new folder as the run goes; swapped in at the end.
        result, written = run_to_folder(
            system,
            out,
            progress=progress,
            figures=not args.no_figures,
            animation=args.animate,
            engine=engine,
        )
    return _finish(args, result.summary(), print_run_table, written)


def _hooks(args):
    """The CLI's own steps, for the commands of other engines (MPI, deploy)."""
    from khop.cli.hooks import CliHooks
    from khop.cli.terminal import print_run_table

    return CliHooks(
        load=_load,
        build=lambda scenario: _build(scenario, args),
        output_folder=lambda scenario: _output_folder(args, scenario),
        progress=lambda label: _progress_for(args, label),
        finish=lambda summary, written: _finish(args, summary, print_run_table, written),
    )


def _cmd_agents(args) -> int:
    """``khop agent`` and ``khop deploy`` (:mod:`khop.cli.deploy`)."""
    from khop.cli import deploy as command

    chosen = command.agent_command if args.command == "agent" else command.deploy_command
    return chosen(args, _hooks(args))


def _cmd_compare(args) -> int:
    from khop.cli.terminal import print_compare_tables
    from khop.studies.compare import compare

    scenario = _load(args.scenario)
    out = _output_folder(args, scenario, "compare")
    with _progress_for(args, f"{scenario.name} (3 runs)") as progress:
        comparison = compare(
            scenario, progress=progress, same_gains=args.same_gains, method=args.method
        )
    written = comparison.save(out)
    return _finish(args, comparison.to_dict(), print_compare_tables, written)


def _cmd_design(args) -> int:
    from khop.cli.terminal import print_design_table
    from khop.results.summaries import design_report

    system = _build(_load(args.scenario), args)
    report = design_report(system, agents=_listed_agents(args, system))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_design_table(report)
    return 0


def _cmd_analyze(args) -> int:
    from khop.cli.terminal import print_analyze_table
    from khop.results.summaries import analyze_report

    system = _build(_load(args.scenario), args)
    report = analyze_report(system, agents=_listed_agents(args, system))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_analyze_table(report)
    return 0


#: Above this many agents a table lists only the agents named with --agents.
TABLE_AGENTS = 100


def _listed_agents(args, system) -> list | None:
    """The per-agent rows to report: ``--agents``; else all, but none in a large network's table."""
    if args.agents is not None:
        return [name.strip() for name in args.agents.split(",") if name.strip()]
    if not args.json and system.structure.network.n > TABLE_AGENTS:
        return []
    return None


def _cmd_schema(args) -> int:
    from khop.scenario.schema import json_schema

    print(json.dumps(json_schema(), indent=2))
    return 0


def _cmd_plot(args) -> int:
    from khop.cli.plot import plot_command

    written = plot_command(args.results, args.out)
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0


def _cmd_example(args) -> int:
    from khop.scenario.spec import example_names, example_text

    if args.list or args.name is None:
        for name, description in example_names().items():
            print(f"{name:<20} {description}")
        return 0
    sys.stdout.write(example_text(args.name))
    return 0


def _cmd_study(args) -> int:
    if args.study != "dt":  # the robustness sweeps (khop.cli.study)
        from khop.cli.study import sweep_command

        return sweep_command(args, _load, _output_folder, _progress_for, _finish)
    from khop.cli.terminal import print_study_table
    from khop.studies.dt import DEFAULT_DTS, study_dt

    scenario = _load(args.scenario)
    out = _output_folder(args, scenario, "study")
    with _progress_for(args, f"{scenario.name} (dt study)") as progress:
        result = study_dt(scenario, args.dt or DEFAULT_DTS, T=args.T, progress=progress)
    written = result.save(out)
    return _finish(args, result, print_study_table, written, json_data=result.to_dict())


def _finish(args, report, print_table, written: dict, *, json_data=None) -> int:
    """The end of a command that writes files: JSON on --json, else a table and the paths.

    ``print_table(report)`` draws the table; the JSON is ``json_data`` when
    given, else ``report`` itself, with the files written under ``"written"``.
    """
    files = {name: str(path) for name, path in written.items()}
    if args.json:
        data = dict(report if json_data is None else json_data)
        data["written"] = files
        print(json.dumps(data, indent=2))
    elif not args.quiet:
        print_table(report)
        print(f"wrote {', '.join(files.values())}")
    return 0


COMMANDS = {
    "run": _cmd_run,
    "compare": _cmd_compare,
    "design": _cmd_design,
    "analyze": _cmd_analyze,
    "plot": _cmd_plot,
    "study": _cmd_study,
    "example": _cmd_example,
    "schema": _cmd_schema,
    "agent": _cmd_agents,
    "deploy": _cmd_agents,
}


# ----------------------------------------------------------------- entry point
def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (2 for bad input)."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    args = _parser().parse_args(argv)

    def show_warning(message, category, filename, lineno, file=None, line=None):
        prefix = "warning" if issubclass(category, KhopWarning) else category.__name__
        print(f"khop: {prefix}: {message}", file=sys.stderr)

    shown_before = warnings.showwarning
    warnings.showwarning = show_warning
    # SIGTERM unwinds like Ctrl-C, so that every partial file and folder is removed.
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main else None
    try:
        return COMMANDS[args.command](args)
    except KhopInputError as exc:
        print(f"khop: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (KeyboardInterrupt, Terminated) as exc:
        # A run interrupted part-way keeps its samples so far, and says where (a note).
        notes = getattr(exc, "__notes__", None)
        kept = notes[-1] if notes else "the output folder is as it was before this run"
        print(f"khop: interrupted; {kept}", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    except BrokenPipeError:
        return 0
    except MemoryError:
        print(
            "khop: error: not enough memory for this scenario (fewer agents, a smaller dim, "
            "or a larger [simulation] record_every)",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    except Exception as exc:  # a bug in khop, not bad input: one line, unless debugging
        if os.environ.get("KHOP_DEBUG"):
            raise
        print(
            f"khop: internal error: {type(exc).__name__}: {exc} (please report it; "
            "KHOP_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1
    finally:
        warnings.showwarning = shown_before
        if in_main and previous is not None:  # None: a handler set outside Python
            signal.signal(signal.SIGTERM, previous)


class Terminated(BaseException):
    """SIGTERM, raised where the process is so that clean-up code runs."""


def _raise_terminated(signum, frame):
    raise Terminated


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
