"""The minimiser driver: :func:`relax` chooses and chains FIRE, Newton, TAO and damped MD.

Contract: :func:`relax` minimises a :class:`~ellipslepc.mechanics.potential.System` in place at
fixed box and sizes and returns a :class:`~ellipslepc.relax.fire.MinResult`; ``minimizer`` is one
of :data:`MINIMIZERS` (docs/packing.md, "Minimisers").  :func:`to_packing` turns a relaxed
system into a :class:`~ellipslepc.core.packing.Packing` with its contact statistics and
residuals; :func:`floor` is the scale of the residual's double-precision floor.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..core.contacts import contact_stats
from ..core.geometry import MODELS
from ..core.packing import Packing
from ..errors import InputError
from ..parallel import init
from .fire import MinResult, fire_minimize, floor, md_minimize, residual
from .newton import newton_polish
from .stability import escape, unstable_direction
from .tao import tao_minimize

#: Verlet skin of the protocol's and relax's systems, in units of B_min (System's default is
#: 0.1): FIRE moves particles far at the start of a minimisation and rebuilt the list every few
#: steps (368 rebuilds in 2000 steps, 2D N = 1e4); 0.3 costs 1-2 % more candidate pairs.
SKIN = 0.3

MINIMIZERS = ("auto", "fire", "cg", "newton", "md", "lbfgs")

#: the minimisers of the jamming protocol's dphi ladder (`ellipslepc pack`, a study's variants):
#: all but lbfgs, which is relax-only (its minimum depends on the rank count)
PROTOCOL_MINIMIZERS = tuple(m for m in MINIMIZERS if m != "lbfgs")

#: how a minimisation ends (docs/packing.md, "Stopping rules"):
#: "floor" (the default): to the round-off floor of the residual (a protocol step: until
#: V/N <= V_tol or a positive-energy minimum is found); "vtol": the paper's rule of Sec. II B,
#: V/N <= V_tol or |V_{t+1} - V_t| / V_t <= V_tol between successive iterations (FIRE steps),
#: whichever comes first, with no Newton polish: V_tol sets the minimiser's accuracy (Fig. 18a)
STOP_RULES = ("floor", "vtol")

#: the minimisers that the "vtol" rule applies to: FIRE is the iteration it counts ("auto"
#: without its Newton polish is FIRE alone); md stops on K_tol, TAO and Newton on residuals
VTOL_MINIMIZERS = ("auto", "fire")

#: contact model name of each integer code of core.geometry (System.model)
MODEL_NAMES = {code: name for name, code in MODELS.items()}

TAO_METHOD = {"cg": "bncg", "newton": "bnls"}   # TAO nonlinear CG; TAO line-search Newton

#: protocol steps: FIRE runs in chunks of this many steps; after each chunk that did not decide
#: the step, Newton's method on the contact network decides it (see relax)
PROTOCOL_FIRE_CHUNK = 3000
#: the Newton iterations after each such chunk
PROTOCOL_NEWTON_MAXIT = 8

#: when the Newton polish stops above its target, FIRE runs for at most these many steps before
#: the next polish (then without a cap, three decades further, as before 2026-12-16): a few
#: hundred steps usually unstick Newton, while FIRE run to 1e-3 of the residual near onset took
#: 178,910 steps on one protocol step of 3D N = 128 (alpha = 1.05, seed 1, phi = 0.655071838)
POLISH_KICKS = (500, 4000, 32000)
#: outside the protocol, after the polish that follows the last, uncapped FIRE: more uncapped
#: cycles (FIRE to FIRE's handover tolerance, then the polish), at most DESCENT_CYCLES, while
#: each lowers V by at least DESCENT_REL of it: the state is still rearranging (a perturbed
#: 10 x 10 tiling of an N = 256 packing went from V/N = 3.55e-7 to 7.5e-8 through all the
#: kicks, and relax gave up after 23 min at a residual of 4.8e-4)
DESCENT_CYCLES, DESCENT_REL = 20, 1e-3

#: a protocol step (vstop, vabove >= 0) whose FIRE reached ftol_rel of the mean contact force at
#: V/N >= ABOVE_FIRE vabove is decided jammed there, without the polish to the floor: on a 3D
#: N = 512 near-sphere onset (alpha = 1.001, seed 2, phi = 0.6359257812, V/N = 1.36e-12)
#: Newton's decrement did not decide the step, and after the 500 / 4,000 / 32,000-step kicks
#: uncapped FIRE crept on for over 20 minutes (docs/packing.md)
ABOVE_FIRE = 10.0

#: saddle escapes of relax (auto and lbfgs, outside the protocol): at most this many times a
#: minimised state whose M has negative eigenvalues is moved down along one and minimised again
ESCAPES = 5


def relax(system, mass, inertia, vstop=-1.0, ftol=1e-15, ftol_rel=1e-4, maxsteps=2_000_000,
          minimizer="auto", ktol=1e-20, comm=None, progress=None, stop="floor", vabove=-1.0,
          vgone=-1.0, escapes=ESCAPES):
    """Minimise `system` in place with `minimizer` (docs/packing.md):

    auto: FIRE to ftol_rel of the mean contact force, then Newton on the exact Hessian to the
    floor (FIRE alone slows down badly near onset, along the flat quartic directions; Newton
    converges in a few iterations from 1e-4); where Newton stops above its target, FIRE runs
    POLISH_KICKS[c] steps (then uncapped) before the next polish, the last FIRE included.
    Outside the protocol (vstop < 0) the polish is convexified (M + tau I where M has negative eigenvalues: down
    from a saddle, not onto it) and stops at the round-off floor once ten steps in a row
    changed V by less than its round-off (newton_polish convexify, floor_stall); fire: FIRE alone to 1e-9 of
    the contact force; cg / newton: TAO bncg / bnls; md: damped MD to K/N < ktol or to the
    round-off floor of K (relax.fire.md_minimize: status "round-off floor", not converged).
    vstop >= 0 (protocol steps): also stop once V/N <= vstop; a configuration without any
    overlap (V = 0 exactly) is returned at once, and FIRE runs in chunks of PROTOCOL_FIRE_CHUNK
    steps, each followed by Newton's method (which either finds the positive-energy minimum, or
    drives V/N below vstop when the overlaps can be removed), so that nearly jammed states need
    not be relaxed by FIRE.
    vabove >= 0 (protocol steps, with vstop; minimizer auto): once FIRE has reached ftol_rel,
    stop with status "energy above vabove" as soon as Newton's decrement shows that the minimum
    lies above V/N = vabove (newton_polish), or at once where V/N >= ABOVE_FIRE vabove there:
    the step is decided as jammed without polishing to the floor.
    comm: an mpi4py communicator; with more than one rank the FIRE pair forces (bitwise the
    one-rank ones), TAO's evaluations and, outside the protocol (vstop < 0), the Newton polish
    (forces, rows of M, MUMPS) are split over the ranks.  A protocol step's polish is
    replicated, so that the protocol takes the one-rank path on any number of ranks.  progress: called
    as progress(stage, step, V/N, residual, config) by FIRE ("fire"), Newton ("newton") and TAO;
    config is (position, orientation) of the live state, or None.
    lbfgs: like auto outside the protocol, with TAO's limited-memory quasi-Newton (lmvm,
    L-BFGS) in place of FIRE as the first stage:
    2.8x less CPU than FIRE from a random overlapping start at 2D N = 1e4, but a 1-ulp change
    of the input moves its minimum by 1e-2 (FIRE: 2e-16), so its result depends on the rank
    count (docs/packing.md, "L-BFGS").
    vgone >= 0 (outside the protocol, vstop < 0; minimizer auto or fire): FIRE, and the Newton
    and FIRE runs of the polish, stop once V/N <= vgone, status "energy below vstop" (no saddle
    check): the packing has unjammed (the dphi ladder: a 2D N = 240 disk packing that unjammed
    at dphi = 1e-3 spent 2,000,000 FIRE steps and 130 s going from V/N = 1e-16 to 1e-33 before;
    the polish of a sliding 3D N = 256 onset window step, 321,896 FIRE steps from V/N = 1.05e-16
    to 5.3e-17).  A minimisation that stays above it is unchanged.
    stop: one of STOP_RULES.  "vtol" (minimizer auto or fire, vstop = V_tol > 0, protocol steps
    and ladder alike) is :func:`vtol_minimize`, the paper's stopping rule.
    escapes (auto and lbfgs, outside the protocol): a converged state where M still has
    negative eigenvalues is a saddle of V (relax.stability): it is moved down along the lowest
    mode and minimised again (FIRE + Newton), up to `escapes` times (0: never checked; above
    stability.CHECK_MAX unknowns it is not checked).  The MinResult's n_negative is the count at
    the end (-1: not checked) and its escapes the moves made.  Returns a MinResult.
    """
    if minimizer not in MINIMIZERS:
        raise InputError(f"minimizer: must be one of {', '.join(MINIMIZERS)}, got {minimizer!r}")
    check_stop(stop, minimizer)
    if stop == "vtol":
        if not vstop > 0:
            raise InputError(f"stop 'vtol': needs V_tol = vstop > 0, got {vstop!r}")
        return vtol_minimize(system, mass, inertia, vstop, ftol=ftol, maxsteps=maxsteps,
                             comm=comm, progress=progress)
    t0 = time.perf_counter()
    if vstop >= 0:
        fr = system.forces()
        if fr.energy == 0.0:          # no overlap at all: exactly unjammed, nothing to do
            return MinResult("energy below vstop", True, 0, 0.0, 0.0, 0, 0,
                             time.perf_counter() - t0)
    first_stage = "fire"
    if minimizer == "lbfgs":
        minimizer, first_stage = "auto", "lmvm"
    if minimizer in TAO_METHOD:
        return _tao_relax(system, TAO_METHOD[minimizer], ftol, maxsteps, vstop,
                          ftol_rel if vstop >= 0 else 0.0, comm=comm, progress=progress)
    if minimizer == "md" and vstop < 0:   # damped MD (Eqs. 3-4) to K/N < ktol
        return md_minimize(system, mass, inertia, ktol=ktol)
    if minimizer == "fire":   # FIRE alone, to 1e-9 of the mean contact force
        r = fire_minimize(system, mass, inertia, ftol=ftol, ftol_rel=1e-9,
                          vstop=vstop if vstop >= 0 else vgone,
                          maxsteps=min(maxsteps, 500_000), comm=comm, progress=progress)
        r.converged = r.status != "maxsteps"
        return r
    N = system.N
    if vstop >= 0:
        # protocol step: FIRE in chunks, Newton decides when FIRE has not
        total = 0
        chunk = PROTOCOL_FIRE_CHUNK
        while True:
            r = fire_minimize(system, mass, inertia, ftol=ftol, ftol_rel=ftol_rel, vstop=vstop,
                              maxsteps=min(chunk, maxsteps - total), comm=comm, progress=progress)
            r.steps += total
            total = r.steps
            if r.status != "maxsteps" or total >= maxsteps:
                break
            # the protocol's decisions stay those of one rank: this polish is replicated (and
            # FIRE's shared forces are bitwise the one-rank ones)
            res, _ = newton_polish(system, ftol=ftol, vstop=vstop, maxit=PROTOCOL_NEWTON_MAXIT,
                                   progress=progress)
            fr = system.forces()
            if fr.energy / N <= vstop:
                r.status, r.converged, r.energy, r.residual = "energy below vstop", True, \
                    fr.energy, res
                r.wall_time = time.perf_counter() - t0
                return r
            if res <= max(ftol, 1e3 * floor(system), ftol_rel * _fmean(system, fr)):
                # a positive-energy minimum (to ftol_rel at least): the step is decided
                r.status, r.converged, r.energy, r.residual = "converged", True, fr.energy, res
                r.wall_time = time.perf_counter() - t0
                return r
            chunk *= 2
    elif first_stage == "lmvm":
        r = _tao_relax(system, "lmvm", ftol, maxsteps, -1.0, ftol_rel, comm=comm,
                       progress=progress)
        fr = system.forces()
        if r.residual <= max(ftol, 1e3 * floor(system), 10.0 * ftol_rel * _fmean(system, fr)):
            r.status, r.converged = "converged", True
        else:       # L-BFGS stopped short (line search, budget): FIRE goes on from there
            more = fire_minimize(system, mass, inertia, ftol=ftol, ftol_rel=ftol_rel,
                                 maxsteps=maxsteps, comm=comm, progress=progress)
            more.steps += r.steps
            r = more
    else:
        r = fire_minimize(system, mass, inertia, ftol=ftol, ftol_rel=ftol_rel,
                          vstop=vstop if vstop >= 0 else vgone, maxsteps=maxsteps, comm=comm,
                          progress=progress)
    if (r.status == "converged" and vstop >= 0 and vabove >= 0
            and r.energy >= ABOVE_FIRE * vabove * N):
        # a protocol step FIRE itself took to ftol_rel, far above the jammed side: decided
        # jammed, as the chunk loop decides a Newton-balanced one (no polish to the floor)
        return _above(r, system, system.forces(), r.residual, t0)
    if r.status == "converged" and r.n_contacts > 0:
        target = max(ftol, 1e3 * floor(system))
        # the V/N at which the polish stops as unjammed: the protocol's vstop, else vgone
        gone = vstop if vstop >= 0 else vgone
        n_kicks = len(POLISH_KICKS)
        v_before = math.inf
        cycle = 0
        while True:
            nr = newton_polish(system, ftol=ftol, vstop=gone, progress=progress,
                               vabove=vabove if vstop >= 0 else -1.0,
                               comm=comm if vstop < 0 else None,
                               convexify=vstop < 0, floor_stall=vstop < 0)
            res = nr.residual
            if nr.status == "above":
                return _above(r, system, system.forces(), res, t0)
            if res <= target or (gone >= 0 and system.energy() / N <= gone):
                break
            v_now = _energy_aside(system) if vstop < 0 and cycle >= n_kicks else math.inf
            if cycle > n_kicks:
                # the polish after the last, uncapped FIRE failed too: give up, unless the
                # state is still descending outside the protocol (DESCENT_CYCLES)
                if not (vstop < 0 and cycle <= n_kicks + DESCENT_CYCLES
                        and v_now < (1.0 - DESCENT_REL) * v_before):
                    break
            # Newton stalled (a contact opening or closing in the step, or a saddle): let FIRE
            # move on, three decades further or for POLISH_KICKS[cycle] steps, then polish again
            # (also after the last, uncapped FIRE: a perturbed 2D N = 4096 tiling ended there
            # at a residual of 9.7e-7, unpolished, and relax failed after 260 s); the FIRE of a
            # descent cycle goes at least to FIRE's handover tolerance (ftol_rel)
            kick = POLISH_KICKS[cycle] if cycle < n_kicks else maxsteps
            fire_tol = max(1e-3 * res, ftol)
            if cycle > n_kicks:
                fire_tol = max(min(fire_tol, ftol_rel * _fmean(system, system.forces())), ftol)
            more = fire_minimize(system, mass, inertia, ftol=fire_tol, ftol_rel=0.0,
                                 maxsteps=min(kick, maxsteps), comm=comm, vstop=gone,
                                 progress=progress)
            r.steps += more.steps
            v_before = v_now
            cycle += 1
        r.residual = res
        r.energy = system.energy()
        below = gone >= 0 and r.energy / N <= gone
        r.converged = res <= target or below
        if below:
            r.status = "energy below vstop"
        if vstop < 0 and escapes > 0 and r.converged and not below:
            r = _stabilise(system, mass, inertia, r, escapes, progress,
                           dict(ftol=ftol, ftol_rel=ftol_rel, maxsteps=maxsteps, comm=comm,
                                progress=progress, vgone=vgone))
    r.wall_time = time.perf_counter() - t0
    return r


def _energy_aside(system):
    """V of `system` without touching its warm-started lambdas: an energy evaluation moves them
    by round-off, and so FIRE's and Newton's later steps, which would change the path of every
    relax that gets here (the descent test of DESCENT_CYCLES only reads V)."""
    lam = system.lam.copy()
    v = system.energy()
    system.lam[:] = lam
    return v


def _stabilise(system, mass, inertia, r, escapes, progress, kwargs):
    """relax's saddle escapes: while M has negative eigenvalues at the minimised state, move
    down along the lowest mode (stability.escape) and relax again (auto, no escapes)."""
    b_min = float(system.semi_axes[:, 1].min())
    moves = 0
    for _ in range(escapes + 1):
        st = unstable_direction(system, mass, inertia)
        r.n_negative = st.n_negative
        if st.stable or st.direction is None or moves >= escapes:
            break
        if escape(system, st.direction, b_min) <= 0.0:
            break                       # no lower energy along it: a round-off saddle
        moves += 1
        if progress is not None:
            progress("escape", moves, system.energy() / system.N, st.lowest, None)
        steps = r.steps
        r = relax(system, mass, inertia, minimizer="auto", escapes=0, **kwargs)
        r.steps += steps
        if not r.converged or r.status == "energy below vstop":
            break
    r.escapes = moves
    return r

def _above(r, system, fr, res, t0):
    """The MinResult of a protocol step decided jammed by Newton's decrement (relax vabove)."""
    r.status, r.converged, r.energy, r.residual = "energy above vabove", True, fr.energy, res
    r.wall_time = time.perf_counter() - t0
    return r


