"""Whole-configuration checks of forces and of the H, S, M assembly (paper Eqs. 13-16)."""
import numpy as np
import pytest

from conftest import random_configuration
from ellipslepc.core import geometry as geo
from ellipslepc.mechanics.assembly import assemble, mass_metric, particle_rows
from ellipslepc.mechanics.potential import System


def make_system(rng, N, dim, model="pw", **kw):
    pos, mu, sa, box = random_configuration(rng, N, dim, **kw)
    return System(pos, mu, sa, box, model=model)


def chart_gradient(system):
    """dV/du in the chart u = (x, theta) (2D) or (x, w) with mu = exp([w]x) mu0 anchored at mu0.

    In 3D, at w != 0, dV/dw = J_l(w)^T (dV/domega) with J_l the left Jacobian of SO(3) and
    dV/domega = g1 e1' + g2 e2' built from the kernel's torque components at the rotated axis.
    """
    return -system.forces().force


def left_jacobian(w):
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-8:
        return np.eye(3) + 0.5 * K
    return np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K


def displaced_gradient(sys0, u, anchor_e):
    """Chart gradient of V at displacement u (N, d_f) from sys0's configuration."""
    d, df = sys0.dim, sys0.d_f
    pos = sys0.position + u[:, :d]
    mu = geo.rotate_orientation(sys0.orientation, u[:, d:])
    s = System(pos, mu, sys0.semi_axes, sys0.box, model=sys0.model)
    g = -s.forces().force
    if d == 2:
        return g.reshape(-1)
    e1n, e2n = geo.tangent_basis(s.orientation)
    e1, e2 = anchor_e
    out = g.copy()
    for k in range(sys0.N):
        w = u[k, 3] * e1[k] + u[k, 4] * e2[k]
        dVdomega = g[k, 3] * e1n[k] + g[k, 4] * e2n[k]
        Jl = left_jacobian(w)
        out[k, 3] = (Jl @ e1[k]) @ dVdomega
        out[k, 4] = (Jl @ e2[k]) @ dVdomega
    return out.reshape(-1)


