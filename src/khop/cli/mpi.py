"""``khop run --engine mpi`` (one MPI rank) and ``khop run --ranks R`` (the launcher).

``khop run S --ranks R`` starts ``mpiexec -n R <python> -m khop run S --engine
mpi ...`` with the ``mpiexec`` installed beside the running Python (the
mpich wheel puts it there) and returns its exit status.  Under
``mpiexec``, every rank loads the scenario and builds its own share of it
(:mod:`khop.engines.mpi.build`), and rank 0 alone checks the output
folder, prints and writes; every failure is agreed on
(:mod:`khop.engines.mpi.transport`), so rank 0 prints one line and the other ranks
stay silent.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

from khop.cli.hooks import CliHooks, launcher_rank
from khop.engines.mpi.transport import EXTRA_HINT, RankFailure, agree, mpi_transport
from khop.errors import KhopInputError, KhopWarning, interruption
from khop.results.files import AFTER_SWAP, NOT_WRITTEN

__all__ = ["launch", "mpiexec_path", "require_extras", "run_command"]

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


def launch(args, hooks: CliHooks) -> int:
    """``khop run --ranks R``: run the same command on R MPI ranks; their exit status.

    The ranks run in a session of their own, so that a terminal's Ctrl-C
    reaches this launcher alone, which then decides (:class:`_Launched`):
    before rank 0 steps, the ranks are ended at once (nothing was kept);
    from then on rank 0 is handed the signal and stops every rank at one
    step, as one process would.
    """
    ranks = args.ranks
    if ranks < 1:
        raise KhopInputError(f"--ranks {ranks}: give at least 1 rank")
    require_extras()
    scenario = hooks.load(args.scenario)
    declared = scenario.network.n  # before any generator's component is taken
    if ranks > declared:
        raise KhopInputError(
            f"--ranks {ranks} for {declared} agents: every rank needs an agent; "
            f"use at most --ranks {declared}"
        )
    command = [str(mpiexec_path()), "-n", str(ranks), sys.executable, "-m", "khop", "run"]
    command += [*_forwarded(args), "--engine", "mpi"]
    env = dict(os.environ)
    for threads in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        # A rank a core: BLAS threads of several ranks would fight over the same cores
        # (and a rank waiting in a collective spins on its own), and the blocks are small.
        env.setdefault(threads, "1")
    here = str(Path(__file__).resolve().parents[2])  # where this khop is imported from
    env["PYTHONPATH"] = os.pathsep.join(p for p in (here, env.get("PYTHONPATH")) if p)
    if hooks.shows_progress:  # rank 0's stderr reaches this terminal through mpiexec's pipes
        env.update({PROGRESS_ENV: "1", "TTY_COMPATIBLE": "1", "TTY_INTERACTIVE": "1"})
    out = hooks.output_path(scenario)  # where rank 0 stages: what to clean if it is ended
    with tempfile.TemporaryDirectory(prefix="khop-mpi-") as control:
        env[CONTROL_ENV] = control
        leftovers = _staging(out)
        proc = subprocess.Popen(command, env=env, start_new_session=True)
        launched = _Launched(proc, Path(control), out, leftovers)
        try:
            return launched.wait()
        except BaseException:  # a signal before wait() took them over: leave no rank behind
            launched._end()
            raise


#: The folder where rank 0 tells the launcher its pid once it steps (``stepping``).
CONTROL_ENV = "KHOP_MPI_CONTROL"
#: Set by the launcher when rank 0 should show progress though its stderr is a pipe.
PROGRESS_ENV = "KHOP_PROGRESS"
#: Seconds the launcher waits, after handing rank 0 a signal, before ending a stuck run.
_STUCK_S = 30.0


def _staging(out: Path) -> set[Path]:
    """The staging folders of ``out`` that exist now (``.name.*.part``, ``.name.*.old``)."""
    parent = out.absolute().parent
    if not parent.is_dir():
        return set()
    return {p for p in parent.glob(f".{out.name}.*") if p.name.endswith((".part", ".old"))}


class _Launched:
    """The ranks under way, and what a SIGINT or SIGTERM to the launcher does to them."""

    def __init__(self, proc: subprocess.Popen, control: Path, out: Path, before: set[Path]):
        self.proc, self.control, self.out, self.before = proc, control, out, before
        self.signum: int | None = None
        self.asked_at = 0.0
        self.ended = False  # the launcher ended the ranks itself

    def _rank0(self) -> int | None:
        try:
            return int((self.control / "stepping").read_text())
        except (OSError, ValueError):
            return None

    def _end(self) -> None:
        """End every rank and mpiexec at once: silently, so that no MPI banner is printed."""
        self.ended = True
        pids = [self.proc.pid]
        for path in self.control.glob("rank-*.pid"):
            with contextlib.suppress(OSError, ValueError):
                pids.append(int(path.read_text()))
        with contextlib.suppress(OSError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        for pid in pids:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)

    def _on_signal(self, signum, frame) -> None:
        if self.signum is not None:  # asked twice: stop now
            self._end()
            return
        self.signum, self.asked_at = signum, time.monotonic()
        if (self.control / "complete").exists():  # nothing left to stop
            return
        rank0 = self._rank0()
        if rank0 is None:  # still setting up: nothing to keep
            self._end()
            return
        try:
            os.kill(rank0, signum)  # rank 0 stops every rank at one step
        except OSError:
            self._end()

    def wait(self) -> int:
        handled = (signal.SIGINT, signal.SIGTERM)
        main = threading.current_thread() is threading.main_thread()
        previous = {s: signal.signal(s, self._on_signal) for s in handled} if main else {}
        try:
            while True:
                try:
                    code = self.proc.wait(timeout=0.1)
                    break
                except subprocess.TimeoutExpired:
                    stuck = time.monotonic() - self.asked_at > _STUCK_S
                    if self.signum is not None and not self.ended and stuck:
                        self._end()
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        if not self.ended:
            if self.signum is not None and (self.control / "complete").exists():
                print(f"khop: interrupted; {AFTER_SWAP} {self.out}", file=sys.stderr)
                return 128 + self.signum  # the shell's status for a signal: 130, 143
            return code
        for leftover in _staging(self.out) - self.before:  # rank 0 was stopped mid-write
            shutil.rmtree(leftover, ignore_errors=True)
        if self._rank0() is None:
            print(f"khop: interrupted; {NOT_WRITTEN}", file=sys.stderr)
        return 128 + self.signum


def run_command(args, hooks: CliHooks) -> int:
    """``khop run``'s MPI paths: the launcher (``--ranks``) or one rank (``--engine mpi``).

    Returns the exit status on every rank; on rank 0 a failure is raised (as
    a :class:`~khop.errors.KhopInputError`, ``MemoryError`` or
    ``RuntimeError``) for the CLI to print, once.
    """
    if args.engine != "mpi":
        return launch(args, hooks)
    rank_env = launcher_rank()
    control = os.environ.get(CONTROL_ENV)
    if control:  # so that the launcher can end a rank that is still setting up
        with contextlib.suppress(OSError):
            Path(control, f"rank-{rank_env}.pid").write_text(str(os.getpid()))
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
        if failure.kind == "interrupted":  # rank 0 says it, with the same status
            return 128 + int(failure.message)
        return 2 if failure.kind in ("input", "memory") else 1


def _run_rank(args, hooks: CliHooks, transport) -> int:
    from khop.engines.mpi.build import prepare_built
    from khop.engines.mpi.engine import MpiRankEngine, abandon, run_rank
    from khop.engines.run import run_to_folder
    from khop.results.folder import complete_in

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
        return scenario, hooks.output_folder(scenario) if root else None

    scenario, out = agree(transport, prepare)
    built = hooks.build_share(scenario, transport)  # each rank its own blocks (agreed inside)
    setup = prepare_built(built, transport)
    if not root:
        run_rank(built, transport, setup)
        return 0
    system = built.system
    _warn_small(system.structure.n_pairs, transport.size)  # once the run is known to go ahead
    from khop.engines.mpi.loop import StopRequest

    engine = MpiRankEngine(transport, setup, StopRequest())
    del setup, built  # the engine holds the steps' share, and lets it go after the run
    _hand_signals_to(engine.stop)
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
        if not engine.started:  # the other ranks wait in the first step: they must hear of it
            abandon(transport, engine.setup, exc)
        raise
    _ignore_signals()  # the folder is in place: nothing left to stop (the launcher says so)
    with complete_in(out):
        return hooks.finish(result.summary(), written)


#: Below about this many pairs, ranks do not pay: a step is too short for what a rank
#: saves to outweigh its halo exchange and the ranks' start (``benchmarks/mpi_step.py``;
#: docs/performance.md, "Where ranks pay").
RANKS_MIN_PAIRS = 100_000


def _warn_small(n_pairs: int, ranks: int) -> None:
    """A :class:`~khop.errors.KhopWarning` where ``ranks > 1`` for too few pairs to pay."""
    if ranks > 1 and n_pairs < RANKS_MIN_PAIRS:
        warnings.warn(
            f"{ranks} MPI ranks for {n_pairs} pairs: below about {RANKS_MIN_PAIRS:,} pairs "
            "ranks do not pay (a step is too short to outweigh their exchanges and start); "
            "one process is likely faster (leave --ranks out)",
            KhopWarning,
            stacklevel=2,
        )


def _hand_signals_to(stop) -> None:
    """Rank 0 under the launcher: from now on, take its SIGINT and SIGTERM.

    While the step loop runs a signal asks every rank to stop at the next
    step (:class:`~khop.engines.mpi.loop.StopRequest`); before and after
    it (rank 0 alone is working: opening or writing the folder) it unwinds
    rank 0 as it would one process.  Then tell the launcher where to send them.
    """

    def on_signal(signum, frame):
        if stop.armed and stop.signum is None:
            stop.signum = signum
            return
        raise interruption(signum)

    _take_signals(on_signal, "stepping", str(os.getpid()))


def _ignore_signals() -> None:
    """Rank 0 under the launcher, once its folder is in place: let SIGINT and SIGTERM pass."""
    _take_signals(signal.SIG_IGN, "complete", "")


def _take_signals(handler, marker: str, text: str) -> None:
    """Under the launcher, in the main thread: ``handler`` for SIGINT and SIGTERM, then
    the marker that tells the launcher so, written whole or not at all."""
    control = os.environ.get(CONTROL_ENV)
    if not control or threading.current_thread() is not threading.main_thread():
        return
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, handler)
    path = Path(control, marker)
    path.with_suffix(".tmp").write_text(text)
    os.replace(path.with_suffix(".tmp"), path)
