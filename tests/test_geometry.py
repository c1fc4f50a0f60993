"""Tests of the pair contact kernel, ellipslepc.geometry.pair_contact.

Exact contact distances, the Gay-Berne error of the paper's Fig. 3, first and second derivatives
against an independent complex-step reference (tests/reference.py), warm starts and symmetries.
"""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))

import reference as ref  # noqa: E402
from ellipslepc.core import geometry  # noqa: E402
from ellipslepc.core.geometry import pair_contact  # noqa: E402

DIMS = (2, 3)
MODELS = ("pw", "gb")


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def ndof(d):
    return 3 if d == 2 else 5


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def rand_unit(rng, d):
    return unit(rng.normal(size=d))


def perp(v, rng=None):
    """A unit vector perpendicular to v (random one in 3D if rng is given)."""
    v = unit(v)
    if v.shape[0] == 2:
        return np.array([-v[1], v[0]])
    t = rng.normal(size=3) if rng is not None else np.eye(3)[np.argmin(np.abs(v))]
    t = t - (t @ v) * v
    return unit(t)


def rand_rotation(rng, d):
    """Random proper rotation matrix."""
    if d == 2:
        a = rng.uniform(0, 2 * np.pi)
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    q, rr = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(rr))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def rotate_small(v, angle, rng):
    """v rotated by `angle` about an axis perpendicular to v."""
    v = unit(v)
    p = perp(v, rng)
    return unit(np.cos(angle) * v + np.sin(angle) * p)


def contact(x0, mu0, semi, model="pw", **kw):
    x0 = np.asarray(x0, dtype=float)
    return pair_contact(x0[1] - x0[0], mu0[0], semi[0], mu0[1], semi[1], model=model, **kw)


def semi_of(A, alpha):
    return (float(A), float(A) / float(alpha))


def relerr(a, b):
    return abs(a - b) / abs(b)


def place(rng, d, mu0, semi, rhat, s_target, model):
    """Reference configuration x0 with r along rhat at separation giving s = s_target."""
    s_unit = ref.ref_s(np.zeros(2 * ndof(d)), np.array([np.zeros(d), rhat]), mu0, semi, model)
    xi = rng.uniform(-2, 2, size=d)
    return np.array([xi, xi + rhat * s_target / s_unit])


def random_pair(seed, d, model):
    rng = np.random.default_rng(1000 * d + seed + (0 if model == "pw" else 500))
    mu0 = np.array([rand_unit(rng, d), rand_unit(rng, d)])
    A = rng.uniform(1, 3, size=2)
    alpha = rng.uniform(1, 4, size=2)
    semi = np.column_stack([A, A / alpha])
    rhat = rand_unit(rng, d)
    x0 = place(rng, d, mu0, semi, rhat, rng.uniform(0.55, 1.15), model)
    return x0, mu0, semi


HARD = ["parallel", "parallel_end", "parallel_side", "near_parallel", "perpendicular",
        "T_shape", "alpha_1p1e-9", "disks", "disk_ellipse", "ellipse_disk", "alpha10",
        "alpha10_T", "ratio1.4", "ratio3", "lam_small", "lam_large", "lam_tiny"]


def hard_pair(name, d, model):
    rng = np.random.default_rng(sum(map(ord, name)) * 7 + d)
    m = rand_unit(rng, d)
    rhat = rand_unit(rng, d)
    semi = np.array([[2.0, 1.0], [1.5, 0.5]])
    s_target = 0.9
    if name == "parallel":
        mu0 = [m, m]
    elif name == "parallel_end":
        mu0 = [rhat, rhat]
    elif name == "parallel_side":
        p = perp(rhat, rng)
        mu0 = [p, p]
    elif name == "near_parallel":
        mu0 = [m, rotate_small(m, 1e-8, rng)]
    elif name == "perpendicular":
        mu0 = [m, perp(m, rng)]
    elif name == "T_shape":
        mu0 = [rhat, perp(rhat, rng)]
    elif name == "alpha_1p1e-9":
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([semi_of(2.0, 1 + 1e-9), semi_of(1.3, 1 + 1e-9)])
    elif name == "disks":
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([[1.0, 1.0], [1.7, 1.7]])
    elif name == "disk_ellipse":
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([[1.2, 1.2], [2.0, 0.8]])
    elif name == "ellipse_disk":
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([[2.0, 0.8], [1.2, 1.2]])
    elif name == "alpha10":
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([semi_of(2.0, 10), semi_of(3.0, 10)])
    elif name == "alpha10_T":
        mu0 = [rhat, perp(rhat, rng)]
        semi = np.array([semi_of(2.0, 10), semi_of(3.0, 10)])
    elif name == "ratio1.4":
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([semi_of(1.0, 2), semi_of(1.4, 2)])
    elif name == "ratio3":
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([semi_of(1.0, 2.5), semi_of(3.0, 1.5)])
    elif name == "lam_small":      # tiny i, large j: lam* ~ 3e-3
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([semi_of(0.01, 2), semi_of(3.0, 3)])
    elif name == "lam_large":      # large i, tiny j: lam* ~ 1 - 3e-3
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([semi_of(3.0, 3), semi_of(0.01, 2)])
    elif name == "lam_tiny":       # lam* ~ 1e-4
        mu0 = [m, rand_unit(rng, d)]
        semi = np.array([semi_of(3e-4, 1.5), semi_of(2.0, 2)])
    else:
        raise KeyError(name)
    mu0 = np.array(mu0)
    x0 = place(rng, d, mu0, semi, rhat, s_target, model)
    return x0, mu0, semi


