"""The paper's compression protocol to jamming onset and a ladder of compressions (Sec. II B).

Random positions and orientations at phi0 = 0.2 in the periodic unit box; compress in steps of
dphi_step = 1e-3 (particles grow, box fixed), each followed by energy minimisation; switch between
compression and decompression, halving the step, whenever the minimised V/N crosses 2 V_tol
(upwards) or V_tol (downwards); stop when V_tol < V/N < 2 V_tol (V_tol = 1e-16): that packing
fraction is phi_J.  Each asked dphi is then reached from the onset packing by compression plus
minimisation, polished with Newton's method on the exact Hessian to the round-off floor.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np

from .contacts import contact_stats
from .minimize import fire_minimize, md_minimize, newton_polish, residual
from .packing import Packing, packing_fraction
from .potential import System
from .scenes import random_packing

V_TOL = 1e-16
#: Verlet skin of the protocol's and relax's systems, in units of B_min (System's default is
#: 0.1): FIRE moves particles far at the start of a minimisation and rebuilt the list every few
#: steps (368 rebuilds in 2000 steps, 2D N = 1e4); 0.3 costs 1-2 % more candidate pairs.
SKIN = 0.3
#: protocol steps: FIRE runs in chunks of this many steps; after each chunk that did not decide
#: the step, Newton's method on the contact network decides it (see relax)
PROTOCOL_FIRE_CHUNK = 3000


@dataclass
class JammingResult:
    onset: Packing
    packings: Dict[float, Packing]          # dphi -> packing (dphi = 0: the onset)
    steps: int                              # compression/decompression steps to onset
    history: List[tuple] = field(default_factory=list)   # (phi, V/N, direction, step)
    wall_time: float = 0.0


def _scaled(semi_axes, phi_from, phi_to, dim):
    return semi_axes * (phi_to / phi_from) ** (1.0 / dim)


def _system(pos, mu, semi, box, model):
    return System(pos, mu, semi, box, model=model, skin=SKIN * float(np.min(semi[:, 1])))


MINIMIZERS = ("auto", "fire", "cg", "newton", "md", "lbfgs")
TAO_METHOD = {"cg": "bncg", "newton": "bnls"}   # TAO nonlinear CG; TAO line-search Newton


def relax(system, mass, inertia, vstop=-1.0, ftol=1e-15, ftol_rel=1e-4, maxsteps=2_000_000,
          minimizer="auto", ktol=1e-20, comm=None, progress=None):
    """Minimise `system` in place with `minimizer` (docs/packing.md):

    auto: FIRE to ftol_rel of the mean contact force, then Newton on the exact Hessian to the
    floor (FIRE alone slows down badly near onset, along the flat quartic directions; Newton
    converges in a few iterations from 1e-4); fire: FIRE alone to 1e-9 of the contact force;
    cg / newton: TAO bncg / bnls; md: damped MD to K/N < ktol.  vstop >= 0 (protocol steps):
    also stop once V/N <= vstop; a configuration without any overlap (V = 0 exactly) is
    returned at once, and FIRE runs in chunks of PROTOCOL_FIRE_CHUNK steps, each followed by
    Newton's method (which either finds the positive-energy minimum, or drives V/N below vstop
    when the overlaps can be removed), so that nearly jammed states need not be relaxed by FIRE.
    comm: an mpi4py communicator; with more than one rank the FIRE pair forces and TAO's
    evaluations are split over the ranks (the Newton polish is replicated).  progress: called
    as progress(stage, step, V/N, residual, config) by FIRE ("fire"), Newton ("newton") and TAO;
    config is (position, orientation) of the live state, or None.
    lbfgs: like auto outside the protocol, with TAO's limited-memory quasi-Newton (lmvm,
    L-BFGS) in place of FIRE as the first stage:
    2.8x less CPU than FIRE from a random overlapping start at 2D N = 1e4, but a 1-ulp change
    of the input moves its minimum by 1e-2 (FIRE: 2e-16), so its result depends on the rank
    count (docs/packing.md, "L-BFGS").  Returns a MinResult.
    """
    from .minimize import MinResult
    if minimizer not in MINIMIZERS:
        raise ValueError(f"minimizer: must be one of {', '.join(MINIMIZERS)}, got {minimizer!r}")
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
        r = fire_minimize(system, mass, inertia, ftol=ftol, ftol_rel=1e-9, vstop=vstop,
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
            res, _ = newton_polish(system, ftol=ftol, vstop=vstop, maxit=8, progress=progress)
            fr = system.forces()
            if fr.energy / N <= vstop:
                r.status, r.converged, r.energy, r.residual = "energy below vstop", True, \
                    fr.energy, res
                r.wall_time = time.perf_counter() - t0
                return r
            if res <= max(ftol, 1e3 * _floor(system), ftol_rel * _fmean(system, fr)):
                # a positive-energy minimum (to ftol_rel at least): the step is decided
                r.status, r.converged, r.energy, r.residual = "converged", True, fr.energy, res
                r.wall_time = time.perf_counter() - t0
                return r
            chunk *= 2
    elif first_stage == "lmvm":
        r = _tao_relax(system, "lmvm", ftol, maxsteps, -1.0, ftol_rel, comm=comm,
                       progress=progress)
        fr = system.forces()
        if r.residual <= max(ftol, 1e3 * _floor(system), 10.0 * ftol_rel * _fmean(system, fr)):
            r.status, r.converged = "converged", True
        else:       # L-BFGS stopped short (line search, budget): FIRE goes on from there
            more = fire_minimize(system, mass, inertia, ftol=ftol, ftol_rel=ftol_rel,
                                 maxsteps=maxsteps, comm=comm, progress=progress)
            more.steps += r.steps
            r = more
    else:
        r = fire_minimize(system, mass, inertia, ftol=ftol, ftol_rel=ftol_rel, vstop=vstop,
                          maxsteps=maxsteps, comm=comm, progress=progress)
    if r.status == "converged" and r.n_contacts > 0:
        target = max(ftol, 1e3 * _floor(system))
        for cycle in range(4):
            res, _ = newton_polish(system, ftol=ftol, vstop=vstop, progress=progress)
            if res <= target or (vstop >= 0 and system.energy() / N <= vstop):
                break
            # Newton stalled (a contact opening or closing in the step, or a saddle): let FIRE
            # move on, three decades further, then polish again
            more = fire_minimize(system, mass, inertia, ftol=max(1e-3 * res, ftol), ftol_rel=0.0,
                                 maxsteps=maxsteps, comm=comm, vstop=vstop, progress=progress)
            r.steps += more.steps
        r.residual = res
        r.energy = system.energy()
        r.converged = res <= target or (vstop >= 0 and r.energy / N <= vstop)
        if vstop >= 0 and r.energy / N <= vstop:
            r.status = "energy below vstop"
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
    from .minimize import MinResult
    from .parallel import init
    from .taomin import tao_minimize
    PETSc = init()
    target = max(ftol, 10.0 * _floor(system))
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
    ok = bool(r.converged) or r.residual <= max(ftol, 1e3 * _floor(system)) or (
        vstop >= 0 and "user" in r.message)
    return MinResult(status if ok else str(r.reason), ok, int(r.iterations), float(r.energy),
                     float(r.residual), nc, 0, float(r.wall_time))


def _floor(system):
    """Scale of the double-precision floor of the residual: |F| from one-ulp position noise."""
    sa = system.semi_axes
    k = system.eps / (2.0 * sa[:, 1].min()) ** 2           # stiffest contact
    return float(k * np.spacing(np.max(system.box)))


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
                               contact_model="pw" if system.model == 0 else "gb", **attrs)


def _save_state(path, **arrays):
    """Write a checkpoint .npz atomically, through io's temporary-name-and-rename writer."""
    from .io import _commit, _temporary
    with _temporary(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        _commit(tmp, path)


def _load_state(path, N, dim):
    """The onset-search checkpoint at `path`, or None when there is none (or it does not fit)."""
    if path is None or not os.path.exists(path):
        return None
    try:
        with np.load(path) as z:
            st = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None                       # unreadable (cannot happen with atomic writes)
    if st["position"].shape != (N, dim):
        return None
    return st


def find_onset(pk: Packing, vtol=V_TOL, step0=1e-3, model="pw", max_steps=20000,
               progress: Optional[Callable] = None, minimizer="auto", comm=None,
               checkpoint=None, checkpoint_every=60.0):
    """Compress/decompress pk (at its phi) until vtol < V/N < 2 vtol; returns (system, phi, log).

    minimizer: "cg" or "newton" run the protocol's minimisations with TAO too (the paper used CG
    throughout); anything else uses FIRE + Newton ("md" and "fire" only change the ladder).
    checkpoint: a .npz path; the protocol state (step k, phi, step size, direction, positions,
    orientations, semi-axes, history) is written there every `checkpoint_every` seconds and
    when the onset is found, and a call that finds it there carries on from it.  Every protocol
    step starts from the previous configuration with zero velocities, so a resumed search is
    bitwise the same as an uninterrupted one.  Only rank 0 of `comm` writes it.
    """
    dim, N = pk.dim, pk.N
    pos, mu, semi = pk.position.copy(), pk.orientation.copy(), pk.semi_axes.copy()
    phi = pk.phi
    step = step0
    direction = +1
    history = []
    k0 = 0
    writer = checkpoint is not None and (comm is None or comm.Get_rank() == 0)
    st = _load_state(checkpoint, N, dim)
    if st is not None:
        pos, mu, semi = st["position"].copy(), st["orientation"].copy(), st["semi_axes"].copy()
        phi, step, direction = float(st["phi"]), float(st["step"]), int(st["direction"])
        history = [tuple(h) for h in st["history"].tolist()]
        k0 = int(st["k"])
        if int(st["found"]):
            return _system(pos, mu, semi, pk.box, model), phi, history

    def save(k, found):
        if writer:
            _save_state(checkpoint, k=k, phi=phi, step=step, direction=direction,
                        position=pos, orientation=mu, semi_axes=semi, found=int(found),
                        history=np.array(history, dtype=float).reshape(-1, 4))

    last = time.perf_counter()
    for k in range(k0, max_steps):
        phi_new = phi + direction * step
        semi = _scaled(semi, phi, phi_new, dim)
        phi = phi_new
        system = _system(pos, mu, semi, pk.box, model)
        r = relax(system, pk.mass, pk.inertia, vstop=vtol, ftol=1e-15 * semi[:, 1].min(),
                  minimizer=minimizer if minimizer in ("cg", "newton") else "auto", comm=comm)
        vn = r.energy / N
        pos, mu = system.position.copy(), system.orientation.copy()
        history.append((phi, vn, direction, step))
        if progress is not None:
            progress(k, phi, vn, direction, step)
        if vn > 2 * vtol:
            if direction > 0:
                direction, step = -1, step / 2
        elif vn < vtol:
            if direction < 0:
                direction, step = +1, step / 2
        else:
            save(k + 1, True)
            return system, phi, history
        if step < 1e-15:
            break
        if checkpoint is not None and time.perf_counter() - last >= checkpoint_every:
            save(k + 1, False)
            last = time.perf_counter()
    raise RuntimeError(f"no jamming onset found after {len(history)} steps "
                       f"(phi = {phi:.10f}, V/N = {history[-1][1]:.3e})")


def jam(N, dim, alpha, dphis=(), seed=1, phi0=0.2, ratio=None, large_fraction=1 / 3,
        model="pw", vtol=V_TOL, step0=1e-3, progress=None, minimizer="auto",
        ktol=1e-20, comm=None, checkpoint=None, checkpoint_every=60.0) -> JammingResult:
    """Make the onset packing and one packing per asked dphi (paper Sec. II B).

    comm: an mpi4py communicator whose ranks all work on this one packing (call collectively).
    checkpoint: a path prefix for resumable state: PREFIX.onset.ckpt (see find_onset) and
    PREFIX.ladder.ckpt (the packings finished so far, rewritten after each dphi).  A call with
    the same arguments and prefix resumes where the last one stopped, with the same result;
    the caller removes the files once it has stored the result.
    """
    from .io import read_packings, write_packings
    t0 = time.perf_counter()
    pk0 = random_packing(N, dim, alpha, phi0, seed=seed, ratio=ratio,
                         large_fraction=large_fraction)
    system, _, history = find_onset(
        pk0, vtol=vtol, step0=step0, model=model, progress=progress, minimizer=minimizer,
        comm=comm, checkpoint=None if checkpoint is None else checkpoint + ".onset.ckpt",
        checkpoint_every=checkpoint_every)
    # phi_J is the packing fraction of the onset packing, computed from its sizes and box
    phi_J = packing_fraction(system.semi_axes, system.box, dim)
    extra = dict(alpha_nominal=float(alpha), protocol="compress-decompress", v_tol=vtol,
                 phi0=phi0)
    onset = to_packing(system, pk0.mass, pk0.inertia, phi_J, 0.0, seed, extra)
    out = {0.0: onset}
    pos, mu = onset.position, onset.orientation
    done = 0.0
    ladder = None if checkpoint is None else checkpoint + ".ladder.ckpt"
    if ladder is not None and os.path.exists(ladder):
        try:
            saved = {float(p.dphi): p for p in read_packings(ladder).values()}
        except Exception:           # an unreadable ladder file: redo the ladder
            saved = {}
        if 0.0 in saved and np.array_equal(saved[0.0].position, onset.position):
            out = {d: p for d, p in saved.items() if d == 0.0 or d in set(map(float, dphis))}
            done = max(out)
            onset = out[0.0]
            pos, mu = out[done].position, out[done].orientation
    writer = ladder is not None and (comm is None or comm.Get_rank() == 0)
    for dphi in sorted(float(x) for x in dphis):
        if dphi <= done:
            continue
        # compress in geometric sub-steps (ratio <= sqrt(10)) so that the packing follows its
        # basin: one jump from 1e-3 to 1e-2 let a 64-particle packing rearrange and unjam
        rungs = []
        x = dphi
        while done > 0 and x / done > np.sqrt(10.0) * (1 + 1e-12):
            x /= np.sqrt(10.0)
            rungs.append(x)
        rungs = sorted(rungs) + [dphi]
        for x in rungs:
            semi = _scaled(onset.semi_axes, phi_J, phi_J + x, dim)   # from the onset sizes
            sysd = _system(pos, mu, semi, onset.box, model)
            r = relax(sysd, onset.mass, onset.inertia,
                      minimizer=minimizer if x == dphi else "auto", ktol=ktol, comm=comm)
            pos, mu = sysd.position, sysd.orientation
        done = dphi
        unjammed = r.energy / N < vtol
        if progress is not None:
            progress(-1, phi_J + dphi, r.energy / N, 0, dphi)
        pk = to_packing(sysd, onset.mass, onset.inertia, phi_J, dphi, seed,
                        dict(extra, converged=int(r.converged and not unjammed),
                             unjammed=int(unjammed)))
        out[dphi] = pk
        if writer:
            write_packings(ladder, {f"/dphi{i}": p for i, p in enumerate(out.values())},
                           overwrite=True)
    return JammingResult(onset, out, len(history), history, time.perf_counter() - t0)
