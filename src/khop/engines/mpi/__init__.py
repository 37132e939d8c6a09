"""Running one scenario on several MPI processes: ``mpiexec -n R khop run S --engine mpi``.

Each rank owns a METIS part of the agents: their plants, their controllers
and the target blocks of the agents it owns (:mod:`khop.engines.mpi.partition`),
and builds only those (:mod:`khop.engines.mpi.build`),
so the observers need nothing from other ranks and the halo exchange
carries only what the controllers read from other ranks.  Rank 0 gathers
the recorded samples and produces the same :class:`~khop.results.result.SimulationResult`
as :func:`khop.simulate` (:mod:`khop.engines.mpi.engine`).  Failures on any rank are
agreed on by all (:mod:`khop.engines.mpi.transport`).  ``khop run S --ranks R``
launches the mpiexec (:mod:`khop.cli.mpi`).  See ``docs/mpi.md``.

Nothing here imports mpi4py until a run starts MPI.
"""

from khop.engines.mpi.build import simulate_ranks
from khop.engines.mpi.engine import simulate_mpi
from khop.engines.mpi.partition import LocalPart, check_ranks, local_part, partition_agents
from khop.engines.mpi.transport import MpiTransport, RankFailure, Transport, mpi_transport

__all__ = [
    "LocalPart",
    "MpiTransport",
    "RankFailure",
    "Transport",
    "check_ranks",
    "local_part",
    "mpi_transport",
    "partition_agents",
    "simulate_mpi",
    "simulate_ranks",
]
