"""Ready-made configurations and the default scene of `python -m ellipslepc`."""
from __future__ import annotations

import os
import time

import numpy as np

from .packing import Packing


def random_packing(N, dim, alpha, phi, seed=1, ratio=None, large_fraction=1 / 3, box=1.0):
    """Random positions and orientations in a periodic box of side `box` at packing fraction phi.

    2D: bidisperse, size ratio `ratio` (default 1.4, the paper's a_l/a_s = b_l/b_s) with a number
    fraction `large_fraction` of large particles (default 1/3: small:large = 2:1).  3D: ratio
    defaults to 1 (monodisperse prolate spheroids).  Semi-axes B_s (small minor) and A = alpha B.
    """
    if dim not in (2, 3):
        raise ValueError(f"dim: must be 2 or 3, got {dim}")
    if not (np.isfinite(alpha) and alpha >= 1.0):
        raise ValueError(f"alpha: must be finite and >= 1, got {alpha}")
    if not (np.isfinite(phi) and 0.0 < phi < 2.0):
        raise ValueError(f"phi: must be in (0, 2), got {phi}")
    if ratio is None:
        ratio = 1.4 if dim == 2 else 1.0
    if not (np.isfinite(ratio) and ratio >= 1.0):
        raise ValueError(f"ratio: must be finite and >= 1, got {ratio}")
    if not (0.0 <= large_fraction <= 1.0):
        raise ValueError(f"large_fraction: must be in [0, 1], got {large_fraction}")
    if int(N) < 1:
        raise ValueError(f"N: must be >= 1, got {N}")
    N = int(N)
    rng = np.random.default_rng(seed)
    n_large = int(round(N * large_fraction)) if ratio != 1.0 else 0
    size = np.ones(N)
    size[rng.permutation(N)[:n_large]] = ratio
    L = np.full(dim, float(box))
    if dim == 2:
        Bs = np.sqrt(phi * np.prod(L) / (np.pi * alpha * np.sum(size**2)))
    else:
        Bs = np.cbrt(phi * np.prod(L) / (4.0 / 3.0 * np.pi * alpha * np.sum(size**3)))
    B = Bs * size
    semi = np.stack([alpha * B, B], axis=1)
    pos = rng.random((N, dim)) * L
    mu = rng.normal(size=(N, dim))
    return Packing.from_arrays(pos, mu, semi, L, seed=int(seed), contact_model="pw")


def default_scene(petsc_args=(), out_dir=None):
    """Small end-to-end run: 2D ellipses, N = 64, alpha = 1.05 and 2 (foundation version).

    For each alpha: a random overlapping configuration, its energy, forces, torques, pressure,
    contacts, and the dynamical matrix assembled on the MPI ranks (each its own rows); prints a
    table and writes the configurations to out/default/scene.h5.
    """
    from .parallel import init
    PETSc = init(["ellipslepc"] + list(petsc_args))
    from .assembly import assemble_petsc
    from .io import write_packings
    from .potential import system_from_packing

    comm = PETSc.COMM_WORLD
    rank = comm.getRank()
    out_dir = out_dir or os.path.join(os.getcwd(), "out", "default")
    rows = []
    packs = {}
    t0 = time.perf_counter()
    for alpha in (1.05, 2.0):
        pk = random_packing(64, 2, alpha, 0.95, seed=1)
        system = system_from_packing(pk)
        fr = system.forces()
        M = assemble_petsc(system, which=("M",), mass=pk.mass, inertia=pk.inertia,
                           mass_weighted=True)["M"]
        t = M.createVecRight()
        # uniform x translation: an exact zero mode of M
        lo, hi = M.getOwnershipRange()
        idx = np.arange(lo, hi)
        t.setArray(np.where(idx % 3 == 0, 1.0, 0.0))
        y = M.createVecLeft()
        M.mult(t, y)
        res = y.norm() / max(M.norm(PETSc.NormType.FROBENIUS), 1e-300)
        sym = M.isSymmetric(1e-12)
        info = M.getInfo()
        rows.append((alpha, pk.phi, fr.energy / pk.N, len(fr.contacts), fr.pressure,
                     np.abs(fr.force).max(), int(info["nz_used"]), sym, res))
        packs[f"/alpha{alpha:g}"] = pk
        if rank == 0:
            print(f"[scene] alpha={alpha:g}: phi={pk.phi:.4f} V/N={fr.energy / pk.N:.3e} "
                  f"contacts={len(fr.contacts)}", flush=True)
    if rank == 0:
        os.makedirs(out_dir, exist_ok=True)
        path = os.path.join(out_dir, "scene.h5")
        write_packings(path, packs, overwrite=True)
        print(f"\nDefault scene (2D, N=64, random overlapping configurations; {comm.getSize()} "
              f"rank(s), {time.perf_counter() - t0:.1f} s)")
        print(f"{'alpha':>6} {'phi':>7} {'V/N':>10} {'N_c':>5} {'P':>10} {'max|f|':>10} "
              f"{'nnz(M)':>8} {'sym':>5} {'|M t|/|M|':>10}")
        for r in rows:
            print(f"{r[0]:>6g} {r[1]:>7.4f} {r[2]:>10.3e} {r[3]:>5d} {r[4]:>10.3e} {r[5]:>10.3e} "
                  f"{r[6]:>8d} {str(bool(r[7])):>5} {r[8]:>10.1e}")
        print(f"configurations written to {path}")
    return 0
