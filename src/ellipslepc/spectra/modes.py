"""Vibrational spectra of packings: M = H - S, H and S, zero modes of H, D(omega) (paper Sec. III A-B).

Every matrix is mass-weighted, Gm^-1/2 X Gm^-1/2 with the packing's own mass and inertia, so its
eigenvalues are the omega^2 of M v = omega^2 Gm v in the packing file's units (docs/format.md,
"Modes files").

Two paths solve the same matrix:
  dense  LAPACK (numpy.linalg.eigh) on the whole matrix, for small packings: every eigenvalue;
  slepc  Krylov-Schur with shift-and-invert on MUMPS (ellipslepc.linalg.slepc) for the lowest K
         modes, and exact counts from the inertia of LDL^T factorisations (Sylvester's law,
         docs/geometry.md) for D(omega) and the zero modes of H, without eigenvectors.
Trivial modes are handled identically by both: the d uniform translations are deflated exactly
(dense: A + c T T^T moves them to c, above the spectrum, Wielandt deflation; SLEPc: a deflation
space) and degrees of freedom with exactly zero rows (no contact acts on them) are dropped; both
are reported as exact zeros and flagged `trivial`.
"""
from __future__ import annotations

import os
from typing import Dict

from ..errors import InputError
from ..io.results import check_digest, read_results, write_results
from .common import FORMAT, FORMAT_VERSION, SOLVERS, ModesResult, choose_solver
from .dense import analyse_dense
from .slepc import analyse_slepc



def analyse(packing, solver="auto", nev=None, vectors=False, dos=True, quantities="all",
            model=None, bins=50, comm=None, options=None, progress=None, band=None,
            zero_count="require"):
    """Modes of one packing (docs/format.md, "Modes files") -> :class:`ModesResult`.

    solver: auto (dense up to DENSE_MAX degrees of freedom), dense, slepc.
    nev: the number of lowest non-trivial modes (None: all on the dense path, 100 on SLEPc).
    vectors: store eigenvectors (dense path with nev: the lowest nev non-trivial ones).
    quantities: "all" or "m" (eigenpairs of M only: no H, S, D(omega) or projections).
    band: (omega_lo, omega_hi) in the paper's units: every mode inside, by SLEPc spectrum
    slicing (implies solver="slepc"; nev is then ignored).
    zero_count: "require" (a zero count of H without a gap is a SolveError) or "try" (it is
    stored as n_quartic = -1 with its reason in ``zero_count_error``, and the modes are kept:
    for packings not minimised to the round-off floor, spectra/nullspace.py).
    """
    if solver not in SOLVERS:
        raise InputError(f"solver: must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if quantities not in ("all", "m"):
        raise InputError(f"quantities: must be 'all' or 'm', got {quantities!r}")
    if zero_count not in ("require", "try"):
        raise InputError(f"zero_count: must be 'require' or 'try', got {zero_count!r}")
    n = packing.N * packing.d_f
    if nev is not None:
        nev = int(nev)
        if nev < 1:
            raise InputError(f"nev: must be >= 1, got {nev}")
        if nev > n - packing.dim:
            raise InputError(f"nev: {nev} is larger than the {n - packing.dim} non-trivial "
                             f"modes of this packing (N = {packing.N})")
    if band is not None:
        if not (0 <= band[0] < band[1]):
            raise InputError(f"band: need 0 <= omega_lo < omega_hi, got {band}")
        solver = "slepc"
    if solver == "auto":
        solver = choose_solver(n, nev)
    if solver == "dense":
        return analyse_dense(packing, nev, vectors, dos, quantities, model, bins,
                             zero_count=zero_count)
    return analyse_slepc(packing, nev if nev is not None else min(100, n - packing.dim),
                         vectors, dos, quantities, model, bins, comm, options, band=band,
                         zero_count=zero_count)


# ------------------------------------------------------------------------------- files

def write_modes(path, results: Dict[str, ModesResult], packing_file=None, overwrite=False):
    """Write {group: ModesResult} as a modes file (atomic)."""
    groups = {g: (r.datasets, {k: v for k, v in r.attrs.items() if not k.startswith("_")})
              for g, r in results.items()}
    write_results(path, FORMAT, FORMAT_VERSION, groups,
                  root_attrs=dict(packing_file=os.path.abspath(packing_file) if packing_file
                                  else None), overwrite=overwrite)


def read_modes(path, group=None, packing=None, datasets=None):
    """{group: ModesResult} of a modes file; with `packing`, check `packing_digest` against it."""
    _, groups = read_results(path, FORMAT, group=group, datasets=datasets)
    out = {g: ModesResult(dict(d), dict(a)) for g, (d, a) in groups.items()}
    return out if packing is None else check_digest(path, out, packing, "modes")
