"""Contact geometry of ellipses (2D) and prolate spheroids (3D).

One dimension-generic formulation (docs/geometry.md, "Contact function" and "Derivatives"):

* particle k: centre x_k, unit major axis mu_k, semi-axes A_k >= B_k;
  shape matrix Q_k = A_k^2 mu mu^T + B_k^2 (1 - mu mu^T);
* pair (i, j), r = x_j - x_i (minimum image), C(lam) = (1-lam) Q_i + lam Q_j, G = C^-1, a = G r;
* Perram-Wertheim: F(lam) = lam (1-lam) r^T G r has one maximum on (0, 1); s = r/sigma = sqrt(F(lam*))
  exactly (F is homogeneous of degree 2 in r), overlap iff s < 1.  The paper's Eq. (2) is the 2D
  special case written with full axes (a = 2A, b = 2B), and its lambda is the same lambda.
* Gay-Berne approximation: lam = 1/2, no solve (paper, after Eq. 2).

Degrees of freedom of a particle (d_f = 3 in 2D, 5 in 3D), in this order:
  2D: x, y, theta               (theta: counter-clockwise rotation angle, mu = (cos theta, sin theta))
  3D: x, y, z, w1, w2           (rotation vector w = w1 e1 + w2 e2 in the tangent basis e1, e2 of mu
                                 returned by :func:`tangent_basis`; mu(w) = exp([w]x) mu)
A pair's DOF vector is [x_i, rot_i, x_j, rot_j] (length 2 d_f).

Derivatives follow the envelope theorem with the lambda-correction term
(d2F*/du dv = F_uv - F_u,lam F_v,lam / F_lamlam; the paper's "corr" terms, Eqs. B31-B34).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..errors import InputError

PW = 0  # exact Perram-Wertheim contact function
GB = 1  # Gay-Berne approximation, lambda = 1/2
MODELS = {"pw": PW, "gb": GB}

#: Newton on F_lam = 0 stops when |step| <= LAM_TOL * min(lam, 1 - lam) (relative to the distance
#: from the nearer end, where G varies on the scale of lam or 1 - lam); the step is then applied
#: with a first-order update of G and a, whose relative error is O((step/lam)^2) ~ 1e-20.
LAM_TOL = 1e-10
LAM_MAXIT = 100


def dof_per_particle(dim: int) -> int:
    """d_f: 3 for ellipses, 5 for prolate spheroids (spin about the axis is not a DOF)."""
    if dim == 2:
        return 3
    if dim == 3:
        return 5
    raise InputError(f"dim: must be 2 or 3, got {dim}")


def model_code(model) -> int:
    if isinstance(model, (int, np.integer)) and int(model) in (PW, GB):
        return int(model)
    try:
        return MODELS[str(model).lower()]
    except KeyError:
        raise InputError(f"contact_model: must be 'pw' or 'gb', got {model!r}") from None


# --------------------------------------------------------------------------------------------
# per-particle frames and rotations: the one implementation (Numba), for the kernels and numpy
#
# Q_k = B^2 + (A^2 - B^2) mu mu^T; the generator of the rotational DOF u is E_u = [e_u]x (3D,
# e_u the tangent basis of mu) or the 90-degree rotation J (2D), t_u = E_u mu, and
#   dQ_u = E_u Q - Q E_u = (A^2 - B^2) (t_u mu^T + mu t_u^T),
#   d2Q_uv = (A^2 - B^2) (s mu^T + mu s^T + t_u t_v^T + t_v t_u^T),  s = (E_u t_v + E_v t_u) / 2
# (docs/geometry.md, "Rotations"; the B^2 part of Q commutes with every E and drops out).
# FIRE (relax.fire) calls these inside its compiled loop; the numpy-facing functions below
# loop over particles with the same code, so every caller gets the same bits.
# --------------------------------------------------------------------------------------------

@njit(cache=True, inline="always")
def tangent_of(mu, k, e1, e2):
    """e1, e2 <- the tangent basis of the 3D unit axis mu[k]: e1 is the coordinate axis least
    aligned with mu (lowest index on ties) made orthogonal to mu, e2 = mu x e1."""
    c = 0
    if abs(mu[k, 1]) < abs(mu[k, c]):
        c = 1
    if abs(mu[k, 2]) < abs(mu[k, c]):
        c = 2
    for p in range(3):
        e1[p] = -mu[k, c] * mu[k, p]
    e1[c] += 1.0
    nrm = np.sqrt(e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2)
    for p in range(3):
        e1[p] /= nrm
    e2[0] = mu[k, 1] * e1[2] - mu[k, 2] * e1[1]
    e2[1] = mu[k, 2] * e1[0] - mu[k, 0] * e1[2]
    e2[2] = mu[k, 0] * e1[1] - mu[k, 1] * e1[0]


@njit(cache=True, inline="always")
def _generator_t(mu, k, u, e1, e2, t, d):
    """t <- E_u mu[k] (2D: J mu = (-mu_y, mu_x); 3D: e_u x mu with e1, e2 already set)."""
    if d == 2:
        t[0] = -mu[k, 1]
        t[1] = mu[k, 0]
    else:
        e = e1 if u == 0 else e2
        t[0] = e[1] * mu[k, 2] - e[2] * mu[k, 1]
        t[1] = e[2] * mu[k, 0] - e[0] * mu[k, 2]
        t[2] = e[0] * mu[k, 1] - e[1] * mu[k, 0]


@njit(cache=True, inline="always")
def _frame_of(k, mu, semi, Q, dQ, d2Q, d, second, e1, e2, t, sv):
    """Q[k], dQ[k] and, when `second`, d2Q[k] of the unit axis mu[k] (frames_into's body)."""
    dr = 1 if d == 2 else 2
    A2 = semi[k, 0] ** 2
    B2 = semi[k, 1] ** 2
    g = A2 - B2
    for p in range(d):
        for q in range(d):
            Q[k, p, q] = g * mu[k, p] * mu[k, q]
        Q[k, p, p] += B2
    if d == 3:
        tangent_of(mu, k, e1, e2)
    for u in range(dr):
        _generator_t(mu, k, u, e1, e2, t[u], d)
        for p in range(d):
            for q in range(d):
                dQ[k, u, p, q] = g * (t[u, p] * mu[k, q] + mu[k, p] * t[u, q])
    if second:
        for u in range(dr):
            for v in range(dr):
                # s = (E_u t_v + E_v t_u) / 2
                if d == 2:
                    sv[0] = -t[v, 1]            # J t = (-t_y, t_x); both terms alike
                    sv[1] = t[v, 0]
                else:
                    eu = e1 if u == 0 else e2
                    ev = e1 if v == 0 else e2
                    sv[0] = 0.5 * ((eu[1] * t[v, 2] - eu[2] * t[v, 1])
                                   + (ev[1] * t[u, 2] - ev[2] * t[u, 1]))
                    sv[1] = 0.5 * ((eu[2] * t[v, 0] - eu[0] * t[v, 2])
                                   + (ev[2] * t[u, 0] - ev[0] * t[u, 2]))
                    sv[2] = 0.5 * ((eu[0] * t[v, 1] - eu[1] * t[v, 0])
                                   + (ev[0] * t[u, 1] - ev[1] * t[u, 0]))
                for p in range(d):
                    for q in range(d):
                        d2Q[k, u, v, p, q] = g * (sv[p] * mu[k, q] + mu[k, p] * sv[q]
                                                  + t[u, p] * t[v, q] + t[v, p] * t[u, q])


@njit(cache=True, inline="always")
def frames_into(mu, semi, Q, dQ, d2Q, d, second):
    """Q (N,d,d), dQ (N,d_r,d,d) and, when `second`, d2Q (N,d_r,d_r,d,d) of unit axes mu."""
    e1 = np.empty(3)
    e2 = np.empty(3)
    t = np.empty((2, 3))
    sv = np.empty(3)
    for k in range(mu.shape[0]):
        _frame_of(k, mu, semi, Q, dQ, d2Q, d, second, e1, e2, t, sv)


@njit(cache=True, inline="always")
def frames_rows_into(mu, semi, Q, dQ, rows, d):
    """Q and dQ (as frames_into, no d2Q) of the particles `rows` only, bitwise the same values:
    an MPI rank's owned particles and their ghosts (relax.fire)."""
    e1 = np.empty(3)
    e2 = np.empty(3)
    t = np.empty((2, 3))
    sv = np.empty(3)
    d2Q = np.empty((1, 1, 1, 1, 1))
    for r in range(rows.shape[0]):
        _frame_of(rows[r], mu, semi, Q, dQ, d2Q, d, False, e1, e2, t, sv)


@njit(cache=True, inline="always")
def exp_map(mu, k, w, e1, e2, ax, out, d, delta):
    """Rotate the unit axis mu[k] by the rotational DOF increments w (2D: angle; 3D: tangent
    components, rotation vector w1 e1 + w2 e2).  delta False: out[k] <- exp([w]x) mu[k],
    normalised; delta True: out[k] <- exp([w]x) mu[k] - mu[k], without cancellation
    (cos t - 1 = -2 sin^2(t/2)).  e1, e2, ax: scratch of length 3."""
    if d == 2:
        if delta:
            cm1 = -2.0 * np.sin(0.5 * w[0]) ** 2
            s = np.sin(w[0])
            x = mu[k, 0]
            y = mu[k, 1]
            out[k, 0] = cm1 * x - s * y
            out[k, 1] = s * x + cm1 * y
            return
        c = np.cos(w[0])
        s = np.sin(w[0])
        x = mu[k, 0]
        y = mu[k, 1]
        out[k, 0] = c * x - s * y
        out[k, 1] = s * x + c * y
    else:
        tangent_of(mu, k, e1, e2)
        for p in range(3):
            ax[p] = w[0] * e1[p] + w[1] * e2[p]
        th = np.sqrt(ax[0] ** 2 + ax[1] ** 2 + ax[2] ** 2)
        if delta:
            sinc = np.sin(th) / th if th > 0.0 else 1.0
            cm1 = -2.0 * np.sin(0.5 * th) ** 2
            cx = ax[1] * mu[k, 2] - ax[2] * mu[k, 1]
            cy = ax[2] * mu[k, 0] - ax[0] * mu[k, 2]
            cz = ax[0] * mu[k, 1] - ax[1] * mu[k, 0]
            out[k, 0] = cm1 * mu[k, 0] + sinc * cx
            out[k, 1] = cm1 * mu[k, 1] + sinc * cy
            out[k, 2] = cm1 * mu[k, 2] + sinc * cz
            return
        x0 = mu[k, 0]
        x1 = mu[k, 1]
        x2 = mu[k, 2]
        if th > 0.0:
            for p in range(3):
                ax[p] /= th
            cx = ax[1] * x2 - ax[2] * x1
            cy = ax[2] * x0 - ax[0] * x2
            cz = ax[0] * x1 - ax[1] * x0
            ct = np.cos(th)
            st = np.sin(th)
            out[k, 0] = ct * x0 + st * cx
            out[k, 1] = ct * x1 + st * cy
            out[k, 2] = ct * x2 + st * cz
        else:
            out[k, 0] = x0
            out[k, 1] = x1
            out[k, 2] = x2
    nrm = 0.0
    for p in range(d):
        nrm += out[k, p] ** 2
    nrm = np.sqrt(nrm)
    for p in range(d):
        out[k, p] /= nrm


@njit(cache=True)
def _tangent_all(mu, e1, e2):
    for k in range(mu.shape[0]):
        tangent_of(mu, k, e1[k], e2[k])


@njit(cache=True)
def _rotate_all(mu, rot, out, delta):
    d = mu.shape[1]
    e1 = np.empty(3)
    e2 = np.empty(3)
    ax = np.empty(3)
    for k in range(mu.shape[0]):
        exp_map(mu, k, rot[k], e1, e2, ax, out, d, delta)


@njit(cache=True)
def _frames_all(mu, semi, Q, dQ, d2Q, second):
    frames_into(mu, semi, Q, dQ, d2Q, mu.shape[1], second)


def tangent_basis(mu):
    """Deterministic orthonormal basis (e1, e2) of the plane normal to each unit vector mu (N,3).

    e1 is the coordinate axis least aligned with mu (lowest index on ties), made orthogonal to mu;
    e2 = mu x e1.  Returns two arrays of shape (N, 3) (the kernel :func:`tangent_of`)."""
    mu = np.ascontiguousarray(np.atleast_2d(np.asarray(mu, dtype=float)))
    e1 = np.empty_like(mu)
    e2 = np.empty_like(mu)
    _tangent_all(mu, e1, e2)
    return e1, e2


def _cross_matrix(v):
    """[v]x for an array of vectors (N,3) -> (N,3,3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def rotation_generators(mu):
    """Generators E_k of the rotational DOFs, shape (N, d_r, d, d) (d_r = 1 in 2D, 2 in 3D):
    the 90-degree rotation J in 2D, [e_k]x in 3D (e_k from :func:`tangent_basis`)."""
    mu = np.atleast_2d(np.asarray(mu, dtype=float))
    n, d = mu.shape
    if d == 2:
        J = np.array([[0.0, -1.0], [1.0, 0.0]])
        return np.broadcast_to(J, (n, 1, 2, 2)).copy()
    e1, e2 = tangent_basis(mu)
    return np.stack([_cross_matrix(e1), _cross_matrix(e2)], axis=1)


def _unit_rows(mu):
    mu = np.atleast_2d(np.asarray(mu, dtype=float))
    return np.ascontiguousarray(mu / np.linalg.norm(mu, axis=1)[:, None])


def shape_matrices(mu, A, B):
    """Q_k = A^2 mu mu^T + B^2 (1 - mu mu^T), shape (N, d, d) (the kernel :func:`frames_into`)."""
    mu = np.ascontiguousarray(np.atleast_2d(np.asarray(mu, dtype=float)))
    semi = np.ascontiguousarray(np.column_stack([np.asarray(A, dtype=float).reshape(-1),
                                                 np.asarray(B, dtype=float).reshape(-1)]))
    n, d = mu.shape
    dr = 1 if d == 2 else 2
    Q = np.empty((n, d, d))
    _frames_all(mu, semi, Q, np.empty((n, dr, d, d)), np.empty((1, dr, dr, d, d)), False)
    return Q


@dataclass(frozen=True)
class Frames:
    """Per-particle shape matrices and their rotational derivatives (docs/geometry.md,
    "Rotations")."""

    Q: np.ndarray    # (N, d, d)
    dQ: np.ndarray   # (N, d_r, d, d)      dQ/drot_k = E_k Q - Q E_k
    d2Q: np.ndarray  # (N, d_r, d_r, d, d) symmetric second derivative at rot = 0

    @property
    def dim(self):
        return self.Q.shape[1]


def particle_frames(orientation, semi_axes) -> Frames:
    """Q, dQ and d2Q of every particle (axes normalised here; the kernel :func:`frames_into`)."""
    mu = _unit_rows(orientation)
    sa = np.ascontiguousarray(np.atleast_2d(np.asarray(semi_axes, dtype=float)))
    n, d = mu.shape
    dr = 1 if d == 2 else 2
    Q = np.empty((n, d, d))
    dQ = np.empty((n, dr, d, d))
    d2Q = np.empty((n, dr, dr, d, d))
    _frames_all(mu, sa, Q, dQ, d2Q, True)
    return Frames(Q, dQ, d2Q)


def rotate_orientation(mu, rot):
    """Apply the rotational DOF increments `rot` (N, d_r) to unit axes mu (N, d): the exp map
    (the kernel :func:`exp_map`, also used by FIRE)."""
    mu = np.ascontiguousarray(np.atleast_2d(np.asarray(mu, dtype=float)))
    rot = np.ascontiguousarray(np.asarray(rot, dtype=float).reshape(len(mu), -1))
    out = np.empty_like(mu)
    _rotate_all(mu, rot, out, False)
    return out


def rotation_delta(mu, rot):
    """dmu = mu' - mu for the exp-map rotation `rot` (N, d_r) of unit axes mu (N, d), computed
    without cancellation (cos t - 1 = -2 sin^2(t/2)); the kernel :func:`exp_map`."""
    mu = np.ascontiguousarray(np.atleast_2d(np.asarray(mu, dtype=float)))
    rot = np.ascontiguousarray(np.asarray(rot, dtype=float).reshape(len(mu), -1))
    out = np.empty_like(mu)
    _rotate_all(mu, rot, out, True)
    return out


# --------------------------------------------------------------------------------------------
# Numba pair kernel
#
# Performance note: small arrays are never sliced inside the kernel.  Views of workspace rows
# (C = W[0], ...) cost a reference-count update each, which LLVM cannot prune in a kernel with
# loops and branches; indexing W[0, p, q] directly instead made the kernel 10-15x faster.  The
# dimension d (and d_r) are passed as literal constants so that every loop has a fixed trip count.
# Workspace layout:  W (5, d, d): 0 C, 1 G, 2 D = Qj - Qi, 3 G D;
#                    V (6 + 2 d_r, d): 0 a, 1 D a, 2 G D a, 3, 4 scratch, 5 r, 6.. w_t = dC_t a.
# --------------------------------------------------------------------------------------------

@njit(cache=True, inline="always")
def _inv_w(W, src, dst, d):
    """W[dst] = inverse of the symmetric positive-definite W[src] (adjugate formula)."""
    if d == 2:
        idet = 1.0 / (W[src, 0, 0] * W[src, 1, 1] - W[src, 0, 1] * W[src, 1, 0])
        W[dst, 0, 0] = W[src, 1, 1] * idet
        W[dst, 1, 1] = W[src, 0, 0] * idet
        W[dst, 0, 1] = -W[src, 0, 1] * idet
        W[dst, 1, 0] = W[dst, 0, 1]
    else:
        c00 = W[src, 1, 1] * W[src, 2, 2] - W[src, 1, 2] * W[src, 2, 1]
        c01 = W[src, 1, 2] * W[src, 2, 0] - W[src, 1, 0] * W[src, 2, 2]
        c02 = W[src, 1, 0] * W[src, 2, 1] - W[src, 1, 1] * W[src, 2, 0]
        idet = 1.0 / (W[src, 0, 0] * c00 + W[src, 0, 1] * c01 + W[src, 0, 2] * c02)
        W[dst, 0, 0] = c00 * idet
        W[dst, 0, 1] = (W[src, 0, 2] * W[src, 2, 1] - W[src, 0, 1] * W[src, 2, 2]) * idet
        W[dst, 0, 2] = (W[src, 0, 1] * W[src, 1, 2] - W[src, 0, 2] * W[src, 1, 1]) * idet
        W[dst, 1, 1] = (W[src, 0, 0] * W[src, 2, 2] - W[src, 0, 2] * W[src, 2, 0]) * idet
        W[dst, 1, 2] = (W[src, 0, 2] * W[src, 1, 0] - W[src, 0, 0] * W[src, 1, 2]) * idet
        W[dst, 2, 2] = (W[src, 0, 0] * W[src, 1, 1] - W[src, 0, 1] * W[src, 1, 0]) * idet
        W[dst, 1, 0] = W[dst, 0, 1]
        W[dst, 2, 0] = W[dst, 0, 2]
        W[dst, 2, 1] = W[dst, 1, 2]


@njit(cache=True, inline="always")
def _wv(W, m, V, src, dst, d):
    """V[dst] = W[m] V[src]."""
    for p in range(d):
        acc = 0.0
        for q in range(d):
            acc += W[m, p, q] * V[src, q]
        V[dst, p] = acc


@njit(cache=True, inline="always")
def _vv(V, x, y, d):
    acc = 0.0
    for p in range(d):
        acc += V[x, p] * V[y, p]
    return acc


@njit(cache=True, inline="always")
def _lam_eval(lam, i, j, Q, W, V, d):
    """C, G, a, Da, GDa at lam; returns (r.a, a.D.a, F_lam, F_lamlam)."""
    for p in range(d):
        for q in range(d):
            W[0, p, q] = (1.0 - lam) * Q[i, p, q] + lam * Q[j, p, q]
    _inv_w(W, 0, 1, d)
    _wv(W, 1, V, 5, 0, d)
    _wv(W, 2, V, 0, 1, d)
    _wv(W, 1, V, 1, 2, d)
    ra = _vv(V, 5, 0, d)
    aDa = _vv(V, 0, 1, d)
    aDGDa = _vv(V, 1, 2, d)
    c = lam * (1.0 - lam)
    Fl = (1.0 - 2.0 * lam) * ra - c * aDa
    Fll = -2.0 * ra - 2.0 * (1.0 - 2.0 * lam) * aDa + 2.0 * c * aDGDa
    return ra, aDa, Fl, Fll


@njit(cache=True, inline="always")
def _quad_inv(i, Q, W, V, d):
    """r.Q_i^-1.r (uses W[4] and V[3])."""
    for p in range(d):
        for q in range(d):
            W[4, p, q] = Q[i, p, q]
    _inv_w(W, 4, 1, d)
    _wv(W, 1, V, 5, 3, d)
    return _vv(V, 5, 3, d)


@njit(cache=True, inline="always")
def lambda_star(i, j, Q, W, V, lam0, model, d):
    """The Perram-Wertheim lambda* of the pair (i, j) (r = x_j - x_i in V[5]): safeguarded Newton
    on F_lam = 0 inside the bracket (0, 1), warm-started from lam0 in (0, 1) (else the exact
    sphere value); 0.5 for Gay-Berne.  Leaves G = C(lam*)^-1 in W[1], D = Qj - Qi in W[2], a = G r
    in V[0], D a in V[1], G D a in V[2].  Returns (lam, r.a, F_lamlam, Newton evaluations)."""
    for p in range(d):
        for q in range(d):
            W[2, p, q] = Q[j, p, q] - Q[i, p, q]

    nit = 0
    if model == GB:
        lam = 0.5
        ra, aDa, Fl, Fll = _lam_eval(lam, i, j, Q, W, V, d)
    else:
        lo = 0.0
        hi = 1.0
        lam = lam0
        if not (lam0 > 0.0 and lam0 < 1.0):
            # cold start, exact for spheres: lam* = q/(p+q), p^2 = r.Qi^-1.r, q^2 = r.Qj^-1.r
            pp = np.sqrt(_quad_inv(i, Q, W, V, d))
            qq = np.sqrt(_quad_inv(j, Q, W, V, d))
            lam = qq / (pp + qq)
        while True:
            ra, aDa, Fl, Fll = _lam_eval(lam, i, j, Q, W, V, d)
            nit += 1
            # F is concave in lam, so F_lam decreases: keep the root bracketed
            if Fl > 0.0:
                lo = lam
            else:
                hi = lam
            step = -Fl / Fll
            if abs(step) <= max(LAM_TOL * min(lam, 1.0 - lam), 1e-15):
                if step != 0.0:
                    # apply the last Newton step to first order, G' = G - step G D G,
                    # a' = a - step G D a (error O((step/lam)^2)), instead of a new inversion
                    for p in range(d):
                        for q in range(d):
                            acc = 0.0
                            for k in range(d):
                                acc += W[1, p, k] * W[2, k, q]
                            W[3, p, q] = acc
                    for p in range(d):
                        for q in range(p, d):
                            acc = 0.0
                            for k in range(d):
                                acc += W[3, p, k] * W[1, k, q]
                            W[1, p, q] -= step * acc
                            W[1, q, p] = W[1, p, q]
                    for p in range(d):
                        V[0, p] -= step * V[2, p]
                    lam += step
                    _wv(W, 2, V, 0, 1, d)
                    _wv(W, 1, V, 1, 2, d)
                    ra = _vv(V, 5, 0, d)
                    aDa = _vv(V, 0, 1, d)
                    aDGDa = _vv(V, 1, 2, d)
                    Fll = (-2.0 * ra - 2.0 * (1.0 - 2.0 * lam) * aDa
                           + 2.0 * lam * (1.0 - lam) * aDGDa)
                break
            if nit >= LAM_MAXIT or hi - lo <= 4e-16:
                break
            new = lam + step
            if not (new > lo and new < hi):
                new = 0.5 * (lo + hi)  # safeguard: bisection inside the bracket
            lam = new

    return lam, ra, Fll, nit


@njit(cache=True, inline="always")
def pair_kernel_d(i, j, Q, dQ, d2Q, lam0, model, order, cutoff, gout, krow, hess, W, V, wf,
                  d, dr):
    """Contact function of the pair (i, j) and its derivatives, for a literal dimension d, d_r.

    The caller puts r = x_j - x_i (minimum image) in V[5].  Q (N,d,d), dQ (N,d_r,d,d),
    d2Q (N,d_r,d_r,d,d): per-particle frames.  lam0: warm start in (0,1) (else cold start).
    model: PW or GB.  order: 0 (s), 1 (+grad), 2 (+hess).  Derivatives are computed only when
    s < cutoff: ds/du into gout[krow, :], d2s/du2 into hess (2 d_f, 2 d_f), u = [x_i, rot_i, x_j,
    rot_j].  Returns (s, lam, number of Newton evaluations).
    """
    df = d + dr
    lam, ra, Fll, nit = lambda_star(i, j, Q, W, V, lam0, model, d)

    c = lam * (1.0 - lam)
    F = c * ra
    s = np.sqrt(F)
    if order == 0 or not (s < cutoff):
        return s, lam, nit

    # ---------------- first derivatives of F (at fixed lam: envelope theorem) ----------------
    n = 2 * df
    l1 = 1.0 - lam
    for p in range(d):
        gout[krow, p] = -2.0 * c * V[0, p]          # F_r = 2 c a; d/dx_i = -, d/dx_j = +
        gout[krow, df + p] = 2.0 * c * V[0, p]
    # w_t = dC_t a: i's DOFs (t < dr) with (1-lam) dQi, j's with lam dQj  -> V[6 + t]
    for t in range(2 * dr):
        if t < dr:
            pi, u, fac, col = i, t, l1, d + t
        else:
            pi, u, fac, col = j, t - dr, lam, df + d + (t - dr)
        aw = 0.0
        for p in range(d):
            acc = 0.0
            for q in range(d):
                acc += dQ[pi, u, p, q] * V[0, q]
            V[6 + t, p] = fac * acc
            aw += V[0, p] * V[6 + t, p]
        gout[krow, col] = -c * aw                    # dF = -c a.dC.a

    if order >= 2:
        # ---------------- second derivatives of F at fixed lam ----------------
        for k in range(n):
            for m in range(n):
                hess[k, m] = 0.0
        for p in range(d):
            for q in range(d):
                v = 2.0 * c * W[1, p, q]               # F_rr = 2 c G
                hess[p, q] = v
                hess[df + p, df + q] = v
                hess[p, df + q] = -v
                hess[df + p, q] = -v
        for t in range(2 * dr):
            col = d + t if t < dr else df + d + (t - dr)
            _wv(W, 1, V, 6 + t, 3, d)                  # V[3] = G w_t
            for p in range(d):
                v = -2.0 * c * V[3, p]                 # F_{r,u} = -2 c G w_u
                hess[df + p, col] = v
                hess[col, df + p] = v
                hess[p, col] = -v
                hess[col, p] = -v
            for t2 in range(t, 2 * dr):
                col2 = d + t2 if t2 < dr else df + d + (t2 - dr)
                v = 2.0 * c * _vv(V, 3, 6 + t2, d)     # c [2 w_u.G.w_v - a.d2C_uv.a]
                if (t < dr) == (t2 < dr):
                    if t < dr:
                        pi, u1, u2, fac = i, t, t2, l1
                    else:
                        pi, u1, u2, fac = j, t - dr, t2 - dr, lam
                    acc = 0.0
                    for p in range(d):
                        for q in range(d):
                            acc += V[0, p] * d2Q[pi, u1, u2, p, q] * V[0, q]
                    v -= c * fac * acc
                hess[col, col2] = v
                hess[col2, col] = v

        if model == PW:
            # lambda correction (paper's "corr" terms): - F_{k,lam} F_{m,lam} / F_lamlam with
            #   F_{lam,x_j} = 2 (1-2lam) a - 2 c G D a                      (x_i: minus)
            #   F_{lam,u}   = -(1-2lam) a.dC_u.a + c [2 (GDa).dC_u.a - a.dD_u.a],
            #   dD_u = -dQi_u (u on i) or +dQj_u (u on j);
            #   a.dD.a = -a.w/(1-lam) for i, +a.w/lam for j; c/(1-lam) = lam, c/lam = 1-lam
            for p in range(d):
                v = 2.0 * (1.0 - 2.0 * lam) * V[0, p] - 2.0 * c * V[2, p]
                wf[p] = -v
                wf[df + p] = v
            for t in range(2 * dr):
                aw = _vv(V, 0, 6 + t, d)
                gw = _vv(V, 2, 6 + t, d)
                if t < dr:
                    wf[d + t] = -(1.0 - 2.0 * lam) * aw + 2.0 * c * gw + lam * aw
                else:
                    wf[df + d + t - dr] = -(1.0 - 2.0 * lam) * aw + 2.0 * c * gw - l1 * aw
            inv = -1.0 / Fll
            for k in range(n):
                fk = wf[k] * inv
                for m in range(k, n):
                    hess[k, m] += fk * wf[m]
                    hess[m, k] = hess[k, m]

        # ---------------- derivatives of s = sqrt(F) ----------------
        i2s = 0.5 / s
        i4s3 = 0.25 / (s * s * s)
        for k in range(n):
            for m in range(k, n):
                v = hess[k, m] * i2s - gout[krow, k] * gout[krow, m] * i4s3
                hess[k, m] = v
                hess[m, k] = v
    i2s = 0.5 / s
    for k in range(n):
        gout[krow, k] *= i2s
    return s, lam, nit


@njit(cache=True, inline="always")
def load_separation(pos, box, i, j, V, d):
    """V[5] = minimum image of x_j - x_i."""
    for p in range(d):
        x = pos[j, p] - pos[i, p]
        V[5, p] = x - box[p] * np.rint(x / box[p])


@njit(cache=True)
def pair_kernel(r, Q, dQ, d2Q, lam0, model, order, cutoff, grad, hess):
    """One pair (i, j) = (0, 1) with frames Q (2,d,d), dQ, d2Q; r = x_j - x_i.  See pair_kernel_d.

    grad: (1, 2 d_f) output, hess: (2 d_f, 2 d_f) output.  Returns (s, lam, iterations).
    """
    d = r.shape[0]
    if d == 2:
        W, V, wf = np.empty((5, 2, 2)), np.empty((8, 2)), np.empty(6)
        for p in range(2):
            V[5, p] = r[p]
        return pair_kernel_d(0, 1, Q, dQ, d2Q, lam0, model, order, cutoff, grad, 0, hess, W, V,
                             wf, 2, 1)
    W, V, wf = np.empty((5, 3, 3)), np.empty((10, 3)), np.empty(10)
    for p in range(3):
        V[5, p] = r[p]
    return pair_kernel_d(0, 1, Q, dQ, d2Q, lam0, model, order, cutoff, grad, 0, hess, W, V, wf,
                         3, 2)


@njit(cache=True)
def _solve_lambda_pairs(r, Qi, Qj, lam0, model):
    P, d = r.shape
    W = np.empty((5, d, d))
    V = np.empty((6 + 2 * (d - 1), d))
    Qp = np.empty((2, d, d))
    out = np.empty(P)
    for k in range(P):
        for p in range(d):
            V[5, p] = r[k, p]
            for q in range(d):
                Qp[0, p, q] = Qi[k, p, q]
                Qp[1, p, q] = Qj[k, p, q]
        lam, _, _, _ = lambda_star(0, 1, Qp, W, V, lam0[k], model, d)
        out[k] = lam
    return out


def solve_lambda(r, Qi, Qj, lam=None, model=PW):
    """lambda* of many pairs with separations r (P, d) and shape matrices Qi, Qj (P, d, d): the
    kernel's own solve (:func:`lambda_star`), warm-started where lam is in (0, 1)."""
    r = np.ascontiguousarray(r, dtype=float)
    lam0 = np.full(len(r), -1.0) if lam is None else np.ascontiguousarray(lam, dtype=float)
    return _solve_lambda_pairs(r, np.ascontiguousarray(Qi, dtype=float),
                               np.ascontiguousarray(Qj, dtype=float), lam0, int(model))


@dataclass
class PairResult:
    s: float            # r / sigma
    lam: float          # lambda* (0.5 for Gay-Berne)
    sigma: float        # contact distance along r
    grad: np.ndarray    # ds/du, u = [x_i, rot_i, x_j, rot_j]
    hess: np.ndarray    # d2s/du2
    iterations: int


def pair_contact(r, mu_i, semi_i, mu_j, semi_j, model="pw", order=2, lam0=-1.0, cutoff=np.inf):
    """s = r/sigma of one pair, with its exact first and second derivatives.

    r = x_j - x_i (already minimum-imaged), mu_*: major axes (normalised here), semi_*: (A, B).
    Derivatives are with respect to [x_i, rot_i, x_j, rot_j] (module docstring).
    """
    r = np.ascontiguousarray(r, dtype=float)
    d = r.shape[0]
    fr = particle_frames(np.array([mu_i, mu_j], dtype=float), np.array([semi_i, semi_j], dtype=float))
    n = 2 * dof_per_particle(d)
    grad = np.zeros((1, n))
    hess = np.zeros((n, n))
    s, lam, nit = pair_kernel(r, fr.Q, fr.dQ, fr.d2Q, float(lam0), model_code(model), int(order),
                              float(cutoff), grad, hess)
    return PairResult(s, lam, float(np.linalg.norm(r)) / s, grad[0], hess, nit)
