"""The ``khop`` command: a thin layer over the public API.

Parses arguments (:mod:`khop.cli.parser`), calls the public API
(:mod:`khop.scenario.spec`, :mod:`khop.system`, :mod:`khop.results.result`,
:mod:`khop.results.summaries`, :mod:`khop.studies.compare`, :mod:`khop.studies.dt`,
:mod:`khop.report.run`), prints tables (:mod:`khop.cli.terminal`) or JSON and writes files.
No maths lives here, and each command imports what it runs when it runs: the parser imports
nothing numeric, so that ``khop --help``, ``khop schema`` and ``khop example`` start at once.
Bad input of any kind ends in one line on stderr, ``khop: error: ...``, and exit status 2.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import warnings
from functools import partial
from pathlib import Path

from khop.cli.hooks import launcher_rank
from khop.cli.parser import COMPARE_FOLDER, TABLE_AGENTS, build_parser
from khop.errors import (
    KhopInputError,
    KhopWarning,
    Terminated,
    interrupted_behind,
    raise_on_signals,
)

EXIT_BAD_INPUT = 2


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
    """The scenario's system (a run's engine checks its step and memory, once).

    On a terminal the set-up phase in progress is shown once set-up takes a
    moment (10^5 agents take some seconds), unless ``--quiet`` or ``--json``.
    """
    from khop.cli.terminal import SetupProgress
    from khop.system import build_system

    with SetupProgress(enabled=_shows_progress(args), label=scenario.name) as phase:
        system = build_system(scenario, phase=phase, estimate=partial(_say_estimate, args))
    if getattr(args, "animate", False):
        from khop.plotting.animation import position_components

        position_components(system.team)  # refuse before any work, on every engine
    return system


def _build_share(scenario, transport, args):
    """This MPI rank's share of the scenario (:func:`khop.engines.mpi.build.build_rank`),
    rank 0 showing the set-up's phases as :func:`_build` does."""
    from khop.cli.terminal import SetupProgress
    from khop.engines.mpi.build import build_rank
    from khop.engines.mpi.transport import agree

    shown = _shows_progress(args) and transport.rank == 0
    with SetupProgress(enabled=shown, label=scenario.name) as phase:
        built = build_rank(scenario, transport, phase=phase)
    if getattr(args, "animate", False):  # refused on every rank at once, before any step
        from khop.plotting.animation import position_components

        agree(transport, lambda: position_components(built.team))
    return built


#: A run from this many pairs says, before its set-up's pair-sized phases, the memory it
#: will need and the bytes it will write (smaller runs take a blink and a few MiB).
SAY_ESTIMATE_PAIRS = 20_000
#: ... and so does any run that writes this much.
SAY_ESTIMATE_BYTES = 64 * 2**20


def _say_estimate(args, estimate) -> None:
    """One line on stderr: the run's modelled memory and output (unless ``--quiet``/``--json``)."""
    quiet = getattr(args, "quiet", False) or getattr(args, "json", False)
    quiet = quiet or launcher_rank() != "0"  # an MPI rank: rank 0 says it
    large = estimate.n_pairs >= SAY_ESTIMATE_PAIRS or estimate.written >= SAY_ESTIMATE_BYTES
    if large and not quiet:
        print(f"khop: {estimate.line()}", file=sys.stderr, flush=True)


def _output_folder(args, scenario, sub: str | None = None) -> Path:
    """:func:`_output_path`, checked before any work.

    Nothing is created here: the folder appears, complete, when the results do.
    """
    from khop.results.folder import check_output_folder

    out = _output_path(args, scenario, sub)
    check_output_folder(out)
    return out


def _output_path(args, scenario, sub: str | None = None) -> Path:
    """``--out`` or ``results/<scenario name>[/sub]``."""
    if args.out is not None:
        return Path(args.out)
    out = Path("results") / scenario.name
    return out / sub if sub else out


def _progress_for(args, label: str):
    """A progress bar on a terminal, unless ``--quiet`` or ``--json``."""
    from khop.cli.terminal import Progress

    return Progress(enabled=_shows_progress(args), label=label)


