"""The default scene of `python -m ellipslepc` (``./run``): a small end-to-end study; and
:func:`write_figures_report`, the one writer of a study's figures and report (the scene, `study`
and `figures` use it).

The scene owns ``out/default/`` and refreshes it on every run (its files are replaced without
``--force``; nothing outside that directory is written).
"""
from __future__ import annotations

import os
import re
import time

import numpy as np

from .. import spectra
from ..io import atomic
from ..io.packings import write_packings
from ..mechanics.assembly import assemble_petsc
from ..mechanics.potential import system_from_packing
from ..parallel import init
from ..relax.protocol import jam
from . import config, runner
from . import figures as figmod
from . import fits as fitsmod
from .figures import CAPTIONS, FIGURES, Skip
from .report import write_report


def figure_files(figdir, only=None):
    """The files :func:`write_figures_report` may write into ``figdir`` (PNG and PDF of every
    figure, or of those in ``only``): the outputs a command checks before any work."""
    return [os.path.join(figdir, f"{name}.{ext}") for name in FIGURES
            if not only or name in only for ext in ("png", "pdf")]


def write_figures_report(res, figdir, report, only=None, progress=None):
    """Draw the figures of ``res`` into ``figdir`` and write the Markdown report ``report``,
    together or not at all: everything is written to temporaries first (a staging directory
    ``figdir/.tmp-<pid>`` and ``report.tmp-<pid>``) and renamed into place only when all of it
    is written (:func:`ellipslepc.io.atomic.staged`).  A write failure (full disk, read-only
    directory) raises the OSError naming the final path and leaves nothing behind; a figure
    without data is skipped, and one that fails otherwise is listed as failed in the report.
    Returns ``(drawn, report)``; ``drawn`` as :func:`studies.figures.draw_all`."""
    res = fitsmod.without_saddles(res)     # figures and report of stable packings only
    drawn = {}
    stage, current = None, figdir
    try:
        with atomic.staged() as st:
            stage = st.directory(figdir)
            for name in FIGURES:
                if only and name not in only:
                    continue
                current = os.path.join(figdir, f"{name}.png")
                try:
                    files, note = getattr(figmod, name)(res, stage)
                    files = [st.target(f) for f in files]
                    drawn[name] = dict(files=files, caption=CAPTIONS[name], note=note)
                    msg = f"figures: {name} -> {files[0]}"
                except Skip as e:
                    drawn[name] = dict(files=[], caption=CAPTIONS[name], note=f"skipped: {e}")
                    msg = f"figures: {name} skipped ({e})"
                except (OSError, MemoryError):
                    raise                    # a write failure ends the whole write
                except Exception as e:  # noqa: BLE001 - a broken figure must not lose the others
                    drawn[name] = dict(files=[], caption=CAPTIONS[name],
                                       note=f"failed: {type(e).__name__}: {e}")
                    msg = f"figures: {name} FAILED ({type(e).__name__}: {' '.join(str(e).split())})"
                if progress:
                    progress(msg)
            current = report
            write_report(res, drawn, st.file(report), figdir)
            current = figdir
    except OSError as e:
        name = getattr(e, "filename", None)
        if name is None:
            name = current
        else:                      # the final path, not the temporary that failed
            for _ in range(2):
                name = re.sub(r"[.]tmp-[0-9]+([.][A-Za-z0-9]+)?$", "", str(name))
            if stage is not None and os.path.dirname(os.path.abspath(name)) == \
                    os.path.abspath(stage):
                name = os.path.join(figdir, os.path.basename(name))
        raise OSError(e.errno, e.strerror or str(e), name) from None
    return drawn, report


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
    rank 0 counts the zero modes of H against N_iso - N_c (docs/geometry.md, "Counting"), prints the table,
    writes the packings (out/default/packings.h5), the results in the study format
    (out/default/results.h5), the figures (out/default/figures/) and a report.
    """
    PETSc = init(["ellipslepc"] + list(petsc_args))

    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    rank, size = comm.getRank(), comm.getSize()
    out_dir = out_dir or os.path.join(os.getcwd(), "out", "default")
    text = DEFAULT_SCENE_TOML.format(N=N, alphas=", ".join(repr(float(a)) for a in alphas),
                                     dphis=", ".join(repr(float(d)) for d in dphis),
                                     qdphis=", ".join(["0.0"] + [repr(float(d)) for d in dphis]))
    cfg = config.parse_config(text, where="default scene")
    v = cfg.series[0].variants[0]          # the default variant: PW, auto, V_tol = 1e-16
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
        res = jam(N, 2, alpha, dphis=dphis, seed=1, model=v.contact, vtol=v.vtol,
                  minimizer=v.minimizer, ktol=v.ktol, progress=progress, stop=v.stop)
        for dphi, pk in res.packings.items():
            tag = "onset" if dphi == 0 else f"dphi{dphi:g}"
            mine[f"/alpha{alpha:g}/{tag}"] = pk
            t1 = time.perf_counter()
            info = runner.variant_info(v, "main", f"main/d2_N{N}_a{alpha:g}_v0_s1")
            ds, at = runner.analyse_packing(pk, cfg, info, do_quartic=True)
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
        system = system_from_packing(pk)
        M = assemble_petsc(system, which=("M",), mass=pk.mass, inertia=pk.inertia,
                           mass_weighted=True)["M"]
        sym = M.isSymmetric(1e-12)
        nz, gap, _ = spectra.quartic_count(pk) if rank == 0 else (0, 0.0, 0.0)
        ea = pk.extra_attrs
        at = byg[(round(pk.alpha, 12), pk.dphi)]
        rows.append((g, pk.alpha, pk.dphi, pk.phi_J, ea["z"], 6, ea["n_contacts"], ea["n_iso"],
                     nz, at["omega_1"], at["omega_2"], at["omega_3"], at["delta_star_low"],
                     gap, ea["residual"], sym))
    if rank == 0:
        os.makedirs(out_dir, exist_ok=True)
        path = os.path.join(out_dir, "packings.h5")
        write_packings(path, packs, overwrite=True)
        rpath = os.path.join(out_dir, "results.h5")
        runner.write_study_groups(rpath, allrecs, dict(
            format=runner.FORMAT, format_version=runner.FORMAT_VERSION, config=text,
            config_digest=config.config_digest(cfg), name="default", n_tasks=len(alphas),
            n_done=len(alphas), partial=np.int8(0), failed="[]",
            wall_time=time.perf_counter() - t0))
        figdir = os.path.join(out_dir, "figures")
        print("drawing figures ...", flush=True)
        res = runner.read_study(rpath)
        drawn, rep = write_figures_report(res, figdir, os.path.join(out_dir, "report.md"))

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
        print("N_z(H): zero eigenvalues of H (rattlers removed; counted through G = B B^T), "
              "without the 2 translations (spectra.quartic_count, as the modes files);\nN_iso - N_c: the paper's count (Sec. III B); "
              "omega_1..3 from D(omega) (nan: band not resolved at N = 64),\nin sqrt(eps/(m b_s^2)); "
              "delta*: mean omega/sqrt(2 N c4) over the quartic modes analysed, in b_s sqrt(m).")
        print(f"packings written to {path}")
        print(f"results (study format) written to {rpath}")
        n = sum(1 for d in drawn.values() if d["files"])
        print(f"{n} figures (PNG + PDF) written to {figdir}; report {rep}")
    return 0
