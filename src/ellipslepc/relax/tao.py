"""Energy minimisation of a :class:`~ellipslepc.mechanics.potential.System` at fixed box and sizes with TAO.

Variables are the generalised displacements u (N * d_f, interleaved per particle as in
:mod:`ellipslepc.core.geometry`) from an *anchor* configuration:

    position    = anchor position + u_x
    orientation = rotate_orientation(anchor axis, u_rot)      (exp map)

2D: theta is a global coordinate, the gradient is -force and the Hessian is M exactly.
3D: u_rot = (w1, w2) is a rotation vector w = w1 e1 + w2 e2 in the anchor's tangent basis.  The
exact gradient in that chart is dV/dw_b = (J_l(w) e_b) . dV/domega, with dV/domega = g1 e1' + g2 e2'
(g the kernel's rotational gradient components at the rotated axis, e' its tangent basis) and
J_l the left Jacobian of SO(3).  The Hessian handed to TAO is T^T M T, T_ab = e'_a . J_l(w) e_b
(identity on translations), with M assembled exactly at the trial point: it is exact at w = 0 and
at any force-balanced point (the neglected term is proportional to the gradient), so Newton keeps
its quadratic convergence.  TAO runs in rounds: after a round the anchor moves to the current
configuration and u is reset to 0 (this keeps |w| small; rounds end after `round_its` Newton
iterations, when max |w| exceeds `max_rotation`, or when TAO stops for its own reasons).

Convergence is a custom test on the generalised force residual
``max_i max(|F_i|, |T_i| / B_i)`` (absolute, in the system's units, B_i the minor semi-axis):
gradient norms have a round-off floor (docs/solvers.md, "Facts of this stack (measured)",
"TAO").  TAO's grtol and gttol are off and gatol is 0 unless set with -tao_gatol etc.

Newton methods (bnls, bntr, bntl, nls, ntr, ntl) get the defaults of docs/solvers.md ("Facts of
this stack (measured)", "TAO") in the options database unless the user set them:
``-tao_<bnk|nls|ntr|ntl>_pc_type jacobi`` and ``..._ksp_rtol 1e-12``; the exact M has the d
uniform translations as a null space, which is attached to the matrix (rattlers add further
zero modes; the Steihaug CG copes).  Far from a minimum (residual > `newton_switch`) a
first-order stage (`first_order`, default bncg) runs first, with options prefix ``pre_``
(``-pre_tao_*``), so that -tao_type etc. address the main method only.

All ``-tao_*`` options in the PETSc options database apply (``setFromOptions`` after the
defaults); ``-tao_max_it`` is the total iteration budget over all rounds and replaces `maxit`;
``-tao_max_funcs`` (default: unlimited) counts all objective/gradient evaluations of the call.

Under MPI every rank holds the whole configuration (the same System on every rank); the TAO
vectors and the Hessian are distributed by particles (:func:`ellipslepc.parallel.block_range`),
the solution is gathered to every rank with a scatter-to-all at each evaluation, each rank
evaluates the pair forces of its block of the candidate-pair list and the energies, forces and
s values are summed with an Allreduce (:func:`ellipslepc.mechanics.potential.split_forces`), and each rank assembles its own
rows of M.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..core import geometry as geo
from ..errors import InputError
from ..mechanics.assembly import assemble
from ..mechanics.potential import split_forces
from ..parallel import block_range, init
from .fire import force_residual

NEWTON_PREFIX = {"bnls": "tao_bnk_", "bntr": "tao_bnk_", "bntl": "tao_bnk_", "nls": "tao_nls_",
                 "ntr": "tao_ntr_", "ntl": "tao_ntl_"}
NEWTON_DEFAULTS = (("pc_type", "jacobi"), ("ksp_rtol", "1e-12"))

# marks for why our convergence test ended a round (TAO itself only sees CONVERGED_USER)
_DONE, _ROUND, _ROTATION, _BUDGET, _STALL = "converged", "round", "rotation", "budget", "stall"


@dataclass
class TaoResult:
    converged: bool          # residual < ftol at the end
    reason: str              # TAO converged reason (CONVERGED_USER: residual < ftol; DIVERGED_USER:
                             # no more progress, e.g. the round-off floor; see `message`)
    iterations: int          # TAO iterations, all rounds and stages
    energy: float
    residual: float          # max_i max(|F_i|, |T_i|/B_i)
    wall_time: float
    message: str = ""
    method: str = ""
    rounds: int = 0
    evaluations: int = 0     # objective/gradient evaluations
    hessians: int = 0        # Hessian assemblies
    history: list = field(default_factory=list)   # per round: (method, its, reason, V, residual)


def generalised_residual(system, force=None):
    """max_i max(|F_i|, |T_i| / B_i) (B_i: minor semi-axis); `force` (N, d_f) default forces()."""
    f = system.forces().force if force is None else force
    return force_residual(f, system.semi_axes, system.dim)


def left_jacobian(w):
    """Left Jacobian of SO(3) for rotation vectors w (N, 3): (N, 3, 3)."""
    w = np.atleast_2d(w)
    th2 = np.einsum("ij,ij->i", w, w)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - np.sin(ths)) / ths**3)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _reason_names(PETSc):
    names = {}
    for k, v in vars(PETSc.TAO.Reason).items():
        if k.isupper() and v not in names:
            names[v] = k
    names[0] = "CONTINUE_ITERATING"
    return names


class _Problem:
    """The chart around an anchor, with a one-point cache of the last evaluation."""

    def __init__(self, system, comm, shift=0.0, rotation_scale=None):
        self.system = system
        self.N, self.d, self.df = system.N, system.dim, system.d_f
        # TAO's variables are v = S u: rotations measured as arc lengths L_i * angle
        L = system.semi_axes[:, 1] if rotation_scale is None else \
            np.broadcast_to(np.asarray(rotation_scale, dtype=float), (self.N,))
        S = np.ones((self.N, self.df))
        S[:, self.d:] = L[:, None]
        self.scale = S.reshape(-1)
        self.size, self.rank = comm.getSize(), comm.getRank()
        self.lo, self.hi = block_range(self.N, self.size, self.rank)
        self.mpicomm = comm.tompi4py() if self.size > 1 else None
        self.shift = float(shift)
        self.n_evals = 0
        self.n_hess = 0
        self.reanchor()

    def reanchor(self):
        s = self.system
        self.pos0 = s.position.copy()
        self.mu0 = s.orientation.copy()
        if self.d == 3:
            self.ea = np.stack(geo.tangent_basis(self.mu0), axis=1)        # (N, 2, 3)
        self._u = np.zeros(self.N * self.df)
        self._v = np.zeros(self.N * self.df)
        self._fr = None
        self._grad = None
        self._T = None

    # -- configuration at u --------------------------------------------------------------
    def configure(self, v):
        if self._v is not None and np.array_equal(v, self._v):
            return
        u = v / self.scale
        U = u.reshape(self.N, self.df)
        pos = self.pos0 + U[:, :self.d]
        mu = geo.rotate_orientation(self.mu0, U[:, self.d:])
        self.system.set_configuration(pos, mu)
        self._v = np.array(v, copy=True)
        self._u = u
        self._fr = None
        self._grad = None
        self._T = None

    def rotation_max(self):
        if self._u is None:
            return 0.0
        U = self._u.reshape(self.N, self.df)[:, self.d:]
        return float(np.abs(U).max(initial=0.0)) if self.d == 2 else \
            float(np.sqrt((U**2).sum(axis=1)).max(initial=0.0))

    def _transform(self):
        """Per particle T_ab = e'_a . J_l(w) e_b (3D), the chart -> kernel tangent map."""
        if self._T is None:
            U = self._u.reshape(self.N, self.df)
            w = U[:, 3:4] * self.ea[:, 0] + U[:, 4:5] * self.ea[:, 1]
            J = left_jacobian(w)
            en = np.stack(geo.tangent_basis(self.system.orientation), axis=1)   # (N, 2, 3)
            self._T = en @ J @ self.ea.transpose(0, 2, 1)
        return self._T

    def evaluate(self, v):
        """(V, gradient (N*d_f,) in TAO's variables v) at v."""
        self.configure(v)
        if self._grad is None:
            self._fr = self.system.forces() if self.mpicomm is None else \
                split_forces(self.system, self.mpicomm)
            self.n_evals += 1
            g = -self._fr.force
            if self.d == 3:
                g = g.copy()
                g[:, 3:] = (g[:, None, 3:] @ self._transform())[:, 0]
            self._grad = g.reshape(-1) / self.scale
        return self._fr.energy, self._grad

    def residual(self):
        return generalised_residual(self.system, self._fr.force)

    def hessian_rows(self, v):
        """Local rows (lo..hi) of the Hessian in v as scipy CSR with explicit diagonal."""
        self.configure(v)
        self.n_hess += 1
        df = self.df
        M = assemble(self.system, which=("M",), rows=(self.lo, self.hi))["M"]
        M.sort_indices()
        if self.d == 3:
            # every block row has dense d_f x d_f blocks (assembly._pattern): transform blockwise
            Mb = M.tobsr(blocksize=(df, df), copy=True)
            assert Mb.nnz == M.nnz, "unexpected Hessian pattern"
            T = np.tile(np.eye(df), (self.N, 1, 1))
            T[:, 3:, 3:] = self._transform()
            rows = np.repeat(np.arange(self.lo, self.hi), np.diff(Mb.indptr))
            Mb.data[:] = np.einsum("kba,kbc,kcd->kad", T[rows], Mb.data, T[Mb.indices])
            M = Mb.tocsr()
            M.sort_indices()
        rows = np.repeat(self.lo * df + np.arange(M.shape[0]), np.diff(M.indptr))
        M.data /= self.scale[rows] * self.scale[M.indices]
        return M