ALL_CASES = ([("random", k) for k in range(20)] + [("hard", h) for h in HARD])


def get_case(kind, key, d, model):
    return random_pair(key, d, model) if kind == "random" else hard_pair(key, d, model)


# --------------------------------------------------------------------------------------------
# reference sanity
# --------------------------------------------------------------------------------------------

def test_tangent_basis_matches_spec():
    rng = np.random.default_rng(3)
    mus = [rand_unit(rng, 3) for _ in range(20)] + [np.eye(3)[k] for k in range(3)]
    mus += [unit([1, 1, 1]), unit([1, -1, 0]), unit([0, 1, 1])]
    for mu in mus:
        e1, e2 = geometry.tangent_basis(mu[None])
        f1, f2 = ref.ref_tangent_basis(mu)
        np.testing.assert_allclose(e1[0], f1, atol=1e-15)
        np.testing.assert_allclose(e2[0], f2, atol=1e-15)
        assert abs(e1[0] @ mu) < 1e-15 and abs(e2[0] @ mu) < 1e-15
        assert abs(np.linalg.det(np.array([e1[0], e2[0], mu])) - 1) < 1e-14


@pytest.mark.parametrize("d", DIMS)
def test_rotate_orientation_matches_reference(d):
    rng = np.random.default_rng(11 + d)
    dr = ndof(d) - d
    mu = np.array([rand_unit(rng, d) for _ in range(10)])
    rot = rng.normal(size=(10, dr)) * np.array([1e-9, 0.3, 1.0, 2.5, 4.0, 1e-5, 0.01, 1, 2, 3])[:, None]
    out = geometry.rotate_orientation(mu, rot)
    for k in range(10):
        np.testing.assert_allclose(out[k], ref._axis(mu[k], rot[k]), atol=2e-15)


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("model", MODELS)
def test_reference_dof_convention(d, model):
    """pair_contact at a finitely displaced configuration (positions shifted, axes through
    rotate_orientation) equals ref_s(u): the reference uses the kernel's DOF convention."""
    rng = np.random.default_rng(5 + d)
    df = ndof(d)
    for seed in range(5):
        x0, mu0, semi = random_pair(seed, d, model)
        u = rng.normal(size=2 * df) * 0.3
        mu = geometry.rotate_orientation(mu0, np.array([u[d:df], u[df + d:]]))
        x = x0 + np.array([u[:d], u[df:df + d]])
        res = contact(x, mu, semi, model, order=0)
        assert relerr(res.s, ref.ref_s(u, x0, mu0, semi, model)) < 1e-13


@pytest.mark.parametrize("d", DIMS)
def test_reference_lambda_maximises_F(d):
    for seed in range(5):
        x0, mu0, semi = random_pair(seed, d, "pw")
        r, Qi, Qj = ref.configuration(np.zeros(2 * ndof(d)), x0, mu0, semi)
        lam = ref.ref_lambda(r, Qi, Qj)
        lams = np.linspace(1e-4, 1 - 1e-4, 2001)
        Fs = np.array([ref._F_parts(x, r, Qi, Qj)[0] for x in lams])
        assert ref._F_parts(lam, r, Qi, Qj)[0] >= Fs.max() * (1 - 1e-15)


# --------------------------------------------------------------------------------------------
# exact contact distances (Perram-Wertheim)
# --------------------------------------------------------------------------------------------

