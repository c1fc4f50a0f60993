"""PETSc/SLEPc/MPI start-up.

petsc4py/slepc4py must be initialised with the command line before the first
`from petsc4py import PETSc`, or -eps_*, -st_*, -tao_*, -mat_mumps_* options are silently ignored
(SOLVERS.md).  Call :func:`init` once, early, with the arguments meant for PETSc.
"""
from __future__ import annotations

import sys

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

