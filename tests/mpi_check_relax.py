"""Run under mpirun: FIRE with the pair forces shared out over the ranks takes bitwise the steps
of one rank; the distributed Newton polish (forces, rows of M and MUMPS split over the ranks)
reaches the minimum of the serial polish; newton_solve on distributed rows returns the serial
solution on every rank."""
import sys

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from conftest import random_configuration  # noqa: E402
from ellipslepc.parallel import init  # noqa: E402

init(sys.argv)
from mpi4py import MPI  # noqa: E402

from ellipslepc.mechanics.assembly import assemble, particle_rows  # noqa: E402
from ellipslepc.mechanics.potential import System  # noqa: E402
from ellipslepc.relax import newton  # noqa: E402
from ellipslepc.relax.fire import fire_minimize, floor, residual  # noqa: E402

comm = MPI.COMM_WORLD
rank, size = comm.Get_rank(), comm.Get_size()
ok = True
for dim, N in ((2, 200), (3, 120)):
    assert N * (3 if dim == 2 else 5) >= newton.NEWTON_MUMPS_MIN_N   # the distributed path
    rng = np.random.default_rng(11)            # the same configuration on every rank
    pos, mu, sa, box = random_configuration(rng, N, dim, alpha=1.4, phi=1.0)
    start = System(pos, mu, sa, box)
    r1 = fire_minimize(start, ftol_rel=1e-4)   # serial, identical on every rank
    p0, m0 = start.position.copy(), start.orientation.copy()
    shared = System(pos, mu, sa, box)
    r2 = fire_minimize(shared, ftol_rel=1e-4, comm=comm)
    fire_same = (r1.steps == r2.steps and r1.rebuilds == r2.rebuilds and r2.rebuilds > 1
                 and np.array_equal(shared.position, p0)
                 and np.array_equal(shared.orientation, m0)
                 and np.array_equal(shared.lam, start.lam)
                 and abs(r2.energy - r1.energy) <= 1e-12 * r1.energy)
    ok &= bool(fire_same)
    if rank == 0:
        print(f"dim={dim} N={N}: FIRE {r1.steps} / {r2.steps} steps, {r1.rebuilds} / "
              f"{r2.rebuilds} rebuilds, bitwise the same configuration: {fire_same}")

    # newton_solve: distributed rows against the whole matrix solved on this rank
    fr = start.forces()
    M = assemble(start, which=("M",))["M"]
    b = np.sin(np.arange(M.shape[0]) + 1.0)
    A = M + 1e-3 * np.abs(M.diagonal()).max() * __import__("scipy.sparse").sparse.identity(
        M.shape[0], format="csr")
    x_serial = newton.newton_solve(A, b)
    lo, hi = particle_rows(N, size, rank)
    df = start.d_f
    x_dist = newton.newton_solve(A[lo * df:hi * df], b[lo * df:hi * df], comm)
    err = np.abs(x_dist - x_serial).max() / np.abs(x_serial).max()
    ok &= err < 1e-10
    same = comm.allgather(x_dist.tobytes())
    ok &= all(s == same[0] for s in same)      # every rank holds the same step
    # the inertia (negative pivots) of an indefinite M: distributed equals serial equals dense
    rough = System(pos, mu, sa, box)
    fire_minimize(rough, maxsteps=50)
    Mr = assemble(rough, which=("M",))["M"]
    Ar = Mr + 1e-12 * np.abs(Mr.diagonal()).max() * __import__("scipy.sparse").sparse.identity(
        Mr.shape[0], format="csr")
    neg_dense = int(np.sum(np.linalg.eigvalsh(Ar.toarray()) < 0.0))
    neg_serial = newton._solve(Ar, b)[1]
    neg_dist = newton._solve(Ar[lo * df:hi * df], b[lo * df:hi * df], comm)[1]
    ok &= neg_dense > 0 and neg_serial == neg_dense == neg_dist
    if rank == 0:
        print(f"dim={dim} N={N}: negative eigenvalues dense {neg_dense}, MUMPS serial "
              f"{neg_serial}, distributed {neg_dist}")

    serial = System(p0, m0, sa, box)
    rs = newton.newton_polish(serial, convexify=True)     # one MUMPS analysis kept over the polish
    dist = System(p0, m0, sa, box)
    rd = newton.newton_polish(dist, comm=comm, convexify=True)
    pos_all = comm.allgather(dist.position.tobytes())
    ok &= all(s == pos_all[0] for s in pos_all)  # replicated configuration stays identical
    # the same minimum up to what the polish leaves free: a uniform translation (M's exact zero
    # modes, regularised by the shift only) and the particles without a rigid set of contacts
    # (rattlers: fewer than d + 1 contacts)
    dx = dist.position - serial.position
    dx -= box * np.round(dx / box)
    dx -= dx.mean(axis=0)
    nc = np.bincount(serial.forces().contacts.reshape(-1), minlength=N)
    held = nc > dim
    dx = dx[held]
    dmu = np.abs(np.abs(np.sum(dist.orientation * serial.orientation, axis=1)) - 1.0)[held].max()
    target = 1e3 * floor(serial)
    e_s, e_d = serial.energy(), dist.energy()
    good = (np.abs(dx).max() < 1e-10 and dmu < 1e-12 and rd.residual <= target
            and rs.residual <= target and residual(dist)[0] <= target
            and abs(e_d - e_s) <= 1e-10 * e_s)
    ok &= bool(good)
    if rank == 0:
        print(f"dim={dim} N={N}: solve err {err:.2e}; polish serial {rs.iterations} it "
              f"res {rs.residual:.2e}, distributed {rd.iterations} it res {rd.residual:.2e}; "
              f"|dx| {np.abs(dx).max():.2e}, orientation {dmu:.2e}, dV/V {abs(e_d - e_s) / e_s:.2e}")
ok = comm.allreduce(bool(ok), op=MPI.LAND)
if rank == 0:
    print(f"MPI-RELAX ranks={size} {'ok' if ok else 'FAILED'}")
sys.exit(0 if ok else 1)