@pytest.mark.parametrize("dim,N", [(2, 30), (3, 120)])
@pytest.mark.parametrize("model", ["pw", "gb"])
def test_M_equals_finite_differences_of_forces(rng, dim, N, model):
    sys0 = make_system(rng, N, dim, model=model, alpha=1.7, phi=1.05)
    M = assemble(sys0, which=("M",))["M"].toarray()
    df = sys0.d_f
    n = N * df
    anchor = geo.tangent_basis(sys0.orientation) if dim == 3 else None
    h = 1e-6
    Mfd = np.zeros((n, n))
    for k in range(n):
        u = np.zeros((N, df))
        u[k // df, k % df] = h
        Mfd[:, k] = (displaced_gradient(sys0, u, anchor) - displaced_gradient(sys0, -u, anchor)) / (2 * h)
    assert len(sys0.contacts()[0]) > N  # a configuration with many overlaps
    err = np.abs(Mfd - M).max() / np.abs(M).max()
    assert err < 1e-7, err
    # the FD matrix is symmetric to the same accuracy: the chart is consistent
    assert np.abs(Mfd - Mfd.T).max() / np.abs(M).max() < 1e-7


@pytest.mark.parametrize("dim,N", [(2, 60), (3, 150)])
def test_sparse_equals_dense_sum_of_pairs(rng, dim, N):
    """CSR assembly equals a dense sum over contacts of eps g g^T and eps (1-s) hess(s)."""
    system = make_system(rng, N, dim, alpha=2.0, phi=1.0)
    mats = assemble(system)
    df = system.d_f
    n = N * df
    H = np.zeros((n, n))
    S = np.zeros((n, n))
    pairs, s_c, _ = system.contacts()
    for (i, j) in pairs:
        r = system.position[j] - system.position[i]
        r -= system.box * np.rint(r / system.box)
        res = geo.pair_contact(r, system.orientation[i], system.semi_axes[i],
                               system.orientation[j], system.semi_axes[j])
        idx = np.r_[i * df:(i + 1) * df, j * df:(j + 1) * df]
        H[np.ix_(idx, idx)] += np.outer(res.grad, res.grad)
        S[np.ix_(idx, idx)] += (1 - res.s) * res.hess
    scale = np.abs(H).max()
    assert np.abs(mats["H"].toarray() - H).max() < 1e-12 * scale
    assert np.abs(mats["S"].toarray() - S).max() < 1e-12 * scale
    assert np.abs(mats["M"].toarray() - (H - S)).max() < 1e-12 * scale
    # exact symmetry from the canonical pair order, explicit diagonal everywhere
    for X in mats.values():
        assert (X - X.T).count_nonzero() == 0
        assert X.has_sorted_indices
    diag_stored = np.diff(mats["M"].indptr) >= df
    assert diag_stored.all()
    # H is positive semi-definite
    assert np.linalg.eigvalsh(mats["H"].toarray()).min() > -1e-10 * scale


@pytest.mark.parametrize("dim,N", [(2, 50), (3, 150)])
def test_translation_modes_are_exact_zero_modes(rng, dim, N):
    system = make_system(rng, N, dim)
    M = assemble(system, which=("M",))["M"]
    df = system.d_f
    f = system.forces().force
    assert np.abs(f[:, :dim].sum(axis=0)).max() < 1e-12 * np.abs(f).max()
    for a in range(dim):
        t = np.zeros((N, df))
        t[:, a] = 1.0
        assert np.abs(M @ t.reshape(-1)).max() < 1e-11 * abs(M).max()


def test_global_rotation_by_90_degrees_2d(rng):
    """In a square periodic box, rotating everything by 90 degrees is an exact symmetry."""
    pos, mu, sa, box = random_configuration(rng, 40, 2, alpha=1.8, phi=1.0)
    a = System(pos, mu, sa, box)
    R = np.array([[0.0, -1.0], [1.0, 0.0]])
    b = System((pos @ R.T) % box, mu @ R.T, sa, box)
    fa, fb = a.forces(), b.forces()
    assert np.isclose(fa.energy, fb.energy, rtol=1e-13)
    assert np.allclose(fa.force[:, :2] @ R.T, fb.force[:, :2], atol=1e-12)
    assert np.allclose(fa.force[:, 2], fb.force[:, 2], atol=1e-12)
    assert np.isclose(fa.pressure, fb.pressure, rtol=1e-13)


def test_global_rotation_3d_permutation(rng):
    """Cyclic permutation of the axes of a cubic box is an exact rotation symmetry in 3D."""
    pos, mu, sa, box = random_configuration(rng, 150, 3, alpha=1.8, phi=1.0)
    a = System(pos, mu, sa, box)
    P = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    b = System(pos @ P.T, mu @ P.T, sa, box)
    fa, fb = a.forces(), b.forces()
    assert np.isclose(fa.energy, fb.energy, rtol=1e-13)
    assert np.allclose(fa.force[:, :3] @ P.T, fb.force[:, :3], atol=1e-12)
    # torque vectors rotate too
    def torque_vectors(system, f):
        e1, e2 = geo.tangent_basis(system.orientation)
        return f[:, 3:4] * e1 + f[:, 4:5] * e2
    assert np.allclose(torque_vectors(a, fa.force) @ P.T, torque_vectors(b, fb.force), atol=1e-12)


@pytest.mark.parametrize("dim,N", [(2, 60), (3, 150)])
def test_pressure_is_minus_dV_dVolume(rng, dim, N):
    pos, mu, sa, box = random_configuration(rng, N, dim, alpha=1.6, phi=1.0)
    P = System(pos, mu, sa, box).forces().pressure
    h = 1e-6
    V = []
    for sgn in (1, -1):
        f = 1 + sgn * h
        V.append((System(pos * f, mu, sa, box * f).energy(), np.prod(box * f)))
    dVdvol = (V[0][0] - V[1][0]) / (V[0][1] - V[1][1])
    assert P > 0
    assert abs(P + dVdvol) < 1e-7 * P


@pytest.mark.parametrize("dim,N", [(2, 40), (3, 150)])
def test_mass_weighting_and_row_blocks(rng, dim, N):
    system = make_system(rng, N, dim)
    mass = rng.uniform(0.5, 2.0, N)
    inertia = rng.uniform(0.1, 1.0, N)
    M = assemble(system, which=("M",))["M"].toarray()
    Mw = assemble(system, which=("M",), mass=mass, inertia=inertia, mass_weighted=True)["M"].toarray()
    g = mass_metric(mass, inertia, dim)
    ref = M / np.sqrt(np.outer(g, g))
    assert np.abs(Mw - ref).max() <= 1e-14 * np.abs(ref).max()
    # rows assembled in pieces (as the MPI ranks do) stack to the full matrix
    for size in (2, 3):
        parts = [assemble(system, which=("M",), rows=particle_rows(N, size, r))["M"]
                 for r in range(size)]
        stacked = np.vstack([p.toarray() for p in parts])
        # equal up to round-off: lambda is warm-started from the previous call
        assert np.abs(stacked - M).max() <= 1e-13 * np.abs(M).max()


def test_particle_rows_cover_everything():
    for N in (1, 7, 100):
        for size in (1, 2, 3, 5):
            spans = [particle_rows(N, size, r) for r in range(size)]
            assert spans[0][0] == 0 and spans[-1][1] == N
            assert all(spans[k][1] == spans[k + 1][0] for k in range(size - 1))


def test_contact_free_particle_has_explicit_zero_diagonal_block(rng):
    pos, mu, sa, box = random_configuration(rng, 20, 2, phi=0.3)
    system = System(pos, mu, sa, box)
    M = assemble(system, which=("M",))["M"]
    pairs, _, _ = system.contacts()
    free = np.setdiff1d(np.arange(20), pairs.reshape(-1))
    assert len(free) > 0
    for i in free:
        row = M.getrow(3 * i)
        assert row.nnz == 3 and np.all(row.data == 0)