def config(kind, d, semi_i, semi_j, R, dist=5.0, rng=None):
    """r and axes for an end-to-end / side-by-side / T-shape pair, rotated by R."""
    ex = np.eye(d)[0]
    ey = np.eye(d)[1]
    if kind == "end":
        mi, mj, sigma = ex, ex, semi_i[0] + semi_j[0]
    elif kind == "side":
        mi, mj, sigma = ey, ey, semi_i[1] + semi_j[1]
    elif kind == "T":
        mi, mj, sigma = ex, ey, semi_i[0] + semi_j[1]
    elif kind == "T_rev":  # i across r, j along r
        mi, mj, sigma = ey, ex, semi_i[1] + semi_j[0]
    else:
        raise KeyError(kind)
    if d == 3 and rng is not None and kind in ("side", "T", "T_rev"):
        # the "across" axis anywhere in the plane normal to r
        p = perp(ex, rng)
        mi = p if np.allclose(mi, ey) else mi
        mj = p if np.allclose(mj, ey) else mj
    return R @ (dist * ex), R @ mi, R @ mj, sigma


ALPHAS = [1.0, 1.05, 1.4, 2.0, 3.7, 6.0, 10.0]


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", ["end", "side", "T", "T_rev"])
@pytest.mark.parametrize("alpha_i", ALPHAS)
@pytest.mark.parametrize("ratio", [1.0, 1.4, 1 / 1.4, 2.3])
def test_exact_sigma(d, kind, alpha_i, ratio):
    rng = np.random.default_rng(int(alpha_i * 100) + d + int(ratio * 10))
    for alpha_j in (alpha_i, 1.0, 2.0, 10.0):
        semi_i = semi_of(1.3, alpha_i)
        semi_j = semi_of(1.3 * ratio, alpha_j)
        for trial in range(3):
            R = np.eye(d) if trial == 0 else rand_rotation(rng, d)
            dist = rng.uniform(0.2, 20)
            r, mi, mj, sigma = config(kind, d, semi_i, semi_j, R, dist, rng)
            res = pair_contact(r, mi, semi_i, mj, semi_j, model="pw", order=0)
            assert relerr(res.sigma, sigma) < 1e-12, (kind, semi_i, semi_j, res.sigma, sigma)
            assert relerr(res.s, dist / sigma) < 1e-12


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind", ["end", "side", "T", "T_rev"])
@pytest.mark.parametrize("alpha", [1.0, 2.0, 5.0])
def test_exact_sigma_bidisperse_1p4(d, kind, alpha):
    """Small (A, B) and large 1.4 (A, B) particles, both assignments of i and j."""
    small, large = semi_of(1.0, alpha), semi_of(1.4, alpha)
    rng = np.random.default_rng(d)
    for semi_i, semi_j in ((small, large), (large, small), (small, small), (large, large)):
        for trial in range(3):
            R = np.eye(d) if trial == 0 else rand_rotation(rng, d)
            r, mi, mj, sigma = config(kind, d, semi_i, semi_j, R, 2.0, rng)
            res = pair_contact(r, mi, semi_i, mj, semi_j, model="pw", order=0)
            assert relerr(res.sigma, sigma) < 1e-12, (kind, semi_i, semi_j, res.sigma, sigma)


@pytest.mark.parametrize("d", DIMS)
def test_disks_spheres_exact(d):
    rng = np.random.default_rng(17 + d)
    for _ in range(50):
        Ri, Rj = rng.uniform(0.05, 3, size=2)
        r = rng.normal(size=d) * rng.uniform(0.1, 5)
        for model in ("pw",):
            res = pair_contact(r, rand_unit(rng, d), (Ri, Ri), rand_unit(rng, d), (Rj, Rj),
                               model=model, order=0)
            assert relerr(res.sigma, Ri + Rj) < 1e-12
            assert relerr(res.s, np.linalg.norm(r) / (Ri + Rj)) < 1e-12
            assert abs(res.lam - Ri / (Ri + Rj)) < 1e-12


@pytest.mark.parametrize("d", DIMS)
def test_sigma_rotation_invariant_and_homogeneous(d):
    rng = np.random.default_rng(23 + d)
    for seed in range(20):
        x0, mu0, semi = random_pair(seed, d, "pw")
        r = x0[1] - x0[0]
        base = pair_contact(r, mu0[0], semi[0], mu0[1], semi[1], order=0).sigma
        for _ in range(3):
            R = rand_rotation(rng, d)
            sig = pair_contact(R @ r, R @ mu0[0], semi[0], R @ mu0[1], semi[1], order=0).sigma
            assert relerr(sig, base) < 1e-12
        # axis sign does not matter
        sig = pair_contact(r, -mu0[0], semi[0], mu0[1], semi[1], order=0).sigma
        assert relerr(sig, base) < 1e-12
        for scale in (1e-3, 0.1, 0.7, 3.0, 1e3):
            for model in MODELS:
                b = pair_contact(r, mu0[0], semi[0], mu0[1], semi[1], model=model, order=0)
                res = pair_contact(scale * r, mu0[0], semi[0], mu0[1], semi[1], model=model, order=0)
                assert relerr(res.sigma, b.sigma) < 1e-12
                assert relerr(res.s, scale * b.s) < 1e-12


