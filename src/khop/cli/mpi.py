"""``khop run --engine mpi`` (one MPI rank) and ``khop run --ranks R`` (the launcher).

``khop run S --ranks R`` starts ``mpiexec -n R <python> -m khop run S --engine
mpi ...`` with the ``mpiexec`` installed beside the running Python (the
mpich wheel puts it there) and returns its exit status.  Under
``mpiexec``, every rank loads and builds the scenario, and rank 0 alone
checks the output folder, prints and writes; every failure is agreed on
(:mod:`khop.engines.mpi.transport`), so rank 0 prints one line and the other ranks
stay silent.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

from khop.cli.hooks import CliHooks
from khop.engines.mpi.transport import EXTRA_HINT, RankFailure, agree, mpi_transport
from khop.errors import KhopInputError

__all__ = ["CliHooks", "launch", "mpiexec_path", "require_extras", "run_command"]

#: ``khop run`` options that are the engine's, not forwarded to the ranks as they are.
_ENGINE_OPTIONS = ("command", "scenario", "engine", "ranks")


def require_extras() -> None:
    """Refuse, naming the fix, when mpi4py or pymetis is missing (without starting MPI)."""
    for module in ("mpi4py", "pymetis"):
        if importlib.util.find_spec(module) is None:
            raise KhopInputError(
                f"the MPI engine needs {module}, which is not installed; {EXTRA_HINT}"
            )


def mpiexec_path() -> Path:
    """The ``mpiexec`` beside this Python (the mpich wheel installs it there), else on PATH."""
    here = Path(sys.executable).parent / "mpiexec"
    if here.exists():
        return here
    import shutil

    found = shutil.which("mpiexec")
    if found is None:
        raise KhopInputError(
            f"--ranks needs mpiexec, found neither beside {sys.executable} nor on PATH; "
            f"{EXTRA_HINT} (the mpich wheel installs it)"
        )
    return Path(found)


def _forwarded(args) -> list[str]:
    """The run's other options, as the ranks' command line."""
    out = [] if args.scenario is None else [str(args.scenario)]
    for name, value in vars(args).items():
        if name in _ENGINE_OPTIONS or value is None or value is False:
            continue
        flag = "--" + name.replace("_", "-")
        if value is True:
            out.append(flag)
        elif isinstance(value, (list, tuple)):
            out += [flag, *map(str, value)]
        else:
            out += [flag, str(value)]
    return out


def launch(args, load: Callable) -> int:
    """``khop run --ranks R``: run the same command on R MPI ranks; their exit status."""
    ranks = args.ranks
    if ranks < 1:
        raise KhopInputError(f"--ranks {ranks}: give at least 1 rank")
    require_extras()
    declared = load(args.scenario).network.n  # before any generator's component is taken
    if ranks > declared:
        raise KhopInputError(
            f"--ranks {ranks} for {declared} agents: every rank needs an agent; "
            f"use at most --ranks {declared}"
        )
    command = [str(mpiexec_path()), "-n", str(ranks), sys.executable, "-m", "khop", "run"]
    command += [*_forwarded(args), "--engine", "mpi"]
    env = dict(os.environ)
    here = str(Path(__file__).resolve().parents[2])  # where this khop is imported from
    env["PYTHONPATH"] = os.pathsep.join(p for p in (here, env.get("PYTHONPATH")) if p)
    return subprocess.run(command, env=env, check=False).returncode


def run_command(args, hooks: CliHooks) -> int:
    """``khop run``'s MPI paths: the launcher (``--ranks``) or one rank (``--engine mpi``).

    Returns the exit status on every rank; on rank 0 a failure is raised (as
    a :class:`~khop.errors.KhopInputError`, ``MemoryError`` or
    ``RuntimeError``) for the CLI to print, once.
    """
    if args.engine != "mpi":
        return launch(args, hooks.load)
    rank_env = os.environ.get("PMI_RANK", os.environ.get("OMPI_COMM_WORLD_RANK", "0"))
    try:
        require_extras()
    except KhopInputError:
        if rank_env == "0":
            raise
        return 2  # rank 0 says it
    transport = mpi_transport()
    try:
        with warnings.catch_warnings():
            if transport.rank != 0:  # rank 0 shows the build's warnings, once
                warnings.simplefilter("ignore")
            return _run_rank(args, hooks, transport)
    except RankFailure as failure:
        if transport.rank == 0:
            raise failure.as_error() from None
        return 2 if failure.kind in ("input", "memory") else 1


def _run_rank(args, hooks: CliHooks, transport) -> int:
    from khop.engines.mpi.engine import abandon, prepare_rank, run_rank
    from khop.engines.run import run_to_folder

    if args.ranks is not None and args.ranks != transport.size:
        raise RankFailure(
            "input",
            f"--ranks {args.ranks} under mpiexec with {transport.size} processes; give the "
            "same number (or leave --ranks out under mpiexec)",
            0,
        )
    root = transport.rank == 0

    def prepare():
        scenario = hooks.load(args.scenario)
        system = hooks.build(scenario)
        return system, hooks.output_folder(scenario) if root else None

    system, out = agree(transport, prepare)
    setup = prepare_rank(system, transport)
    if not root:
        run_rank(system, transport, setup)
        return 0
    started = []

    def engine(system, recorder, progress):
        started.append(True)
        return run_rank(system, transport, setup, recorder=recorder, progress=progress)

    try:
        with hooks.progress(system.scenario.name) as progress:  # streamed, as khop run does
            result, written = run_to_folder(
                system,
                out,
                progress=progress,
                engine=engine,
                figures=not args.no_figures,
                animation=args.animate,
            )
    except RankFailure:
        raise
    except BaseException as exc:
        if not started:  # the other ranks wait in the first step: they must hear of it
            abandon(transport, setup, exc)
        raise
    return hooks.finish(result.summary(), written)
