"""The paper's compression protocol to jamming onset and a ladder of compressions (Sec. II B).

Random positions and orientations at phi0 = 0.2 in the periodic unit box; compress in steps of
dphi_step = 1e-3 (particles grow, box fixed), each followed by energy minimisation; switch between
compression and decompression, halving the step, whenever the minimised V/N crosses 2 V_tol
(upwards) or V_tol (downwards); stop when V_tol < V/N < 2 V_tol (V_tol = 1e-16): that packing
fraction is phi_J.  Each asked dphi is then reached from the onset packing by compression plus
minimisation, polished with Newton's method on the exact Hessian to the round-off floor.
With ``stop="vtol"`` (relax.driver.STOP_RULES) every minimisation, protocol steps and ladder,
ends by the paper's own rule instead: V/N <= V_tol or a relative energy change <= V_tol between
successive FIRE steps, so that V_tol also sets how accurate the packings are (Fig. 18a).
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np

from ..core.packing import Packing, packing_fraction, random_packing
from ..errors import InputError, SolveError
from ..io.packings import read_packings, write_packings
from ..io.resume import load_state, save_state
from ..mechanics.potential import System
from .driver import SKIN, check_stop, relax, to_packing
from .fire import fire_minimize, floor
from .newton import newton_polish

V_TOL = 1e-16

#: the onset packing's last polish: at most ONSET_KICKS rounds of ONSET_KICK_STEPS FIRE steps
#: and Newton while its residual is above 10x the floor scale (find_onset)
ONSET_KICKS, ONSET_KICK_STEPS = 4, 500
#: ... and then, still above it, Newton in rounds of ONSET_ROUND_ITS iterations for as long as
#: each round divides the residual by at least ONSET_ROUND_GAIN (at most ONSET_ROUNDS rounds):
#: at a near-sphere onset the shifted Newton step creeps along the soft directions (3D N = 240,
#: alpha = 1.005, seed 2: the residual fell 1.8x in the first 100 iterations, then about 4x per
#: 100, and reached the floor after 700, with V/N 1.104e-16 -> 1.068e-16; after the kicks
#: alone its relative residual was 2.4e-2)
ONSET_ROUND_ITS, ONSET_ROUNDS, ONSET_ROUND_GAIN = 100, 20, 1.25

#: ... and then, still above it with V/N in the window, the step is minimised on (settle_onset):
#: FIRE in chunks of SETTLE_STEPS steps, each followed by a Newton polish of SETTLE_ITS
#: iterations, while V/N stays in the window and each chunk lowers V by at least SETTLE_DROP of
#: it (at most SETTLE_CHUNKS chunks), FIRE's moments of inertia scaled by at most
#: min(1, alpha - 1).  A near-sphere onset can be a state sliding slowly along the soft
#: rotations, not a minimum (2D N = 480, alpha = 1.005, seed 2: V/N 1.0116e-16 at 4,300x the
#: floor scale after the rounds; FIRE with the particles' own inertia lowers V by about 2.4e-3
#: of it per 20,000 steps, with the rotations' scaled by alpha - 1 about 14x as far; 2D N = 256,
#: alpha = 1.005, seed 2 slid by 3e-4 to 3e-3 of V per chunk with its own inertia and ended
#: 87x above the target after 100 chunks, and with the scaled one reached the floor in 34)
SETTLE_STEPS, SETTLE_ITS, SETTLE_DROP, SETTLE_CHUNKS = 20_000, 20, 1e-5, 100

#: the named setting of inertia_scale (find_onset, jam): FIRE's moments of inertia times
#: min(1, alpha - 1), 1 for disks and spheres
INERTIA_ALPHA = "alpha"


def resolve_inertia_scale(inertia_scale, alpha):
    """The factor c of FIRE's moments of inertia (find_onset's inertia_scale) as a float:
    INERTIA_ALPHA gives min(1, alpha - 1) (1 at alpha = 1, where rotations are trivial), a
    number must be finite and positive.  The minima of V do not depend on it, only FIRE's path
    to them, and so which minimum a protocol step reaches (docs/packing.md, "Rotational
    inertia")."""
    if isinstance(inertia_scale, str):
        if inertia_scale != INERTIA_ALPHA:
            raise InputError(f"inertia_scale: a positive number or {INERTIA_ALPHA!r}, "
                             f"got {inertia_scale!r}")
        return min(1.0, alpha - 1.0) if alpha > 1.0 else 1.0
    c = float(inertia_scale)
    if not (np.isfinite(c) and c > 0):
        raise InputError(f"inertia_scale: must be finite and positive, got {inertia_scale!r}")
    return c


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


#: a rung of the dphi ladder whose V/N falls to LADDER_UNJAMMED V_tol has unjammed (its onset
#: had V/N > V_tol, and compression only raises the minimum of a jammed basin): FIRE stops there
#: (relax vgone) instead of running to its step limit
LADDER_UNJAMMED = 1e-4

#: the ladder minimisers whose packings relax leaves above 10x the floor scale are minimised on
#: (settle, as a window step of the onset search): FIRE's and the auto FIRE + Newton path (2D
#: N = 480, alpha = 1.001, seed 1, dphi = 1e-8: relax stopped at 200x the floor scale, the
#: torques unbalanced, and the zero-mode count of H had a gap of 1.8e5 only; one settle chunk
#: took it to 3.4x, gap 2.6e7); damped MD's and TAO's packings are kept as they end
LADDER_SETTLE_MINIMIZERS = ("auto", "fire")

#: the onset protocols (find_onset, jam): "paper" is the paper's compress/decompress with a halved
#: step at each reversal (Sec. II B); "pressure" places each step after the first jammed one
#: from the pressure of the last jammed minimum; "regrow" is the paper's, but the step doubles
#: again (up to step0) once REGROW_AFTER steps in a row after a reversal went the same way
#: (PROTOCOLS_ATTR: the packings' "protocol")
PROTOCOLS = ("paper", "pressure", "regrow")
PROTOCOLS_ATTR = {"paper": "compress-decompress", "pressure": "pressure-guided",
                  "regrow": "compress-decompress-regrow"}
#: the regrow protocol doubles the step from the REGROW_AFTER-th step in a row that goes the same
#: way as the last reversal's.  While the bracket holds, bisection has at most one such step
#: (from a jammed phi_a down to phi_a - s/2, unjammed: up by s/4, unjammed, and up by s/4 to
#: phi_a, jammed again); a second means phi_a itself no longer is, and a third goes past it: the
#: configuration has rearranged.  The paper's protocol goes on at the halved step: 3D N = 256,
#: alpha = 1.01, seed 6 (inertia_scale "alpha") crept at 1.5e-8 a step, each step ending with
#: V/N a hair under V_tol, for more than 900 steps
REGROW_AFTER = 3
#: the pressure protocol aims at this V/N (in units of V_tol): the middle of the window (1, 2)
GUIDED_TARGET = 1.5
#: ... but lowers V/N by at most this factor per step: a jammed step well above the window is
#: decided at once by Newton's decrement (relax vabove), while one jump from V/N = 1.2e-7 to the
#: window took 86,918 FIRE steps on 2D N = 256 (alpha = 1.5, seed 1), most of the whole
#: protocol's 102,331 with the paper's rule
GUIDED_MAX_DROP = 1e4
#: ... and after this many unjammed steps in a row it drops the bracket's jammed top
GUIDED_RELEASE = 3


def estimate_phi_J(phi, vn, n, pressure, volume):
    """phi_J estimated from one jammed minimum at phi with V/N = vn (n particles) and virial
    pressure P (System.forces().pressure).  For harmonic contacts V = A N (phi - phi_J)^2 near
    jamming, and at a minimum dV/dphi = P Vol / phi: scaling every semi-axis by 1 + e moves each
    contact's s to s / (1 + e), so dV/de = sum eps (1 - s) s = d P Vol, while dphi/de = d phi.
    So phi - phi_J = 2 V / (dV/dphi) = 2 V phi / (P Vol).  NaN without contacts."""
    if not (pressure > 0 and vn > 0 and volume > 0):
        return float("nan")
    return phi - 2.0 * vn * n * phi / (pressure * volume)


def guided_phi(phi, vn, n, pressure, volume, vtol):
    """The pressure protocol's next phi from one jammed minimum (estimate_phi_J): where
    V/N = max(GUIDED_TARGET vtol, vn / GUIDED_MAX_DROP) on V ~ (phi - phi_J)^2, i.e.
    phi_J + (phi - phi_J) sqrt(target / vn)."""
    phi_J = estimate_phi_J(phi, vn, n, pressure, volume)
    target = max(GUIDED_TARGET * vtol, vn / GUIDED_MAX_DROP)
    return phi_J + (phi - phi_J) * np.sqrt(target / vn)


def _next_guided(lo, hi, phi_t, vn_hi, vtol, unjammed_in_a_row):
    """The pressure protocol's next phi inside the bracket (lo unjammed, hi jammed): the pressure
    estimate phi_t of the last jammed minimum where it lies inside; after an unjammed step the
    false position on sqrt(V/N), which is 0 at lo and sqrt(vn_hi) at hi; bisection after two
    unjammed steps in a row (false position can creep along one side)."""
    width = hi - lo
    if unjammed_in_a_row == 0 and lo < phi_t < hi:
        return phi_t
    if unjammed_in_a_row >= 2 or not vn_hi > 0:
        return lo + 0.5 * width
    x = lo + width * np.sqrt(GUIDED_TARGET * vtol / vn_hi)
    return min(max(x, lo + 1e-3 * width), hi - 1e-3 * width)


def paper_step(direction, step, run, jammed, regrow=False, step0=1e-3):
    """The paper protocol's next (direction, step, run) after a step decided jammed (V/N above
    2 V_tol) or unjammed (below V_tol): a step against the direction reverses it and halves the
    step (Sec. II B), run counting the steps since the last reversal.  With `regrow`, from the
    REGROW_AFTER-th step in a row the step doubles, at most to step0."""
    if (direction > 0) == jammed:
        return -direction, step / 2, 0
    run += 1
    if regrow and run >= REGROW_AFTER:
        step = min(2.0 * step, step0)
    return direction, step, run


def settle_target(system):
    """The residual the protocol polishes its stored packings to: 10x the floor scale
    (relax.fire.floor).  polish_onset, settle, find_onset's window steps and jam's ladder."""
    return 10 * floor(system)


def polish_onset(system, mass, inertia, vtol=-1.0, comm=None):
    """Polish a protocol step in the onset window to the round-off floor, in place: relax, then
    while the residual is above 10x the floor scale (relax.fire.floor) at most ONSET_KICKS
    rounds of ONSET_KICK_STEPS FIRE steps and Newton, then Newton in rounds of ONSET_ROUND_ITS
    iterations while each round divides the residual by ONSET_ROUND_GAIN.  Returns relax's
    result with the residual and energy of the polished state.  The Newton polishes run
    replicated on every rank (the protocol's decisions are one-rank decisions); FIRE takes
    `comm`.
    vtol >= 0 (find_onset's V_tol): relax, the kicks and the rounds stop once V/N <= vtol, as
    the protocol's own steps do (relax vstop): the step has left the window downwards and is
    decided unjammed, the decision polishing it on would give (a sliding 3D N = 256 window
    step went on for a 321,896-step FIRE from V/N = 1.05e-16 to 5.3e-17: docs/benchmarks.md).
    """
    ftol = 1e-15 * system.semi_axes[:, 1].min()
    r = relax(system, mass, inertia, ftol=ftol, vgone=vtol)
    target = settle_target(system)

    def done():
        return r.residual <= target or (vtol >= 0 and r.energy / system.N <= vtol)
    for _ in range(ONSET_KICKS):
        if done():
            break
        # Newton can stop (no step accepted) well above the floor at onset, where V/N is at
        # its own round-off: 2D N = 256 seed 12 stopped at 170x the floor scale; a few hundred
        # FIRE steps move it on, and Newton then reaches the floor
        fire_minimize(system, mass, inertia, ftol=target, ftol_rel=0.0,
                      maxsteps=ONSET_KICK_STEPS, comm=comm, vstop=vtol)
        r.residual = newton_polish(system, ftol=ftol, vstop=vtol).residual
        r.energy = system.energy()
    if not done():
        r.residual = newton_rounds(system, r.residual, ftol, target, vtol)
        r.energy = system.energy()
    return r


def settle(system, mass, inertia, r, vlow, vhigh, comm=None):
    """Minimise on, in place, a state a polish left above its target (10x the floor scale):
    FIRE (stopping at V/N <= vlow) in chunks of SETTLE_STEPS steps, each followed by
    SETTLE_ITS Newton iterations, while V/N stays inside (vlow, vhigh), the residual above the
    target, and each chunk lowers V by at least SETTLE_DROP of it (a minimum just above the
    target stops after one chunk); at most SETTLE_CHUNKS chunks, after which the state is kept
    as it stands (its residual is stored with it).
    inertia: FIRE's moments of inertia; the protocol gives the rotations' scaled by
    min(1, alpha - 1), or by its inertia_scale where that is smaller (the minima do not depend
    on it, and a state off its minimum near spheres moves along the soft rotations).
    Returns (r, steps): r with the residual and energy of the final state, and the FIRE steps
    run.  FIRE takes `comm`; Newton runs replicated."""
    target = settle_target(system)
    ftol = 1e-15 * system.semi_axes[:, 1].min()
    N = system.N
    steps = 0
    for _ in range(SETTLE_CHUNKS):
        if r.residual <= target or not vlow < r.energy / N < vhigh:
            break
        before = r.energy
        f = fire_minimize(system, mass, inertia, ftol=target, ftol_rel=0.0, vstop=vlow,
                          maxsteps=SETTLE_STEPS, comm=comm)
        steps += f.steps
        r.residual = newton_polish(system, ftol=ftol, maxit=SETTLE_ITS, vstop=vlow).residual
        r.energy = system.energy()
        if not before - r.energy >= SETTLE_DROP * before:
            break
    return r, steps


def settle_inertia(inertia, c_inertia, alpha):
    """settle's moments of inertia: the particles' `inertia` times min(c_inertia, 1, alpha - 1)
    (c_inertia: the protocol's resolved inertia_scale), since a state off its minimum near
    spheres moves along the soft rotations."""
    return inertia * min(c_inertia, resolve_inertia_scale(INERTIA_ALPHA, alpha))


def settle_onset(system, mass, inertia, r, vtol, comm=None):
    """:func:`settle` of a window step (find_onset): V/N kept inside (vtol, 2 vtol).  A state
    sliding along the soft rotations leaves the window downwards and the step is decided
    unjammed, as the paper's protocol decides a minimum below V_tol; after SETTLE_CHUNKS
    chunks the step is decided on its V/N as it stands."""
    return settle(system, mass, inertia, r, vtol, 2 * vtol, comm=comm)


def newton_rounds(system, residual, ftol, target, vstop=-1.0):
    """Newton in rounds of ONSET_ROUND_ITS iterations (at most ONSET_ROUNDS) while the residual
    is above `target` and each round divides it by ONSET_ROUND_GAIN; returns the last residual.
    For the creep of the shifted Newton step along a near-sphere onset's soft directions.
    vstop >= 0: also stop once V/N <= vstop (newton_polish)."""
    for _ in range(ONSET_ROUNDS):
        if residual <= target:
            break
        before = residual
        nr = newton_polish(system, ftol=ftol, maxit=ONSET_ROUND_ITS, vstop=vstop)
        residual = nr.residual
        if nr.status == "vstop" or not residual * ONSET_ROUND_GAIN <= before:
            break
    return residual


def find_onset(pk: Packing, vtol=V_TOL, step0=1e-3, model="pw", max_steps=20000,
               progress: Optional[Callable] = None, minimizer="auto", comm=None,
               checkpoint=None, checkpoint_every=60.0, stop="floor", early=True,
               protocol="paper", inertia_scale=1.0):
    """Compress/decompress pk (at its phi) until vtol < V/N < 2 vtol; returns (system, phi, log).

    protocol: "paper" (default): steps of step0, reversed and halved whenever V/N crosses 2 vtol
    upwards or vtol downwards (paper Sec. II B).  "pressure": the same compression by step0 up to
    the first jammed step; from then on each step goes where guided_phi puts V/N = 1.5 vtol,
    from the V/N and pressure of the last jammed minimum, kept inside the bracket of the highest
    unjammed and the lowest jammed phi so far (false position on sqrt(V/N) after an unjammed
    step, bisection after two; after GUIDED_RELEASE unjammed steps in a row the jammed top is
    dropped and the compression goes on past it, the top having been another configuration's):
    a different path to the window, so a separate protocol (on 16 seeds of 2D N = 256 it ended
    in the paper protocol's packings, in 3 steps after the first jammed one instead of 24, but
    with as many FIRE steps: docs/packing.md, "Pressure-guided onset").  "regrow": the paper's
    steps, reversals and halvings, and from the REGROW_AFTER-th step in a row that does not
    reverse, the step doubled (at most step0) each step: the same path as "paper" until that
    happens, then a shorter one (docs/packing.md, "When the protocol creeps").

    minimizer: "cg" or "newton" run the protocol's minimisations with TAO too (the paper used CG
    throughout); anything else uses FIRE + Newton ("md" and "fire" only change the ladder).
    stop: "floor" (default) or "vtol": every step minimised by the paper's rule (FIRE until
    V/N <= vtol or |V_{t+1} - V_t| / V_t <= vtol; relax.driver.vtol_minimize).
    early: decide a jammed step as soon as Newton's decrement puts its minimum above 2 vtol
    (relax vabove; newton_polish) instead of polishing it to the round-off floor first: the
    same decisions, so the same sequence of phi and the same phi_J; only the configuration a
    step starts from differs, within the minimiser's tolerance (docs/packing.md, "Protocol
    steps").  The onset packing itself is polished to the floor (polish_onset); near spheres
    the polish can stop above it on a state still sliding along the soft rotations, and such
    a step is minimised on (settle_onset) until it is at the floor or leaves the window
    (docs/packing.md, "A sliding onset is minimised on").
    checkpoint: a .npz path; the protocol state (step k, phi, step size, direction, positions,
    orientations, semi-axes, history) is written there every `checkpoint_every` seconds and
    when the onset is found, and a call that finds it there carries on from it.  Every protocol
    step starts from the previous configuration with zero velocities, so a resumed search is
    bitwise the same as an uninterrupted one.  Only rank 0 of `comm` writes it.
    inertia_scale: FIRE integrates the rotations with pk.inertia times this
    (resolve_inertia_scale; 1: the particles' own): near spheres the rotations are V's softest
    directions, and a smaller c lets FIRE follow them in fewer steps.  It changes the path, so
    the packing found; not the paper's default (docs/packing.md, "Rotational inertia").
    """
    if protocol not in PROTOCOLS:
        raise InputError(f"protocol: must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    guided = protocol == "pressure"
    regrow = protocol == "regrow"
    dim, N = pk.dim, pk.N
    c_inertia = resolve_inertia_scale(inertia_scale, pk.alpha)
    inertia = pk.inertia * c_inertia       # FIRE's moments of inertia (the minima: pk's own)
    inertia_settle = settle_inertia(pk.inertia, c_inertia, pk.alpha)
    pos, mu, semi = pk.position.copy(), pk.orientation.copy(), pk.semi_axes.copy()
    phi = pk.phi
    step = step0
    direction = +1
    history = []
    k0 = 0
    # the pressure protocol's bracket (highest unjammed, lowest jammed phi), the V/N and the
    # estimate of the lowest jammed minimum, and the unjammed steps since the last jammed one
    lo, hi, vn_hi, phi_t, n_un = -np.inf, np.inf, np.nan, np.nan, 0
    run = 0         # the steps in a row since the last reversal (the regrow protocol)
    writer = checkpoint is not None and (comm is None or comm.Get_rank() == 0)
    st = load_state(checkpoint)
    if st is not None and (st["position"].shape != (N, dim)
                           or str(st.get("stop", "floor")) != stop
                           or str(st.get("protocol", "paper")) != protocol
                           or float(st.get("inertia_scale", 1.0)) != c_inertia):
        st = None      # another packing, stopping rule, protocol or FIRE inertia: afresh
    if st is not None:
        pos, mu, semi = st["position"].copy(), st["orientation"].copy(), st["semi_axes"].copy()
        phi, step, direction = float(st["phi"]), float(st["step"]), int(st["direction"])
        history = [tuple(h) for h in st["history"].tolist()]
        k0 = int(st["k"])
        run = int(st.get("run", 0))
        if guided:
            lo, hi, vn_hi, phi_t, n_un = (float(x) for x in st["bracket"])
            n_un = int(n_un)
        if int(st["found"]):
            return _system(pos, mu, semi, pk.box, model), phi, history

    def save(k, found):
        if writer:
            save_state(checkpoint, k=k, phi=phi, step=step, direction=direction,
                        position=pos, orientation=mu, semi_axes=semi, found=int(found),
                        history=np.array(history, dtype=float).reshape(-1, 4),
                        stop=np.array(stop), protocol=np.array(protocol),
                        inertia_scale=np.array(c_inertia), run=np.array(run),
                        bracket=np.array([lo, hi, vn_hi, phi_t, n_un], dtype=float))

    last = time.perf_counter()
    for k in range(k0, max_steps):
        if guided and hi < np.inf:
            phi_new = _next_guided(lo, hi, phi_t, vn_hi, vtol, n_un)
            direction, step = (1 if phi_new > phi else -1), abs(phi_new - phi)
        else:
            phi_new = phi + direction * step
        semi = _scaled(semi, phi, phi_new, dim)
        phi = phi_new
        system = _system(pos, mu, semi, pk.box, model)
        r = relax(system, pk.mass, inertia, vstop=vtol, ftol=1e-15 * semi[:, 1].min(),
                  minimizer=minimizer if minimizer in ("cg", "newton") else "auto", comm=comm,
                  stop=stop, vabove=2 * vtol if early else -1.0)
        vn = r.energy / N
        if (vtol < vn < 2 * vtol and stop == "floor" and minimizer not in ("cg", "newton")
                and not r.residual <= max(1e-15 * semi[:, 1].min(), settle_target(system))):
            # in the window but decided at FIRE's tolerance (a positive-energy minimum to 1e-4
            # of the contact force, relax's chunked protocol step): the onset packing is stored,
            # so polish it to the round-off floor, and decide on the polished V/N (replicated
            # on every rank, as the protocol steps: the decision is the one-rank decision)
            r = polish_onset(system, pk.mass, inertia, vtol, comm=comm)
            # still above the floor: a state sliding along the soft rotations rather than a
            # minimum in the window; minimise it on until it settles or leaves the window
            # (docs/packing.md, "A sliding onset is minimised on")
            r, _ = settle_onset(system, pk.mass, inertia_settle, r, vtol, comm=comm)
            vn = r.energy / N
        pos, mu = system.position.copy(), system.orientation.copy()
        history.append((phi, vn, direction, step))
        if progress is not None:
            progress(k, phi, vn, direction, step)
        if vn > 2 * vtol:
            if guided:      # a jammed minimum: the new top of the bracket, and its estimate
                hi, vn_hi, n_un = phi, vn, 0
                phi_t = guided_phi(phi, vn, N, system.forces().pressure,
                                   float(np.prod(pk.box)), vtol)
            else:
                direction, step, run = paper_step(direction, step, run, True, regrow, step0)
        elif vn < vtol:
            if guided:
                lo = phi
                n_un += hi < np.inf
                if n_un >= GUIDED_RELEASE:
                    # the jammed top of the bracket belonged to an earlier configuration: this
                    # one unjams right below it (2D N = 256, alpha = 1.5, seed 7 bisected up to
                    # within 1e-15 of it).  Compress past it as the paper does, by twice what is
                    # left of the bracket, until a jammed step gives a new top
                    direction, step = +1, 2.0 * (hi - lo)
                    hi, n_un = np.inf, 0
            else:
                direction, step, run = paper_step(direction, step, run, False, regrow, step0)
        else:
            save(k + 1, True)
            return system, phi, history
        if step < 1e-15 or hi - lo < 1e-15:
            break
        if checkpoint is not None and time.perf_counter() - last >= checkpoint_every:
            save(k + 1, False)
            last = time.perf_counter()
    raise SolveError(f"no jamming onset found after {len(history)} steps "
                       f"(phi = {phi:.10f}, V/N = {history[-1][1]:.3e})")


#: the checkpoint files of jam(checkpoint=PREFIX): PREFIX + each of these
CHECKPOINT_TAILS = (".onset.ckpt", ".ladder.ckpt")


def remove_checkpoints(prefix):
    """Remove jam's checkpoint files of `prefix` (CHECKPOINT_TAILS), once its result is
    stored."""
    for tail in CHECKPOINT_TAILS:
        if os.path.exists(prefix + tail):
            os.remove(prefix + tail)


def jam(N, dim, alpha, dphis=(), seed=1, phi0=0.2, ratio=None, large_fraction=1 / 3,
        model="pw", vtol=V_TOL, step0=1e-3, progress=None, minimizer="auto",
        ktol=1e-20, comm=None, checkpoint=None, checkpoint_every=60.0,
        stop="floor", early=True, protocol="paper", inertia_scale=1.0) -> JammingResult:
    """Make the onset packing and one packing per asked dphi (paper Sec. II B).

    protocol: the onset protocol (PROTOCOLS; find_onset): "paper" (default), "pressure" or
    "regrow"; the packings carry it as the attribute "protocol" (PROTOCOLS_ATTR).
    stop: how every minimisation ends (relax.driver.STOP_RULES): "floor" (default: to the
    round-off floor; vtol is then only the onset window; a ladder packing of minimizer auto or
    fire that relax leaves above 10x the floor scale is minimised on by settle) or "vtol"
    (the paper's rule with V_tol = vtol, minimizer auto or fire; the packings carry the
    attribute stop = "vtol").
    inertia_scale: FIRE's moments of inertia times this, onset search and ladder alike
    (find_onset; INERTIA_ALPHA: min(1, alpha - 1) of the asked alpha); the packings keep the
    particles' own moments of inertia, and carry the attribute inertia_scale where it is not 1.

    comm: an mpi4py communicator whose ranks all work on this one packing (call collectively).
    checkpoint: a path prefix for resumable state: PREFIX.onset.ckpt (see find_onset) and
    PREFIX.ladder.ckpt (the packings finished so far, rewritten after each dphi).  A call with
    the same arguments and prefix resumes where the last one stopped, with the same result;
    the caller removes the files (remove_checkpoints) once it has stored the result.
    """
    check_stop(stop, minimizer)
    c_inertia = resolve_inertia_scale(inertia_scale, alpha)
    t0 = time.perf_counter()
    pk0 = random_packing(N, dim, alpha, phi0, seed=seed, ratio=ratio,
                         large_fraction=large_fraction)
    system, _, history = find_onset(
        pk0, vtol=vtol, step0=step0, model=model, progress=progress, minimizer=minimizer,
        comm=comm, checkpoint=None if checkpoint is None else checkpoint + ".onset.ckpt",
        checkpoint_every=checkpoint_every, stop=stop, early=early, protocol=protocol,
        inertia_scale=c_inertia)
    # phi_J is the packing fraction of the onset packing, computed from its sizes and box
    phi_J = packing_fraction(system.semi_axes, system.box, dim)
    extra = dict(alpha_nominal=float(alpha), protocol=PROTOCOLS_ATTR[protocol], v_tol=vtol,
                 phi0=phi0)
    if stop != "floor":
        extra["stop"] = stop          # only then: the default packings' attributes unchanged
    if c_inertia != 1.0:
        extra["inertia_scale"] = c_inertia
    onset = to_packing(system, pk0.mass, pk0.inertia, phi_J, 0.0, seed, extra)
    inertia_settle = settle_inertia(onset.inertia, c_inertia, alpha)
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
            r = relax(sysd, onset.mass, onset.inertia * c_inertia,
                      minimizer=minimizer if x == dphi else "auto", ktol=ktol, comm=comm,
                      stop=stop, vstop=vtol if stop == "vtol" else -1.0,
                      vgone=LADDER_UNJAMMED * vtol)
            pos, mu = sysd.position, sysd.orientation
        if (stop == "floor" and minimizer in LADDER_SETTLE_MINIMIZERS and r.converged
                and r.residual > settle_target(sysd)):
            # relax counts a packing converged at 1e3x the floor scale; near spheres a ladder
            # packing sits there with its torques unbalanced along the soft rotations, too far
            # from balance for the zero-mode count of H (docs/packing.md, "A ladder packing is
            # minimised on"): minimise it on, FIRE stopping where it unjams (V/N <= V_tol)
            r, _ = settle(sysd, onset.mass, inertia_settle, r, vtol, math.inf, comm=comm)
            pos, mu = sysd.position, sysd.orientation
        done = dphi
        unjammed = r.energy / N < vtol
        if progress is not None:
            progress(-1, phi_J + dphi, r.energy / N, 0, dphi)
        more = dict(converged=int(r.converged and not unjammed), unjammed=int(unjammed))
        if r.escapes > 0 or r.n_negative > 0:
            # moved down from a saddle (relax.stability), or M still has negative eigenvalues
            more.update(saddle_escapes=int(r.escapes), n_negative=int(r.n_negative))
        if minimizer == "md":
            # K/N reached and why MD stopped: "round-off floor" when double precision kept K
            # above K_tol (relax.fire.md_minimize); that packing is as balanced as MD gets
            more.update(md_kinetic=r.kinetic, md_status=r.status, md_gamma=r.gamma,
                        converged=int((r.converged or r.status == "round-off floor")
                                      and not unjammed))
        pk = to_packing(sysd, onset.mass, onset.inertia, phi_J, dphi, seed, dict(extra, **more))
        out[dphi] = pk
        if writer:
            write_packings(ladder, {f"/dphi{i}": p for i, p in enumerate(out.values())},
                           overwrite=True)
    return JammingResult(onset, out, len(history), history, time.perf_counter() - t0)
