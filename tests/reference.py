"""Independent pure-numpy reference for the contact function s(u) (no import of ellipslepc).

Complex-step safe: every operation is analytic in u (no abs, no conjugation, no norm of a
complex vector), so s(u + i h e_k) = s(u) + i h ds/du_k + O(h^2) and the gradient

    grad_k = Im s(u + i h e_k) / h,      h = 1e-30,

is exact to round-off.  The Hessian is a central difference of that gradient.

Conventions (docs/geometry.md, "Conventions"; module docstring of ellipslepc.core.geometry):

* x0 (2, d): reference centres of i and j; mu0 (2, d): reference major axes; semi (2, 2): (A, B)
  of i and j.  u (2 d_f,) = [dx_i (d), rot_i (d_r), dx_j (d), rot_j (d_r)], a displacement from
  the reference configuration.
* 2D: mu(theta) = R(theta) mu0, R(theta) = [[cos, -sin], [sin, cos]].
* 3D: w = w1 e1 + w2 e2 in the tangent basis (e1, e2) of mu0, mu(w) = exp([w]x) mu0 (Rodrigues,
  written with w.w, a Taylor branch for small |w.w|).
* Q = A^2 mu mu^T + B^2 (1 - mu mu^T); C(lam) = (1-lam) Q_i + lam Q_j; r = x_j - x_i;
  PW: lam* solves F_lam = 0 with F(lam) = lam (1-lam) r^T C^-1 r; GB: lam = 1/2;
  s = sqrt(F(lam*)).
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

H_CS = 1e-30          # complex step
H_FD = 1e-5           # finite-difference step of the Hessian


# --------------------------------------------------------------------------------------------
# kinematics
# --------------------------------------------------------------------------------------------

def ref_tangent_basis(mu):
    """(e1, e2) for one unit vector mu (3,): e1 = least-aligned coordinate axis (lowest index on
    ties) made orthogonal to mu, e2 = mu x e1 (specification of geometry.tangent_basis)."""
    mu = np.asarray(mu, dtype=float)
    mu = mu / np.sqrt(mu @ mu)
    k = int(np.argmin(np.abs(mu)))
    e = np.zeros(3)
    e[k] = 1.0
    e1 = e - (e @ mu) * mu
    e1 = e1 / np.sqrt(e1 @ e1)
    e2 = np.cross(mu, e1)
    return e1, e2


def _cross_mat(w):
    z = np.zeros_like(w[0])
    return np.array([[z, -w[2], w[1]],
                     [w[2], z, -w[0]],
                     [-w[1], w[0], z]])


def rodrigues(w):
    """R = exp([w]x) = I + f1(t) W + f2(t) W^2, t = w.w (no conjugation: analytic in w)."""
    w = np.asarray(w)
    W = _cross_mat(w)
    t = w @ w
    if abs(t) < 1e-6:
        f1 = 1.0 - t / 6.0 + t * t / 120.0 - t**3 / 5040.0
        f2 = 0.5 - t / 24.0 + t * t / 720.0 - t**3 / 40320.0
    else:
        th = np.sqrt(t + 0j) if np.iscomplexobj(t) else np.sqrt(t)
        f1 = np.sin(th) / th
        f2 = (1.0 - np.cos(th)) / t
    return np.eye(3) + f1 * W + f2 * (W @ W)


def _axis(mu0, rot):
    """Rotated unit axis (analytic in rot)."""
    mu0 = np.asarray(mu0, dtype=float)
    mu0 = mu0 / np.sqrt(mu0 @ mu0)
    if mu0.shape[0] == 2:
        th = rot[0]
        c, s = np.cos(th), np.sin(th)
        return np.array([c * mu0[0] - s * mu0[1], s * mu0[0] + c * mu0[1]])
    e1, e2 = ref_tangent_basis(mu0)
    w = rot[0] * e1 + rot[1] * e2
    return rodrigues(w) @ mu0


def _shape(mu, A, B):
    d = mu.shape[0]
    mm = np.outer(mu, mu)              # no conjugate
    return A * A * mm + B * B * (np.eye(d) - mm)


def configuration(u, x0, mu0, semi):
    """(r, Q_i, Q_j) at displacement u (real or complex)."""
    x0 = np.asarray(x0, dtype=float)
    mu0 = np.asarray(mu0, dtype=float)
    semi = np.asarray(semi, dtype=float)
    d = x0.shape[1]
    dr = 1 if d == 2 else 2
    df = d + dr
    u = np.asarray(u)
    xi = x0[0] + u[:d]
    xj = x0[1] + u[df:df + d]
    mi = _axis(mu0[0], u[d:df])
    mj = _axis(mu0[1], u[df + d:2 * df])
    Qi = _shape(mi, semi[0, 0], semi[0, 1])
    Qj = _shape(mj, semi[1, 0], semi[1, 1])
    return xj - xi, Qi, Qj


# --------------------------------------------------------------------------------------------
# contact function
# --------------------------------------------------------------------------------------------

def _F_parts(lam, r, Qi, Qj):
    """F, F_lam, F_lamlam at lam (analytic)."""
    C = (1.0 - lam) * Qi + lam * Qj
    D = Qj - Qi
    a = np.linalg.solve(C, r)
    Da = D @ a
    GDa = np.linalg.solve(C, Da)
    ra = r @ a
    aDa = a @ Da
    c = lam * (1.0 - lam)
    F = c * ra
    Fl = (1.0 - 2.0 * lam) * ra - c * aDa
    Fll = -2.0 * ra - 2.0 * (1.0 - 2.0 * lam) * aDa + 2.0 * c * (Da @ GDa)
    return F, Fl, Fll


def ref_lambda(r, Qi, Qj, model="pw"):
    """lam*: real bracketed solve (brentq) on the real parts, then Newton in complex arithmetic."""
    if model == "gb":
        return 0.5
    rr, Qir, Qjr = np.real(r), np.real(Qi), np.real(Qj)

    def fl(x):
        return _F_parts(x, rr, Qir, Qjr)[1]

    lam = brentq(fl, 0.0, 1.0, xtol=1e-300, maxiter=500)
    for _ in range(3):  # real Newton polish
        _, Fl, Fll = _F_parts(lam, rr, Qir, Qjr)
        step = -Fl / Fll
        if not (0.0 < lam + step < 1.0):
            break
        lam += step
        if abs(step) < 1e-17:
            break
    if np.iscomplexobj(r) or np.iscomplexobj(Qi) or np.iscomplexobj(Qj):
        lam = complex(lam)
        for _ in range(3):
            _, Fl, Fll = _F_parts(lam, r, Qi, Qj)
            lam = lam - Fl / Fll
    return lam


def ref_contact(u, x0, mu0, semi, model="pw"):
    """(s, lam) at displacement u."""
    r, Qi, Qj = configuration(u, x0, mu0, semi)
    lam = ref_lambda(r, Qi, Qj, model)
    F = _F_parts(lam, r, Qi, Qj)[0]
    return np.sqrt(F + 0j) if np.iscomplexobj(F) else np.sqrt(F), lam


def ref_s(u, x0, mu0, semi, model="pw"):
    return ref_contact(u, x0, mu0, semi, model)[0]


def ref_grad(u, x0, mu0, semi, model="pw", h=H_CS):
    u = np.asarray(u, dtype=float)
    n = u.shape[0]
    g = np.empty(n)
    for k in range(n):
        up = u.astype(complex)
        up[k] += 1j * h
        g[k] = np.imag(ref_s(up, x0, mu0, semi, model)) / h
    return g


def ref_hess(u, x0, mu0, semi, model="pw", step=H_FD, stencil=2):
    """Central differences of the complex-step gradient, symmetrised.

    stencil=2: (g(u+h) - g(u-h)) / 2h; stencil=4: fourth-order five-point formula.
    """
    u = np.asarray(u, dtype=float)
    n = u.shape[0]
    H = np.empty((n, n))
    for k in range(n):
        e = np.zeros(n)
        e[k] = step
        if stencil == 2:
            H[:, k] = (ref_grad(u + e, x0, mu0, semi, model)
                       - ref_grad(u - e, x0, mu0, semi, model)) / (2 * step)
        else:
            H[:, k] = (-ref_grad(u + 2 * e, x0, mu0, semi, model)
                       + 8 * ref_grad(u + e, x0, mu0, semi, model)
                       - 8 * ref_grad(u - e, x0, mu0, semi, model)
                       + ref_grad(u - 2 * e, x0, mu0, semi, model)) / (12 * step)
    return 0.5 * (H + H.T)
