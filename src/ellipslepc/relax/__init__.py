"""Minimisation and the jamming protocol (layer 4): FIRE and damped MD (:mod:`.fire`), Newton on
the exact Hessian (:mod:`.newton`), PETSc TAO (:mod:`.tao`), the driver that chains them
(:mod:`.driver`), the paper's compression protocol (:mod:`.protocol`, Sec. II B) and seed
sweeps over MPI ranks (:mod:`.sweep`).
"""
from .driver import MINIMIZERS, SKIN, floor, measured_residual, relax, to_packing
from .fire import MinResult, apply_displacement, fire_minimize, force_residual, md_minimize, residual
from .newton import newton_polish, newton_solve
from .protocol import V_TOL, JammingResult, find_onset, jam
from .sweep import group_name, parse_seeds, run_sweep
from .tao import TaoResult, tao_minimize

__all__ = ["MINIMIZERS", "SKIN", "floor", "measured_residual", "relax", "to_packing",
           "MinResult", "apply_displacement", "fire_minimize", "force_residual", "md_minimize",
           "residual", "newton_polish", "newton_solve", "V_TOL", "JammingResult", "find_onset",
           "jam", "group_name", "parse_seeds", "run_sweep", "TaoResult", "tao_minimize"]
