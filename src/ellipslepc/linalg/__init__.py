"""SLEPc/MUMPS on PETSc matrices (layer 4, beside :mod:`ellipslepc.relax`): lowest modes by
shift-and-invert, inertia counts, spectrum slicing, MUMPS memory analysis.  No physics: the
packing's operators are built in :mod:`ellipslepc.spectra.slepc`.
"""
from .slepc import (TARGET_REL, ModesResult, check_factor_memory, default_target,
                    drop_zero_dofs, expand, inertia_counts, lowest_modes, modes_in_interval,
                    mumps_analysis)

__all__ = ["TARGET_REL", "ModesResult", "check_factor_memory", "default_target",
           "drop_zero_dofs", "expand", "inertia_counts", "lowest_modes", "modes_in_interval",
           "mumps_analysis"]