# ---- overlap iff s < 1, by sampling the boundary of i ----

def _fj(p, xj, Qj_inv):
    q = p - xj
    return np.einsum("...a,ab,...b->...", q, Qj_inv, q) - 1.0


def min_inside_j(xi, mui, semi_i, xj, muj, semi_j):
    """min over the boundary of i of f_j(x) = (x-x_j)^T Q_j^-1 (x-x_j) - 1 (zooming grid)."""
    d = xi.shape[0]
    Qj = ref._shape(unit(muj), *semi_j)
    Qj_inv = np.linalg.inv(Qj)
    A, B = semi_i
    mui = unit(mui)
    if d == 2:
        pi = perp(mui)

        def pts(t):
            return xi + A * np.cos(t)[..., None] * mui + B * np.sin(t)[..., None] * pi

        t = np.linspace(0, 2 * np.pi, 4096, endpoint=False)
        f = _fj(pts(t), xj, Qj_inv)
        t0, h = t[np.argmin(f)], t[1] - t[0]
        for _ in range(10):
            t = np.linspace(t0 - 4 * h, t0 + 4 * h, 81)
            f = _fj(pts(t), xj, Qj_inv)
            t0, h = t[np.argmin(f)], t[1] - t[0]
        return f.min()
    e1, e2 = ref.ref_tangent_basis(mui)

    def pts(t, p):
        t, p = np.meshgrid(t, p, indexing="ij")
        return (xi + A * np.cos(t)[..., None] * mui
                + B * np.sin(t)[..., None] * (np.cos(p)[..., None] * e1 + np.sin(p)[..., None] * e2))

    t = np.linspace(0, np.pi, 257)
    p = np.linspace(0, 2 * np.pi, 512, endpoint=False)
    f = _fj(pts(t, p), xj, Qj_inv)
    k, l = np.unravel_index(np.argmin(f), f.shape)
    t0, p0, ht, hp = t[k], p[l], t[1] - t[0], p[1] - p[0]
    for _ in range(14):
        t = np.linspace(t0 - 4 * ht, t0 + 4 * ht, 41)
        p = np.linspace(p0 - 4 * hp, p0 + 4 * hp, 41)
        f = _fj(pts(t, p), xj, Qj_inv)
        k, l = np.unravel_index(np.argmin(f), f.shape)
        t0, p0, ht, hp = t[k], p[l], t[1] - t[0], p[1] - p[0]
    return f.min()


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("seed", range(6))
def test_overlap_iff_s_below_one(d, seed):
    if seed < 4:
        x0, mu0, semi = random_pair(seed, d, "pw")
    elif seed == 4:
        x0, mu0, semi = hard_pair("alpha10", d, "pw")
    else:
        x0, mu0, semi = hard_pair("ratio3", d, "pw")
    rhat = unit(x0[1] - x0[0])
    sigma = contact(x0, mu0, semi, order=0).sigma
    for fac, inside in ((1 - 1e-6, True), (1 + 1e-6, False)):
        xj = x0[0] + rhat * sigma * fac
        fmin = min_inside_j(x0[0], mu0[0], semi[0], xj, mu0[1], semi[1])
        if inside:
            assert fmin < -1e-8, (fac, fmin)
        else:
            assert fmin > 1e-8, (fac, fmin)


# --------------------------------------------------------------------------------------------
# Gay-Berne error (paper, Fig. 3)
# --------------------------------------------------------------------------------------------

def gb_error(d, kind, semi_i, semi_j):
    r, mi, mj, sigma = config(kind, d, semi_i, semi_j, np.eye(d), 3.0)
    pw = pair_contact(r, mi, semi_i, mj, semi_j, model="pw", order=0)
    gb = pair_contact(r, mi, semi_i, mj, semi_j, model="gb", order=0)
    assert relerr(pw.sigma, sigma) < 1e-12
    return (gb.sigma - pw.sigma) / pw.sigma


