"""Independent oracle: the paper's 2D closed forms (Schreck et al., Phys. Rev. E 85, 061305
(2012), Sec. II A-C).

Everything here is written from the paper's equations, in the paper's own variables, and does not
import ``ellipslepc``.  Conventions (docs/geometry.md, "Conventions"):

* a_k, b_k are FULL axis lengths (major, minor): a = 2A, b = 2B with A, B the semi-axes used by
  the package.  Eq. (2)'s sigma0 gives (b_i + b_j)/2 for disks, Eq. (10)'s prefactor is b_i/2.
* r_ij = r_j - r_i, psi_ij its polar angle, psi_hat = (-sin psi, cos psi); theta_k the angle of
  the major axis mu_k = (cos theta_k, sin theta_k).
* V = eps/2 (1 - r/sigma)^2 for r < sigma (Eq. 1).

Functions
---------
sigma_lambda        Eq. (2): sigma_ij(lambda) with sigma0, chi, beta (complex lambda allowed, so the
                    lambda-derivative can be taken by complex step).
sigma_exact         Eq. (2): sigma_ij = min over lambda in (0,1); returns (sigma, lambda_min).
contact_state       sigma, lambda_min, sigma0, chi, beta, eta_pm (Eq. 8), v_pm (Eq. 9),
                    d ln sigma / d psi (Eq. 7), d ln sigma / d theta_i (Eq. 14b) and
                    d ln sigma / d theta_j (Eq. B25) at a given pair geometry.
force_eq5           Eqs. (5)-(6): force vector on i due to j.
torque_eq14         Eq. (14a): F_theta = -sigma dV/dsigma  d ln sigma / d theta_i.
contact_point_eq10  Eqs. (10)-(11): r^c_ij (relative to the centre of i) and tan tau_ij.
torque_eq12         Eq. (12): T_ij = [r^c x F] . z in closed form.
torque_eq10_cross   r^c (Eq. 10) x F (Eq. 5), evaluated as a plain cross product.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, minimize_scalar

__all__ = [
    "sigma_lambda", "sigma_exact", "contact_state", "ContactState", "force_eq5", "dV_dr",
    "torque_eq14", "contact_point_eq10", "torque_eq12", "torque_eq10_cross",
]


# ----------------------------------------------------------------------------------------------
# Eq. (2)
# ----------------------------------------------------------------------------------------------

def _eq2_parts(lam, a_i, b_i, a_j, b_j):
    """sigma0(lambda), chi(lambda), beta(lambda) of Eq. (2) (full axes)."""
    ki = (1.0 - lam) / lam * b_i**2          # (1-lambda)/lambda b_i^2
    kj = lam / (1.0 - lam) * b_j**2          # lambda/(1-lambda) b_j^2
    sigma0 = 0.5 * np.sqrt(b_i**2 / lam + b_j**2 / (1.0 - lam))
    ei = a_i**2 - b_i**2
    ej = a_j**2 - b_j**2
    chi = np.sqrt(ei * ej / ((a_j**2 + ki) * (a_i**2 + kj)))
    beta = (ei * (a_j**2 + ki) / (ej * (a_i**2 + kj))) ** 0.25
    return sigma0, chi, beta


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def sigma_lambda(lam, r_hat, th_i, th_j, a_i, b_i, a_j, b_j):
    """Eq. (2): sigma_ij(lambda) = sigma0 / sqrt(1 - chi/2 sum_pm [beta r.mu_i pm r.mu_j/beta]^2
    / (1 pm chi mu_i.mu_j)).  ``lam`` may be a (complex) scalar or array.  Requires a > b for both
    particles (beta is 0/0 at alpha = 1)."""
    r_hat = _unit(r_hat)
    mu_i = np.array([np.cos(th_i), np.sin(th_i)])
    mu_j = np.array([np.cos(th_j), np.sin(th_j)])
    ri = r_hat @ mu_i
    rj = r_hat @ mu_j
    c = mu_i @ mu_j
    lam = np.asarray(lam)
    if not np.iscomplexobj(lam):
        lam = lam.astype(float)
    sigma0, chi, beta = _eq2_parts(lam, a_i, b_i, a_j, b_j)
    tot = 0.0
    for sgn in (1.0, -1.0):
        tot = tot + (beta * ri + sgn * rj / beta) ** 2 / (1.0 + sgn * chi * c)
    return sigma0 / np.sqrt(1.0 - 0.5 * chi * tot)


def _dsigma_dlam(lam, *args):
    """d sigma(lambda)/d lambda of Eq. (2) by complex step (exact to rounding)."""
    h = 1e-30
    return float(np.imag(sigma_lambda(complex(lam, h), *args)) / h)


def sigma_exact(r_hat, th_i, th_j, a_i, b_i, a_j, b_j, method="brentq", xtol=1e-15):
    """Eq. (2): sigma_ij = min_{lambda in (0,1)} sigma_ij(lambda).  Returns (sigma, lambda_min).

    A coarse grid brackets the (single) minimum; then ``method="brentq"`` finds the zero of
    d sigma/d lambda (complex-step derivative of Eq. 2) to ``xtol``, or ``method="bounded"`` runs
    scipy's bounded Brent minimiser (lambda only to ~sqrt(machine eps): the minimum is flat).
    """
    args = (r_hat, th_i, th_j, a_i, b_i, a_j, b_j)
    grid = np.linspace(1e-6, 1.0 - 1e-6, 401)
    vals = sigma_lambda(grid, *args)
    k = int(np.argmin(vals))
    lo = grid[max(k - 1, 0)]
    hi = grid[min(k + 1, len(grid) - 1)]
    if method == "brentq":
        dlo = _dsigma_dlam(lo, *args)
        dhi = _dsigma_dlam(hi, *args)
        if dlo == 0.0:
            lam = lo
        elif dhi == 0.0:
            lam = hi
        else:
            if not (dlo < 0.0 < dhi):
                raise RuntimeError(f"no sign change of dsigma/dlambda on [{lo}, {hi}]")
            lam = brentq(_dsigma_dlam, lo, hi, args=args, xtol=xtol, rtol=4 * np.finfo(float).eps,
                         maxiter=200)
    elif method == "bounded":
        res = minimize_scalar(lambda x: float(sigma_lambda(x, *args)), bounds=(lo, hi),
                              method="bounded", options={"xatol": 1e-14, "maxiter": 500})
        lam = float(res.x)
    else:
        raise ValueError(method)
    return float(sigma_lambda(lam, *args)), float(lam)


# ----------------------------------------------------------------------------------------------
# Eqs. (5)-(9), (14), (B25)
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ContactState:
    r: float                 # |r_ij|
    psi: float               # polar angle of r_ij = r_j - r_i
    th_i: float
    th_j: float
    sigma: float             # sigma_ij (exact, or at the given lambda)
    lam: float               # lambda_min
    sigma0: float
    chi: float
    beta: float
    eta: tuple               # (eta_+, eta_-), Eq. (8)
    v: tuple                 # (v_+, v_-),     Eq. (9)
    dlnsig_dpsi: float       # Eq. (7)
    dlnsig_dthi: float       # Eq. (14b) = (B24)
    dlnsig_dthj: float       # Eq. (B25)

    @property
    def s(self):
        """r_ij / sigma_ij."""
        return self.r / self.sigma

    @property
    def r_hat(self):
        return np.array([np.cos(self.psi), np.sin(self.psi)])

    @property
    def psi_hat(self):
        return np.array([-np.sin(self.psi), np.cos(self.psi)])


def contact_state(r, th_i, th_j, a_i, b_i, a_j, b_j, lam=None, method="brentq"):
    """Paper quantities of the pair at r = r_j - r_i.  ``lam=None``: the exact sigma (lambda_min
    of Eq. 2); ``lam=0.5`` gives the Gay-Berne approximation."""
    r = np.asarray(r, dtype=float)
    rn = float(np.linalg.norm(r))
    psi = float(np.arctan2(r[1], r[0]))
    args = (r / rn, th_i, th_j, a_i, b_i, a_j, b_j)
    if lam is None:
        sigma, lam = sigma_exact(*args, method=method)
    else:
        lam = float(lam)
        sigma = float(sigma_lambda(lam, *args))
    sigma0, chi, beta = (float(x) for x in _eq2_parts(lam, a_i, b_i, a_j, b_j))
    cij = np.cos(th_i - th_j)
    sij = np.sin(th_i - th_j)
    ci, si = np.cos(th_i - psi), np.sin(th_i - psi)
    cj, sj = np.cos(th_j - psi), np.sin(th_j - psi)
    eta = {}
    v = {}
    for sgn in (1.0, -1.0):
        den = 1.0 + sgn * chi * cij
        eta[sgn] = (beta * ci + sgn * cj / beta) / den          # Eq. (8)
        v[sgn] = (beta * si + sgn * sj / beta) / den            # Eq. (9)
    pref = 0.5 * chi * (sigma / sigma0) ** 2
    # Eq. (7)
    dpsi = pref * sum(eta[sg] * v[sg] * (1.0 + sg * chi * cij) for sg in (1.0, -1.0))
    ep, em = eta[1.0], eta[-1.0]
    # Eq. (14b) / (B24)
    dthi = pref * (ep + em) * (-beta * si + 0.5 * chi * (ep - em) * sij)
    # Eq. (B25)
    dthj = pref * (ep - em) * (-sj / beta - 0.5 * chi * (ep + em) * sij)
    return ContactState(rn, psi, float(th_i), float(th_j), float(sigma), float(lam), sigma0, chi,
                        beta, (ep, em), (v[1.0], v[-1.0]), float(dpsi), float(dthi), float(dthj))


def dV_dr(st: ContactState, eps=1.0):
    """dV/dr = -eps (1 - r/sigma)/sigma (after Eq. 9), zero without overlap."""
    return -eps * (1.0 - st.s) / st.sigma if st.s < 1.0 else 0.0


def force_eq5(st: ContactState, eps=1.0):
    """Eqs. (5)-(6): F_ij = F_ij (r_hat - dln sigma/dpsi psi_hat)/sqrt(1 + (dln sigma/dpsi)^2),
    F_ij = dV/dr sqrt(1 + (dln sigma/dpsi)^2).  Returns (vector force on i, signed F_ij)."""
    g = st.dlnsig_dpsi
    root = np.sqrt(1.0 + g * g)
    Fij = dV_dr(st, eps) * root                                  # Eq. (6)
    vec = Fij * (st.r_hat - g * st.psi_hat) / root               # Eq. (5)
    return vec, Fij


def torque_eq14(st: ContactState, eps=1.0):
    """Eq. (14a): F_theta = -sigma dV/dsigma dln sigma/dtheta_i, -sigma dV/dsigma = -eps s (1-s)."""
    s = st.s
    m_sig_dVdsig = -eps * s * (1.0 - s) if s < 1.0 else 0.0
    return m_sig_dVdsig * st.dlnsig_dthi


# ----------------------------------------------------------------------------------------------
# Eqs. (10)-(12)
# ----------------------------------------------------------------------------------------------

def contact_point_eq10(st: ContactState, alpha, b_i):
    """Eqs. (10)-(11) with alpha = a_i/b_i (particle i's aspect ratio) and b_i its full minor axis.
    Returns (r^c_ij relative to the centre of i, tan tau_ij).  Note: tan tau fixes tau only mod pi
    and Eq. (10) always returns the branch with r^c . mu_i > 0."""
    g = st.dlnsig_dpsi
    t0 = np.tan(st.psi - st.th_i)
    tt = alpha**-2 * (t0 - g) / (1.0 + t0 * g)                   # Eq. (11)
    ci, si = np.cos(st.th_i), np.sin(st.th_i)
    pref = 0.5 * b_i / np.sqrt(alpha**-2 + tt**2)
    rc = pref * np.array([ci - si * tt, si + ci * tt])           # Eq. (10)
    return rc, tt


def torque_eq12(st: ContactState, alpha, b_i, eps=1.0):
    """Eq. (12): T_ij = b_i F_ij/2 (1 - alpha^-2) tan tau / sqrt((alpha^-4 + tan^2)(alpha^-2 + tan^2))."""
    _, Fij = force_eq5(st, eps)
    _, tt = contact_point_eq10(st, alpha, b_i)
    return (0.5 * b_i * Fij * (1.0 - alpha**-2) * tt
            / np.sqrt((alpha**-4 + tt**2) * (alpha**-2 + tt**2)))


def torque_eq10_cross(st: ContactState, alpha, b_i, eps=1.0):
    """[r^c (Eq. 10) x F (Eq. 5)] . z as a plain cross product."""
    F, _ = force_eq5(st, eps)
    rc, _ = contact_point_eq10(st, alpha, b_i)
    return float(rc[0] * F[1] - rc[1] * F[0])
