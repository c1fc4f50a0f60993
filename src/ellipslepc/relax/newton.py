"""Newton's method on the exact Hessian M, to the round-off floor of the residual.

Contract: :func:`newton_polish` moves a :class:`~ellipslepc.mechanics.potential.System` in place
(exp-map rotations, re-anchored every step) and returns a :class:`NewtonResult` (unpacks as
(residual, iterations); ``.status`` says why it stopped); each step solves
(M + mu I) du = F (:func:`newton_solve`: SuperLU below NEWTON_MUMPS_MIN_N unknowns, MUMPS LDL^T
above) with a backtracking line search that is safe at the round-off floor.

Under MPI (``comm`` of several ranks, called collectively, every rank holding the same
configuration) from NEWTON_MUMPS_MIN_N unknowns on, the work is split: the pair kernel of every
force evaluation (:func:`~ellipslepc.mechanics.potential.split_forces`), the rows of M (each rank
its particles', :func:`~ellipslepc.mechanics.assembly.particle_rows`) and MUMPS's factorisation
of the distributed matrix; every rank then receives the whole step du, so the configuration
stays replicated and identical on every rank.  Below that size every rank runs the serial polish.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..mechanics.assembly import assemble, particle_rows
from ..mechanics.potential import split_forces
from ..parallel import init
from .fire import apply_displacement, force_residual, residual

# From this many unknowns on the Newton step is solved by MUMPS (an LDL^T of the symmetric,
# possibly indefinite, M + mu I through PETSc) instead of SuperLU (spsolve, COLAMD): measured on
# relaxed 2D packings at alpha = 1.5 (docs/benchmarks.md, "Newton's linear solve"), SuperLU /
# MUMPS per solve 0.7 / 1.2 ms at n = 192, 6.5 / 2.6 ms at n = 768, 48 / 10 ms at n = 3072,
# 130 / 21 ms at n = 6144, 500 / 67 ms at n = 12,288; 10.7 s (0.94 GB) by MUMPS at n = 2.7e5,
# where SuperLU's fill makes spsolve impractical (docs/packing.md, "Large N").
NEWTON_MUMPS_MIN_N = 500


class NewtonResult(tuple):
    """(residual, iterations) of :func:`newton_polish`, with ``status``: "ftol" (residual <=
    ftol or zero force), "vstop" (V/N <= vstop), "above" (the minimum is certainly above
    vabove), "floor" (no step accepted: the round-off floor), "stalled" (see newton_polish),
    "saddle" (newton_polish saddle_stop), "maxit"."""

    def __new__(cls, residual, iterations, status):
        t = super().__new__(cls, (residual, iterations))
        t.status = status
        return t

    residual = property(lambda self: self[0])
    iterations = property(lambda self: self[1])

def _distributed(comm):
    return comm is not None and comm.Get_size() > 1


def newton_solve(A, b, comm=None):
    """x with A x = b for the sparse symmetric Newton matrix A.

    Without `comm` (or with one rank) A is the whole matrix, solved on this rank alone: SuperLU
    below NEWTON_MUMPS_MIN_N unknowns, MUMPS above.  With an mpi4py `comm` of several ranks
    (collective) A holds this rank's contiguous block of rows (global column indices), b the same
    rows of the right-hand side; MUMPS factorises the distributed matrix and every rank returns
    the whole x.  NaNs where the factorisation or the solve fails (the caller then falls back to
    steepest descent).
    """
    return _solve(A, b, comm)[0]


def _solve(A, b, comm=None, factor=None):
    """(newton_solve's x, the number of negative eigenvalues of A or -1 where unknown): MUMPS's
    LDL^T counts its negative pivots (INFOG(12), Sylvester's law of inertia); SuperLU does not.
    factor: a Factorisation to solve with (kept by the caller between calls), else a new one."""
    if not _distributed(comm) and A.shape[1] < NEWTON_MUMPS_MIN_N:
        return spla.spsolve(A.tocsc(), b), -1
    if factor is not None:
        return factor.solve(A, b)
    factor = Factorisation(comm)
    try:
        return factor.solve(A, b)
    finally:
        factor.destroy()


class Factorisation:
    """MUMPS LDL^T (SYM = 2: symmetric indefinite is fine) of a matrix given by this rank's
    contiguous block of rows, kept between calls: a matrix with the same sparsity pattern on
    every rank reuses MUMPS's analysis (ordering, symbolic factorisation) and is only
    refactorised (about 35 % cheaper at n = 76,800, docs/benchmarks.md); another pattern starts
    afresh.  Call destroy() when done (collective under MPI)."""

    def __init__(self, comm=None, ordering=None):
        self.comm = comm if _distributed(comm) else None
        # MUMPS's ICNTL(7) by default (through the options database: MatMumpsSetIcntl before the
        # analysis does not reach ICNTL(7) in PETSc 3.18); -newton_mat_mumps_icntl_7 overrides
        self.ordering = ordering
        self.mat = self.ksp = self.x = self.rhs = None
        self.pattern = None

    def _same_pattern(self, A):
        same = (self.pattern is not None and np.array_equal(A.indptr, self.pattern[0])
                and np.array_equal(A.indices, self.pattern[1]))
        if self.comm is not None:
            from mpi4py import MPI
            same = self.comm.allreduce(bool(same), op=MPI.LAND)
        return same

    def solve(self, A, b):
        PETSc = init()
        A = A.tocsr()
        A.sort_indices()
        n, nloc = A.shape[1], A.shape[0]
        csr = (A.indptr.astype(PETSc.IntType), A.indices.astype(PETSc.IntType), A.data)
        neg, failed = -1, False
        try:
            if self._same_pattern(A):
                self.mat.setValuesCSR(*csr)
                self.mat.assemble()
                self.ksp.setOperators(self.mat)     # numeric refactorisation only
            else:
                self.destroy()
                self.pattern = (A.indptr.copy(), A.indices.copy())
                self.mat = PETSc.Mat().createAIJ(
                    size=((nloc, n), (nloc, n)), csr=csr,
                    comm=PETSc.Comm(self.comm) if self.comm is not None else PETSc.COMM_SELF)
                self.mat.assemble()
                self.ksp = PETSc.KSP().create(self.mat.getComm())
                if self.ordering is not None:
                    self.ksp.setOptionsPrefix(OPTIONS_PREFIX)
                    opts = PETSc.Options()
                    if not opts.hasName(f"{OPTIONS_PREFIX}mat_mumps_icntl_7"):
                        opts.setValue(f"{OPTIONS_PREFIX}mat_mumps_icntl_7", int(self.ordering))
                self.ksp.setOperators(self.mat)
                self.ksp.setType("preonly")
                pc = self.ksp.getPC()
                pc.setType("cholesky")
                pc.setFactorSolverType("mumps")
                if self.comm is not None:
                    # no ScaLAPACK root node: with it INFOG(12) misses the root's negative pivots
                    pc.setFactorSetUpSolverType()
                    pc.getFactorMatrix().setMumpsIcntl(13, 1)
                self.x, self.rhs = self.mat.createVecs()
            self.rhs.setArray(np.ascontiguousarray(b, dtype=float))
            self.ksp.solve(self.rhs, self.x)
            failed = self.ksp.getConvergedReason() < 0
            neg = int(self.ksp.getPC().getFactorMatrix().getMumpsInfog(12))
        except PETSc.Error:
            failed = True
        if self.comm is not None:
            from mpi4py import MPI
            failed = self.comm.allreduce(failed, op=MPI.LOR)
        if failed:
            self.destroy()                      # the next call starts afresh
            return np.full(n, np.nan), -1
        local = self.x.getArray().copy()
        if self.comm is None:
            return local, neg
        out = np.empty(n)
        self.comm.Allgatherv(local, [out, self.comm.allgather(nloc)])
        return out, neg

    def solve_again(self, b):
        """x with A x = b for the A of the last successful solve (its factorisation reused;
        serial only); NaNs if there is none or the solve fails."""
        PETSc = init()
        n = self.rhs.getSize() if self.rhs is not None else len(b)
        if self.ksp is None or self.comm is not None:
            return np.full(n, np.nan)
        try:
            self.rhs.setArray(np.ascontiguousarray(b, dtype=float))
            self.ksp.solve(self.rhs, self.x)
            if self.ksp.getConvergedReason() < 0:
                return np.full(n, np.nan)
        except PETSc.Error:
            return np.full(n, np.nan)
        return self.x.getArray().copy()

    def destroy(self):
        # destroy every handle: a PC left to the garbage collector kept its MUMPS factor
        # (+46 MB per call at n = 3e4, 4.6 GB peak RSS for a 2D N = 1e4 relax)
        for obj in (self.x, self.rhs, self.ksp, self.mat):
            if obj is not None:
                obj.destroy()
        self.mat = self.ksp = self.x = self.rhs = None
        self.pattern = None


def _newton_matrix(system, fr, comm):
    """(M, F, max|diag M|, first row) for newton_polish: the whole M and F, or under a
    distributed `comm` this rank's particle rows of M (from the contacts of `fr`) and of F."""
    F = fr.force.reshape(-1)
    if not _distributed(comm):
        M = assemble(system, which=("M",))["M"]
        return M, F, max(float(np.abs(M.diagonal()).max()), 1e-300), 0
    from mpi4py import MPI
    df = system.d_f
    lo, hi = particle_rows(system.N, comm.Get_size(), comm.Get_rank())
    c = fr.s < 1.0
    M = assemble(system, which=("M",), rows=(lo, hi), contacts=(fr.pairs[c], fr.lam[c]))["M"]
    diag = M[:, lo * df:hi * df].diagonal()
    scale = max(comm.allreduce(float(np.abs(diag).max(initial=0.0)), op=MPI.MAX), 1e-300)
    return M, F[lo * df:hi * df], scale, lo * df


def _shifted(M, row0, mu):
    """M + mu I for the rows of M that start at global row row0."""
    return M + mu * sp.eye(M.shape[0], M.shape[1], k=row0, format="csr")


#: convexify (newton_polish): the first extra shift, relative to max|diag M|, tried when M
#: has negative eigenvalues, its growth per refactorisation and its largest value
CONVEX_SHIFT0, CONVEX_GROWTH, CONVEX_SHIFT_MAX = 1e-9, 10.0, 1e2
#: MUMPS's ordering (ICNTL(7)) of the polish's kept factorisation: AMF, never slower than the
#: default (PORD here) on relaxed 2D packings (one rank, docs/benchmarks.md): 0.043 s against
#: 0.063 s at n = 12,288, 0.131 against 0.161 at 27,648 (where AMD took 0.117), 0.428 against
#: 0.544 at 76,800 (the fastest there)
CONVEX_ORDERING = 2
#: options prefix of that factorisation: -newton_mat_mumps_icntl_* reach it
OPTIONS_PREFIX = "newton_"


#: the stall rule of newton_polish (off unless the caller gives stall_above): stop when the
#: best residual of the last STALL_WINDOW accepted iterations is not STALL_FACTOR below the best
#: one before them, while the residual is above stall_above.  It was written for 60 iterations
#: at a residual of 8e-8 on a perturbed 2D N = 25,600 tiling (docs/benchmarks.md), which turned
#: out to be Newton converging onto a saddle: convexify is the cure for that.  relax does not
#: use it: near onset Newton also gains less than a factor 2 in 10 iterations while it still
#: converges (2D N = 256, alpha = 1.5, seed 3: V/N = 1.4e-14 at a residual of 1.3e-10, just
#: above 1e3 x the floor scale), and handing that back to FIRE made the run 1.7x slower.
STALL_WINDOW = 10
STALL_FACTOR = 2.0


def newton_polish(system, ftol=0.0, maxit=60, shift_rel=1e-12, max_halvings=40, vstop=-1.0,
                  progress=None, vabove=-1.0, stall_above=-1.0, comm=None, convexify=False,
                  floor_stall=False, saddle_stop=False):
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
    vabove >= 0 (a V/N, the protocol's "jammed" side 2 V_tol): stop as soon as the Newton
    decrement lambda^2 = F.du of a Newton step puts the minimum above it with a margin of four,
    V - 2 lambda^2 >= vabove N (the quadratic model's minimum is V - lambda^2 / 2; the soft
    directions near onset make du and so lambda^2 larger, never smaller), and only once the
    previous step was a whole Newton step (t = 1: the quadratic regime, not a saddle or a state
    FIRE would still leave); no step is taken then.
    stall_above >= 0: stop with status "stalled" when the residual is above it and has not
    improved STALL_FACTOR-fold over the last STALL_WINDOW iterations (off by default).
    floor_stall: stop with status "floor" when the residual has not improved STALL_FACTOR-fold
    over the last STALL_WINDOW iterations, each of them a step whose predicted energy decrease
    was below the round-off of V (accepted because ||F|| fell a little): the round-off floor,
    where a perturbed 2D N = 25,600 tiling spent 36 iterations going from 1.8e-12 to 1.4e-12.
    progress: called as progress("newton", iteration, V/N, residual, (position, orientation))
    after each accepted iteration.
    comm: an mpi4py communicator whose ranks all hold this configuration (collective): from
    NEWTON_MUMPS_MIN_N unknowns on, forces, M and its factorisation are split over its ranks.
    convexify: where M has negative eigenvalues (the LDL^T's negative pivots; MUMPS only, so
    from NEWTON_MUMPS_MIN_N unknowns on) solve with M + tau I instead, tau the first of
    CONVEX_SHIFT0, x CONVEX_GROWTH, ... (relative to max|diag M|) that leaves none, so that the
    step leads down from a saddle instead of onto it (Nocedal & Wright, Sec. 3.4); the next
    iteration starts from tau / CONVEX_GROWTH.  Without it Newton can converge to a saddle: a
    perturbed 2D N = 4096 tiling sat at a residual of 1e-8 with 5 negative eigenvalues for 60
    iterations (docs/benchmarks.md).  One MUMPS factorisation is kept over such a polish:
    where the pattern of M + tau I is unchanged (every shift of an iteration, and the steps
    whose contacts do not change) MUMPS's analysis is reused.
    saddle_stop (with convexify): stop with status "saddle" when each of the last STALL_WINDOW
    iterations needed a shift (M indefinite) and the residual has not improved STALL_FACTOR-fold
    over them: convexified steps creep off a saddle, and the caller can move off it along the
    unstable mode instead (relax.stability).  relax does not use it: on a perturbed 2D
    N = 25,600 tiling the polish it stopped was descending, and escaping there made the relax
    139 s instead of 107 s (docs/benchmarks.md).
    Returns a NewtonResult: (residual max_i max(|F_i|, |T_i|/B_i), iterations), .status.
    """
    if system.N * system.d_f < NEWTON_MUMPS_MIN_N:
        comm = None                   # small: every rank runs the same serial polish
    if _distributed(comm):
        def residual_(system):
            f = split_forces(system, comm)
            return force_residual(f.force, system.semi_axes, system.dim), f
    else:
        residual_ = residual
    res, fr = residual_(system)
    tau = 0.0                     # convexify's extra shift (relative to max|diag M|)
    noisy = 0                     # accepted steps in a row whose energy change was round-off
    indefinite = 0                # iterations in a row whose M needed convexify's shift
    it = 0
    status = "maxit"
    full_step = False             # the last step was a whole Newton step (the quadratic regime)
    history = [res]               # residual after each accepted iteration
    # convexify refactorises M + tau I, and M itself changes little from step to step near the
    # floor: one factorisation kept over the polish reuses MUMPS's analysis where it can
    factor = Factorisation(comm, ordering=CONVEX_ORDERING) if convexify else None
    try:
        for it in range(1, maxit + 1):
            F = fr.force.reshape(-1)
            gnorm = float(np.linalg.norm(F))
            if res <= ftol or gnorm == 0.0:
                status = "ftol"
                break
            if vstop >= 0 and fr.energy / system.N <= vstop:
                status = "vstop"
                break
            M, b, scale, row0 = _newton_matrix(system, fr, comm)
            du, neg = _solve(_shifted(M, row0, (shift_rel + tau) * scale), b, comm, factor)
            while convexify and neg > 0 and tau < CONVEX_SHIFT_MAX:
                tau = max(tau * CONVEX_GROWTH, CONVEX_SHIFT0)
                du, neg = _solve(_shifted(M, row0, (shift_rel + tau) * scale), b, comm, factor)
            shifted = tau > 0.0
            indefinite = indefinite + 1 if shifted else 0
            tau = tau / CONVEX_GROWTH if tau > CONVEX_SHIFT0 else 0.0
            newton_dir = bool(np.all(np.isfinite(du))) and float(F @ du) > 0.0
            if not newton_dir:
                du = F / scale
            elif (vabove >= 0 and full_step
                  and fr.energy - 2.0 * float(F @ du) >= vabove * system.N):
                status = "above"
                break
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
                    r1, f1 = residual_(system)
                    g1 = float(np.linalg.norm(f1.force))
                    if t * slope > noise:
                        ok = f1.energy <= V0 - 1e-4 * t * slope
                    else:
                        ok = g1 < gnorm
                    if ok:
                        res, fr, accepted = r1, f1, True
                        full_step = newton_dir and direction is du and t == 1.0 and not shifted
                        noisy = noisy + 1 if t * slope <= noise else 0
                        break
                    system.set_configuration(pos0, mu0)
                    t *= 0.5
                if accepted:
                    break
            if not accepted:
                status = "floor"
                break
            if progress is not None:
                progress("newton", it, fr.energy / system.N, res,
                         (system.position, system.orientation))
            history.append(res)
            if (len(history) > STALL_WINDOW
                    and min(history[-STALL_WINDOW:]) * STALL_FACTOR > min(history[:-STALL_WINDOW])):
                if stall_above >= 0 and res > stall_above:
                    status = "stalled"
                    break
                if floor_stall and noisy >= STALL_WINDOW:
                    status = "floor"
                    break
                if saddle_stop and indefinite >= STALL_WINDOW:
                    status = "saddle"
                    break
    finally:
        if factor is not None:
            factor.destroy()
    res, fr = residual_(system)
    if status == "maxit" and (res <= ftol or (vstop >= 0 and fr.energy / system.N <= vstop)):
        status = "ftol" if res <= ftol else "vstop"
    return NewtonResult(res, it, status)