def check_stop(stop, minimizer):
    """InputError (one line) unless `stop` is one of STOP_RULES and fits `minimizer`."""
    if stop not in STOP_RULES:
        raise InputError(f"stop: must be one of {', '.join(STOP_RULES)}, got {stop!r}")
    if stop == "vtol" and minimizer not in VTOL_MINIMIZERS:
        raise InputError(f"stop 'vtol' (the paper's V_tol rule on FIRE steps) needs minimizer "
                         f"{' or '.join(VTOL_MINIMIZERS)}, got {minimizer!r}")


def vtol_minimize(system, mass, inertia, vtol, ftol=1e-15, maxsteps=2_000_000, comm=None,
                  progress=None):
    """The paper's minimisation (Sec. II B) with FIRE as the routine: stop when V/N <= vtol
    (status "energy below vstop") or when the relative energy change between successive FIRE
    steps |V_{t+1} - V_t| / V_t <= vtol (status "energy change below V_tol"), whichever comes
    first; FIRE's residual rule stays only as a backstop at `ftol` (the round-off floor).
    No Newton polish: the packing is as accurate as vtol makes it (its residual scales about as
    sqrt(vtol) of the contact force).  converged: any of these rules, not maxsteps."""
    t0 = time.perf_counter()
    r = fire_minimize(system, mass, inertia, ftol=ftol, ftol_rel=0.0, vstop=vtol, dvtol=vtol,
                      maxsteps=maxsteps, comm=comm, progress=progress)
    if r.status == "energy change below dvtol":
        r.status = "energy change below V_tol"
    r.converged = r.status != "maxsteps"
    r.wall_time = time.perf_counter() - t0
    return r


