"""Contact geometry of ellipses (2D) and prolate spheroids (3D).

One dimension-generic formulation (../shared/MATH.md):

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
    raise ValueError(f"dim: must be 2 or 3, got {dim}")


def model_code(model) -> int:
    if isinstance(model, (int, np.integer)) and int(model) in (PW, GB):
        return int(model)
    try:
        return MODELS[str(model).lower()]
    except KeyError:
        raise ValueError(f"contact_model: must be 'pw' or 'gb', got {model!r}") from None


# --------------------------------------------------------------------------------------------
# per-particle frames: Q, dQ/drot, d2Q/drot2
# --------------------------------------------------------------------------------------------

def tangent_basis(mu):
    """Deterministic orthonormal basis (e1, e2) of the plane normal to each unit vector mu (N,3).

    e1 is the coordinate axis least aligned with mu (lowest index on ties), made orthogonal to mu;
    e2 = mu x e1.  Returns two arrays of shape (N, 3).
    """
    mu = np.atleast_2d(np.asarray(mu, dtype=float))
    k = np.argmin(np.abs(mu), axis=1)
    ax = np.zeros_like(mu)
    ax[np.arange(len(mu)), k] = 1.0
    e1 = ax - np.sum(ax * mu, axis=1)[:, None] * mu
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    e2 = np.cross(mu, e1)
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
    """Generators E_k of the rotational DOFs, shape (N, d_r, d, d) (d_r = 1 in 2D, 2 in 3D)."""
    mu = np.atleast_2d(np.asarray(mu, dtype=float))
    n, d = mu.shape
    if d == 2:
        J = np.array([[0.0, -1.0], [1.0, 0.0]])
        return np.broadcast_to(J, (n, 1, 2, 2)).copy()
    e1, e2 = tangent_basis(mu)
    return np.stack([_cross_matrix(e1), _cross_matrix(e2)], axis=1)


def shape_matrices(mu, A, B):
    """Q_k = A^2 mu mu^T + B^2 (1 - mu mu^T), shape (N, d, d)."""
    mu = np.atleast_2d(np.asarray(mu, dtype=float))
    A = np.asarray(A, dtype=float).reshape(-1)
    B = np.asarray(B, dtype=float).reshape(-1)
    d = mu.shape[1]
    mm = mu[:, :, None] * mu[:, None, :]
    return (A**2 - B**2)[:, None, None] * mm + (B**2)[:, None, None] * np.eye(d)[None]


@dataclass(frozen=True)
class Frames:
    """Per-particle shape matrices and their rotational derivatives (MATH.md, Rotations)."""

    Q: np.ndarray    # (N, d, d)
    dQ: np.ndarray   # (N, d_r, d, d)      dQ/drot_k = E_k Q - Q E_k
    d2Q: np.ndarray  # (N, d_r, d_r, d, d) symmetric second derivative at rot = 0

    @property
    def dim(self):
        return self.Q.shape[1]


def particle_frames(orientation, semi_axes) -> Frames:
    mu = np.atleast_2d(np.asarray(orientation, dtype=float))
    sa = np.atleast_2d(np.asarray(semi_axes, dtype=float))
    mu = mu / np.linalg.norm(mu, axis=1)[:, None]
    Q = shape_matrices(mu, sa[:, 0], sa[:, 1])
    E = rotation_generators(mu)
    EQ = E @ Q[:, None]
    QE = Q[:, None] @ E
    dQ = EQ - QE
    n, dr, d, _ = E.shape
    d2Q = np.empty((n, dr, dr, d, d))
    for k in range(dr):
        for l in range(dr):
            Ek, El = E[:, k], E[:, l]
            sym = 0.5 * (Ek @ El + El @ Ek)
            d2Q[:, k, l] = sym @ Q + Q @ sym - Ek @ Q @ El - El @ Q @ Ek
    return Frames(np.ascontiguousarray(Q), np.ascontiguousarray(dQ), np.ascontiguousarray(d2Q))


def rotate_orientation(mu, rot):
    """Apply the rotational DOF increments `rot` (N, d_r) to unit axes mu (N, d): exp map."""
    mu = np.atleast_2d(np.asarray(mu, dtype=float))
    rot = np.asarray(rot, dtype=float).reshape(len(mu), -1)
    if mu.shape[1] == 2:
        c, s = np.cos(rot[:, 0]), np.sin(rot[:, 0])
        out = np.stack([c * mu[:, 0] - s * mu[:, 1], s * mu[:, 0] + c * mu[:, 1]], axis=1)
    else:
        e1, e2 = tangent_basis(mu)
        w = rot[:, :1] * e1 + rot[:, 1:2] * e2          # w is orthogonal to mu
        th = np.linalg.norm(w, axis=1)[:, None]
        axis = np.divide(w, th, out=np.zeros_like(w), where=th > 0)
        # Rodrigues with the rotation axis orthogonal to mu
        out = np.cos(th) * mu + np.sin(th) * np.cross(axis, mu)
    return out / np.linalg.norm(out, axis=1)[:, None]


# --------------------------------------------------------------------------------------------
# Numba pair kernel
# --------------------------------------------------------------------------------------------

@njit(cache=True, inline="always")
def _inv_sym(C, G, d):
    """Inverse of a symmetric positive-definite 2x2 or 3x3 matrix (adjugate formula)."""
    if d == 2:
        idet = 1.0 / (C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0])
        G[0, 0] = C[1, 1] * idet
        G[1, 1] = C[0, 0] * idet
        G[0, 1] = -C[0, 1] * idet
        G[1, 0] = G[0, 1]
    else:
        c00 = C[1, 1] * C[2, 2] - C[1, 2] * C[2, 1]
        c01 = C[1, 2] * C[2, 0] - C[1, 0] * C[2, 2]
        c02 = C[1, 0] * C[2, 1] - C[1, 1] * C[2, 0]
        idet = 1.0 / (C[0, 0] * c00 + C[0, 1] * c01 + C[0, 2] * c02)
        G[0, 0] = c00 * idet
        G[0, 1] = (C[0, 2] * C[2, 1] - C[0, 1] * C[2, 2]) * idet
        G[0, 2] = (C[0, 1] * C[1, 2] - C[0, 2] * C[1, 1]) * idet
        G[1, 1] = (C[0, 0] * C[2, 2] - C[0, 2] * C[2, 0]) * idet
        G[1, 2] = (C[0, 2] * C[1, 0] - C[0, 0] * C[1, 2]) * idet
        G[2, 2] = (C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]) * idet
        G[1, 0] = G[0, 1]
        G[2, 0] = G[0, 2]
        G[2, 1] = G[1, 2]


@njit(cache=True, inline="always")
def _matvec(M, v, out, d):
    for p in range(d):
        acc = 0.0
        for q in range(d):
            acc += M[p, q] * v[q]
        out[p] = acc


@njit(cache=True, inline="always")
def _dot(u, v, d):
    acc = 0.0
    for p in range(d):
        acc += u[p] * v[p]
    return acc


@njit(cache=True, inline="always")
def _lam_eval(lam, r, Qi, Qj, D, C, G, a, Da, GDa, d):
    """C, G, a, Da, GDa at lam; returns (r.a, a.D.a, F_lam, F_lamlam)."""
    for p in range(d):
        for q in range(d):
            C[p, q] = (1.0 - lam) * Qi[p, q] + lam * Qj[p, q]
    _inv_sym(C, G, d)
    _matvec(G, r, a, d)
    _matvec(D, a, Da, d)
    _matvec(G, Da, GDa, d)
    ra = _dot(r, a, d)
    aDa = _dot(a, Da, d)
    aDGDa = _dot(Da, GDa, d)
    c = lam * (1.0 - lam)
    Fl = (1.0 - 2.0 * lam) * ra - c * aDa
    Fll = -2.0 * ra - 2.0 * (1.0 - 2.0 * lam) * aDa + 2.0 * c * aDGDa
    return ra, aDa, Fl, Fll


@njit(cache=True)
def pair_kernel(r, Qi, Qj, dQi, dQj, d2Qi, d2Qj, lam0, model, order, cutoff, grad, hess, wm, wv, wf):
    """Contact function of one pair and its derivatives.

    r: (d,) minimum-image x_j - x_i.  Q*, dQ*, d2Q*: frames of i and j.  lam0: warm start in (0,1)
    (anything else: cold start).  model: PW or GB.  order: 0 (s), 1 (+grad), 2 (+hess).
    cutoff: derivatives are only computed when s < cutoff.  grad (2 d_f,), hess (2 d_f, 2 d_f):
    outputs, derivatives of s with respect to [x_i, rot_i, x_j, rot_j].
    Workspace: wm (4, d, d), wv (5 + 2 d_r, d), wf (2 d_f,).
    Returns (s, lam, number of Newton evaluations).
    """
    d = r.shape[0]
    dr = dQi.shape[0]
    df = d + dr
    C = wm[0]
    G = wm[1]
    D = wm[2]
    a = wv[0]
    Da = wv[1]
    GDa = wv[2]
    tmp = wv[3]
    tmp2 = wv[4]
    for p in range(d):
        for q in range(d):
            D[p, q] = Qj[p, q] - Qi[p, q]

    nit = 0
    if model == GB:
        lam = 0.5
        ra, aDa, Fl, Fll = _lam_eval(lam, r, Qi, Qj, D, C, G, a, Da, GDa, d)
    else:
        lo = 0.0
        hi = 1.0
        lam = lam0
        if not (lam0 > 0.0 and lam0 < 1.0):
            # cold start, exact for spheres: lam* = q/(p+q), p^2 = r.Qi^-1.r, q^2 = r.Qj^-1.r
            _inv_sym(Qi, G, d)
            _matvec(G, r, a, d)
            pp = np.sqrt(_dot(r, a, d))
            _inv_sym(Qj, G, d)
            _matvec(G, r, a, d)
            qq = np.sqrt(_dot(r, a, d))
            lam = qq / (pp + qq)
        while True:
            ra, aDa, Fl, Fll = _lam_eval(lam, r, Qi, Qj, D, C, G, a, Da, GDa, d)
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
                    # a' = a - step G D a (error O(step^2) ~ 1e-20), instead of a new inversion
                    GD = wm[3]
                    for p in range(d):
                        for q in range(d):
                            acc = 0.0
                            for k in range(d):
                                acc += G[p, k] * D[k, q]
                            GD[p, q] = acc
                    for p in range(d):
                        for q in range(p, d):
                            acc = 0.0
                            for k in range(d):
                                acc += GD[p, k] * G[k, q]
                            G[p, q] -= step * acc
                            G[q, p] = G[p, q]
                    for p in range(d):
                        a[p] -= step * GDa[p]
                    lam += step
                    _matvec(D, a, Da, d)
                    _matvec(G, Da, GDa, d)
                    ra = _dot(r, a, d)
                    aDa = _dot(a, Da, d)
                    aDGDa = _dot(Da, GDa, d)
                    Fll = (-2.0 * ra - 2.0 * (1.0 - 2.0 * lam) * aDa
                           + 2.0 * lam * (1.0 - lam) * aDGDa)
                break
            if nit >= LAM_MAXIT or hi - lo <= 4e-16:
                break
            new = lam + step
            if not (new > lo and new < hi):
                new = 0.5 * (lo + hi)  # safeguard: bisection inside the bracket
            lam = new

    c = lam * (1.0 - lam)
    F = c * ra
    s = np.sqrt(F)
    if order == 0 or not (s < cutoff):
        return s, lam, nit

    # ---------------- first derivatives of F (at fixed lam: envelope theorem) ----------------
    n = 2 * df
    l1 = 1.0 - lam
    for k in range(n):
        grad[k] = 0.0
    for p in range(d):
        grad[p] = -2.0 * c * a[p]          # F_r = 2 c a; d/dx_i = -, d/dx_j = +
        grad[df + p] = 2.0 * c * a[p]
    # w_t = dC_t a for the rotational DOFs: i's (t < dr) with (1-lam) dQi, j's with lam dQj
    for u in range(dr):
        wi = wv[5 + u]
        wj = wv[5 + dr + u]
        _matvec(dQi[u], a, wi, d)
        _matvec(dQj[u], a, wj, d)
        for p in range(d):
            wi[p] *= l1
            wj[p] *= lam
        grad[d + u] = -c * _dot(a, wi, d)  # dF = -c a.dC.a
        grad[df + d + u] = -c * _dot(a, wj, d)

    if order >= 2:
        # ---------------- second derivatives of F at fixed lam ----------------
        for k in range(n):
            for m in range(n):
                hess[k, m] = 0.0
        for p in range(d):
            for q in range(d):
                v = 2.0 * c * G[p, q]      # F_rr = 2 c G
                hess[p, q] = v
                hess[df + p, df + q] = v
                hess[p, df + q] = -v
                hess[df + p, q] = -v
        for t in range(2 * dr):
            w = wv[5 + t]
            col = d + t if t < dr else df + d + (t - dr)
            _matvec(G, w, tmp, d)
            for p in range(d):
                v = -2.0 * c * tmp[p]      # F_{r,u} = -2 c G w_u
                hess[df + p, col] = v
                hess[col, df + p] = v
                hess[p, col] = -v
                hess[col, p] = -v
            for t2 in range(t, 2 * dr):
                col2 = d + t2 if t2 < dr else df + d + (t2 - dr)
                v = 2.0 * c * _dot(tmp, wv[5 + t2], d)   # c [2 w_u.G.w_v - a.d2C_uv.a]
                if t < dr and t2 < dr:
                    _matvec(d2Qi[t, t2], a, tmp2, d)
                    v -= c * l1 * _dot(a, tmp2, d)
                elif t >= dr and t2 >= dr:
                    _matvec(d2Qj[t - dr, t2 - dr], a, tmp2, d)
                    v -= c * lam * _dot(a, tmp2, d)
                hess[col, col2] = v
                hess[col2, col] = v

        if model == PW:
            # lambda correction (paper's "corr" terms): - F_{k,lam} F_{m,lam} / F_lamlam with
            #   F_{lam,x_j} = 2 (1-2lam) a - 2 c G D a                      (x_i: minus)
            #   F_{lam,u}   = -(1-2lam) a.dC_u.a + c [2 (GDa).dC_u.a - a.dD_u.a],
            #   dD_u = -dQi_u (u on i) or +dQj_u (u on j)
            for p in range(d):
                v = 2.0 * (1.0 - 2.0 * lam) * a[p] - 2.0 * c * GDa[p]
                wf[p] = -v
                wf[df + p] = v
            for u in range(dr):
                wi = wv[5 + u]
                wj = wv[5 + dr + u]
                awi = _dot(a, wi, d)
                awj = _dot(a, wj, d)
                # a.dD.a = -awi/(1-lam) for i, +awj/lam for j; c/(1-lam) = lam, c/lam = 1-lam
                wf[d + u] = -(1.0 - 2.0 * lam) * awi + 2.0 * c * _dot(GDa, wi, d) + lam * awi
                wf[df + d + u] = -(1.0 - 2.0 * lam) * awj + 2.0 * c * _dot(GDa, wj, d) - l1 * awj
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
                v = hess[k, m] * i2s - grad[k] * grad[m] * i4s3
                hess[k, m] = v
                hess[m, k] = v
    i2s = 0.5 / s
    for k in range(n):
        grad[k] *= i2s
    return s, lam, nit


def workspace(dim):
    """Scratch arrays for :func:`pair_kernel`."""
    dr = dof_per_particle(dim) - dim
    return (np.empty((4, dim, dim)), np.empty((5 + 2 * dr, dim)),
            np.empty(2 * dof_per_particle(dim)))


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
    r = np.asarray(r, dtype=float)
    d = r.shape[0]
    fr = particle_frames(np.array([mu_i, mu_j], dtype=float), np.array([semi_i, semi_j], dtype=float))
    n = 2 * dof_per_particle(d)
    grad = np.zeros(n)
    hess = np.zeros((n, n))
    wm, wv, wf = workspace(d)
    s, lam, nit = pair_kernel(r, fr.Q[0], fr.Q[1], fr.dQ[0], fr.dQ[1], fr.d2Q[0], fr.d2Q[1],
                              float(lam0), model_code(model), int(order), float(cutoff),
                              grad, hess, wm, wv, wf)
    return PairResult(s, lam, float(np.linalg.norm(r)) / s, grad, hess, nit)
