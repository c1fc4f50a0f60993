"""The kernel against the paper's 2D closed forms (Schreck et al., Phys. Rev. E 85, 061305
(2012), Eqs. 2, 5-12, 14, B25).

The oracle is tests/paper2d.py, written from the paper with FULL axes a = 2A, b = 2B.
Pairs overlap (s = r/sigma in 0.8..0.999) with random orientations and directions; monodisperse
and bidisperse (size ratio 1.4) mixes, aspect ratios in [1.01, 5] (alpha = 1 is excluded: Eq. 2's
beta is 0/0 there).

Relations established here:
* Eq. (2) sigma(lambda) = |r| / sqrt(F(lambda)), F = lambda (1-lambda) r.C(lambda)^-1.r, with the
  same lambda as the kernel; its minimum is the kernel's sigma and lambda_min the kernel's lam.
* Eqs. (5)-(9) give the kernel's force on i; Eq. (14) and (B25) give the kernel's torques.
* Eqs. (10)-(12): Eq. (10) is the contact point on the UNSCALED ellipse i, while the exact torque
  acts at the contact point of the ellipses scaled by s (the Perram-Wertheim point
  p = (1-lam) Q_i C^-1 r = s r^c), so T_exact = s * T_Eq12.  Eq. (10) fixes tau only mod pi; it
  returns the branch with r^c.mu_i > 0, so a plain cross product r^c(Eq. 10) x F(Eq. 5) has the
  wrong sign whenever the contact lies on the rear half of i (about half of random pairs);
  Eq. (12) itself is branch-free and correct.
"""
from __future__ import annotations

import functools
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper2d as P  # noqa: E402

from ellipslepc.core.geometry import pair_contact  # noqa: E402

EPS = 1.0          # spring constant eps of Eq. (1)
RTOL = 1e-10       # the brief's tolerance for forces and torques
NPAIRS = 40

# (label, alpha_i, b_i, alpha_j, b_j) with FULL minor axes b; a = alpha b.
CASES = [
    ("mono-1.01", 1.01, 1.0, 1.01, 1.0),
    ("mono-1.05", 1.05, 1.0, 1.05, 1.0),
    ("mono-2", 2.0, 1.0, 2.0, 1.0),
    ("mono-5", 5.0, 1.0, 5.0, 1.0),
    ("bi-1.05-sl", 1.05, 1.0, 1.05, 1.4),
    ("bi-2-sl", 2.0, 1.0, 2.0, 1.4),
    ("bi-2-ls", 2.0, 1.4, 2.0, 1.0),
    ("bi-2-ll", 2.0, 1.4, 2.0, 1.4),
    ("bi-5-sl", 5.0, 1.0, 5.0, 1.4),
    ("bi-5-ls", 5.0, 1.4, 5.0, 1.0),
    ("mixed-alpha", 1.3, 1.0, 4.0, 1.4),   # Eq. (2) is general; Eqs. (10)-(12) use alpha_i
]
IDS = [c[0] for c in CASES]


def _Q(mu, A, B):
    """Shape matrix of the semi-axes A (along mu), B."""
    mm = np.outer(mu, mu)
    return A**2 * mm + B**2 * (np.eye(2) - mm)


def _mu(th):
    return np.array([np.cos(th), np.sin(th)])


@functools.lru_cache(maxsize=None)
def pairs(case):
    """NPAIRS overlapping pairs of one case: dicts with the geometry, the oracle state and the
    kernel result.  |r| = s_target * sigma_Eq2 along a random direction."""
    label, al_i, b_i, al_j, b_j = case
    a_i, a_j = al_i * b_i, al_j * b_j
    rng = np.random.default_rng(zlib.crc32(label.encode()))
    out = []
    for _ in range(NPAIRS):
        th_i, th_j, psi = rng.uniform(-np.pi, np.pi, 3)
        r_hat = _mu(psi)
        sig, _ = P.sigma_exact(r_hat, th_i, th_j, a_i, b_i, a_j, b_j)
        r = rng.uniform(0.8, 0.999) * sig * r_hat
        st = P.contact_state(r, th_i, th_j, a_i, b_i, a_j, b_j)
        semi_i, semi_j = (a_i / 2, b_i / 2), (a_j / 2, b_j / 2)
        res = pair_contact(r, _mu(th_i), semi_i, _mu(th_j), semi_j, model="pw", order=2)
        out.append(dict(r=r, th_i=th_i, th_j=th_j, semi_i=semi_i, semi_j=semi_j, st=st, res=res,
                        al_i=al_i, b_i=b_i, full=(a_i, b_i, a_j, b_j)))
    return out


def _rel(x, y):
    x, y = np.asarray(x, float), np.asarray(y, float)
    return float(np.linalg.norm(x - y) / np.linalg.norm(y))