def _shows_progress(args) -> bool:
    # KHOP_PROGRESS=1: an MPI rank 0 whose stderr reaches the launcher's terminal
    # through mpiexec's pipes (khop.cli.mpi).
    return (
        not getattr(args, "quiet", False)
        and not getattr(args, "json", False)
        and (sys.stderr.isatty() or os.environ.get("KHOP_PROGRESS") == "1")
    )


def _cmd_run(args) -> int:
    from khop.cli.terminal import print_run_table
    from khop.engines.run import run_to_folder
    from khop.results.folder import complete_in

    if args.engine == "mpi" or args.ranks is not None:  # on several processes: khop.engines.mpi
        from khop.cli.mpi import run_command

        return run_command(args, _hooks(args))
    from khop.engines.run import engine_named

    scenario = _load(args.scenario)
    engine = engine_named(args.engine)
    system = _build(scenario, args)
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
    with complete_in(out):  # Ctrl-C from here on finds the run complete
        return _finish(args, result.summary(), print_run_table, written)


def _hooks(args):
    """The CLI's own steps, for the commands of other engines (MPI, deploy)."""
    from khop.cli.hooks import CliHooks
    from khop.cli.terminal import print_run_table

    return CliHooks(
        load=_load,
        build=lambda scenario: _build(scenario, args),
        build_share=lambda scenario, transport: _build_share(scenario, transport, args),
        output_folder=lambda scenario: _output_folder(args, scenario),
        output_path=lambda scenario: _output_path(args, scenario),
        progress=lambda label: _progress_for(args, label),
        finish=lambda summary, written: _finish(args, summary, print_run_table, written),
        shows_progress=_shows_progress(args),
    )


def _cmd_agents(args) -> int:
    """``khop agent``, ``plan``, ``merge`` and ``deploy`` (:mod:`khop.cli.deploy`)."""
    from khop.cli import deploy as command

    chosen = {
        "agent": command.agent_command,
        "plan": command.plan_command,
        "merge": command.merge_command,
        "deploy": command.deploy_command,
    }[args.command]
    return chosen(args, _hooks(args))


def _cmd_compare(args) -> int:
    from khop.cli.terminal import print_compare_tables
    from khop.studies.compare import compare

    scenario = _load(args.scenario)
    out = _output_folder(args, scenario, COMPARE_FOLDER)
    with _progress_for(args, f"{scenario.name} (3 runs)") as progress:
        comparison = compare(
            scenario, progress=progress, same_gains=args.same_gains, method=args.method
        )
    written = comparison.save(out)
    return _finish(args, comparison.to_dict(), print_compare_tables, written)


def _cmd_design(args) -> int:
    from khop.cli.terminal import print_design_table
    from khop.results.summaries import design_report

    if args.from_run:
        return _design_from_run(args)
    return _report_command(args, design_report, print_design_table)


def _design_from_run(args) -> int:
    """``khop design --from-run``: design, run, measure, raise the broken bounds; each round."""
    from khop.cli.lines import design_round_line
    from khop.cli.terminal import print_design_table
    from khop.results.trajectory import check_run
    from khop.studies.verified import verified_design

    if args.rounds < 1:
        raise KhopInputError(f"--rounds {args.rounds}: give at least 1")
    scenario = _load(args.scenario)
    system = _build(scenario, args)
    check_run(system)  # refused before the first run, as khop run would
    verified = verified_design(
        scenario,
        system=system,
        rounds=args.rounds,
        on_round=None if args.json else (lambda r: print(design_round_line(r), flush=True)),
    )
    if args.json:
        print(json.dumps(verified.to_dict(), indent=2))
        return 0
    print_design_table(verified.design)
    if verified.outcome == "met":
        print(f"every premise met after {len(verified.rounds)} round(s); in [observer]:")
        print(verified.observer_toml, end="")
    else:
        print(f"premises {verified.outcome}: {verified.reason}")
    return 0


def _cmd_analyze(args) -> int:
    from khop.cli.terminal import print_analyze_table
    from khop.results.summaries import analyze_report

    return _report_command(args, analyze_report, print_analyze_table)