@pytest.mark.parametrize("d", DIMS)
def test_gay_berne_error_fig3(d):
    small, large = semi_of(1.0, 2.0), semi_of(1.4, 2.0)
    # (a) identical, end-to-end: exact
    e = gb_error(d, "end", small, small)
    assert abs(e) < 1e-12, f"identical end-to-end: e = {e:.3e}"
    # (b) identical, side-to-end (T): ~5%
    e = gb_error(d, "T", small, small)
    assert 0.04 < e < 0.06, f"identical T-shape: e = {e:.4f}"
    # (c) a_j/a_i = 1.4, end-to-end: ~1%
    e = gb_error(d, "end", small, large)
    assert 0.005 < e < 0.02, f"1.4 end-to-end: e = {e:.4f}"
    # (d) a_j/a_i = 1.4, side-to-end, large particle along r: ~10%
    e = gb_error(d, "T", large, small)
    assert 0.08 < e < 0.12, f"1.4 T-shape, large along r: e = {e:.4f}"
    # the other assignment (large particle across r) is not the paper's 10% configuration
    e_other = gb_error(d, "T", small, large)
    assert 0.005 < e_other < 0.03, f"1.4 T-shape, large across r: e = {e_other:.4f}"


# --------------------------------------------------------------------------------------------
# derivatives against the complex-step reference
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("kind,key", ALL_CASES, ids=[f"{k}-{v}" for k, v in ALL_CASES])
def test_derivatives_against_reference(d, model, kind, key):
    x0, mu0, semi = get_case(kind, key, d, model)
    n = 2 * ndof(d)
    u0 = np.zeros(n)
    res = contact(x0, mu0, semi, model, order=2)
    s_ref, lam_ref = ref.ref_contact(u0, x0, mu0, semi, model)
    g_ref = ref.ref_grad(u0, x0, mu0, semi, model)
    H_ref = ref.ref_hess(u0, x0, mu0, semi, model)

    assert 0.4 < s_ref < 1.3
    assert relerr(res.s, s_ref) < 1e-13, (res.s, s_ref)
    if model == "gb":
        assert res.lam == 0.5
    else:
        assert abs(res.lam - lam_ref) < 1e-12, (res.lam, lam_ref)
    if key == "lam_small" and model == "pw":
        assert res.lam < 1e-2
    if key == "lam_large" and model == "pw":
        assert res.lam > 1 - 1e-2
    if key == "lam_tiny" and model == "pw":
        assert res.lam < 3e-4

    eg = np.abs(res.grad - g_ref).max() / np.abs(g_ref).max()
    assert eg < 1e-12, f"grad rel error {eg:.2e}\n{res.grad}\n{g_ref}"
    eh = np.abs(res.hess - H_ref).max() / np.abs(H_ref).max()
    assert eh < 1e-7, f"hess rel error {eh:.2e}\n{res.hess - H_ref}"


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("model", MODELS)
def test_second_order_taylor(d, model):
    """Kernel-only check: s(u) = s0 + g.u + u.H.u/2 + O(|u|^3) for finite displacements."""
    rng = np.random.default_rng(31 + d)
    df = ndof(d)
    for seed in range(4):
        x0, mu0, semi = random_pair(seed, d, model)
        res = contact(x0, mu0, semi, model)
        v = rng.normal(size=2 * df)
        errs = []
        for eps in (1e-2, 5e-3):
            u = eps * v
            mu = geometry.rotate_orientation(mu0, np.array([u[d:df], u[df + d:]]))
            x = x0 + np.array([u[:d], u[df:df + d]])
            s = contact(x, mu, semi, model, order=0).s
            errs.append(abs(s - res.s - res.grad @ u - 0.5 * u @ res.hess @ u))
        assert errs[0] < 1e-4
        assert 4 < errs[0] / errs[1] < 12, errs  # cubic: ratio 8


# --------------------------------------------------------------------------------------------
# warm start, lambda
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("kind,key", [c for c in ALL_CASES[::3] if c[1] != "lam_tiny"]
                         + [("hard", "lam_small"), ("hard", "lam_large")])
def test_warm_start(d, kind, key):
    x0, mu0, semi = get_case(kind, key, d, "pw")
    cold = contact(x0, mu0, semi, "pw")
    warm = contact(x0, mu0, semi, "pw", lam0=cold.lam)
    # lam near 1 is resolved only to eps / (1 - lam) relative in 1 - lam, and the gradient is not
    # stationary in lam: allow 10x more there (lam_small / lam_large cases)
    f = 1.0 if 0.05 < cold.lam < 0.95 else 10.0
    assert warm.iterations == 1
    assert relerr(warm.s, cold.s) < 1e-14 * f
    assert abs(warm.lam - cold.lam) < 1e-14
    gs = np.abs(cold.grad).max()
    hs = np.abs(cold.hess).max()
    assert np.abs(warm.grad - cold.grad).max() < 1e-14 * f * gs
    assert np.abs(warm.hess - cold.hess).max() < 1e-13 * f * hs
    for lam0 in (1e-12, 1 - 1e-12, 0.5, 1e-3, 0.999):
        w = contact(x0, mu0, semi, "pw", lam0=lam0)
        assert relerr(w.s, cold.s) < 1e-14 * f, (lam0, w.s, cold.s)
        assert abs(w.lam - cold.lam) < 1e-12, (lam0, w.lam, cold.lam)
        assert np.abs(w.grad - cold.grad).max() < 1e-13 * f * gs
        assert np.abs(w.hess - cold.hess).max() < 1e-11 * f * hs
        assert w.iterations < geometry.LAM_MAXIT