# ------------------------------------------------------------------------------------------------
# oracle sanity (independent of the kernel)
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("alpha,b_i,b_j", [(2.0, 1.0, 1.0), (5.0, 1.0, 1.4), (1.05, 1.4, 1.0)])
def test_eq2_exact_configurations(alpha, b_i, b_j):
    """End-to-end (a_i+a_j)/2, side-by-side (b_i+b_j)/2, T-shape (a_i+b_j)/2: full axes."""
    a_i, a_j = alpha * b_i, alpha * b_j
    x = np.array([1.0, 0.0])
    full = (a_i, b_i, a_j, b_j)
    for th_i, th_j, want in [(0.0, 0.0, (a_i + a_j) / 2), (np.pi / 2, np.pi / 2, (b_i + b_j) / 2),
                             (0.0, np.pi / 2, (a_i + b_j) / 2)]:
        sig, lam = P.sigma_exact(x, th_i, th_j, *full)
        assert abs(sig / want - 1) < 1e-13
        res = pair_contact(0.9 * want * x, _mu(th_i), (a_i / 2, b_i / 2), _mu(th_j),
                           (a_j / 2, b_j / 2))
        assert abs(res.sigma / want - 1) < 1e-13
        assert abs(res.lam - lam) < 1e-10


@pytest.mark.parametrize("case", CASES[1:4] + CASES[5:6] + CASES[-1:], ids=lambda c: c[0])
def test_oracle_derivatives_by_finite_differences(case):
    """Eq. (7), (14b), (B25) are the derivatives of min_lambda Eq. (2) (envelope theorem)."""
    h = 1e-5
    for p in pairs(case)[:8]:
        st, full = p["st"], p["full"]
        f = lambda psi, ti, tj: np.log(P.sigma_exact(_mu(psi), ti, tj, *full)[0])  # noqa: E731
        psi, ti, tj = st.psi, st.th_i, st.th_j
        d_psi = (f(psi + h, ti, tj) - f(psi - h, ti, tj)) / (2 * h)
        d_ti = (f(psi, ti + h, tj) - f(psi, ti - h, tj)) / (2 * h)
        d_tj = (f(psi, ti, tj + h) - f(psi, ti, tj - h)) / (2 * h)
        assert abs(d_psi - st.dlnsig_dpsi) < 1e-8
        assert abs(d_ti - st.dlnsig_dthi) < 1e-8
        assert abs(d_tj - st.dlnsig_dthj) < 1e-8


# ------------------------------------------------------------------------------------------------
# Eq. (2)
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_eq2_is_pw_contact_function(case):
    """sigma(lambda) of Eq. (2) = |r|/sqrt(F(lambda)) for every lambda in (0,1)."""
    lams = np.linspace(0.005, 0.995, 199)
    worst = 0.0
    for p in pairs(case):
        r = p["r"]
        Qi = _Q(_mu(p["th_i"]), *p["semi_i"])
        Qj = _Q(_mu(p["th_j"]), *p["semi_j"])
        F = np.array([l * (1 - l) * r @ np.linalg.solve((1 - l) * Qi + l * Qj, r) for l in lams])
        want = np.linalg.norm(r) / np.sqrt(F)
        got = P.sigma_lambda(lams, r / np.linalg.norm(r), p["th_i"], p["th_j"], *p["full"])
        worst = max(worst, float(np.max(np.abs(got / want - 1))))
    assert worst < 1e-12, worst


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_eq2_minimum_is_kernel_sigma_and_lambda(case):
    for p in pairs(case):
        st, res = p["st"], p["res"]
        assert 0.8 <= res.s <= 0.999
        assert abs(res.sigma / st.sigma - 1) < 1e-12
        assert abs(res.s / st.s - 1) < 1e-12
        assert abs(res.lam - st.lam) < 1e-10          # same lambda, not 1 - lambda
        if p["full"][1] == p["full"][3] and p["full"][0] == p["full"][2]:
            # identical particles: the swap i <-> j maps lambda -> 1 - lambda
            sw = P.sigma_exact(-p["r"] / st.r, st.th_j, st.th_i, *p["full"])
            assert abs(sw[1] - (1 - st.lam)) < 1e-10


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_gay_berne_is_eq2_at_half(case):
    for p in pairs(case)[:10]:
        gb = pair_contact(p["r"], _mu(p["th_i"]), p["semi_i"], _mu(p["th_j"]), p["semi_j"],
                          model="gb", order=0)
        want = float(P.sigma_lambda(0.5, p["r"] / p["st"].r, p["th_i"], p["th_j"], *p["full"]))
        assert gb.lam == 0.5
        assert abs(gb.sigma / want - 1) < 1e-12
        assert gb.sigma >= p["st"].sigma * (1 - 1e-14)    # Eq. (2) minimises over lambda


