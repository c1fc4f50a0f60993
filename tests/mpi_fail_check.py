"""Under mpirun -n 2: one rank fails in the middle of `ellipslepc modes` (the other waits for it
in a collective call).  The job must end promptly with a clear message, not hang.

    mpirun -n 2 python tests/mpi_fail_check.py PACKINGS.h5 OUT.h5 [rank-that-fails]
"""
import sys

from mpi4py import MPI

from ellipslepc import spectra
from ellipslepc.cli import main

bad_rank = int(sys.argv[3]) if len(sys.argv) > 3 else 1
real = spectra.analyse


def analyse(*a, **kw):
    if MPI.COMM_WORLD.Get_rank() == bad_rank:
        raise RuntimeError(f"injected failure on rank {bad_rank}")
    return real(*a, **kw)


spectra.analyse = analyse
raise SystemExit(main(["modes", sys.argv[1], "--out", sys.argv[2], "--quiet"]))