# Extreme size ratios: lambda* ~ 1e-5 (one particle 1e5 times smaller).  The Newton stopping
# rule must be relative to min(lam, 1 - lam): an absolute step tolerance exits early from a
# warm start at the far end of the interval and loses accuracy in the first-order final update.
_TINY_MU = np.array([[0.6, 0.8], [1.0, 0.0]])
_TINY_R = np.array([0.7, 1.3])


@pytest.mark.parametrize("mirror", [False, True], ids=["tiny_i-lam0=1e-12", "tiny_j-lam0=1-1e-12"])
def test_warm_start_far_end_extreme_size_ratio(mirror):
    semi = np.array([[1e-5, 1e-5 / 1.5], [2.0, 1.0]])
    mu, r, lam0 = _TINY_MU, _TINY_R, 1e-12
    if mirror:
        semi, mu, r, lam0 = semi[::-1], mu[::-1], -r, 1 - 1e-12
    x0 = np.array([np.zeros(2), r])
    s_ref = ref.ref_s(np.zeros(6), x0, mu, semi)
    res = pair_contact(r, mu[0], semi[0], mu[1], semi[1], lam0=lam0)
    # with lam* = 1 - 9e-6, 1 - lam is only resolved to eps/(1 - lam*) ~ 2.5e-11 relative:
    # a floating-point limit of the (1-lam, lam) parametrisation, not of the solver
    tol = 1e-11 if mirror else 1e-13
    assert res.iterations < 40
    assert relerr(res.s, s_ref) < tol, f"s = {res.s!r}, reference {s_ref!r}, it = {res.iterations}"


def test_warm_start_precision_small_lambda():
    semi = np.array([[3e-4, 2e-4], [2.0, 1.0]])     # lam* = 2.7e-4
    x0 = np.array([np.zeros(2), _TINY_R])
    s_ref = ref.ref_s(np.zeros(6), x0, _TINY_MU, semi)
    worst = max(relerr(pair_contact(_TINY_R, _TINY_MU[0], semi[0], _TINY_MU[1], semi[1],
                                    lam0=l, order=0).s, s_ref)
                for l in np.linspace(1e-3, 1 - 1e-3, 200))
    assert worst < 1e-14, f"worst relative error of s over warm starts: {worst:.2e}"


@pytest.mark.parametrize("d", DIMS)
def test_gay_berne_lambda_is_half(d):
    for seed in range(5):
        x0, mu0, semi = random_pair(seed, d, "gb")
        for lam0 in (-1.0, 0.2, 0.9):
            res = contact(x0, mu0, semi, "gb", lam0=lam0)
            assert res.lam == 0.5
            assert relerr(res.s, ref.ref_s(np.zeros(2 * ndof(d)), x0, mu0, semi, "gb")) < 1e-13


# --------------------------------------------------------------------------------------------
# symmetries
# --------------------------------------------------------------------------------------------

SYM_CASES = [("random", k) for k in range(10)] + [("hard", h) for h in
                                                  ("disk_ellipse", "alpha10", "ratio3", "T_shape")]


