"""Mechanics of a configuration (layer 3): the harmonic potential (energy, forces, torques,
virial) and the matrices H, S and M = H - S (paper Eqs. 13-16), as scipy CSR or PETSc AIJ.
"""
from .assembly import assemble, assemble_packing, assemble_petsc, mass_metric, particle_rows
from .potential import ForceResult, System, pair_values, split_forces, system_from_packing

__all__ = ["assemble", "assemble_packing", "assemble_petsc", "mass_metric", "particle_rows",
           "ForceResult", "System", "pair_values", "split_forces", "system_from_packing"]
