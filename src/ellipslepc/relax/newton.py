"""Newton's method on the exact Hessian M, to the round-off floor of the residual.

Contract: :func:`newton_polish` moves a :class:`~ellipslepc.mechanics.potential.System` in place
(exp-map rotations, re-anchored every step) and returns (residual, iterations); each step solves
(M + mu I) du = F on this rank (:func:`newton_solve`: SuperLU below NEWTON_MUMPS_MIN_N unknowns,
MUMPS LDL^T above) with a backtracking line search that is safe at the round-off floor.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..mechanics.assembly import assemble
from ..parallel import init
from .fire import apply_displacement, residual

# Above this many unknowns the Newton step is solved by MUMPS (an LDL^T of the symmetric,
# possibly indefinite, M + mu I through PETSc) instead of SuperLU: at 2D N = 1e4 (n = 3e4)
# MUMPS took 0.43 s against 1.44 s for spsolve, and 10.7 s (0.94 GB) at n = 2.7e5, where
# SuperLU's fill makes spsolve impractical (docs/packing.md, "Large N").
NEWTON_MUMPS_MIN_N = 20_000

def newton_solve(A, b):
    """x with A x = b for the sparse symmetric Newton matrix A (serial, this rank only)."""
    n = A.shape[0]
    if n < NEWTON_MUMPS_MIN_N:
        return spla.spsolve(A.tocsc(), b)
    PETSc = init()
    A = A.tocsr()
    mat = PETSc.Mat().createAIJ(size=A.shape, comm=PETSc.COMM_SELF,
                                csr=(A.indptr.astype(PETSc.IntType),
                                     A.indices.astype(PETSc.IntType), A.data))
    ksp = PETSc.KSP().create(PETSc.COMM_SELF)
    pc = x = rhs = None
    try:
        ksp.setOperators(mat)
        ksp.setType("preonly")
        pc = ksp.getPC()
        pc.setType("cholesky")                  # MUMPS LDL^T (SYM = 2): indefinite is fine
        pc.setFactorSolverType("mumps")
        x, rhs = mat.createVecs()
        rhs.setArray(np.ascontiguousarray(b, dtype=float))
        try:
            ksp.solve(rhs, x)
        except PETSc.Error:
            return np.full(n, np.nan)
        if ksp.getConvergedReason() < 0:
            return np.full(n, np.nan)           # the caller falls back to steepest descent
        return x.getArray().copy()
    finally:
        # destroy every handle: a PC left to the garbage collector kept its MUMPS factor
        # (+46 MB per call at n = 3e4, 4.6 GB peak RSS for a 2D N = 1e4 relax)
        for obj in (pc, x, rhs, ksp, mat):
            if obj is not None:
                obj.destroy()

def newton_polish(system, ftol=0.0, maxit=60, shift_rel=1e-12, max_halvings=40, vstop=-1.0,
                  progress=None):
    """Newton with the exact Hessian M and a backtracking line search, re-anchored each step.

    Each iteration solves (M + mu I) du = F at the current configuration (so the 3D exp-map
    chart is exact there; mu = shift_rel * max|diag M| regularises the exact zero modes:
    translations, contact-free rattlers).  M is positive on the non-trivial subspace of a stable
    packing, so du is a descent direction; the step t du (t = 1, 1/2, ...) is accepted when the
    energy satisfies Armijo's condition while the predicted decrease is above the round-off of V,
    and when ||F|| falls below that (near onset, energy decreases approach round-off).  Near onset the quartic directions are soft and
    Newton converges only linearly along them: the line search keeps it safe.
    Stops at residual <= ftol, when no step is accepted (the round-off floor), when
    V/N <= vstop (vstop >= 0: the protocol's "unjammed"), or after maxit.
    progress: called as progress("newton", iteration, V/N, residual, (position, orientation))
    after each accepted iteration.
    Returns (residual max_i max(|F_i|, |T_i|/B_i), iterations).
    """
    res, fr = residual(system)
    it = 0
    for it in range(1, maxit + 1):
        F = fr.force.reshape(-1)
        gnorm = float(np.linalg.norm(F))
        if res <= ftol or gnorm == 0.0 or (vstop >= 0 and fr.energy / system.N <= vstop):
            break
        M = assemble(system, which=("M",))["M"]
        scale = max(float(np.abs(M.diagonal()).max()), 1e-300)
        du = newton_solve(M + shift_rel * scale * sp.identity(M.shape[0], format="csr"), F)
        if not np.all(np.isfinite(du)) or float(F @ du) <= 0.0:
            du = F / scale
        V0 = fr.energy
        # round-off of V: each overlap 1 - s carries an absolute error ~ eps_mach
        ov = 1.0 - fr.s[fr.s < 1.0]
        noise = 1e2 * np.finfo(float).eps * system.eps * (float(ov.sum()) + 1e-300)
        pos0, mu0 = system.position.copy(), system.orientation.copy()
        accepted = False
        # Newton direction, then steepest descent (soft quartic directions at onset); Armijo on
        # the energy while the predicted decrease is above its round-off, else ||F|| decides
        for direction in (du, F / scale):
            slope = float(F @ direction)
            t = 1.0
            for _ in range(max_halvings):
                apply_displacement(system, t * direction)
                r1, f1 = residual(system)
                g1 = float(np.linalg.norm(f1.force))
                if t * slope > noise:
                    ok = f1.energy <= V0 - 1e-4 * t * slope
                else:
                    ok = g1 < gnorm
                if ok:
                    res, fr, accepted = r1, f1, True
                    break
                system.set_configuration(pos0, mu0)
                t *= 0.5
            if accepted:
                break
        if not accepted:
            break
        if progress is not None:
            progress("newton", it, fr.energy / system.N, res,
                     (system.position, system.orientation))
    res, fr = residual(system)
    return res, it
