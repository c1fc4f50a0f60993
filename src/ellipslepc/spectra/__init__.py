"""Spectra of packings: modes of M = H - S, H and S, zero modes of H, D(omega) (layer 5).

* :mod:`.common` -- the modes-file record, counting, D(omega) and omega_1..3, shared by both paths;
* :mod:`.dense` -- LAPACK on the whole matrix (small packings: every eigenvalue);
* :mod:`.slepc` -- SLEPc/MUMPS on the packing's PETSc matrices (any size, any number of ranks);
* :mod:`.nullspace` -- the zero modes of H from the Gram matrix B B^T of the contact Jacobian
  (both paths);
* :mod:`.modes` -- :func:`analyse` (chooses the path), :func:`write_modes`, :func:`read_modes`.

``from ellipslepc import spectra; spectra.analyse(packing)`` is the entry point.
"""
from .common import (D_PLATEAU_HALF, DENSE_ALWAYS, DENSE_MAX, FORMAT, FORMAT_VERSION,
                     NEGATIVE_REL, SOLVERS, ModesResult, available_memory,
                     characteristic_frequencies, check_dense_memory, choose_solver, counting,
                     dense_memory, dos_edges, dos_from_counts, mode_projections, omega_unit,
                     translation_vectors, zero_count, zero_rows)
from .dense import h_zero_modes_eigvalsh, quartic_count
from .modes import analyse, read_modes, write_modes
from .nullspace import NullCount, h_zero_modes, null_count
from .slepc import Operator, operator_from_packing

__all__ = ["D_PLATEAU_HALF", "DENSE_ALWAYS", "DENSE_MAX", "FORMAT", "FORMAT_VERSION",
           "NEGATIVE_REL", "SOLVERS", "ModesResult", "available_memory",
           "characteristic_frequencies", "check_dense_memory", "choose_solver", "counting",
           "dense_memory", "dos_edges", "dos_from_counts", "mode_projections", "omega_unit",
           "translation_vectors", "zero_count", "zero_rows", "h_zero_modes_eigvalsh", "quartic_count", "analyse",
           "read_modes", "write_modes", "NullCount", "h_zero_modes", "null_count", "Operator",
           "operator_from_packing"]
