"""Whether a minimised packing is a minimum of V, and the way down from a saddle.

Contract: :func:`unstable_direction` looks at the mass-weighted dynamical matrix
M = Gm^-1/2 (H - S) Gm^-1/2 of a :class:`~ellipslepc.mechanics.potential.System` (the matrix
whose eigenvalues are omega^2, on the scale the spectra's NEGATIVE_REL rule uses: unweighted,
the rotations' round-off-sized entries hid an eigenvalue of -1e-12 max|lambda| of a 2D N = 240
packing under the translations' round-off) and returns a :class:`Stability`: the number of
eigenvalues below -STABLE_REL max|diag M| (Sylvester's inertia of the LDL^T of
M + STABLE_REL max|diag M| I; dense below DENSE_MAX unknowns) and, where there are any, a
direction of negative curvature as a generalised displacement (the coordinates of
:func:`~ellipslepc.relax.fire.apply_displacement`).  :func:`escape` moves the system down
along it, to the lowest energy of a doubling line search on both signs.  Neither minimises:
the caller (relax) minimises again from there and asks again.

Why: FIRE followed by Newton on the exact Hessian stops where the force vanishes, and Newton
converges to saddles as readily as to minima.  Of the 1,221 packings of the 2D N = 240 study
made before this check, 25 were saddles (M had 1-2 eigenvalues below -1e-12 of its norm, one of
-0.305 in mass-weighted units), 10 of them at dphi = 1e-2; the paper's packings are mechanically
stable (every eigenvalue of M non-negative, Sec. II C).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.linalg as sla

from ..mechanics.assembly import assemble, mass_metric
from .fire import apply_displacement
from .newton import NEWTON_MUMPS_MIN_N, Factorisation

#: an eigenvalue of M below -STABLE_REL max|diag M| is negative: 1e-13, some 500 eps (round-off
#: of M's eigenvalues is a few eps of its norm, itself a few max|diag M|), ten times stricter
#: than the report's rule (spectra.NEGATIVE_REL = 1e-12 of the norm of the mass-weighted M), so
#: that a packing this check passes is not called a saddle there
STABLE_REL = 1e-13

#: below this many unknowns the eigenvalues come from a dense eigensolver (LAPACK), above from
#: MUMPS's inertia and inverse iteration with its factorisation
DENSE_MAX = NEWTON_MUMPS_MIN_N

#: the check is skipped above this many unknowns: one MUMPS factorisation of M at 3e5 unknowns
#: is about 10 s and 1 GB (docs/packing.md, "Large N")
CHECK_MAX = 300_000

#: inverse iteration: at most this many solves, and the bisection of the shift to this ratio
INVERSE_ITERATIONS = 30
SHIFT_RATIO = 1.15

#: escape's line search: displacements (largest component, in units of B_min) from KICK_MIN,
#: doubling, up to KICK_MAX
KICK_MIN, KICK_MAX = 1e-7, 0.1


@dataclass
class Stability:
    """n_negative: eigenvalues of M below -STABLE_REL max|diag M| (-1: not checked);
    lowest: the lowest eigenvalue found (Rayleigh quotient of `direction`), else nan;
    direction: a unit vector (N * d_f) with direction.M.direction = lowest < 0, or None."""
    n_negative: int
    lowest: float = float("nan")
    direction: Optional[np.ndarray] = None

    @property
    def stable(self) -> bool:
        return self.n_negative == 0


def _inertia(factor, M, shift, b):
    """Negative eigenvalues of M + shift I (MUMPS LDL^T), and x with (M + shift I) x = b."""
    import scipy.sparse as sp
    x, neg = factor.solve(M + shift * sp.eye(M.shape[0], format="csr"), b)
    return neg, x


def unstable_direction(system, mass, inertia, rng=None) -> Stability:
    """The Stability of `system` (particles of `mass` and moment of `inertia`) at its
    configuration (serial; every rank of a replicated run computes the same).  `lowest` is an
    eigenvalue of the mass-weighted M (omega^2), `direction` a generalised displacement.
    rng: the start of the inverse iteration (a numpy Generator; default seeded 0, so the
    result is reproducible)."""
    st = _weighted(assemble(system, which=("M",), mass=mass, inertia=inertia,
                            mass_weighted=True)["M"].tocsr(), rng)
    if st.direction is not None:
        u = st.direction / np.sqrt(mass_metric(mass, inertia, system.dim))
        st.direction = u / np.linalg.norm(u)
    return st


def _weighted(M, rng):
    """unstable_direction on the mass-weighted M (direction in its coordinates)."""
    n = M.shape[0]
    if n > CHECK_MAX:
        return Stability(-1)
    scale = max(float(np.abs(M.diagonal()).max(initial=0.0)), 1e-300)
    tol = STABLE_REL * scale
    if n < DENSE_MAX:
        w, V = sla.eigh(M.toarray())
        neg = int(np.sum(w < -tol))
        if not neg:
            return Stability(0, float(w[0]))
        return Stability(neg, float(w[0]), V[:, 0] / np.linalg.norm(V[:, 0]))
    rng = np.random.default_rng(0) if rng is None else rng
    factor = Factorisation(None)
    try:
        b = rng.standard_normal(n)
        neg, _ = _inertia(factor, M, tol, b)
        if neg <= 0:
            return Stability(neg)            # 0: stable; -1: the factorisation failed
        # bracket the lowest eigenvalue: M + c I has negative eigenvalues at c_lo, none at c_hi
        c_lo, c_hi = tol, tol * 10.0
        while _inertia(factor, M, c_hi, b)[0] > 0:
            c_lo, c_hi = c_hi, c_hi * 10.0
            if c_hi > 1e3 * scale:
                return Stability(neg)
        while c_hi / c_lo > SHIFT_RATIO:
            c = np.sqrt(c_lo * c_hi)
            if _inertia(factor, M, c, b)[0] > 0:
                c_lo = c
            else:
                c_hi = c
        # inverse iteration with M + c_hi I (positive semi-definite, its lowest eigenvalue
        # lambda_min + c_hi < (1 - 1/SHIFT_RATIO) c_hi): converges to the lowest mode of M
        x = b / np.linalg.norm(b)
        q = np.inf
        _inertia(factor, M, c_hi, x)           # factorise M + c_hi I once
        for _ in range(INVERSE_ITERATIONS):
            y = factor.solve_again(x)
            if not np.all(np.isfinite(y)):
                break
            x_new = y / np.linalg.norm(y)
            q_new = float(x_new @ (M @ x_new))
            done = abs(q_new - q) <= 1e-6 * abs(q_new)
            x, q = x_new, q_new
            if done and q < 0:
                break
        if not q < 0:
            return Stability(neg)
        return Stability(neg, q, x)
    finally:
        factor.destroy()


def escape(system, direction, b_min):
    """Move `system` along +-direction to the lowest energy of a doubling line search (the
    largest displacement of a particle's centre or tip, |dx| or A |dtheta|, from KICK_MIN to
    KICK_MAX times b_min; the sign with the lower energy); returns the energy decrease (0 when
    no step lowered V: the system is then unchanged)."""
    v = np.asarray(direction, dtype=float).reshape(system.N, system.d_f)
    d = system.dim
    reach = np.maximum(np.abs(v[:, :d]).max(axis=1),
                       np.abs(v[:, d:]).max(axis=1) * system.semi_axes[:, 0])
    v = (v / max(float(reach.max()), 1e-300)).reshape(-1)
    pos0, mu0 = system.position.copy(), system.orientation.copy()
    V0 = system.energy()
    best_V, best_t = V0, 0.0
    for sign in (1.0, -1.0):
        t = KICK_MIN * b_min
        last = V0
        while t <= KICK_MAX * b_min:
            apply_displacement(system, sign * t * v)
            V = system.energy()
            system.set_configuration(pos0, mu0)
            if V < best_V:
                best_V, best_t = V, sign * t
            if V > last and best_t * sign > 0:
                break            # past the lowest point on this side
            last = V
            t *= 2.0
    if best_t != 0.0:
        apply_displacement(system, best_t * v)
    return V0 - best_V