# ------------------------------------------------------------------------------------------------
# Eqs. (5)-(9) and (14)
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_eq5_force_equals_kernel(case):
    worst = 0.0
    for p in pairs(case):
        st, res = p["st"], p["res"]
        F_i = EPS * (1 - res.s) * res.grad[0:2]        # -dV/dx_i
        F_j = EPS * (1 - res.s) * res.grad[3:5]
        F5, Fij = P.force_eq5(st, EPS)
        assert Fij < 0                                 # repulsive: F_ij = dV/dr sqrt(...) < 0
        worst = max(worst, _rel(F_i, F5))
        assert _rel(F_j, -F5) < RTOL
        # direction: Eq. (5)'s force on i points away from j
        assert F5 @ st.r_hat < 0
    assert worst < RTOL, worst


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_eq14_torque_equals_kernel(case):
    worst = 0.0
    for p in pairs(case):
        st, res = p["st"], p["res"]
        T_i = EPS * (1 - res.s) * res.grad[2]          # -dV/dtheta_i
        T_j = EPS * (1 - res.s) * res.grad[5]
        worst = max(worst, abs(P.torque_eq14(st, EPS) / T_i - 1))
        # the same formula for j with Eq. (B25)'s d ln sigma / d theta_j
        T_j_paper = -EPS * st.s * (1 - st.s) * st.dlnsig_dthj
        assert abs(T_j_paper / T_j - 1) < RTOL
    assert worst < RTOL, worst


# ------------------------------------------------------------------------------------------------
# Eqs. (10)-(12)
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_eq12_torque_is_kernel_torque_over_s(case):
    """T_exact = s * T_Eq12 (alpha = alpha_i, b_i the full minor axis of i)."""
    worst = 0.0
    for p in pairs(case):
        st, res = p["st"], p["res"]
        T_i = EPS * (1 - res.s) * res.grad[2]
        T12 = P.torque_eq12(st, p["al_i"], p["b_i"], EPS)
        worst = max(worst, abs(res.s * T12 / T_i - 1))
        # and Eq. (12) alone is off by the factor 1/s (a relative error (1-s)/s >= 1e-3 here)
        assert abs(T12 / T_i - 1) > 0.5 * (1 - res.s)
    assert worst < RTOL, worst


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_eq10_contact_point_geometry(case):
    """Eq. (10) lies on the unscaled ellipse i, with Eq. (11)'s tau making its normal parallel to
    Eq. (5)'s force; the Perram-Wertheim contact point is s * r^c (up to the branch of tau), and the
    plain cross product r^c x F has the sign of r^c_true . mu_i."""
    branches = set()
    for p in pairs(case):
        st = p["st"]
        mu_i = _mu(p["th_i"])
        Qi = _Q(mu_i, *p["semi_i"])
        Qj = _Q(_mu(p["th_j"]), *p["semi_j"])
        lam = st.lam
        rc, _ = P.contact_point_eq10(st, p["al_i"], p["b_i"])
        assert rc @ mu_i > 0                                        # Eq. (10)'s branch
        assert abs(rc @ np.linalg.solve(Qi, rc) - 1) < 1e-12          # on the unscaled ellipse
        n_out = st.r_hat - st.dlnsig_dpsi * st.psi_hat               # Eq. (5) direction
        grad_i = np.linalg.solve(Qi, rc)                             # normal of i at rc
        assert abs(grad_i[0] * n_out[1] - grad_i[1] * n_out[0]) < 1e-12 * np.linalg.norm(
            grad_i) * np.linalg.norm(n_out)
        branch = float(np.sign(n_out @ mu_i))                        # true contact: branch * rc
        branches.add(branch)
        pc = (1 - lam) * Qi @ np.linalg.solve((1 - lam) * Qi + lam * Qj, p["r"])
        assert _rel(pc, st.s * branch * rc) < 1e-12
        assert abs(pc @ np.linalg.solve(Qi, pc) / st.s**2 - 1) < 1e-12  # on i scaled by s
        # the exact torque is p_c x F_i
        res = p["res"]
        F_i = EPS * (1 - res.s) * res.grad[0:2]
        T_i = EPS * (1 - res.s) * res.grad[2]
        assert abs((pc[0] * F_i[1] - pc[1] * F_i[0]) / T_i - 1) < RTOL
        T12 = P.torque_eq12(st, p["al_i"], p["b_i"], EPS)
        Tx = P.torque_eq10_cross(st, p["al_i"], p["b_i"], EPS)
        assert abs(Tx / (branch * T12) - 1) < 1e-9
    assert branches == {1.0, -1.0}   # both halves of i are sampled, so the sign caveat is exercised
