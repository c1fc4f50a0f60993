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


def zero_modes_of_H(packing, gap_min=1e3):
    """Non-trivial zero modes of the mass-weighted H, from a dense eigendecomposition.

    H is built from the contacts that survive recursive rattler removal and restricted to the
    non-rattler DOFs (d_f N' of them); its zero eigenvalues are the d translations plus the
    quartic modes.  The zero threshold is the largest ratio gap lambda_{k+1}/lambda_k in the lower
    half of the spectrum (0 modes if no gap exceeds gap_min).
    Returns (N_z = zeros - d, gap).
    """
    from .assembly import assemble
    from .contacts import rattlers
    system = _system(packing)
    pairs, _, lam = system.contacts()
    ratt, alive = rattlers(pairs, packing.N, packing.dim)
    H = assemble(system, which=("H",), mass=packing.mass, inertia=packing.inertia,
                 mass_weighted=True, contacts=(pairs[alive], lam[alive]))["H"]
    keep = np.repeat(~ratt, packing.d_f)
    w = np.abs(np.linalg.eigvalsh(H[keep][:, keep].toarray()))
    w = np.sort(np.maximum(w, 1e-300 * w.max()))
    ratios = w[1:] / w[:-1]
    k = int(np.argmax(ratios[: len(ratios) // 2]))
    if ratios[k] < gap_min:
        return 0, float(ratios[k])
    return k + 1 - packing.dim, float(ratios[k])


def _system(packing):
    from .potential import system_from_packing
    return system_from_packing(packing)


DEFAULT_SCENE_TOML = """name = "default"
description = "default scene of python -m ellipslepc"
[study]
dims = [2]
N = [{N}]
alpha = [{alphas}]
dphi = [{dphis}]
samples = 1
quartic_dphi = [{qdphis}]
[spectra]
solver = "dense"
[quartic]
modes = 3
above_band = 1
per_decade = 2
[fits]
alpha_max = 1.5
"""


def default_scene(petsc_args=(), out_dir=None, N=64, alphas=(1.05, 2.0), dphis=(1e-6, 1e-4)):
    """Small end-to-end run: 2D ellipses, N = 64, alpha = 1.05 and 2, a few dphi.

    Each MPI rank makes the packings of its share of the alphas (paper protocol, Sec. II B), their
    modes (spectra) and the quartic response of the lowest modes (quartic); then every packing's
    dynamical matrix is assembled on all ranks (PETSc AIJ, each rank its rows) and checked, and
    rank 0 counts the zero modes of H against N_iso - N_c (MATH.md, Counting), prints the table,
    writes the packings (out/default/packings.h5), the results in the study format
    (out/default/results.h5), the figures (out/default/figures/) and a report.
    """
    from .parallel import init
    PETSc = init(["ellipslepc"] + list(petsc_args))
    from .assembly import assemble_petsc
    from .io import write_packings
    from .jamming import jam
    from . import study

    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    rank, size = comm.getRank(), comm.getSize()
    out_dir = out_dir or os.path.join(os.getcwd(), "out", "default")
    text = DEFAULT_SCENE_TOML.format(N=N, alphas=", ".join(repr(float(a)) for a in alphas),
                                     dphis=", ".join(repr(float(d)) for d in dphis),
                                     qdphis=", ".join(["0.0"] + [repr(float(d)) for d in dphis]))
    cfg = study.parse_config(text, where="default scene")
    t0 = time.perf_counter()
    mine, recs = {}, {}
    for k, alpha in enumerate(alphas):
        if k % size != rank:
            continue

        def progress(step, phi, vn, direction, dstep, alpha=alpha):
            if step < 0 or step % 100 == 0:
                print(f"[rank {rank}] alpha={alpha:g}: "
                      + (f"dphi={dstep:.0e}" if step < 0 else f"step {step}")
                      + f" phi={phi:.8f} V/N={vn:.2e}", flush=True)
        res = jam(N, 2, alpha, dphis=dphis, seed=1, progress=progress)
        for dphi, pk in res.packings.items():
            tag = "onset" if dphi == 0 else f"dphi{dphi:g}"
            mine[f"/alpha{alpha:g}/{tag}"] = pk
            t1 = time.perf_counter()
            info = dict(series="main", task=f"main/d2_N{N}_a{alpha:g}_v0_s1", minimizer="auto",
                        vtol=1e-16, ktol=1e-20, variant="PW auto V_tol=1e-16")
            ds, at = study.analyse_packing(pk, cfg, info, do_quartic=True)
            recs[f"/{info['task']}/{tag}"] = (ds, at)
            print(f"[rank {rank}] alpha={alpha:g} {tag}: modes + quartic response of "
                  f"{at['n_modes_quartic']} modes, delta* = {at['delta_star_low']:.3g} "
                  f"({time.perf_counter() - t1:.1f} s)", flush=True)
    packs = {}
    for part in mpi.allgather(mine):
        packs.update(part)
    allrecs = {}
    for part in mpi.allgather(recs):
        allrecs.update(part)
    byg = {}
    for g, (ds, at) in allrecs.items():
        byg[(round(at["alpha"], 12), at["dphi"])] = at
    rows = []
    for g in sorted(packs, key=lambda g: (packs[g].alpha, packs[g].dphi)):
        pk = packs[g]
        system = _system(pk)
        M = assemble_petsc(system, which=("M",), mass=pk.mass, inertia=pk.inertia,
                           mass_weighted=True)["M"]
        sym = M.isSymmetric(1e-12)
        nz, gap = zero_modes_of_H(pk) if rank == 0 else (0, 0.0)
        ea = pk.extra_attrs
        at = byg[(round(pk.alpha, 12), pk.dphi)]
        rows.append((g, pk.alpha, pk.dphi, pk.phi_J, ea["z"], 6, ea["n_contacts"], ea["n_iso"],
                     nz, at["omega_1"], at["omega_2"], at["omega_3"], at["delta_star_low"],
                     gap, ea["residual"], sym))
    if rank == 0:
        from .figures import draw_all
        from .report import write_report
        os.makedirs(out_dir, exist_ok=True)
        path = os.path.join(out_dir, "packings.h5")
        write_packings(path, packs, overwrite=True)
        rpath = os.path.join(out_dir, "results.h5")
        study._write_groups(rpath, allrecs, dict(
            format=study.FORMAT, format_version=study.FORMAT_VERSION, config=text,
            config_digest=study.config_digest(cfg), name="default", n_tasks=len(alphas),
            n_done=len(alphas), partial=np.int8(0), failed="[]",
            wall_time=time.perf_counter() - t0))
        figdir = os.path.join(out_dir, "figures")
        print("drawing figures ...", flush=True)
        res = study.read_study(rpath)
        drawn = draw_all(res, figdir)
        rep = write_report(res, drawn, os.path.join(out_dir, "report.md"), figdir)

        def f(x):
            return f"{x:.2e}" if np.isfinite(x) else "nan"
        print(f"\nDefault scene: 2D bidisperse ellipses, N={N}, {size} rank(s), "
              f"{time.perf_counter() - t0:.1f} s")
        print(f"{'alpha':>6} {'dphi':>7} {'phi_J':>11} {'z':>6} {'z_iso':>5} {'N_c':>4} "
              f"{'N_iso':>5} {'N_z(H)':>6} {'N_iso-N_c':>9} {'omega_1':>8} {'omega_2':>8} "
              f"{'omega_3':>8} {'delta*':>8} {'gap':>8} {'residual':>9} {'M sym':>5}")
        for g, al, dp, pj, z, ziso, nc, niso, nz, w1, w2, w3, dst, gap, res_, sym in rows:
            print(f"{al:>6g} {dp:>7.0e} {pj:>11.8f} {z:>6.3f} {ziso:>5d} {nc:>4d} {niso:>5d} "
                  f"{nz:>6d} {niso - nc:>9d} {f(w1):>8} {f(w2):>8} {f(w3):>8} {f(dst):>8} "
                  f"{gap:>8.1e} {res_:>9.1e} {str(bool(sym)):>5}")
        print("N_z(H): zero eigenvalues of H (rattlers removed) below the largest spectral gap, "
              "without the 2 translations;\nN_iso - N_c: the paper's count (Sec. III B); "
              "omega_1..3 from D(omega) (nan: band not resolved at N = 64),\nin sqrt(eps/(m b_s^2)); "
              "delta*: mean omega/sqrt(2 N c4) over the quartic modes analysed, in b_s sqrt(m).")
        print(f"packings written to {path}")
        print(f"results (study format) written to {rpath}")
        n = sum(1 for d in drawn.values() if d["files"])
        print(f"{n} figures (PNG + PDF) written to {figdir}; report {rep}")
    return 0