@pytest.mark.parametrize("d", DIMS)
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("kind,key", SYM_CASES)
def test_symmetries(d, model, kind, key):
    x0, mu0, semi = get_case(kind, key, d, model)
    df = ndof(d)
    n = 2 * df
    res = contact(x0, mu0, semi, model)
    g, H = res.grad, res.hess
    gs, hs = np.abs(g).max(), np.abs(H).max()
    r = x0[1] - x0[0]

    # Hessian symmetric
    assert np.array_equal(H, H.T)

    # swapping i and j
    sw = pair_contact(-r, mu0[1], semi[1], mu0[0], semi[0], model=model)
    P = np.r_[np.arange(df, n), np.arange(df)]
    assert relerr(sw.s, res.s) < 1e-14
    if model == "pw":
        assert abs(sw.lam - (1 - res.lam)) < 1e-12
    assert np.abs(sw.grad - g[P]).max() < 1e-14 * gs
    assert np.abs(sw.hess - H[np.ix_(P, P)]).max() < 1e-12 * hs

    # translation invariance: grad_x_i = -grad_x_j, and translations are null vectors of H
    assert np.abs(g[:d] + g[df:df + d]).max() <= 1e-15 * gs
    for k in range(d):
        t = np.zeros(n)
        t[k] = t[df + k] = 1.0
        assert np.abs(H @ t).max() < 1e-13 * hs

    # rotation invariance: d/dphi s under a global rotation vanishes
    if d == 2:
        J = np.array([[0.0, -1.0], [1.0, 0.0]])
        for p in (np.zeros(2), x0[0], np.array([3.0, -7.0])):
            rate = (g[:2] @ (J @ (x0[0] - p)) + g[3:5] @ (J @ (x0[1] - p)) + g[2] + g[5])
            assert abs(rate) < 1e-13 * gs * max(1.0, np.abs(x0 - p).max())
    else:
        (e1i, e1j), (e2i, e2j) = geometry.tangent_basis(mu0)
        rng = np.random.default_rng(1)
        for nax in list(np.eye(3)) + [rand_unit(rng, 3)]:
            for p in (np.zeros(3), x0[1]):
                rate = (g[0:3] @ np.cross(nax, x0[0] - p) + g[5:8] @ np.cross(nax, x0[1] - p)
                        + (nax @ e1i) * g[3] + (nax @ e2i) * g[4]
                        + (nax @ e1j) * g[8] + (nax @ e2j) * g[9])
                assert abs(rate) < 1e-13 * gs * max(1.0, np.abs(x0 - p).max())


# --------------------------------------------------------------------------------------------
# one implementation serves every caller: frames, the exp map, the lambda solve
# --------------------------------------------------------------------------------------------

def _numpy_frames(mu, semi):
    """Independent matrix formulas: Q = B^2 + (A^2-B^2) mu mu^T, dQ = E Q - Q E,
    d2Q = sym(E_k E_l) Q + Q sym(E_k E_l) - E_k Q E_l - E_l Q E_k."""
    E = geometry.rotation_generators(mu)
    d = mu.shape[1]
    A, B = semi[:, 0], semi[:, 1]
    Q = ((A**2 - B**2)[:, None, None] * mu[:, :, None] * mu[:, None, :]
         + (B**2)[:, None, None] * np.eye(d))
    dQ = E @ Q[:, None] - Q[:, None] @ E
    dr = E.shape[1]
    d2Q = np.empty((len(mu), dr, dr, d, d))
    for k in range(dr):
        for m in range(dr):
            Ek, Em = E[:, k], E[:, m]
            sym = 0.5 * (Ek @ Em + Em @ Ek)
            d2Q[:, k, m] = sym @ Q + Q @ sym - Ek @ Q @ Em - Em @ Q @ Ek
    return Q, dQ, d2Q


@pytest.mark.parametrize("d", DIMS)
def test_frames_kernel_equals_matrix_formulas_and_finite_differences(d):
    rng = np.random.default_rng(40 + d)
    N = 50
    mu = np.array([rand_unit(rng, d) for _ in range(N)])
    mu = mu / np.linalg.norm(mu, axis=1)[:, None]          # as particle_frames normalises
    semi = np.column_stack([rng.uniform(1.0, 3.0, N), np.ones(N)])
    fr = geometry.particle_frames(mu, semi)
    Q, dQ, d2Q = _numpy_frames(mu, semi)
    np.testing.assert_allclose(fr.Q, Q, rtol=0, atol=4e-15 * np.abs(Q).max())
    np.testing.assert_allclose(fr.dQ, dQ, rtol=0, atol=4e-15 * np.abs(Q).max())
    np.testing.assert_allclose(fr.d2Q, d2Q, rtol=0, atol=1e-14 * np.abs(Q).max())
    mun = mu / np.linalg.norm(mu, axis=1)[:, None]         # particle_frames normalises again
    assert np.array_equal(geometry.shape_matrices(mun, semi[:, 0], semi[:, 1]), fr.Q)
    # derivatives along the exp map: central differences of Q(rotate_orientation(mu, w))
    dr = fr.dQ.shape[1]
    h = 1e-4
    for k in range(dr):
        w = np.zeros((N, dr))
        w[:, k] = h
        Qp = geometry.shape_matrices(geometry.rotate_orientation(mu, w), semi[:, 0], semi[:, 1])
        Qm = geometry.shape_matrices(geometry.rotate_orientation(mu, -w), semi[:, 0], semi[:, 1])
        np.testing.assert_allclose((Qp - Qm) / (2 * h), fr.dQ[:, k], atol=1e-9)
        np.testing.assert_allclose((Qp - 2 * fr.Q + Qm) / h**2, fr.d2Q[:, k, k], atol=2e-6)


