"""Saddles of V: relax.stability finds M's negative eigenvalues and relax moves down from them."""
import numpy as np
import pytest
import scipy.linalg as sla

from ellipslepc.mechanics.assembly import assemble
from ellipslepc.mechanics.potential import System
from ellipslepc.relax import driver, stability
from ellipslepc.relax.fire import apply_displacement


def straight_chain(N, spacing=0.98, width=6.0):
    """N unit disks on a straight line through a periodic box of length N * spacing: every
    contact is compressed along the line, so the forces balance by symmetry, but the chain's
    transverse (zig-zag) displacements lower V at second order (a contact of force f opened
    by a transverse shift dy loses f dy^2 / (2 spacing)): a saddle with zero force."""
    pos = np.stack([np.arange(N) * spacing + 0.5, np.full(N, width / 2)], axis=1)
    mu = np.tile([1.0, 0.0], (N, 1))
    semi = np.full((N, 2), 0.5)
    return System(pos, mu, semi, np.array([N * spacing, width]))


MASS, INERTIA = 1.0, 0.125      # unit disks of mass 1


def weighted_M(s):
    return assemble(s, which=("M",), mass=np.full(s.N, MASS), inertia=np.full(s.N, INERTIA),
                    mass_weighted=True)["M"].toarray()


def check(s):
    return stability.unstable_direction(s, np.full(s.N, MASS), np.full(s.N, INERTIA))


@pytest.mark.parametrize("N", [8, 170], ids=["dense", "mumps"])
def test_straight_chain_is_a_saddle_and_the_direction_is_its_lowest_mode(N):
    s = straight_chain(N)
    assert s.N * s.d_f < stability.DENSE_MAX if N == 8 else s.N * s.d_f >= stability.DENSE_MAX
    assert np.abs(s.forces().force).max() < 1e-12          # balanced
    W = weighted_M(s)
    w = sla.eigvalsh(W)
    tol = stability.STABLE_REL * np.abs(np.diag(W)).max()
    st = check(s)
    assert st.n_negative == int(np.sum(w < -tol)) >= 1
    assert not st.stable
    u = st.direction                    # a generalised displacement
    assert abs(np.linalg.norm(u) - 1) < 1e-12
    # (nearly) the lowest omega^2: the chain's transverse modes near the zig-zag are nearly
    # degenerate, so inverse iteration ends close to it, with its Rayleigh quotient
    g = np.sqrt(np.tile([MASS, MASS, INERTIA], s.N))
    v = g * u / np.linalg.norm(g * u)
    q = float(v @ W @ v)
    assert abs(st.lowest - q) <= 1e-9 * abs(q)
    assert w[0] * (1 + 1e-12) <= q < 0.99 * w[0]
    # and V falls along u as (u.M.u) t^2 / 2, M unweighted (the force is zero)
    Mu = assemble(s, which=("M",))["M"].toarray()
    c = float(u @ Mu @ u)
    assert c < 0
    V0 = s.energy()
    pos0, mu0 = s.position.copy(), s.orientation.copy()
    for t in (1e-4, 2e-4):
        apply_displacement(s, t * u)
        dV = s.energy() - V0
        s.set_configuration(pos0, mu0)
        assert abs(dV / (0.5 * c * t * t) - 1) < 1e-2, (t, dV)


def triangular_crystal(nx, ny, spacing=0.98):
    """Unit disks on a triangular lattice compressed isotropically (six contacts each): a
    stable state, M positive but for the translations and the disks' rotations."""
    x, y = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    pos = np.stack([(x + 0.5 * (y % 2)) * spacing, y * spacing * np.sqrt(3) / 2],
                   axis=-1).reshape(-1, 2) + 0.25
    N = len(pos)
    return System(pos, np.tile([1.0, 0.0], (N, 1)), np.full((N, 2), 0.5),
                  np.array([nx * spacing, ny * spacing * np.sqrt(3) / 2]))


@pytest.mark.parametrize("nx,ny", [(4, 4), (12, 14)], ids=["dense", "mumps"])
def test_a_compressed_crystal_is_stable_and_relax_leaves_it(nx, ny):
    s = triangular_crystal(nx, ny)
    assert np.abs(s.forces().force).max() < 1e-12
    w = sla.eigvalsh(weighted_M(s))
    assert w[0] > -1e-14 * np.abs(w).max()       # stable to round-off
    st = check(s)
    assert st.n_negative == 0 and st.stable and st.direction is None
    pos0 = s.position.copy()
    r = driver.relax(s, np.full(s.N, MASS), np.full(s.N, INERTIA), ftol=1e-13)
    assert r.converged and r.escapes == 0 and r.n_negative == 0
    assert np.array_equal(s.position, pos0)


@pytest.mark.parametrize("N", [8, 170], ids=["dense", "mumps"])
def test_relax_moves_down_from_the_saddle(N):
    s = straight_chain(N)
    V0 = s.energy()
    mass, inertia = np.full(N, MASS), np.full(N, INERTIA)
    # without escapes relax stops at once: no force, nothing to do
    r0 = driver.relax(s, mass, inertia, ftol=1e-13, escapes=0)
    assert r0.converged and r0.escapes == 0 and r0.n_negative == -1
    assert s.energy() == V0
    r = driver.relax(s, mass, inertia, ftol=1e-13)
    assert r.converged and r.escapes >= 1
    assert r.n_negative == 0
    assert s.energy() < 0.5 * V0
    assert check(s).stable
    # reproducible: the same moves from the same start
    s2 = straight_chain(N)
    r2 = driver.relax(s2, mass, inertia, ftol=1e-13)
    assert r2.escapes == r.escapes and np.array_equal(s2.position, s.position)


def test_newton_stops_creeping_off_a_saddle_when_asked():
    """Convexified Newton leaves a saddle only slowly (each shifted step grows the unstable
    component by 1 + |lambda| / tau): from the chain shifted by 1e-6 it took 46 iterations here.
    saddle_stop ends it after STALL_WINDOW shifted iterations without progress, status
    "saddle", for relax to move along the unstable mode instead."""
    from ellipslepc.relax.newton import STALL_WINDOW, newton_polish
    s = straight_chain(170)
    p = s.position.copy()
    p[:, 1] += 1e-6 * np.random.default_rng(1).standard_normal(s.N)
    s.set_configuration(p, s.orientation)
    V0 = s.energy()
    slow = newton_polish(s, ftol=1e-14, convexify=True, floor_stall=True, maxit=200)
    assert slow.status != "saddle" and slow.iterations > 2 * STALL_WINDOW
    assert s.energy() < 1e-6 * V0
    s.set_configuration(p, s.orientation)
    fast = newton_polish(s, ftol=1e-14, convexify=True, floor_stall=True, saddle_stop=True,
                         maxit=200)
    assert fast.status == "saddle" and fast.iterations <= 2 * STALL_WINDOW
    assert not check(s).stable
