"""Under mpirun (tests/test_nullspace.py): the zero modes of H of every packing of a file by the
SLEPc path, and a SHA-256 of the Gram matrix B B^T gathered from the ranks' rows.

    mpirun -n R python tests/mpi_nullspace_check.py PACKINGS.h5 OUT.json
"""
import hashlib
import json
import sys

import numpy as np


def main(path, out):
    from ellipslepc.parallel import init
    PETSc = init([])
    import scipy.sparse as sp
    from ellipslepc import spectra
    from ellipslepc.core.contacts import trivial_dofs
    from ellipslepc.io import read_packings
    from ellipslepc.mechanics.assembly import contact_order
    from ellipslepc.mechanics.potential import system_from_packing
    from ellipslepc.parallel import block_range
    from ellipslepc.spectra import nullspace as ns
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    size, rank = comm.getSize(), comm.getRank()
    res = {}
    for name, pk in read_packings(path).items():
        system = system_from_packing(pk)
        pairs, _, lam = system.contacts()
        cnt = spectra.counting(pk, contacts=(pairs, lam))
        z = ns.h_zero_modes(pk, system, cnt, method="slepc", comm=comm)
        # this rank's Gram rows (the rows gram_petsc hands to PETSc), gathered
        cp, perm = contact_order(pairs)
        keep = ~trivial_dofs(pairs, pk.N, pk.dim, pk.semi_axes)
        lo, hi = block_range(pk.N, size, rank)
        c_lo, c_hi = (int(x) for x in np.searchsorted(cp[:, 0], [lo, hi]))
        G = ns.gram_rows(pk, system, cp, lam[perm], keep, c_lo, c_hi)
        parts = mpi.gather(G, root=0)
        if rank == 0:
            Gf = sp.vstack(parts).tocsr()
            Gf.sort_indices()
            h = hashlib.sha256()
            for arr in (Gf.indptr.astype(np.int64), Gf.indices.astype(np.int64), Gf.data):
                h.update(np.ascontiguousarray(arr).tobytes())
            res[name.strip("/")] = dict(counts=[z["n_zero_h"], z["n_quartic"],
                                                z["n_self_stress"]],
                                        h_gap=z["h_gap"], ranks=size, gram_sha256=h.hexdigest(),
                                        method=z["quartic"].method)
    if rank == 0:
        with open(out, "w") as f:
            json.dump(res, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