def _fmean(system, fr):
    """Mean contact-force magnitude eps (1 - s) / sigma of a ForceResult (0 without contacts)."""
    m = fr.s < 1.0
    if not m.any():
        return 0.0
    pairs = fr.pairs[m]
    r = system.position[pairs[:, 1]] - system.position[pairs[:, 0]]
    r -= system.box * np.rint(r / system.box)
    sigma = np.linalg.norm(r, axis=1) / fr.s[m]
    return float(np.mean(system.eps * (1.0 - fr.s[m]) / sigma))

def _tao_relax(system, method, ftol, maxit, vstop=-1.0, ftol_rel=0.0, comm=None, progress=None):
    """PETSc TAO on this rank alone (COMM_SELF: a sweep runs one packing per rank).

    In the protocol (vstop >= 0) it stops at V/N <= vstop or at ftol_rel of the contact force,
    like FIRE; on the ladder it runs to the floor (10x the floor scale) or until it stalls.
    """
    PETSc = init()
    target = max(ftol, 10.0 * floor(system))
    pcomm = PETSc.COMM_SELF
    if comm is not None and comm.Get_size() > 1:
        pcomm = PETSc.Comm(comm)
    monitor = None
    if progress is not None:
        def monitor(info):
            if info["iteration"] % 100 == 0:
                progress("tao " + str(info["method"]), int(info["iteration"]),
                         info["energy"] / system.N, info["residual"],
                         (system.position, system.orientation))    # TAO's last evaluation
    r = tao_minimize(system, method=method, ftol=target, maxit=min(maxit, 200_000),
                     comm=pcomm, vstop=vstop, ftol_rel=ftol_rel, monitor=monitor)
    nc = int(np.sum(system.contacts()[1] < 1.0))
    status = "converged"
    if vstop >= 0 and r.energy / system.N <= vstop:
        status = "energy below vstop"
    ok = bool(r.converged) or r.residual <= max(ftol, 1e3 * floor(system)) or (
        vstop >= 0 and "user" in r.message)
    return MinResult(status if ok else str(r.reason), ok, int(r.iterations), float(r.energy),
                     float(r.residual), nc, 0, float(r.wall_time))

def measured_residual(system):
    """(absolute residual, residual / mean contact-force magnitude)."""
    res, fr = residual(system)
    if not (fr.s < 1.0).any():
        return res, 0.0 if res == 0 else math.inf
    # contact-force magnitude eps (1 - s) |ds/dx| ~ eps (1 - s) / sigma
    return res, res / _fmean(system, fr)

def to_packing(system, mass, inertia, phi_J, dphi, seed, extra=None):
    fr = system.forces()
    st = contact_stats(fr.contacts, system.N, system.dim)
    res_abs, res_rel = measured_residual(system)
    attrs = dict(residual=res_rel, residual_abs=res_abs, n_contacts=st.n_contacts,
                 n_rattlers=st.n_rattlers, z=st.z, n_iso=st.n_iso, pressure=fr.pressure)
    attrs.update(extra or {})
    return Packing.from_arrays(system.position, system.orientation, system.semi_axes, system.box,
                               mass=mass, inertia=inertia, phi_J=phi_J, dphi=dphi,
                               energy=fr.energy, seed=seed,
                               contact_model=MODEL_NAMES[system.model], **attrs)