def _report_command(args, make_report, print_table) -> int:
    """``khop design`` and ``khop analyze``: a report of the built system, as JSON or tables."""
    from khop.results.trajectory import check_run

    system = _build(_load(args.scenario), args)
    check_run(system)  # the run this report is for must be one khop can make
    report = make_report(system, agents=_listed_agents(args, system))
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print_table(report)
    return 0


def _listed_agents(args, system) -> list | None:
    """The per-agent rows to report: ``--agents``; else all, but none in a large network's table."""
    if args.agents is not None:
        return [name.strip() for name in args.agents.split(",") if name.strip()]
    if not args.json and system.structure.network.n > TABLE_AGENTS:
        return []
    return None


def _cmd_schema(args) -> int:
    """The scenario's JSON Schema; with ``--output``, that of an output file."""
    if args.output == "summary":
        from khop.results.contracts import summary_schema as schema
    elif args.output == "compare":
        from khop.studies.contracts import compare_schema as schema
    elif args.output == "design-from-run":
        from khop.studies.contracts import verified_schema as schema
    else:
        from khop.scenario.schema import json_schema as schema
    print(json.dumps(schema(), indent=2))
    return 0


def _cmd_plot(args) -> int:
    from khop.cli.plot import plot_command

    written = plot_command(args.results, args.out, agent=args.agent)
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
    """``khop study dt`` and the sweeps (:mod:`khop.cli.study`), with the CLI's own steps."""
    from khop.cli.study import study_command

    return study_command(args, _load, _output_folder, _progress_for, _finish)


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
    "plan": _cmd_agents,
    "merge": _cmd_agents,
    "deploy": _cmd_agents,
}


# ----------------------------------------------------------------- entry point
def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (2 for bad input)."""
    os.environ.setdefault("MPLBACKEND", "Agg")

    def show_warning(message, category, filename, lineno, file=None, line=None):
        prefix = "warning" if issubclass(category, KhopWarning) else category.__name__
        print(f"khop: {prefix}: {message}", file=sys.stderr)

    shown_before = warnings.showwarning
    warnings.showwarning = show_warning
    # SIGTERM unwinds like Ctrl-C, so that every partial file and folder is removed.
    restore_signals = raise_on_signals()
    try:
        # Parsed inside: a Ctrl-C this early is an interruption like any other.
        args = build_parser().parse_args(argv)
        return COMMANDS[args.command](args)
    except KhopInputError as exc:
        print(f"khop: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (KeyboardInterrupt, Terminated) as exc:
        # A run interrupted part-way keeps its samples so far, and says where (a note).
        notes = getattr(exc, "__notes__", None)
        from khop.results.files import NOT_WRITTEN

        kept = notes[-1] if notes else NOT_WRITTEN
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
        if isinstance(exc, ImportError) and interrupted_behind(exc):
            # An import that turned the user's Ctrl-C into its own error (numpy's C parts
            # do): still an interruption, and before anything was written.
            from khop.results.files import NOT_WRITTEN

            print(f"khop: interrupted; {NOT_WRITTEN}", file=sys.stderr)
            return 130
        print(
            f"khop: internal error: {type(exc).__name__}: {exc} (please report it; "
            "KHOP_DEBUG=1 shows the traceback)",
            file=sys.stderr,
        )
        return 1
    finally:
        warnings.showwarning = shown_before
        restore_signals()


def entry() -> None:
    """The ``khop`` command: :func:`main`, then exit with its status.

    Once :func:`main` has returned, its work is done and said: a Ctrl-C or
    SIGTERM that lands while the process exits changes nothing, so it is
    let pass instead of turning a finished run's status into a signal's.
    """
    status = main()
    # CPython marks a KeyboardInterrupt that leaves any exec() of a string (numpy's and
    # scipy's imports exec some) as unhandled, even when caught further out, and under
    # ``python -m`` then ends the process by SIGINT after this status (-2, not 130).
    # Each exec of a string clears that mark first: the status below is the one that stands.
    exec("None")
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
    sys.exit(status)


if __name__ == "__main__":  # pragma: no cover
    entry()
