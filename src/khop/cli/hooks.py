"""The CLI's own steps, handed to the commands of other engines (``--ranks``, ``khop deploy``)."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["CliHooks"]


@dataclass(frozen=True, slots=True)
class CliHooks:
    """The CLI's own steps, so that another engine's command (``--ranks``, ``khop deploy``)
    loads, checks and prints as ``khop run`` does.

    Attributes
    ----------
    load : callable
        ``load(path_or_name) -> Scenario``.
    build : callable
        ``build(scenario) -> System`` (the engine checks its step and memory).
    build_share : callable
        ``build_share(scenario, transport) -> RankBuild``: an MPI rank's share
        (:func:`khop.engines.mpi.build.build_rank`), every rank at once.
    output_folder : callable
        ``output_folder(scenario) -> Path``, checked (rank 0 only).
    output_path : callable
        ``output_path(scenario) -> Path``: the same folder, unchecked (the MPI launcher's).
    progress : callable
        ``progress(label)``: a context manager giving ``progress(done, total)`` or None.
    finish : callable
        ``finish(summary, written) -> int``: print the table or JSON (rank 0 only).
    shows_progress : bool
        Whether this command shows progress (a terminal, neither ``--quiet`` nor ``--json``).
    """

    load: Callable
    build: Callable
    output_folder: Callable
    output_path: Callable
    progress: Callable
    finish: Callable
    shows_progress: bool = False
    build_share: Callable | None = None


def launcher_rank() -> str:
    """This process's MPI rank as its launcher set it (MPICH ``PMI_RANK``, Open MPI
    ``OMPI_COMM_WORLD_RANK``), before MPI starts; ``"0"`` outside ``mpiexec``."""
    return os.environ.get("PMI_RANK", os.environ.get("OMPI_COMM_WORLD_RANK", "0"))