@pytest.mark.parametrize("d", DIMS)
def test_fire_uses_the_same_frames_and_exp_map(d):
    """FIRE's compiled loop calls geometry's kernels: its Q, dQ and rotations are the bits
    particle_frames and rotate_orientation give."""
    from ellipslepc.relax import fire
    rng = np.random.default_rng(7 + d)
    N = 20
    mu = np.array([rand_unit(rng, d) for _ in range(N)])
    mu = np.ascontiguousarray(mu / np.linalg.norm(mu, axis=1)[:, None])
    semi = np.ascontiguousarray(np.column_stack([rng.uniform(1.0, 3.0, N), np.ones(N)]))
    dr = 1 if d == 2 else 2
    Q, dQ = np.empty((N, d, d)), np.empty((N, dr, d, d))
    fr = geometry.particle_frames(mu, semi)
    mun = np.ascontiguousarray(mu / np.linalg.norm(mu, axis=1)[:, None])   # as particle_frames
    fire._PARTS[d]["frames"](mun, semi, Q, dQ)
    assert np.array_equal(Q, fr.Q) and np.array_equal(dQ, fr.dQ)


@pytest.mark.parametrize("d", DIMS)
def test_rotation_delta_is_the_exp_map_without_cancellation(d):
    rng = np.random.default_rng(21 + d)
    dr = ndof(d) - d
    mu = np.array([rand_unit(rng, d) for _ in range(40)])
    for scale in (1e-12, 1e-6, 1e-2, 1.0):
        rot = rng.normal(size=(40, dr)) * scale
        dmu = geometry.rotation_delta(mu, rot)
        full = geometry.rotate_orientation(mu, rot)
        np.testing.assert_allclose(dmu, full - mu, rtol=0, atol=1e-15)
    # tiny rotations: the difference itself keeps full relative accuracy (a plain difference
    # mu' - mu would lose ~12 digits at t = 1e-12); reference: w x mu - |w|^2 mu / 2 + O(t^3)
    rot = rng.normal(size=(40, dr)) * 1e-12
    dmu = geometry.rotation_delta(mu, rot)
    if d == 2:
        w = np.column_stack([np.zeros((40, 2)), rot[:, 0]])
        mu3 = np.column_stack([mu, np.zeros(40)])
    else:
        e1, e2 = geometry.tangent_basis(mu)
        w = rot[:, :1] * e1 + rot[:, 1:2] * e2
        mu3 = mu
    expect = np.cross(w, mu3) - 0.5 * np.sum(w * w, axis=1)[:, None] * mu3
    err = np.abs(dmu - expect[:, :d]).max(axis=1) / np.abs(expect).max(axis=1)
    assert err.max() < 1e-14, err.max()


@pytest.mark.parametrize("d", DIMS)
def test_solve_lambda_is_the_kernels_and_maximises_F(d):
    """The vectorised lambda solve (used by the quartic analysis) is the pair kernel's own:
    the same lambda as pair_contact, cold or warm, and F_lam = 0 to round-off."""
    rng = np.random.default_rng(60 + d)
    P = 30
    rs, Qis, Qjs, lams = [], [], [], []
    for seed in range(P):
        x0, mu0, semi = random_pair(seed, d, "pw")
        r = x0[1] - x0[0]
        res = contact(x0, mu0, semi, "pw", order=0)
        Q = geometry.particle_frames(mu0, semi).Q           # the frames pair_contact uses
        rs.append(r)
        Qis.append(Q[0])
        Qjs.append(Q[1])
        lams.append(res.lam)
    rs, Qis, Qjs, lams = map(np.array, (rs, Qis, Qjs, lams))
    cold = geometry.solve_lambda(rs, Qis, Qjs)
    assert np.array_equal(cold, lams)
    warm = geometry.solve_lambda(rs * (1 + 1e-6), Qis, Qjs, lam=cold)
    for k in range(P):
        _, Fl, Fll = ref._F_parts(warm[k], rs[k] * (1 + 1e-6), Qis[k], Qjs[k])
        assert abs(Fl) <= 1e-14 * abs(Fll)
        assert abs(warm[k] - ref.ref_lambda(rs[k] * (1 + 1e-6), Qis[k], Qjs[k])) < 1e-14
