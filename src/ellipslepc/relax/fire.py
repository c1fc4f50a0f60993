"""Energy minimisation at fixed box and particle sizes: FIRE with rotational DOFs, in Numba.

FIRE (Bitzek et al., PRL 97, 170201 (2006), with the FIRE 2.0 half-step correction of Guenole et
al., Comput. Mater. Sci. 175, 109584 (2020)) runs on the generalised coordinates of
:mod:`ellipslepc.core.geometry`: translations and rotations, with masses m and moments of inertia I.
Velocity mixing uses the mass-weighted metric (sqrt(m) v and F / sqrt(m)), so translations and
rotations are mixed consistently.  The whole loop (frames, pair forces, integration) is one Numba
call; it hands control back to Python when the Verlet list must be rebuilt, every PROGRESS_STEPS
steps, and at least every CHUNK_SECONDS of compiled work (so that SIGINT/SIGTERM, which Python
handles only between calls, end a run within a fraction of a second; a return that is not a
rebuild leaves the state untouched, so the result is bitwise the same).  With an MPI
communicator of several ranks (``fire_minimize(comm=...)``) the step loop runs in Python around the
same compiled parts: each rank owns the particles of one slab of the box and evaluates the pairs
that touch them (:class:`_Share`), the forces of the owned particles are gathered on every rank
(an Allgatherv), and every rank integrates the whole (replicated) configuration.  The forces are
bitwise those of one rank, so the trajectory does not depend on the number of ranks.

Stopping rules (whichever comes first):
  * residual = max_i max(|F_i|, |T_i| / B_i) <= max(ftol, ftol_rel * mean contact force);
  * V/N <= vstop (the protocol's "unjammed" test, paper Sec. II B);
  * |V_{t+1} - V_t| / V_t <= dvtol between successive FIRE steps t, t + 1 (the paper's
    energy-change rule of Sec. II B, with dvtol = V_tol; off at dvtol = 0, the default);
  * maxsteps.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from .. import jitcache
from ..core import geometry as geo
from ..core.packing import default_inertia
from ..mechanics.assembly import assemble
from ..mechanics import potential

CONVERGED, UNJAMMED, MAXSTEPS, REBUILD, ENERGY_CHANGE, FLOOR = 0, 1, 2, 3, 4, 5
STATUS = {CONVERGED: "converged", UNJAMMED: "energy below vstop", MAXSTEPS: "maxsteps",
          REBUILD: "rebuild", ENERGY_CHANGE: "energy change below dvtol",
          FLOOR: "round-off floor"}

#: the `count` of the force kernel when every pair counts (one rank: all of them)
ALL = np.empty(0, dtype=np.uint8)

# FIRE parameters (Bitzek 2006 defaults)
N_MIN, F_INC, F_DEC, ALPHA0, F_ALPHA = 5, 1.1, 0.5, 0.1, 0.99


def _make_fire(d, dr):
    df = d + dr
    n = 2 * df

    @njit(cache=True)
    def frames(mu, semi, Q, dQ):
        """Q and dQ of every particle (geometry's kernel; d2Q is not needed for forces)."""
        geo.frames_into(mu, semi, Q, dQ, np.empty((1, dr, dr, d, d)), d, False)

    @njit(cache=True)
    def forces(pos, box, Q, dQ, d2Q, pairs, lam, model, eps, F, grad, h, W, V, wf, count):
        """V, generalised forces F (N, d_f), number of contacts and sum of |contact force|, from
        every pair of `pairs`, in its order.  count: empty (every pair counts), or per pair
        whether its V, contact and force magnitude enter the three sums (an MPI rank's share,
        see _Share); F always gets every pair's forces."""
        for k in range(F.shape[0]):
            for m in range(df):
                F[k, m] = 0.0
        E = 0.0
        nc = 0
        fsum = 0.0
        every = count.shape[0] == 0
        for k in range(pairs.shape[0]):
            i = pairs[k, 0]
            j = pairs[k, 1]
            geo.load_separation(pos, box, i, j, V, d)
            s, lk, _ = geo.pair_kernel_d(i, j, Q, dQ, d2Q, lam[k], model, 1, 1.0, grad, 0, h, W,
                                         V, wf, d, dr)
            lam[k] = lk
            if s < 1.0:
                e, w = potential.pair_force(F, i, j, s, eps, grad, 0, df)
                if not (every or count[k] != 0):
                    continue
                E += e
                nc += 1
                fx = 0.0
                for p in range(d):
                    fx += grad[0, p] ** 2
                fsum += w * np.sqrt(fx)
        return E, nc, fsum

    @njit(cache=True)
    def rotate(mu, k, w, e1, e2, ax):
        """mu_k <- exp([w]x) mu_k with w the rotation increment (geometry's exp map)."""
        geo.exp_map(mu, k, w, e1, e2, ax, mu, d, False)

    @njit(cache=True, inline="always")
    def move_one(pos, mu, vel, dt, k, e1, e2, wbuf, om, ax):
        """Particle k: x += dt v; rotation by dt omega, omega carried into the new tangent basis
        (3D)."""
        for p in range(d):
            pos[k, p] += dt * vel[k, p]
        for u in range(dr):
            wbuf[u] = dt * vel[k, d + u]
        if d == 3:
            geo.tangent_of(mu, k, e1, e2)
            for p in range(3):
                om[p] = vel[k, 3] * e1[p] + vel[k, 4] * e2[p]
            rotate(mu, k, wbuf, e1, e2, ax)
            geo.tangent_of(mu, k, e1, e2)
            vel[k, 3] = om[0] * e1[0] + om[1] * e1[1] + om[2] * e1[2]
            vel[k, 4] = om[0] * e2[0] + om[1] * e2[1] + om[2] * e2[2]
        else:
            rotate(mu, k, wbuf, e1, e2, ax)

    @njit(cache=True)
    def move(pos, mu, vel, dt, e1, e2, wbuf, om, ax):
        """x += dt v; rotations by dt omega, carrying omega into the new tangent basis (3D)."""
        for k in range(pos.shape[0]):
            move_one(pos, mu, vel, dt, k, e1, e2, wbuf, om, ax)

    @njit(cache=True)
    def workspace(N):
        """Frames and kernel scratch shared by the FIRE and MD loops."""
        return (np.empty((N, d, d)), np.empty((N, dr, d, d)), np.zeros((1, dr, dr, d, d)),
                np.empty((1, n)), np.empty((n, n)), np.empty((5, d, d)),
                np.empty((6 + 2 * dr, d)), np.empty(n), np.empty(3), np.empty(3), np.empty(2),
                np.empty(3), np.empty(3))

    @njit(cache=True)
    def max_residual_rows(F, semi, rows):
        """max over i in rows of max(|F_i|, |T_i| / B_i)."""
        res = 0.0
        for r in range(rows.shape[0]):
            k = rows[r]
            ft = 0.0
            for p in range(d):
                ft += F[k, p] ** 2
            tt = 0.0
            for u in range(dr):
                tt += F[k, d + u] ** 2
            r1 = max(np.sqrt(ft), np.sqrt(tt) / semi[k, 1])
            if r1 > res:
                res = r1
        return res

    @njit(cache=True)
    def max_residual(F, semi):
        """max_i max(|F_i|, |T_i| / B_i)."""
        return max_residual_rows(F, semi, np.arange(F.shape[0]))

    @njit(cache=True)
    def moved_far(pos, ref, box, half2):
        """Has any particle moved by more than sqrt(half2) since the Verlet list was built?"""
        for k in range(pos.shape[0]):
            dd = 0.0
            for p in range(d):
                x = pos[k, p] - ref[k, p]
                x -= box[p] * np.rint(x / box[p])
                dd += x * x
            if dd > half2:
                return True
        return False

    @njit(cache=True)
    def stop_rule(res, E, E_prev, nc, fsum, N, ftol, ftol_rel, vstop, dvtol, steps, maxsteps):
        """The stopping rules of the module docstring: CONVERGED, UNJAMMED, ENERGY_CHANGE,
        MAXSTEPS or -1.  E_prev: V of the previous step (NaN at the first evaluation)."""
        fmean = fsum / nc if nc > 0 else 0.0
        if res <= max(ftol, ftol_rel * fmean):
            return CONVERGED
        if E / N <= vstop:
            return UNJAMMED
        if dvtol > 0.0 and E_prev == E_prev and abs(E - E_prev) <= dvtol * E_prev:
            return ENERGY_CHANGE
        if steps >= maxsteps:
            return MAXSTEPS
        return -1

    # One FIRE step, in three parts that act on the particles `rows` (every particle in one
    # process; an MPI rank's own ones, _fire_mpi) between the sums over all particles that
    # FIRE needs: each sum is taken per particle first and then over the particles in their
    # order (ordered_sum), so that a rank count only changes who computes a term, never the
    # order of the additions: the trajectory is bitwise that of one process.

    @njit(cache=True)
    def power_rows(F, vel, rows, out):
        """out[k] = F_k . v_k for k in rows (the terms of P)."""
        for r in range(rows.shape[0]):
            k = rows[r]
            p_ = 0.0
            for m in range(df):
                p_ += F[k, m] * vel[k, m]
            out[k] = p_

    @njit(cache=True)
    def ordered_sum(x):
        t = 0.0
        for k in range(x.shape[0]):
            t += x[k]
        return t

    @njit(cache=True)
    def fire_scalars(P, st, dtmax, prm):
        """FIRE's dt / alpha / N_pos update from P; st [dt, alpha, npos, ...] updated in place.
        Returns whether the step is undone by half (P <= 0, FIRE 2.0) and velocities zeroed."""
        if P > 0.0:
            st[2] += 1
            if st[2] > prm[0]:
                st[0] = min(st[0] * prm[1], dtmax)
                st[1] *= prm[4]
            return False
        st[2] = 0
        st[0] = st[0] * prm[2]
        st[1] = prm[3]
        return True

    @njit(cache=True)
    def kick_rows(pos, mu, vel, F, minv, rows, dt, undo, vn, fn, e1, e2, wbuf, om, ax):
        """(undo: half a step back, v = 0), then v += dt F / m; vn[k], fn[k] the terms of
        |v|^2_m and |F|^2_{1/m}, for k in rows."""
        for r in range(rows.shape[0]):
            k = rows[r]
            if undo:
                move_one(pos, mu, vel, -0.5 * dt, k, e1, e2, wbuf, om, ax)
                for m in range(df):
                    vel[k, m] = 0.0
            a = 0.0
            b = 0.0
            for m in range(df):
                vel[k, m] += dt * F[k, m] * minv[k, m]
                a += vel[k, m] ** 2 / minv[k, m]
                b += F[k, m] ** 2 * minv[k, m]
            vn[k] = a
            fn[k] = b

    @njit(cache=True)
    def mix_move_rows(pos, mu, vel, F, minv, rows, alpha, c, mix, dt, e1, e2, wbuf, om, ax):
        """FIRE's velocity mixing (when `mix`) and the move, for k in rows."""
        for r in range(rows.shape[0]):
            k = rows[r]
            if mix:
                for m in range(df):
                    vel[k, m] = (1.0 - alpha) * vel[k, m] + c * F[k, m] * minv[k, m]
            move_one(pos, mu, vel, dt, k, e1, e2, wbuf, om, ax)

    @njit(cache=True)
    def fire_step(pos, mu, vel, F, minv, st, dtmax, prm, e1, e2, wbuf, om, ax, rows, pb, vb,
                  fb):
        """One FIRE step of every particle (velocity mixing, dt/alpha update, move).
        st: [dt, alpha, npos, steps]; prm: [N_min, f_inc, f_dec, alpha0, f_alpha]; rows: every
        particle; pb, vb, fb: (N,) scratch for the per-particle terms of the sums."""
        power_rows(F, vel, rows, pb)
        undo = fire_scalars(ordered_sum(pb), st, dtmax, prm)
        dt = st[0]
        kick_rows(pos, mu, vel, F, minv, rows, dt, undo, vb, fb, e1, e2, wbuf, om, ax)
        vn = ordered_sum(vb)
        fn = ordered_sum(fb)
        c = st[1] * np.sqrt(vn / fn) if fn > 0.0 else 0.0
        mix_move_rows(pos, mu, vel, F, minv, rows, st[1], c, fn > 0.0, dt, e1, e2, wbuf, om, ax)
        st[3] += 1

    @njit(cache=True)
    def run(pos, mu, semi, box, pairs, lam, minv, ref, skin, model, eps, vel, st, maxsteps,
            ftol, ftol_rel, vstop, dvtol, dtmax, F, prm):
        """FIRE steps until a stopping rule or a needed rebuild.

        st (float array): [dt, alpha, npos, steps_done, resume, V, n_c, sum f, V_prev]; updated
        in place.  A MAXSTEPS return stores the last evaluation (F, V, n_c, sum f) and sets
        resume, so that the next call carries on without evaluating the forces again (a second
        evaluation at the same point would differ in round-off: the PW lambda is warm-started).
        V_prev (the energy of the step before, for dvtol; NaN before the first step) is set just
        before each step, so that a resumed call tests the same pair of energies again.
        minv (N, d_f): inverse masses/inertias.  Returns (status, V, residual, n_contacts).
        """
        N = pos.shape[0]
        Q, dQ, d2Q, grad, h, W, V, wf, e1, e2, wbuf, om, ax = workspace(N)
        half2 = (0.5 * skin) ** 2
        status = MAXSTEPS
        E = 0.0
        res = 0.0
        nc = 0
        fsum = 0.0
        resume = st[4] != 0.0
        st[4] = 0.0
        rows = np.arange(N)
        pb, vb, fb = np.empty(N), np.empty(N), np.empty(N)
        while True:
            if resume:
                E, nc, fsum = st[5], int(st[6]), st[7]
                resume = False
            else:
                frames(mu, semi, Q, dQ)
                E, nc, fsum = forces(pos, box, Q, dQ, d2Q, pairs, lam, model, eps, F, grad, h,
                                     W, V, wf, ALL)
            res = max_residual_rows(F, semi, rows)
            stop = stop_rule(res, E, st[8], nc, fsum, N, ftol, ftol_rel, vstop, dvtol, st[3],
                             maxsteps)
            if stop >= 0:
                status = stop
                if stop == MAXSTEPS:
                    st[4], st[5], st[6], st[7] = 1.0, E, nc, fsum
                break
            st[8] = E
            fire_step(pos, mu, vel, F, minv, st, dtmax, prm, e1, e2, wbuf, om, ax, rows, pb, vb,
                      fb)
            if moved_far(pos, ref, box, half2):     # the Verlet list must be rebuilt
                status = REBUILD
                break
        return status, E, res, nc

    @njit(cache=True)
    def run_md(pos, mu, semi, box, pairs, lam, minv, ref, skin, model, eps, vel, st, maxsteps,
               ktol, gamma, dt, F, window, res_floor):
        """Damped MD, paper Eqs. 3-4 (m r'' = F - b_r v, I theta'' = T - b_theta theta', with
        b = gamma m, gamma I), by velocity Verlet with the damping treated implicitly.  Stops when
        K/N < ktol (CONVERGED), or at the round-off floor (FLOOR): K has not halved over the
        last `window` steps (window > 0) while the residual is <= res_floor.
        st: [resume, V, n_c, steps, K_ref, step_ref, K]: a MAXSTEPS return stores the last
        evaluation (F, V, n_c) and sets resume, so that the next call carries on without
        evaluating the forces again (as in run); K_ref is K at step step_ref, the start of the
        current window, and K the kinetic energy after the last step.
        Returns (status, V, residual, nc)."""
        N = pos.shape[0]
        Q, dQ, d2Q, grad, h, W, V, wf, e1, e2, wbuf, om, ax = workspace(N)
        steps = int(st[3])
        half2 = (0.5 * skin) ** 2
        E = 0.0
        nc = 0
        if st[0] != 0.0:
            E, nc = st[1], int(st[2])
            st[0] = 0.0
        else:
            frames(mu, semi, Q, dQ)
            E, nc, fsum = forces(pos, box, Q, dQ, d2Q, pairs, lam, model, eps, F, grad, h, W, V,
                                 wf, ALL)
        status = MAXSTEPS
        damp = 1.0 / (1.0 + 0.5 * dt * gamma)
        while steps < maxsteps:
            for k in range(N):
                for m in range(df):
                    vel[k, m] += 0.5 * dt * (F[k, m] * minv[k, m] - gamma * vel[k, m])
            move(pos, mu, vel, dt, e1, e2, wbuf, om, ax)
            frames(mu, semi, Q, dQ)
            E, nc, fsum = forces(pos, box, Q, dQ, d2Q, pairs, lam, model, eps, F, grad, h, W, V,
                                 wf, ALL)
            K = 0.0
            for k in range(N):
                for m in range(df):
                    vel[k, m] = (vel[k, m] + 0.5 * dt * F[k, m] * minv[k, m]) * damp
                    K += 0.5 * vel[k, m] ** 2 / minv[k, m]
            steps += 1
            st[6] = K
            if K / N < ktol:
                status = CONVERGED
                break
            if window > 0 and steps - st[5] >= window:
                if K > 0.5 * st[4] and max_residual(F, semi) <= res_floor:
                    status = FLOOR
                    break
                st[4] = K
                st[5] = steps
            if moved_far(pos, ref, box, half2):
                status = REBUILD
                break
        if status == MAXSTEPS:
            st[0], st[1], st[2] = 1.0, E, nc
        res = max_residual(F, semi)
        st[3] = steps
        return status, E, res, nc

    @njit(cache=True)
    def frames_rows(mu, semi, Q, dQ, rows):
        """Q and dQ of the particles `rows` (bitwise frames' values)."""
        geo.frames_rows_into(mu, semi, Q, dQ, rows, d)

    parts = dict(frames=frames, frames_rows=frames_rows, forces=forces,
                 max_residual_rows=max_residual_rows, stop_rule=stop_rule, moved_far=moved_far,
                 workspace=workspace, power_rows=power_rows, ordered_sum=ordered_sum,
                 fire_scalars=fire_scalars, kick_rows=kick_rows, mix_move_rows=mix_move_rows)
    jitcache.name_kernels(locals(), f"relax.fire.{d}d")
    return run, run_md, parts


_FIRE = {}
_MD = {}
_PARTS = {}
_FIRE[2], _MD[2], _PARTS[2] = _make_fire(2, 1)
_FIRE[3], _MD[3], _PARTS[3] = _make_fire(3, 2)


@dataclass
class MinResult:
    status: str
    converged: bool      # residual criterion met (or energy below vstop when that was asked)
    steps: int
    energy: float
    residual: float      # max_i max(|F_i|, |T_i|/B_i), absolute
    n_contacts: int
    rebuilds: int
    wall_time: float
    kinetic: float = float("nan")    # damped MD: K/N at the stop (paper's K_tol criterion)
    gamma: float = float("nan")      # damped MD: the damping rate b_r / m = b_theta / I used
    n_negative: int = -1             # relax: negative eigenvalues of M at the end (-1: unchecked)
    escapes: int = 0                 # relax: moves down from a saddle (relax.stability)


def inverse_masses(mass, inertia, dim):
    df = geo.dof_per_particle(dim)
    minv = np.empty((len(mass), df))
    minv[:, :dim] = 1.0 / np.asarray(mass, dtype=float)[:, None]
    minv[:, dim:] = 1.0 / np.asarray(inertia, dtype=float)[:, None]
    return minv


def _dynamics(system, mass, inertia):
    """(mass, inertia, per-DOF inverse masses, contact time 2 B_min sqrt(m_min / eps)) of FIRE
    and damped MD: unit masses and the default moments of inertia where mass / inertia are
    None."""
    if mass is None:
        mass = np.ones(system.N)
    if inertia is None:
        inertia = default_inertia(mass, system.semi_axes, system.dim)
    minv = inverse_masses(mass, inertia, system.dim)
    tc = 2.0 * system.semi_axes[:, 1].min() * np.sqrt(np.min(mass) / system.eps)
    return mass, inertia, minv, tc


#: default dt_max of FIRE in units of the stiffest contact's time 2 B_min sqrt(m_min / eps).
#: 0.1 was the first choice; a scan on 2D N = 1e3 / 1e4 random overlapping starts at phi = 0.92
#: (to 1e-4 of the mean contact force) took 25,433 / 37,231 steps at 0.1 and 3,520 / 15,577
#: at 0.4 (0.2: 11,077, 0.5: 2,635, 0.6: 3,917, 0.8: 19,699, 1.0: 71,224 at N = 1e3);
#: above about 0.6 the integration is near its stability limit and FIRE keeps restarting.
DT_MAX = 0.4


# FIRE returns to Python at least this often (to report progress); a return that is not a
# Verlet rebuild leaves the state untouched, so the result does not depend on it.
PROGRESS_STEPS = 1000

#: the longest stretch of compiled FIRE / MD steps between two returns to Python (seconds):
#: Python runs its signal handlers only between calls, so this bounds how long SIGINT/SIGTERM wait.
CHUNK_SECONDS = 0.25


class _Chunks:
    """Step budgets for the compiled loops: as many steps as the measured rate fits into
    CHUNK_SECONDS (the first call, which may compile, gets a few)."""

    def __init__(self):
        self.steps = 8

    def stop(self, done, limit):
        """The step count at which the next call returns, at most ``limit``."""
        return min(int(limit), int(done) + self.steps)

    def measured(self, steps, seconds):
        if steps > 0:
            rate = steps / max(seconds, 1e-6)
            self.steps = int(min(max(1.0, CHUNK_SECONDS * rate), 1e9))


def fire_minimize(system, mass=None, inertia=None, ftol=1e-13, ftol_rel=0.0, vstop=-1.0,
                  maxsteps=1_000_000, dtmax=None, dt0=None, comm=None, params=None,
                  progress=None, dvtol=0.0):
    """Minimise the energy of a :class:`~ellipslepc.mechanics.potential.System` in place with FIRE.

    ftol: absolute residual target; ftol_rel: relative to the mean contact force; vstop: stop
    when V/N <= vstop; dvtol > 0: stop when |V_{t+1} - V_t| / V_t <= dvtol between two
    successive steps (status "energy change below dvtol"; the paper's rule, Sec. II B, with
    vstop = dvtol = V_tol: relax.driver's stop = "vtol").  dtmax defaults to
    DT_MAX * 2 B_min * sqrt(m_min / eps) (DT_MAX = 0.4: 0.4 / sqrt(k_max), k_max =
    eps / (2 B_min)^2 the stiffest contact).
    params: FIRE's (N_min, f_inc, f_dec, alpha0, f_alpha), default Bitzek et al.'s.
    comm: an mpi4py communicator with more than one rank: every rank holds the whole
      configuration, computes the frames of the particles of its slab of the box (_Share) and
      of their ghosts, the pair forces on its particles, and integrates them; the per-particle
      terms of FIRE's sums and the moved particles are gathered each step, so every rank keeps
      the same configuration, bitwise that of one rank.  Call collectively with the same system
      on every rank.
    progress: called as progress("fire", steps, V/N, residual, (position, orientation)) every
      PROGRESS_STEPS steps (the arrays are FIRE's live state: copy them to keep them).
    """
    t0 = time.perf_counter()
    N, dim = system.N, system.dim
    mass, inertia, minv, tc = _dynamics(system, mass, inertia)
    if dtmax is None:
        dtmax = DT_MAX * tc
    prm = np.array((N_MIN, F_INC, F_DEC, ALPHA0, F_ALPHA) if params is None else params,
                   dtype=float)
    st = np.array([dtmax / 10.0 if dt0 is None else dt0, prm[3], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                   np.nan])
    vel = np.zeros((N, system.d_f))
    F = np.empty((N, system.d_f))
    pos = system.position.copy()
    mu = system.orientation.copy()
    builds0 = system.n_builds
    if comm is not None and comm.Get_size() > 1:
        status, E, res, nc = _fire_mpi(system, pos, mu, minv, vel, st, int(maxsteps),
                                       float(ftol), float(ftol_rel), float(vstop),
                                       float(dvtol), float(dtmax), F, prm, comm, progress)
    else:
        run = _FIRE[dim]
        chunks = _Chunks()
        while True:
            stop = chunks.stop(st[3], min(int(maxsteps),
                                          (int(st[3]) // PROGRESS_STEPS + 1) * PROGRESS_STEPS))
            s0, t1 = int(st[3]), time.perf_counter()
            status, E, res, nc = run(pos, mu, system.semi_axes, system.box, system.pairs,
                                     system.lam, minv, system.verlet.position_at_build,
                                     system.skin, system.model, system.eps, vel, st,
                                     stop, float(ftol), float(ftol_rel), float(vstop),
                                     float(dvtol), float(dtmax), F, prm)
            chunks.measured(int(st[3]) - s0, time.perf_counter() - t1)
            if status == MAXSTEPS and st[3] < maxsteps:
                # only a chunk or progress stop: pos, mu, vel and st carry on unchanged
                if progress is not None and int(st[3]) % PROGRESS_STEPS == 0:
                    progress("fire", int(st[3]), E / N, res, (pos, mu))
                continue
            system.set_configuration(pos % system.box, mu)
            pos = system.position.copy()
            mu = system.orientation.copy()
            if status != REBUILD:
                break
            if progress is not None and int(st[3]) % PROGRESS_STEPS == 0:
                progress("fire", int(st[3]), E / N, res, (pos, mu))
    conv = status == CONVERGED or (status == UNJAMMED and vstop >= 0) or \
        status == ENERGY_CHANGE
    return MinResult(STATUS[status], conv, int(st[3]), float(E), float(res), int(nc),
                     system.n_builds - builds0, time.perf_counter() - t0)


@njit(cache=True)
def _take_rows(src, idx, out):
    """out[k] = src[idx[k]] (the owned rows, contiguous for the gather)."""
    for k in range(idx.shape[0]):
        for m in range(src.shape[1]):
            out[k, m] = src[idx[k], m]


@njit(cache=True)
def _put_rows(src, idx, out):
    """out[idx[k]] = src[k] (the gathered rows back in particle order)."""
    for k in range(idx.shape[0]):
        for m in range(src.shape[1]):
            out[idx[k], m] = src[k, m]


class _Share:
    """One rank's share of FIRE under MPI (owner computes and integrates).

    The box is cut into `size` slabs along x; a rank owns the particles whose centre lies in
    its slab (at the time of the share, made after every Verlet rebuild) and evaluates every
    candidate pair that touches one of them (pairs across a slab boundary are evaluated by both
    ranks: the ghosts), in the order of the pair list.  Each owned particle thus receives its
    pair forces in the same order as in a one-rank run, so that after the gather every rank
    holds forces bitwise equal to the serial ones: FIRE's trajectory does not depend on the
    rank count.  V, the contact count and the force sum count each pair once (on the rank that
    owns its first particle) and are summed by an Allreduce.
    """

    def __init__(self, system, comm):
        size, rank = comm.Get_size(), comm.Get_rank()
        x = system.position[:, 0]
        owner = np.minimum((x * (size / system.box[0])).astype(np.int64), size - 1)
        pairs = system.pairs
        o0, o1 = owner[pairs[:, 0]], owner[pairs[:, 1]]
        self.index = np.flatnonzero((o0 == rank) | (o1 == rank))
        self.pairs = np.ascontiguousarray(pairs[self.index])
        self.lam = system.lam[self.index].copy()
        self.count = (o0[self.index] == rank).astype(np.uint8)
        self.own = np.flatnonzero(owner == rank)
        # the particles whose frames this rank needs: its own and their partners (ghosts)
        self.frame_rows = np.union1d(self.pairs.reshape(-1), self.own)
        self.order = np.argsort(owner, kind="stable")      # particles in gathered order
        self.counts = np.bincount(owner, minlength=size)
        self.comm = comm
        self._buf = {}
        self._send = {}

    def gather(self, local, out):
        """out (N, k) on every rank from each rank's rows of its own particles in `local`."""
        k = out.shape[1]
        if k not in self._buf:
            self._buf[k] = np.empty((len(self.order), k))
            self._send[k] = np.empty((len(self.own), k))
        _take_rows(local, self.own, self._send[k])
        self.comm.Allgatherv(self._send[k], [self._buf[k], self.counts * k])
        _put_rows(self._buf[k], self.order, out)

    def store_lam(self, system):
        """system.lam of every pair, each from the rank that counts it (the serial values)."""
        from mpi4py import MPI
        lam = np.zeros(len(system.pairs))
        c = self.count != 0
        lam[self.index[c]] = self.lam[c]
        self.comm.Allreduce(MPI.IN_PLACE, lam, op=MPI.SUM)
        system.lam[:] = lam


def _fire_mpi(system, pos, mu, minv, vel, st, maxsteps, ftol, ftol_rel, vstop, dvtol, dtmax, F,
              prm, comm, progress=None):
    """FIRE shared out over the ranks of `comm` (see fire_minimize, _Share): each rank computes
    the frames of its particles and their ghosts, the pair forces on its own particles and
    integrates its own particles; the per-particle terms of FIRE's sums and the new positions
    and axes are gathered each step, the velocities at each Verlet rebuild.  Every rank ends
    with the configuration of one process, bitwise."""
    from mpi4py import MPI
    P_ = _PARTS[system.dim]
    forces = P_["forces"]
    N, d = system.N, system.dim
    Q, dQ, d2Q, grad, h, W, V, wf, e1, e2, wbuf, om, ax = P_["workspace"](N)
    semi, box = system.semi_axes, system.box
    half2 = (0.5 * system.skin) ** 2
    red = np.empty(3)
    rmax = np.empty(1)
    status = MAXSTEPS
    E = res = 0.0
    nc = 0
    terms = np.empty((N, 1))          # per-particle terms of P, then of |v|^2 and |F|^2
    terms2 = np.empty((N, 2))
    conf = np.empty((N, 2 * d))       # gathered positions and axes
    share = _Share(system, comm)
    while True:
        P_["frames_rows"](mu, semi, Q, dQ, share.frame_rows)
        e, n_c, fsum = forces(pos, box, Q, dQ, d2Q, share.pairs, share.lam, system.model,
                              system.eps, F, grad, h, W, V, wf, share.count)
        red[:] = (e, n_c, fsum)
        comm.Allreduce(MPI.IN_PLACE, red, op=MPI.SUM)
        rmax[0] = P_["max_residual_rows"](F, semi, share.own)
        comm.Allreduce(MPI.IN_PLACE, rmax, op=MPI.MAX)
        E, nc, fsum, res = float(red[0]), int(round(red[1])), float(red[2]), float(rmax[0])
        status = P_["stop_rule"](res, E, st[8], nc, fsum, N, ftol, ftol_rel, vstop, dvtol, st[3],
                                 maxsteps)
        if status >= 0:
            break
        st[8] = E
        if progress is not None and st[3] > 0 and int(st[3]) % PROGRESS_STEPS == 0:
            progress("fire", int(st[3]), E / N, res, (pos, mu))
        # one FIRE step (fire_step's parts), the sums over all particles in particle order
        own = share.own
        P_["power_rows"](F, vel, own, terms[:, 0])
        share.gather(terms, terms)
        undo = P_["fire_scalars"](P_["ordered_sum"](terms[:, 0]), st, dtmax, prm)
        dt = st[0]
        P_["kick_rows"](pos, mu, vel, F, minv, own, dt, undo, terms2[:, 0], terms2[:, 1], e1,
                        e2, wbuf, om, ax)
        share.gather(terms2, terms2)
        vn = P_["ordered_sum"](terms2[:, 0])
        fn = P_["ordered_sum"](terms2[:, 1])
        c = st[1] * np.sqrt(vn / fn) if fn > 0.0 else 0.0
        P_["mix_move_rows"](pos, mu, vel, F, minv, own, st[1], c, fn > 0.0, dt, e1, e2, wbuf,
                            om, ax)
        st[3] += 1
        conf[:, :d], conf[:, d:] = pos, mu
        share.gather(conf, conf)
        pos[:], mu[:] = conf[:, :d], conf[:, d:]
        if P_["moved_far"](pos, system.verlet.position_at_build, box, half2):
            share.gather(vel, vel)                     # the new owners need the velocities
            share.store_lam(system)
            system.set_configuration(pos % box, mu)     # identical on every rank
            pos = system.position.copy()
            mu = system.orientation.copy()
            share = _Share(system, comm)
    share.gather(vel, vel)
    share.store_lam(system)
    system.set_configuration(pos % box, mu)
    return status, E, res, nc


def force_residual(force, semi_axes, dim):
    """max_i max(|F_i|, |T_i| / B_i), B_i the minor semi-axis: the residual used everywhere."""
    f = np.asarray(force)
    F = np.linalg.norm(f[:, :dim], axis=1)
    T = np.linalg.norm(f[:, dim:], axis=1) / semi_axes[:, 1]
    return float(max(F.max(initial=0.0), T.max(initial=0.0)))


#: damped MD picks its damping from the spectrum of M (dense LAPACK) up to this many DOFs
MD_DENSE_MAX_DOF = 3000

#: eigenvalues of the mass-weighted M below this fraction of the largest count as zero modes
#: (translations, rattlers, trivial rotations: round-off, ~1e-16 of it); quartic-band modes
#: at dphi = 1e-8 are ~1e-9 of it
MD_ZERO_MODE = 1e-12

#: the round-off floor test of damped MD: no halving of K over MD_FLOOR_WINDOW e-folding times
#: of the slowest mode's amplitude, with the residual below MD_FLOOR_RESIDUAL x floor(system)
MD_FLOOR_WINDOW = 10.0
MD_FLOOR_RESIDUAL = 100.0


def floor(system):
    """Scale of the double-precision floor of the residual: |F| from one-ulp position noise."""
    sa = system.semi_axes
    k = system.eps / (2.0 * sa[:, 1].min()) ** 2           # stiffest contact
    return float(k * np.spacing(np.max(system.box)))


def lowest_mode(system, mass, inertia):
    """omega_min^2: the lowest eigenvalue of the mass-weighted dynamical matrix M above
    MD_ZERO_MODE of its largest (dense, up to MD_DENSE_MAX_DOF DOFs); None when larger or when
    M has no positive mode."""
    if system.N * system.d_f > MD_DENSE_MAX_DOF:
        return None
    M = assemble(system, which=("M",), mass=mass, inertia=inertia, mass_weighted=True)["M"]
    w = np.linalg.eigvalsh(M.toarray())
    if not len(w) or w[-1] <= 0.0:
        return None
    w = w[w > MD_ZERO_MODE * w[-1]]
    return float(w[0])


def md_minimize(system, mass=None, inertia=None, ktol=1e-20, gamma=None, dt=None,
                maxsteps=5_000_000):
    """Damped molecular dynamics (paper Eqs. 3-4) until the kinetic energy per particle K/N < ktol.

    The paper integrates with a fifth-order Gear predictor-corrector; this uses velocity Verlet
    with implicit damping, b_r = gamma m, b_theta = gamma I.  t_c = 2 B_min sqrt(m_min / eps)
    (the contact time scale), dt = 0.05 t_c.  Damping (gamma=None): near-critical for the
    lowest mode, gamma = 2 omega_min (omega_min^2 = :func:`lowest_mode` at the start), so that
    every mode decays at least at the rate omega_min; the contact-time damping 1 / t_c leaves
    the soft modes of a packing near jamming overdamped, decaying at omega_min^2 t_c only (2D
    N = 12, alpha = 1.05, dphi = 1e-5: omega_min t_c = 1.2e-3, K/N still 6e-23 after 5e6
    steps; docs/packing.md, "Damped MD").  Without a spectrum (more than MD_DENSE_MAX_DOF DOFs,
    or no positive mode) gamma = 1 / t_c.
    Round-off floor: K cannot fall below the level that the residual's round-off sustains
    (positions resolve only an ulp: K/N ~ 1e-30 for that packing); near-critical damping stops
    with status "round-off floor" once K has not halved for MD_FLOOR_WINDOW / omega_min while
    the residual is at most MD_FLOOR_RESIDUAL x floor(system).  The result's `kinetic` is K/N
    at the stop and `gamma` the damping used.
    """
    t0 = time.perf_counter()
    N, dim = system.N, system.dim
    mass, inertia, minv, tc = _dynamics(system, mass, inertia)
    dt = 0.05 * tc if dt is None else dt
    window = 0
    if gamma is None:
        w2 = lowest_mode(system, mass, inertia)
        if w2 is None:
            gamma = 1.0 / tc
        else:
            gamma = 2.0 * np.sqrt(w2)
            window = int(np.ceil(MD_FLOOR_WINDOW / (0.5 * gamma * dt)))
    res_floor = MD_FLOOR_RESIDUAL * floor(system)
    st = np.zeros(7)
    st[4] = np.inf
    vel = np.zeros((N, system.d_f))
    F = np.empty((N, system.d_f))
    pos, mu = system.position.copy(), system.orientation.copy()
    builds0 = system.n_builds
    chunks = _Chunks()
    while True:
        s0, t1 = int(st[3]), time.perf_counter()
        status, E, res, nc = _MD[dim](pos, mu, system.semi_axes, system.box, system.pairs,
                                      system.lam, minv, system.verlet.position_at_build,
                                      system.skin, system.model, system.eps, vel, st,
                                      chunks.stop(st[3], maxsteps), float(ktol), float(gamma),
                                      float(dt), F, int(window), float(res_floor))
        chunks.measured(int(st[3]) - s0, time.perf_counter() - t1)
        if status == MAXSTEPS and st[3] < maxsteps:
            continue                 # a chunk stop: pos, mu, vel, F and st carry on unchanged
        system.set_configuration(pos % system.box, mu)
        pos, mu = system.position.copy(), system.orientation.copy()
        if status != REBUILD:
            break
    return MinResult(STATUS[status], status == CONVERGED, int(st[3]), float(E), float(res),
                     int(nc), system.n_builds - builds0, time.perf_counter() - t0,
                     kinetic=float(st[6]) / N, gamma=float(gamma))


def residual(system):
    """(force_residual of the current configuration, its ForceResult)."""
    fr = system.forces()
    return force_residual(fr.force, system.semi_axes, system.dim), fr


def apply_displacement(system, u):
    """Move a System by the generalised displacement u (N, d_f): x + u_x, exp-map rotations."""
    d = system.dim
    u = np.asarray(u, dtype=float).reshape(system.N, system.d_f)
    system.set_configuration((system.position + u[:, :d]) % system.box,
                             geo.rotate_orientation(system.orientation, u[:, d:]))


