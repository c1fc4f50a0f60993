"""PETSc/SLEPc/MPI start-up and the one block split over ranks (layer 0, imports nothing).

petsc4py/slepc4py must be initialised with the command line before the first
`from petsc4py import PETSc`, or -eps_*, -st_*, -tao_*, -mat_mumps_* options are silently ignored
(docs/solvers.md).  Call :func:`init` once, early, with the arguments meant for PETSc.

:func:`block_range` is the one contiguous split of n items over the ranks of a communicator:
particle rows of the assembled matrices, candidate pairs of the pair kernel, TAO's vectors.
"""
from __future__ import annotations

import sys

__all__ = ["init", "block_range", "mpi_comm", "world"]

_initialised = False


def init(argv=None):
    """Initialise slepc4py (and with it petsc4py) with `argv` (default sys.argv); return PETSc."""
    global _initialised
    if not _initialised:
        import slepc4py
        args = list(sys.argv if argv is None else argv)
        if not args or args[0].startswith("-"):
            args = ["ellipslepc"] + args
        slepc4py.init(args)
        _initialised = True
    from petsc4py import PETSc
    return PETSc


def block_range(n, size, rank):
    """Contiguous block [lo, hi) of n items owned by `rank` of `size` (the first n % size ranks
    get one more)."""
    q, r = divmod(int(n), int(size))
    lo = rank * q + min(rank, r)
    return lo, lo + q + (1 if rank < r else 0)


def mpi_comm():
    """MPI.COMM_WORLD when the job has more than one rank, else None."""
    try:
        from mpi4py import MPI
    except ImportError:  # pragma: no cover
        return None
    return MPI.COMM_WORLD if MPI.COMM_WORLD.Get_size() > 1 else None


def world():
    """(rank, size) of MPI.COMM_WORLD if MPI is running (never initialises MPI itself)."""
    mod = sys.modules.get("mpi4py.MPI")
    if mod is None:
        return 0, 1
    try:
        if not mod.Is_initialized() or mod.Is_finalized():
            return 0, 1
        return mod.COMM_WORLD.Get_rank(), mod.COMM_WORLD.Get_size()
    except Exception:  # pragma: no cover
        return 0, 1
