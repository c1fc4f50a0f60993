"""The SLEPc layer: lowest vibrational modes, exact eigenvalue counts and spectrum slices.

Everything here works on a real symmetric, positive semi-definite-ish matrix A with the identity
metric: the mass-weighted dynamical matrix Gm^-1/2 M Gm^-1/2 (eigenvalues omega^2), or the
mass-weighted stiffness matrix H.  Settings and the failure modes handled are described in
docs/solvers.md, with the measured facts of this PETSc/SLEPc stack.

Contract: PETSc Mats and Vecs in, numbers and Vecs out; no physics (the packing's matrices and
their deflation space are built in :mod:`ellipslepc.spectra.slepc`).

Typical use (every call is collective: run it on all ranks)::

    PETSc = ellipslepc.parallel.init(argv)            # -eps_*, -st_*, -mat_mumps_* reach PETSc
    op = spectra.slepc.operator_from_packing(packing, "M")   # contact-free DOFs dropped
    res = lowest_modes(op.A, 40, deflation=op.deflation)
    counts = inertia_counts(op.A, [1e-6, 1e-4, 1e-2]) # #{omega^2 < t}, no eigenvectors
    lam, X = modes_in_interval(op.A, -1e-10, 1e-3)

API
---
* :func:`drop_zero_dofs` -- reduced PETSc AIJ without the exactly-zero rows/columns, keep mask.
* :func:`lowest_modes` -- Krylov-Schur, shift-and-invert about a small negative target, MUMPS
  Cholesky, translations deflated; eigenvalues ascending, eigenvectors gathered to rank 0, stats.
* :func:`inertia_counts` -- #{eigenvalues < t} for many t from MUMPS LDL^T inertia (Sylvester).
* :func:`modes_in_interval` -- all eigenpairs in [a, b] by spectrum slicing.
* :func:`expand` -- reduced vectors back to the full DOF vector (zeros on dropped DOFs).
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .. import memory
from ..errors import InputError, SolveError
from ..parallel import init

__all__ = ["drop_zero_dofs", "lowest_modes", "ModesResult", "inertia_counts", "modes_in_interval", "expand",
           "default_target", "TARGET_REL"]

# The default shift is -TARGET_REL * max|diag(A)| (see default_target).
TARGET_REL = 1e-8


def _petsc():
    return init()


def _comm(comm):
    PETSc = _petsc()
    return PETSc.COMM_WORLD if comm is None else comm


def _allreduce_max(comm, x):
    from mpi4py import MPI
    return comm.tompi4py().allreduce(x, op=MPI.MAX)


# ----------------------------------------------------------------------------------------------
# Reduced matrix
# ----------------------------------------------------------------------------------------------

def drop_zero_dofs(csr_local, row_lo, n_global, comm=None, tol=0.0, keep=None):
    """PETSc AIJ of A without its zero rows (and, by symmetry, columns); returns (A, keep).

    csr_local: scipy CSR of this rank's rows ``row_lo .. row_lo + nrows`` of the symmetric
    n_global x n_global matrix, with global column indices (what
    ``assembly.assemble(..., rows=(lo, hi))`` returns, with row_lo = lo * d_f).  The ranks' row
    blocks must be contiguous and in rank order.  A row is dropped when all its entries satisfy
    ``|a_ij| <= tol * max|A|`` (tol = 0: exactly zero, i.e. a contact-free DOF: a particle without
    contacts, or a disk's rotation, which no contact force can turn).  ``keep`` (global bool mask)
    may be passed instead to reuse a mask.  The only communication is an allgather of the local
    mask (and an allreduce of max|A| when tol > 0).

    The reduced matrix has block size 1, the kept rows of each rank stay on that rank, and every
    row stores its diagonal explicitly (explicit 0 if need be), so MatShift and the same-pattern
    refactorisations of :func:`inertia_counts` never change the pattern.
    Returns (A, keep) with keep a global (replicated) numpy bool array of length n_global.
    """
    import scipy.sparse as sp
    PETSc = _petsc()
    comm = _comm(comm)
    mpi = comm.tompi4py()
    C = sp.csr_matrix(csr_local)
    nloc = C.shape[0]
    if C.shape[1] != n_global:
        raise InputError(f"csr_local: expected {n_global} columns (global indices), got {C.shape[1]}")
    if keep is None:
        amax = float(np.abs(C.data).max()) if C.nnz else 0.0
        thr = 0.0
        if tol > 0:
            thr = tol * mpi.allreduce(amax, op=_mpi_max())
        rowmax = np.zeros(nloc)
        if C.nnz:
            rows = np.repeat(np.arange(nloc), np.diff(C.indptr))
            np.maximum.at(rowmax, rows, np.abs(C.data))
        keep_loc = rowmax > thr
        parts = mpi.allgather((int(row_lo), keep_loc))
        keep = np.zeros(n_global, dtype=bool)
        for lo, k in parts:
            keep[lo:lo + len(k)] = k
    else:
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (n_global,):
            raise InputError(f"keep: expected shape ({n_global},), got {keep.shape}")
    newidx = np.cumsum(keep) - 1
    keep_loc = keep[row_lo:row_lo + nloc]
    R = C[np.flatnonzero(keep_loc)].tocoo()
    colmask = keep[R.col]
    rows_new = R.row[colmask]
    cols_new = newidx[R.col[colmask]]
    vals = R.data[colmask]
    nk = int(keep_loc.sum())
    new_lo = int(newidx[row_lo - 1] + 1) if row_lo > 0 else 0
    # explicit diagonal: add a structural zero on every row (coo -> csr sums duplicates and
    # keeps explicit zeros)
    diag_r = np.arange(nk)
    rows_all = np.concatenate([rows_new, diag_r])
    cols_all = np.concatenate([cols_new, diag_r + new_lo])
    vals_all = np.concatenate([vals, np.zeros(nk)])
    nred = int(keep.sum())
    R2 = sp.coo_matrix((vals_all, (rows_all, cols_all)), shape=(nk, nred)).tocsr()
    R2.sum_duplicates()
    R2.sort_indices()
    A = PETSc.Mat().createAIJ(size=((nk, nred), (nk, nred)),
                              csr=(R2.indptr.astype(PETSc.IntType),
                                   R2.indices.astype(PETSc.IntType), R2.data), comm=comm)
    A.assemble()
    return A, keep


def _mpi_max():
    from mpi4py import MPI
    return MPI.MAX


def expand(vectors, keep):
    """Reduced vectors (k, n_kept) or (n_kept,) -> full DOF vectors with zeros on dropped DOFs."""
    keep = np.asarray(keep, dtype=bool)
    v = np.asarray(vectors)
    out = np.zeros(v.shape[:-1] + (len(keep),), dtype=v.dtype)
    out[..., keep] = v
    return out


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------

def diag_scale(A):
    d = A.getDiagonal()
    return float(d.norm(_petsc().NormType.INFINITY))


def default_target(A):
    """The default shift: -TARGET_REL * max|diag(A)| (a small negative number).

    A (mass-weighted M or H) is singular: the d translations, the contact-free DOFs if they were
    not dropped, the quartic zero modes of H.  Shift-and-invert about sigma = 0 would factor a
    singular matrix: MUMPS then meets (near-)null pivots, whose treatment depends on round-off,
    and the inverse is not defined on the null space.  A small negative sigma makes A - sigma I
    positive definite (smallest eigenvalue |sigma|, condition number ~ ||A|| / |sigma| = 1e8),
    while |sigma| stays far below the lowest non-trivial eigenvalue of jammed packings
    (~1e-6 .. 1e-3 of max diag at the dphi studied), so the shift-and-invert separation ratios
    (lambda_i - sigma) / (lambda_j - sigma) are barely changed.
    """
    s = diag_scale(A)
    return -TARGET_REL * (s if s > 0 else 1.0)


_LOG_STARTED = False


def _log_begin():
    global _LOG_STARTED
    PETSc = _petsc()
    if not _LOG_STARTED:
        PETSc.Log.begin()
        _LOG_STARTED = True


def _events(names):
    PETSc = _petsc()
    out = {}
    for n in names:
        info = PETSc.Log.Event(n).getPerfInfo()
        out[n] = (int(info["count"]), float(info["time"]))
    return out


_FACTOR_EV = ("MatCholFctrSym", "MatCholFctrNum", "MatLUFactorSym", "MatLUFactorNum")
_EV = ("MatSolve", "BVOrthogonalizeV") + _FACTOR_EV


def _event_delta(before, after):
    return {k: (after[k][0] - before[k][0], after[k][1] - before[k][1]) for k in before}


def _set_default_options(values):
    """Put values in the options DB unless already set; return the keys we set (to clear later)."""
    PETSc = _petsc()
    opts = PETSc.Options()
    mine = []
    for k, v in values.items():
        if not opts.hasName(k):
            opts.setValue(k, v)
            mine.append(k)
    return mine


def _clear_options(keys):
    PETSc = _petsc()
    opts = PETSc.Options()
    for k in keys:
        opts.delValue(k)


def _gather_vec_to_zero(vec):
    PETSc = _petsc()
    scatter, vz = PETSc.Scatter.toZero(vec)
    scatter.scatter(vec, vz, addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
    arr = vz.getArray().copy() if vec.getComm().getRank() == 0 else None
    scatter.destroy()
    vz.destroy()
    return arr


def _mumps_info(F):
    """A few MUMPS INFOG values of factor F (collective-free getters): nnz of the factors etc."""
    out = {}
    try:
        out["infog29_factor_entries"] = float(F.getMumpsInfog(29))   # entries in the factors
        out["infog3_factor_reals"] = float(F.getMumpsInfog(3))      # estimated reals (<0: 1e6 x)
        out["infog22_mem_mb_total"] = float(F.getMumpsInfog(22))    # memory (MB), all procs
        out["infog21_mem_mb_max"] = float(F.getMumpsInfog(21))      # memory (MB), largest proc
        out["infog12_neg_pivots"] = int(F.getMumpsInfog(12))
    except Exception:  # pragma: no cover - not a MUMPS factor
        pass
    return out


# ----------------------------------------------------------------------------------------------
# Memory: MUMPS's own estimate, before the numerical factorisation (issue 7)
# ----------------------------------------------------------------------------------------------

#: the analysis check runs when a pessimistic model of the factor (the 3D fill law, entries
#: 4.96e7 (n / 40960)^1.54, an overestimate in 2D) exceeds this fraction of the budget
MUMPS_CHECK_FRACTION = 0.25


def mumps_analysis(A, comm=None, prefix=""):
    """MUMPS's analysis of the Cholesky of A, without the numerical factorisation: a dict of
    INFOG(16) / INFOG(17) (estimated MB, in-core, largest rank / all ranks), INFOG(26) / INFOG(27)
    (the same out-of-core, ICNTL(22) = 1), INFOG(20) (estimated entries in the factors) and
    INFOG(7) (the ordering used: 5 METIS, 3 SCOTCH, 4 PORD, 2 AMF, 0 AMD) and RINFOG(1) (the
    estimated flops of the elimination).  ICNTL(23) = 1 MB makes the numerical factorisation stop
    at once (INFOG(1) = -19, "ICNTL(23) too small") before it allocates anything; the factor is
    thrown away.  ``-[prefix]mat_mumps_icntl_*`` options (e.g. the ordering ICNTL(7), the
    workspace relaxation ICNTL(14)) apply, so with the prefix of the solver's PC (``st_`` for the
    EPS ones) the estimate is that of the factorisation it will make.  Collective."""
    PETSc = _petsc()
    comm = A.getComm() if comm is None else comm
    pc = PETSc.PC().create(comm)
    try:
        pc.setOperators(A, A)
        pc.setType(PETSc.PC.Type.CHOLESKY)
        pc.setFactorSolverType("mumps")
        pc.setFactorSetUpSolverType()
        F = pc.getFactorMatrix()
        # F takes its prefix from A's factor prefix, which the last PC with a prefix that factored
        # A left behind (MatSetOptionsPrefixFactor; petsc4py 3.18 has no setter): set it here
        F.setOptionsPrefix(prefix or None)
        F.setMumpsIcntl(23, 1)
        F.setMumpsIcntl(13, 1)
        pc.setUp()
        F = pc.getFactorMatrix()
        g = F.getMumpsInfog
        entries = g(20)
        return dict(mb_max=int(g(16)), mb_total=int(g(17)), ooc_mb_max=int(g(26)),
                    ooc_mb_total=int(g(27)), ordering=int(g(7)), flops=float(F.getMumpsRinfog(1)),
                    factor_entries=float(entries if entries >= 0 else -1e6 * entries))
    finally:
        pc.destroy()


def mumps_memory_estimate(A, comm=None):
    """(INFOG(16), INFOG(17)): MUMPS's estimate in MB of the in-core Cholesky of A, the largest
    rank and all ranks, from the analysis phase alone (:func:`mumps_analysis`).  Collective."""
    a = mumps_analysis(A, comm)
    return a["mb_max"], a["mb_total"]


def out_of_core_requested(prefix=""):
    """True if the options database asks MUMPS for an out-of-core factorisation, ICNTL(22) = 1
    (``-[prefix]mat_mumps_icntl_22 1``, prefix that of the factor's PC, ``st_`` for the EPS
    solvers): the factors then go to files in $MUMPS_OOC_TMPDIR (default /tmp) and only about
    INFOG(27) MB stay in memory."""
    return _petsc().Options().getInt(f"{prefix}mat_mumps_icntl_22", 0) == 1


def check_factor_memory(A, comm=None, what=None, force=False, prefix=""):
    """ResourceError (one line, memory.check) before MUMPS factors A if MUMPS's own analysis
    estimate (INFOG(17), all ranks of this node; INFOG(27) when an out-of-core factorisation is
    requested, :func:`out_of_core_requested`) does not fit the budget (memory.budget, taken
    on rank 0 and broadcast so that every rank decides alike).  The analysis is only run when a
    pessimistic model says the factor could take MUMPS_CHECK_FRACTION of the budget (or
    force=True).  If the in-core factorisation does not fit but the out-of-core one would, the
    message says so.  prefix: the options prefix of the PC that will factor A (``st_`` inside an
    EPS), so that its -mat_mumps_icntl_* options count.  Returns the estimate in bytes (x 1.1),
    or None when not run.  Collective."""
    comm = A.getComm() if comm is None else comm
    mpi = comm.tompi4py()
    avail = mpi.bcast(memory.budget() if mpi.Get_rank() == 0 else None, root=0)
    if avail is None:
        return None
    n = A.getSize()[0]
    ooc = out_of_core_requested(prefix)
    pessimistic = 1.4 * 8.0 * 4.96e7 * (n / 40960.0) ** 1.54 * (0.5 if ooc else 1.0)
    if not force and pessimistic <= MUMPS_CHECK_FRACTION * avail:
        return None
    a = mumps_analysis(A, comm, prefix)
    need = 1.1 * (a["ooc_mb_total"] if ooc else a["mb_total"]) * 2.0 ** 20
    hint = None
    if ooc:
        what = what or f"the out-of-core MUMPS factorisation (n = {n}, MUMPS analysis INFOG(27))"
    else:
        what = what or f"the MUMPS factorisation (n = {n}, MUMPS analysis estimate INFOG(17))"
        need_ooc = 1.1 * a["ooc_mb_total"] * 2.0 ** 20
        if need_ooc <= avail:
            hint = (f"out of core it needs {memory.gib(need_ooc)} GiB: add -{prefix}mat_mumps_icntl_22 1 "
                    f"(the {memory.gib(8 * a['factor_entries'])} GiB of factors go to $MUMPS_OOC_TMPDIR)")
    memory.check(what, need, available=avail, hint=hint)
    return need


# ----------------------------------------------------------------------------------------------
# Lowest modes
# ----------------------------------------------------------------------------------------------

@dataclass
class ModesResult:
    eigenvalues: np.ndarray                 # ascending, replicated on all ranks
    vectors: Optional[np.ndarray]           # (k, n) on rank 0 (reduced DOFs), else None
    stats: dict = field(default_factory=dict)

    @property
    def numerically_zero(self):
        """Boolean mask of eigenvalues at round-off level (|lambda| <= n eps ||A||)."""
        return np.asarray(self.stats.get("numerically_zero", np.zeros(len(self.eigenvalues), bool)))


def lowest_modes(A, nev, deflation=None, target=None, vectors=True, tol=1e-12, ncv=None,
                 mpd=None, max_it=None, options_prefix=None, comm=None, verify=False,
                 restart=None):
    """The nev eigenpairs of symmetric A nearest a small negative target (the lowest ones).

    Krylov-Schur (HEP), shift-and-invert ST about `target`, KSP preonly, PC Cholesky by MUMPS;
    the `deflation` vectors (PETSc Vecs, e.g. :func:`translation_vectors`, orthonormal or not)
    are deflated with EPSSetDeflationSpace, so the pairs returned are the lowest *non-trivial*
    ones.  target: default :func:`default_target`; a target of exactly 0 on a singular A is
    replaced by the default (with a warning).  ncv defaults to max(2 nev, nev + 32) (SLEPc's
    own default is max(2 nev, nev + 15)): room for clusters of (near-)degenerate eigenvalues, e.g.
    the k^d-fold Bloch copies of a tiled packing.  `restart` sets
    EPSKrylovSchurSetRestart (keep fraction).  EPS.setFromOptions is called last, so every
    ``-[prefix]eps_*``, ``-[prefix]st_*``, ``-[prefix]st_mat_mumps_*`` option overrides these.

    verify: also count #{eigenvalues < lambda_max found} by MUMPS inertia (one more
    factorisation) and compare with the number found + deflated: catches a missed copy of a
    degenerate eigenvalue; the result goes to stats["verified"].  It also counts the
    eigenvalues below the target (stats["n_below_target"], warning if > 0): a negative
    eigenvalue of M (an unstable state) is only returned if it is among the nearest to the
    target.

    Returns :class:`ModesResult`: eigenvalues ascending (all ranks), eigenvectors of the
    reduced DOFs gathered to rank 0 (None elsewhere or if vectors=False), and stats: nconv,
    its, t_total, t_factor (MUMPS analysis + numerical factorisation, max over ranks),
    n_solves / t_solve (MatSolve calls and their time), solves_per_pair, t_orthogonalize
    (BVOrthogonalizeV: Gram-Schmidt of each new Krylov vector against up to ncv others), max_residual
    (max ||A x - lambda x|| / ||A||_inf), residuals, numerically_zero (|lambda| <= n eps ||A||),
    target, ncv, mpd, factor info (INFOG).
    Raises RuntimeError if fewer than nev pairs converged.
    """
    PETSc = _petsc()
    from slepc4py import SLEPc
    comm = A.getComm() if comm is None else comm
    _log_begin()
    n = A.getSize()[0]
    nev = int(nev)
    ndefl = len(deflation) if deflation else 0
    if nev < 1 or nev > n - ndefl:
        raise InputError(f"nev: must be in 1..{n - ndefl}, got {nev}")
    anorm = A.norm(PETSc.NormType.INFINITY)
    if target is None:
        target = default_target(A)
    elif target == 0.0:
        sigma = default_target(A)
        warnings.warn(f"lowest_modes: target 0 on a (possibly) singular matrix: shift-and-invert "
                      f"would factor A itself; using target {sigma:.3e} instead", RuntimeWarning,
                      stacklevel=2)
        target = sigma
    if ncv is None:
        ncv = min(n - ndefl, max(2 * nev, nev + 32))
    if mpd is None:
        mpd = ncv

    check_factor_memory(A, comm, prefix=f"{options_prefix or ''}st_")   # before MUMPS factors
    eps = SLEPc.EPS().create(comm)
    eps.setOperators(A)
    eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
    eps.setType(SLEPc.EPS.Type.KRYLOVSCHUR)
    eps.setDimensions(nev, ncv, mpd)
    eps.setWhichEigenpairs(SLEPc.EPS.Which.TARGET_MAGNITUDE)
    eps.setTarget(float(target))
    eps.setTolerances(tol, max_it if max_it is not None else max(100, 10 * nev))
    eps.setConvergenceTest(SLEPc.EPS.Conv.REL)
    if restart is not None:
        eps.setKrylovSchurRestart(float(restart))
    if deflation:
        eps.setDeflationSpace(list(deflation))
    st = eps.getST()
    st.setType(SLEPc.ST.Type.SINVERT)
    ksp = st.getKSP()
    ksp.setType(PETSc.KSP.Type.PREONLY)
    pc = ksp.getPC()
    pc.setType(PETSc.PC.Type.CHOLESKY)
    pc.setFactorSolverType("mumps")
    if options_prefix:
        eps.setOptionsPrefix(options_prefix)
    eps.setFromOptions()

    ev0 = _events(_EV)
    t0 = time.perf_counter()
    eps.solve()
    t_total = time.perf_counter() - t0
    ev = _event_delta(ev0, _events(_EV))
    nconv = eps.getConverged()
    its = eps.getIterationNumber()
    target_used = eps.getTarget()
    ncv_used = eps.getDimensions()
    if nconv < nev:
        raise SolveError(f"lowest_modes: only {nconv} of {nev} eigenpairs converged in {its} "
                           f"restarts (tol {tol:g}, ncv {ncv_used[1]}): raise ncv or max_it")
    nkeep = nconv
    lam = np.array([eps.getEigenvalue(i).real for i in range(nkeep)])
    res = np.array([eps.computeError(i, SLEPc.EPS.ErrorType.ABSOLUTE) for i in range(nkeep)])
    order = np.argsort(lam, kind="stable")
    # the nev closest to the target (SLEPc may return a few more)
    sel = order[np.argsort(np.abs(lam[order] - target_used), kind="stable")[:nev]]
    sel = sel[np.argsort(lam[sel], kind="stable")]
    lam_sel = lam[sel]
    X = None
    if vectors:
        X = []
        v = A.createVecRight()
        for i in sel:
            eps.getEigenvector(int(i), v)
            arr = _gather_vec_to_zero(v)
            if arr is not None:
                X.append(arr)
        v.destroy()
        X = np.array(X) if comm.getRank() == 0 else None
    try:
        F = pc.getFactorMatrix()
        finfo = _mumps_info(F)
    except Exception:  # pragma: no cover
        finfo = {}
    nsolve, tsolve = ev["MatSolve"]
    tfac = sum(ev[k][1] for k in _FACTOR_EV)
    tsolve = _allreduce_max(comm, tsolve)
    tfac = _allreduce_max(comm, tfac)
    torth = _allreduce_max(comm, ev["BVOrthogonalizeV"][1])
    zero_tol = n * np.finfo(float).eps * anorm
    stats = dict(nconv=int(nconv), its=int(its), t_total=t_total, t_factor=tfac,
                 n_solves=int(nsolve), t_solve=tsolve,
                 solves_per_pair=nsolve / max(nev, 1),
                 t_per_solve=tsolve / nsolve if nsolve else float("nan"),
                 t_orthogonalize=torth,
                 residuals=res[sel] / anorm, max_residual=float(np.max(res[sel]) / anorm),
                 numerically_zero=np.abs(lam_sel) <= zero_tol, zero_tol=zero_tol,
                 target=float(target_used), ncv=int(ncv_used[1]), mpd=int(ncv_used[2]),
                 tol=float(tol), norm_inf=float(anorm), n=int(n), n_deflated=ndefl,
                 solver=pc.getFactorSolverType(), **finfo)
    if stats["numerically_zero"].any():
        warnings.warn(f"lowest_modes: {int(stats['numerically_zero'].sum())} eigenvalue(s) at "
                      f"round-off level (|lambda| <= n eps ||A|| = {zero_tol:.1e}): numerically "
                      "zero modes (undeflated null vectors of A)", RuntimeWarning, stacklevel=2)
    eps.destroy()
    if verify:
        below = int(inertia_counts(A, [target_used], comm=comm)[0])
        stats["n_below_target"] = below
        if below:
            warnings.warn(f"lowest_modes: A has {below} eigenvalue(s) below the target "
                          f"{target_used:.3e}: not positive semi-definite (an unstable state, "
                          "e.g. a tiled packing); those far below the target may be missing "
                          "from the pairs nearest the target", RuntimeWarning, stacklevel=2)
        top = lam_sel[-1]
        thr = top + max(1e-9 * abs(top), 10 * zero_tol)
        count = inertia_counts(A, [thr], comm=comm)[0]
        nfound = int(np.sum(lam <= thr)) + ndefl
        stats["verified"] = bool(count == nfound)
        stats["inertia_count"] = int(count)
        if count != nfound:
            warnings.warn(f"lowest_modes: inertia counts {count} eigenvalues below {thr:.6e} but "
                          f"{nfound} were found (incl. {ndefl} deflated): a degenerate copy was "
                          "missed; raise ncv", RuntimeWarning, stacklevel=2)
    return ModesResult(lam_sel, X, stats)


# ----------------------------------------------------------------------------------------------
# Inertia counts
# ----------------------------------------------------------------------------------------------

def inertia_counts(A, thresholds, comm=None, return_info=False):
    """Exact #{eigenvalues of A < t} for each t (Sylvester's law of inertia), no eigenvectors.

    For each t: A - t I = L D L^T by MUMPS (Cholesky PC, i.e. MUMPS SYM=2, symmetric
    indefinite); the number of negative pivots of D is the number of eigenvalues below t.
    MUMPS ICNTL(24) = 1 (null-pivot detection: PETSc's MatGetInertia needs it) and
    ICNTL(13) = 1 (no ScaLAPACK root: required for the inertia in parallel).  One copy of A with
    the same nonzero pattern is shifted and refactored for every t, so the analysis (symbolic
    factorisation) is done once.  A must store its diagonal explicitly (drop_zero_dofs does).
    A threshold that is (numerically) an eigenvalue gives null pivots: they are not counted as
    below t, and a warning is issued.

    Returns an int array of counts (same order as thresholds); with return_info also a dict
    (t_first, t_each, n_zero pivots per t, factor info).
    """
    PETSc = _petsc()
    comm = A.getComm() if comm is None else comm
    thresholds = np.atleast_1d(np.asarray(thresholds, dtype=float))
    check_factor_memory(A, comm)
    B = A.duplicate(copy=True)
    pc = PETSc.PC().create(comm)
    pc.setType(PETSc.PC.Type.CHOLESKY)
    pc.setFactorSolverType("mumps")
    counts = np.empty(len(thresholds), dtype=np.int64)
    nzero = np.empty(len(thresholds), dtype=np.int64)
    times = []
    finfo = {}
    for k, t in enumerate(thresholds):
        t0 = time.perf_counter()
        if k > 0:
            A.copy(B, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
        if t != 0.0:
            B.shift(-float(t))
        pc.setOperators(B, B)
        if k == 0:
            pc.setFactorSetUpSolverType()
            F = pc.getFactorMatrix()
            F.setMumpsIcntl(24, 1)
            F.setMumpsIcntl(13, 1)
        pc.setUp()
        F = pc.getFactorMatrix()
        nneg, nz, _ = F.getInertia()
        counts[k], nzero[k] = nneg, nz
        times.append(time.perf_counter() - t0)
        if k == 0:
            finfo = _mumps_info(F)
    if nzero.any():
        bad = thresholds[nzero > 0]
        warnings.warn(f"inertia_counts: null pivots at t = {bad[:5]} (t is numerically an "
                      "eigenvalue): those eigenvalues are not counted as below t",
                      RuntimeWarning, stacklevel=2)
    pc.destroy()
    B.destroy()
    if return_info:
        info = dict(t_first=times[0], t_each=float(np.mean(times[1:])) if len(times) > 1 else
                    float("nan"), t_total=float(np.sum(times)), n_zero=nzero, **finfo)
        return counts, info
    return counts


# ----------------------------------------------------------------------------------------------
# Spectrum slicing
# ----------------------------------------------------------------------------------------------

def modes_in_interval(A, a, b, comm=None, vectors=True, tol=1e-12, options_prefix=None,
                      nev_hint=None):
    """All eigenpairs of A with eigenvalue in [a, b], by Krylov-Schur spectrum slicing.

    EPS Which.ALL + setInterval(a, b); shift-and-invert with MUMPS Cholesky, whose inertia
    SLEPc uses to know how many eigenvalues each slice holds.  Pitfall (docs/solvers.md, "Facts
    of this stack (measured)", "Inertia and spectrum slicing"): the slicing inner solver ignores a
    programmatic setFactorSolverType('mumps') and silently uses PETSc's native Cholesky (and the
    PC type likewise: a programmatic Cholesky is lost and MUMPS LU has no inertia), so the
    defaults go in through the options DB before setFromOptions:
    ``-[prefix]st_ksp_type preonly``, ``-[prefix]st_pc_type cholesky``,
    ``-[prefix]st_pc_factor_mat_solver_type mumps``, ``-[prefix]st_mat_mumps_icntl_13 1`` (needed
    in parallel) and ``-[prefix]st_mat_mumps_icntl_24 1``; options already given on the command
    line win, and the ones set here are removed again afterwards.
    An endpoint that is numerically an eigenvalue makes the inertia ill-defined: an endpoint
    exactly 0 on a singular A is moved to -default shift magnitude (warning).
    Returns (eigenvalues ascending, vectors (k, n) on rank 0 or None).
    """
    PETSc = _petsc()
    from slepc4py import SLEPc
    comm = A.getComm() if comm is None else comm
    a, b = float(a), float(b)
    if not a < b:
        raise InputError(f"interval: need a < b, got [{a}, {b}]")
    sig = default_target(A)
    if a == 0.0:
        warnings.warn(f"modes_in_interval: endpoint a = 0 on a (possibly) singular matrix: "
                      f"moved to {sig:.3e}", RuntimeWarning, stacklevel=2)
        a = sig
    if b == 0.0:
        warnings.warn(f"modes_in_interval: endpoint b = 0 moved to {-sig:.3e}", RuntimeWarning,
                      stacklevel=2)
        b = -sig
    check_factor_memory(A, comm, prefix=f"{options_prefix or ''}st_")
    pre = options_prefix or ""
    mine = _set_default_options({
        f"-{pre}st_ksp_type": "preonly",
        f"-{pre}st_pc_type": "cholesky",
        f"-{pre}st_pc_factor_mat_solver_type": "mumps",
        f"-{pre}st_mat_mumps_icntl_13": "1",
        f"-{pre}st_mat_mumps_icntl_24": "1",
    })
    try:
        eps = SLEPc.EPS().create(comm)
        eps.setOperators(A)
        eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
        eps.setType(SLEPc.EPS.Type.KRYLOVSCHUR)
        eps.setWhichEigenpairs(SLEPc.EPS.Which.ALL)
        eps.setInterval(a, b)
        eps.setTolerances(tol, 1000)
        st = eps.getST()
        st.setType(SLEPc.ST.Type.SINVERT)
        ksp = st.getKSP()
        ksp.setType(PETSc.KSP.Type.PREONLY)
        ksp.getPC().setType(PETSc.PC.Type.CHOLESKY)
        if nev_hint:
            eps.setKrylovSchurDimensions(nev=int(nev_hint))
        if pre:
            eps.setOptionsPrefix(pre)
        eps.setFromOptions()
        eps.solve()
        nconv = eps.getConverged()
        lam = np.array([eps.getEigenvalue(i).real for i in range(nconv)])
        order = np.argsort(lam, kind="stable")
        X = None
        if vectors:
            X = []
            v = A.createVecRight()
            for i in order:
                eps.getEigenvector(int(i), v)
                arr = _gather_vec_to_zero(v)
                if arr is not None:
                    X.append(arr)
            v.destroy()
            X = np.array(X).reshape(-1, A.getSize()[0]) if comm.getRank() == 0 else None
        eps.destroy()
    finally:
        _clear_options(mine)
    return lam[order], X
