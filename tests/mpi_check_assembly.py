"""Run under mpirun: the PETSc AIJ matrices assembled rank-by-rank equal the serial scipy CSR."""
import sys

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from conftest import random_configuration  # noqa: E402
from ellipslepc.parallel import init  # noqa: E402

PETSc = init(sys.argv)
from ellipslepc.mechanics.assembly import assemble, assemble_petsc, particle_rows  # noqa: E402
from ellipslepc.mechanics.potential import System  # noqa: E402

comm = PETSc.COMM_WORLD
rank, size = comm.getRank(), comm.getSize()
worst = 0.0
for dim, N in ((2, 300), (3, 200)):
    rng = np.random.default_rng(7)  # same configuration on every rank
    pos, mu, sa, box = random_configuration(rng, N, dim, alpha=1.6, phi=1.0)
    mass = rng.uniform(0.5, 2.0, N)
    inertia = rng.uniform(0.1, 1.0, N)
    for weighted in (False, True):
        system = System(pos, mu, sa, box)
        contacts = system.contacts()
        cont = (contacts[0], contacts[2])
        serial = assemble(System(pos, mu, sa, box), which=("H", "S", "M"), mass=mass,
                          inertia=inertia, mass_weighted=weighted, contacts=cont)
        mats = assemble_petsc(system, which=("H", "S", "M"), mass=mass, inertia=inertia,
                              mass_weighted=weighted, contacts=cont)
        df = system.d_f
        lo, hi = particle_rows(N, size, rank)
        for name, A in mats.items():
            rs, re = A.getOwnershipRange()
            assert (rs, re) == (lo * df, hi * df), (rs, re, lo, hi)
            assert A.getSize() == (N * df, N * df)
            ip, ind, val = A.getValuesCSR()
            ref = serial[name][rs:re].tocsr()
            ref.sort_indices()
            assert np.array_equal(ip, ref.indptr), name
            assert np.array_equal(ind, ref.indices), name
            err = np.abs(val - ref.data).max() / max(np.abs(serial[name].data).max(), 1e-300)
            worst = max(worst, err)
            # a collective check: y = A x equals the serial product
            x = A.createVecRight()
            xs = np.sin(np.arange(N * df))
            x.setArray(xs[rs:re])
            y = A.createVecLeft()
            A.mult(x, y)
            yerr = np.abs(y.getArray() - (serial[name] @ xs)[rs:re]).max()
            worst = max(worst, yerr / max(np.abs(serial[name] @ xs).max(), 1e-300))
            assert A.isSymmetric(1e-13)
worst = comm.tompi4py().allreduce(worst, op=__import__("mpi4py.MPI", fromlist=["MPI"]).MAX)
if rank == 0:
    print(f"MPI-ASSEMBLY ranks={size} max relative error {worst:.3e}")
sys.exit(0 if worst < 1e-13 else 1)