def _set_default(opts, name, value, added):
    if not opts.hasName(name):
        opts.setValue(name, value)
        added.append(name)


def tao_minimize(system, method="bncg", ftol=1e-12, maxit=10000, options=None, comm=None,
                 vstop=-1.0, ftol_rel=0.0,
                 monitor=None, round_its=None, max_rotation=1.0, newton_switch=None,
                 first_order="bncg", shift=0.0, max_rounds=200, rotation_scale=None,
                 stall_its=3):
    """Minimise the energy of `system` in place (fixed box and sizes) with PETSc TAO `method`.

    ftol: target of the residual max_i max(|F_i|, |T_i|/B_i) (absolute).
    vstop: also stop when V/N <= vstop (the jamming protocol's "unjammed"); ftol_rel: also stop
      when the residual <= ftol_rel * the mean contact-force magnitude eps (1 - s) / sigma.
    maxit: total TAO iteration budget (``-tao_max_it`` in the options database replaces it).
    options: dict of PETSc options set for this call (keys without the leading '-'), restored
      afterwards; they take precedence over the built-in defaults, as do options already in the
      database.
    comm: PETSc communicator (default COMM_WORLD); under MPI call collectively, with the same
      system on every rank.
    monitor: callable(info: dict) called at every iteration with keys stage, method, round,
      iteration (total), energy, residual, gnorm.
    round_its: iterations per round before re-anchoring (default 10 for Newton methods,
      unlimited for first-order ones); max_rotation: re-anchor when max |w| exceeds it.
    newton_switch: Newton methods first run `first_order` until the residual is below this
      (default 1e-6 eps / B_min).
    shift: add shift * I to the Hessian (0: none).
    rotation_scale: TAO works in v = S u with rotations scaled by a length L_i (default the minor
      semi-axis B_i, so the gradient components are F_i and T_i / B_i, the residual's terms, and
      translations and rotations are comparably stiff: plain u makes first-order methods slow);
      Newton steps do not depend on it.
    stall_its: a Newton round ends when the residual has not reached a new low for this many
      iterations; a stalled round without progress ends the minimisation (round-off floor).
    Returns a :class:`TaoResult`; the system is left at the final configuration.
    """
    PETSc = init()
    comm = PETSc.COMM_WORLD if comm is None else comm
    method = str(method).lower()
    reason_names = _reason_names(PETSc)
    R = PETSc.TAO.Reason
    t0 = time.perf_counter()
    opts = PETSc.Options()
    saved = {}
    added = []
    if options:
        for k, v in options.items():
            k = str(k).lstrip("-")
            if opts.hasName(k):
                saved[k] = opts.getString(k)
            else:
                added.append(k)
            if v is None:
                v = ""
            opts.setValue(k, str(v).lower() if isinstance(v, bool) else str(v))
    method = opts.getString("tao_type", method).lower()       # -tao_type wins
    newton = method in NEWTON_PREFIX
    if newton:
        for name, val in NEWTON_DEFAULTS:
            _set_default(opts, NEWTON_PREFIX[method] + name, val, added)
    if first_order in NEWTON_PREFIX:
        raise InputError("first_order: must be a first-order TAO type")
    budget = opts.getInt("tao_max_it", int(maxit))
    if newton_switch is None:
        newton_switch = 1e-6 * system.eps / float(system.semi_axes[:, 1].min())
    if round_its is None:
        round_its = 10 if newton else 0

    prob = _Problem(system, comm, shift=shift, rotation_scale=rotation_scale)
    df, lo, hi = prob.df, prob.lo, prob.hi
    n, nloc = prob.N * df, (hi - lo) * df
    x = PETSc.Vec().createMPI((nloc, n), bsize=df, comm=comm)
    gvec = x.duplicate()
    scatter, xfull = PETSc.Scatter.toAll(x)
    H = PETSc.Mat().create(comm=comm)
    H.setSizes(((nloc, n), (nloc, n)), bsize=df)
    H.setType(PETSc.Mat.Type.AIJ)
    H.setUp()
    vecs = []
    for a in range(prob.d):
        v = x.duplicate()
        arr = np.zeros((hi - lo, df))
        arr[:, a] = 1.0 / np.sqrt(prob.N)
        v.setArray(arr.reshape(-1))
        vecs.append(v)
    nullsp = PETSc.NullSpace().create(constant=False, vectors=vecs, comm=comm)

    def gather(v):
        scatter.scatter(v, xfull, addv=PETSc.InsertMode.INSERT_VALUES,
                        mode=PETSc.ScatterMode.FORWARD)
        return xfull.getArray(readonly=True)

    def objgrad(tao, xv, g):
        V, grad = prob.evaluate(gather(xv))
        g.setArray(grad[lo * df:hi * df])
        return V

    def hessian(tao, xv, Hm, Pm):
        A = prob.hessian_rows(gather(xv))
        Hm.setPreallocationCSR((A.indptr.astype(PETSc.IntType), A.indices.astype(PETSc.IntType),
                                A.data))
        Hm.assemble()
        if prob.shift:
            Hm.shift(prob.shift)
        Hm.setNullSpace(nullsp)

    state = {}
    N_particles = system.N

    def user_done(V, res):
        """The caller's extra stopping rules: energy below vstop, relative residual."""
        if vstop >= 0 and V / N_particles <= vstop:
            return True
        if ftol_rel > 0:
            fr = prob._fr if getattr(prob, "_fr", None) is not None else system.forces()
            m = fr.s < 1.0
            if m.any():
                fmean = system.eps * float(np.mean(1.0 - fr.s[m])) / (
                    2.0 * float(np.mean(system.semi_axes[:, 1])))
                return res <= ftol_rel * fmean
        return False

    def converged_test(tao):
        its = tao.getIterationNumber()
        V, _ = prob.evaluate(gather(tao.getSolution()))
        res = prob.residual()
        gnorm = tao.getSolutionStatus()[2]
        total = state["its0"] + its
        if monitor is not None:
            monitor(dict(stage=state["stage"], method=state["method"], round=state["round"],
                         iteration=total, energy=V, residual=res, gnorm=gnorm))
        if its == 0 or res < state["best"]:
            state["best"], state["best_it"] = res, its
        gatol, grtol, gttol = tao.getTolerances()
        reason, mark = R.CONTINUE_ITERATING, None
        if not (np.isfinite(V) and np.isfinite(res)):
            reason = R.DIVERGED_NAN
        elif res < ftol or res < state["target"] or user_done(V, res):   # target: 1st stage end
            reason, mark = R.CONVERGED_USER, _DONE
        elif gatol > 0 and gnorm <= gatol:
            reason = R.CONVERGED_GATOL
        elif grtol > 0 and V != 0 and gnorm / abs(V) <= grtol:
            reason = R.CONVERGED_GRTOL
        elif gttol > 0 and state["g0"] is not None and gnorm <= gttol * state["g0"]:
            reason = R.CONVERGED_GTTOL
        elif total >= state["budget"]:
            reason, mark = R.DIVERGED_MAXITS, _BUDGET
        elif 0 <= state["max_funcs"] <= prob.n_evals:
            reason = R.DIVERGED_MAXFCN
        elif state["round_its"] and its >= state["round_its"]:
            reason, mark = R.CONVERGED_USER, _ROUND
        elif prob.d == 3 and prob.rotation_max() > max_rotation:
            reason, mark = R.CONVERGED_USER, _ROTATION
        elif state["stall"] and its - state["best_it"] >= state["stall"]:
            reason, mark = R.CONVERGED_USER, _STALL
        if its == 0:
            state["g0"] = gnorm
        state["mark"] = mark
        tao.setConvergedReason(reason)

    def finish(reason, message):
        state["reason"], state["message"] = reason, message

    def run_stage(stage, tao_type, prefix, target, r_its, stall):
        """Rounds of one TAO type until done, budget, no progress or a hard failure."""
        tao = PETSc.TAO().create(comm=comm)
        if prefix:
            tao.setOptionsPrefix(prefix)
        tao.setType(tao_type)
        tao.setObjectiveGradient(objgrad, gvec)
        tao.setHessian(hessian, H, H)     # unused by first-order types
        tao.setConvergenceTest(converged_test)
        tao.setTolerances(gatol=0.0, grtol=0.0, gttol=0.0)
        tao.setMaximumIterations(max(budget, 1))
        tao.setMaximumFunctionEvaluations(-1)
        tao.setFromOptions()
        actual = tao.getType()
        max_funcs = tao.getMaximumFunctionEvaluations()    # -1 unless -tao_max_funcs is given
        stale = 0
        try:
            while True:
                prob.reanchor()
                V0, _ = prob.evaluate(prob._v)
                res0 = prob.residual()
                if res0 < ftol or res0 < target or user_done(V0, res0):
                    return finish("CONVERGED_USER", "residual < ftol" if res0 < ftol else
                                  "residual < newton_switch or a user rule")
                if state["its0"] >= budget:
                    return finish("DIVERGED_MAXITS", f"iteration budget {budget} used")
                if state["round"] >= max_rounds:
                    return finish("DIVERGED_USER", f"max_rounds {max_rounds} used")
                state.update(stage=stage, method=actual, target=target, round_its=r_its,
                             g0=None, mark=None, budget=budget, best=np.inf, best_it=0,
                             stall=stall, max_funcs=max_funcs)
                x.set(0.0)
                tao.setSolution(x)
                tao.setMaximumIterations(max(budget - state["its0"], 1))
                tao.solve()
                its = tao.getIterationNumber()
                reason = int(tao.getConvergedReason())
                V1, _ = prob.evaluate(gather(x).copy())   # leaves the system at the solution
                res1 = prob.residual()
                state["its0"] += its
                state["round"] += 1
                rname = reason_names.get(reason, str(reason))
                mark = state["mark"]
                state["history"].append((actual, its, rname if mark is None else
                                         f"{rname}:{mark}", V1, res1))
                if mark == _DONE:
                    return finish(rname, "residual < ftol" if res1 < ftol else
                                  "residual < newton_switch")
                if mark == _BUDGET or reason == int(R.DIVERGED_MAXITS):
                    return finish("DIVERGED_MAXITS", f"iteration budget {budget} used")
                if reason in (int(R.DIVERGED_NAN), int(R.DIVERGED_MAXFCN)):
                    return finish(rname, f"TAO {actual}: {rname}")
                if reason > 0 and mark is None:        # a user tolerance (-tao_gatol, ...)
                    return finish(rname, f"TAO {actual}: {rname}")
                progress = its > 0 and ((res1 < 0.5 * res0)
                                        or (V1 < V0 - 1e-12 * max(abs(V0), 1e-300)))
                stale = 0 if progress else stale + 1
                if mark is None and its == 0:
                    # TAO stopped on its own at once: another round would repeat it
                    return finish(rname, f"TAO {actual}: {rname} without a step")
                if stale >= (1 if mark == _STALL else 2):
                    return finish("DIVERGED_USER", f"no progress in {stale} round(s) (round-off "
                                  f"floor?); last round: {state['history'][-1][2]}")
        finally:
            tao.destroy()

    state.update(its0=0, round=0, history=[], stage="", method=method, target=0.0,
                 round_its=0, g0=None, mark=None, budget=budget, best=np.inf, best_it=0,
                 stall=0, max_funcs=-1, reason=None, message="")
    try:
        if newton:
            prob.evaluate(prob._v)
            if prob.residual() > newton_switch:
                run_stage("first-order", first_order, "pre_", newton_switch, 0, 0)
        run_stage("main", method, None, 0.0, round_its, stall_its if newton else 0)
    finally:
        for k in added:
            opts.delValue(k)
        for k, v in saved.items():
            opts.setValue(k, v)
        for obj in (x, gvec, xfull, scatter, H, nullsp):
            if obj is not None:
                obj.destroy()
    V, _ = prob.evaluate(prob._v)
    res = prob.residual()
    prob.reanchor()
    return TaoResult(converged=bool(res < ftol), reason=state["reason"], message=state["message"],
                     iterations=int(state["its0"]), energy=float(V), residual=res,
                     wall_time=time.perf_counter() - t0, method=method, rounds=state["round"],
                     evaluations=prob.n_evals, hessians=prob.n_hess, history=state["history"])
