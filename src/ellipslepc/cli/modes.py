"""`ellipslepc modes FILE.h5 --out MODES.h5`: spectra of every packing in a file (issue 4).

Dense packings are spread over the MPI ranks (one packing per rank at a time); on the SLEPc path
all ranks work on each packing together.  Rank 0 writes the modes file atomically at the end.
"""
from __future__ import annotations

import sys
import time

from .. import memory, spectra
from ..core.packing import CONTACT_MODELS
from ..io.packings import read_packing, read_packings
from .args import UsageError, check_output, finite, output_lock, positive_int, start_petsc

HELP = "spectra of M = H - S, H and S; zero modes of H; D(omega) (docs/format.md, Modes files)"


def add_arguments(p):
    p.add_argument("file")
    p.add_argument("--out", required=True)
    p.add_argument("--solver", choices=spectra.SOLVERS, default="auto",
                   help="dense LAPACK, SLEPc shift-and-invert + MUMPS, or auto by size")
    p.add_argument("--nev", type=positive_int("--nev"), default=None,
                   help="the K lowest non-trivial eigenpairs (default: all on the dense path, "
                        "100 with SLEPc)")
    p.add_argument("--vectors", action="store_true", help="store eigenvectors")
    p.add_argument("--dos", action="store_true",
                   help="D(omega) on log bins and omega_1..3 (dense: from the eigenvalues; "
                        "SLEPc: from inertia counts)")
    p.add_argument("--bins", type=positive_int("--bins", 3), default=50,
                   help="log bins of D(omega) (default 50)")
    p.add_argument("--quantities", choices=("all", "m"), default="all",
                   help="m: only the eigenpairs of M (no H, S, D(omega), projections)")
    p.add_argument("--band", type=finite("--band"), nargs=2, default=None,
                   metavar=("OMEGA_LO", "OMEGA_HI"),
                   help="every mode with omega (paper units) in this range, by SLEPc spectrum "
                        "slicing")
    p.add_argument("--group", default=None, help="only this packing group")
    p.add_argument("--contact", choices=CONTACT_MODELS, default=None,
                   help="contact model for the matrices (default: the file's)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")


def check_outputs_of(a):
    if not a.out.endswith((".h5", ".hdf5")):
        raise UsageError("--out: the modes file must end in .h5 or .hdf5")
    check_output(a.out, a.force, inputs=[a.file])


def run(a, petsc_args):
    with output_lock(a.out, lambda: check_outputs_of(a)):
        return cmd_modes(a, petsc_args)


def cmd_modes(a, petsc_args):
    packs = {a.group: read_packing(a.file, a.group)} if a.group else read_packings(a.file)
    if not packs:
        raise UsageError(f"{a.file}: holds no packings")
    # every check before any work: nothing is written on bad input
    plans = {}
    for g, pk in packs.items():
        n = pk.N * pk.d_f
        if a.nev is not None and a.nev > n - pk.dim:
            raise UsageError(f"--nev: {a.nev} is larger than the {n - pk.dim} non-trivial modes "
                             f"of {g} (N = {pk.N})")
        solver = a.solver if a.solver != "auto" else spectra.choose_solver(n, a.nev)
        if a.band is not None:
            if not 0 <= a.band[0] < a.band[1]:
                raise UsageError("--band: need 0 <= OMEGA_LO < OMEGA_HI")
            if a.solver == "dense":
                raise UsageError("--band: spectrum slicing needs --solver slepc (or auto)")
            solver = "slepc"
        if solver == "slepc" and a.nev is None and a.band is None and n - pk.dim < 100:
            raise UsageError(f"--solver slepc: the default --nev 100 is more than the "
                             f"{n - pk.dim} non-trivial modes of {g} (N = {pk.N}); give --nev "
                             "(fewer when particles have no contacts) or use --solver dense")
        plans[g] = solver
    # memory (issue 7): refused before any work, one line, status 1 (memory.py); D(omega)'s
    # bins are a size the user sets (issue 16)
    if a.dos:
        memory.check(f"D(omega) with --bins {a.bins}", memory.estimate_bins(a.bins, len(packs)))
    size = _mpi_size()
    dense = [g for g in packs if plans[g] == "dense"]
    for g in dense:
        spectra.check_dense_memory(packs[g].N * packs[g].d_f, a.quantities,
                                   copies=min(size, len(dense)))
    for g in packs:
        if plans[g] == "slepc":
            pk = packs[g]
            memory.check(f"modes --solver slepc of {g} (N = {pk.N}, {pk.dim}D, nev "
                         f"{a.nev or 100})",
                         memory.estimate_modes_slepc(pk.N * pk.d_f, pk.dim, a.nev or 100, size,
                                                     a.vectors))
    comm = None
    if any(s == "slepc" for s in plans.values()) or _mpi_size() > 1:
        PETSc = start_petsc(petsc_args)
        comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py() if comm is not None else None
    rank, size = (mpi.Get_rank(), mpi.Get_size()) if mpi is not None else (0, 1)
    results = {}
    t0 = time.perf_counter()
    dense = [g for g in packs if plans[g] == "dense"]
    for k, g in enumerate(dense):
        if k % size != rank:
            continue
        r = spectra.analyse(packs[g], solver="dense", nev=a.nev, vectors=a.vectors,
                            dos=a.dos, quantities=a.quantities, model=a.contact, bins=a.bins)
        results[g] = r
        if not a.quiet:
            _progress(g, r, rank, t0)
    if mpi is not None and size > 1:
        gathered = mpi.gather(results, root=0)
        if rank == 0:
            results = {}
            for part in gathered:
                results.update(part)
    for g in packs:
        if plans[g] != "slepc":
            continue
        r = spectra.analyse(packs[g], solver="slepc", nev=a.nev, vectors=a.vectors,
                            dos=a.dos, quantities=a.quantities, model=a.contact, bins=a.bins,
                            comm=comm, band=a.band)
        if rank == 0:
            results[g] = r
            if not a.quiet:
                _progress(g, r, rank, t0)
    if rank == 0:
        ordered = {g: results[g] for g in packs}
        spectra.write_modes(a.out, ordered, packing_file=a.file, overwrite=a.force)
        print(f"wrote {a.out}: {len(ordered)} modes group(s)")
    if mpi is not None:
        mpi.Barrier()
    return 0


def _mpi_size():
    try:
        from mpi4py import MPI
        return MPI.COMM_WORLD.Get_size()
    except Exception:  # pragma: no cover
        return 1


def _progress(g, r, rank, t0):
    a = r.attrs
    nq = a.get("n_quartic", "-")
    rule = a.get("nz_rule", "-")
    print(f"[modes r{rank}] {g}: {a['solver']} n={a['n_dof']} N_c={a['n_contacts']} "
          f"N_r={a['n_rattlers']} N_z={nq} N_iso-N_c={a['n_iso'] - a['n_contacts']} rule={rule} "
          f"omega_1={a.get('omega_1', float('nan')):.4g} ({time.perf_counter() - t0:.1f} s)",
          file=sys.stderr, flush=True)
