"""Running one scenario on several MPI processes: ``mpiexec -n R khop run S --engine mpi``.

Each rank owns a METIS part of the agents: their plants, their controllers
and the target blocks of the agents it owns (:mod:`khop.mpi.partition`),
so the observers need nothing from other ranks and the halo exchange
carries only what the controllers read from other ranks.  Rank 0 gathers
the recorded samples and produces the same :class:`~khop.results.SimulationResult`
as :func:`khop.simulate` (:mod:`khop.mpi.engine`).  Failures on any rank are
agreed on by all (:mod:`khop.mpi.transport`).  ``khop run S --ranks R``
launches the mpiexec (:mod:`khop.mpi.command`).  See ``docs/mpi.md``.

Nothing here imports mpi4py until a run starts MPI.
"""

from khop.mpi.command import CliHooks, launch, mpiexec_path, require_extras, run_command
from khop.mpi.engine import simulate_mpi
from khop.mpi.partition import LocalPart, check_ranks, local_part, partition_agents
from khop.mpi.transport import MpiTransport, RankFailure, Transport, mpi_transport

__all__ = [
    "CliHooks",
    "LocalPart",
    "MpiTransport",
    "RankFailure",
    "Transport",
    "check_ranks",
    "launch",
    "local_part",
    "mpi_transport",
    "mpiexec_path",
    "partition_agents",
    "require_extras",
    "run_command",
    "simulate_mpi",
]
