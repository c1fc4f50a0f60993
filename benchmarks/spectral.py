"""./run bench spectral: lowest modes, inertia counts and D(omega) of large packings (issue 4).

Large static packings are made cheaply by tiling a jammed seed (ellipslepc.packing.tile_packing):
2D N = 1024, alpha = 1.5, dphi = 1e-4 and 3D N = 128, alpha = 1.1, dphi = 1e-4, jammed once with
jam() and cached in benchmarks/out/spectral_seed_{2d,3d}.h5 (~10 min for the 2D seed).
Every measurement runs in its own process (mpirun -n R for R ranks) so that the peak RSS
(getrusage maxrss, per rank) belongs to that run alone.  Parts (--parts, default all):

  scaling  lowest 100 non-trivial modes of the mass-weighted M against N, 1 and 2 ranks
           (SLEPc Krylov-Schur, shift-and-invert, MUMPS Cholesky, translations deflated)
  scipy    the same 100 modes of 2D N ~ 1e5 with scipy eigsh(sigma, mode='normal') and a splu
           (MMD_AT_PLUS_A) OPinv, eigenvalues compared with SLEPc's
  tune     ncv / mpd / restart / tol variants at 2D N ~ 1e5: solves per converged pair
  dos      2D N ~ 1e5 D(omega) from MUMPS inertia counts in 30 log bins
  3d       3D lowest 100 modes at --n-3d (default 1e5; the largest that fits here is ~4.4e4 on
           2 ranks and ~6.6e4 on 1, see fit3d)
  blas     3D N = 16000 lowest modes with PETSc/MUMPS on Debian's netlib BLAS and on OpenBLAS
  fit3d    MUMPS's analysis alone (its INFOG memory estimates, in and out of core, and flops)
           for 3D tilings up to N = 128000: which N fits the memory budget, 1 and 2 ranks

Prints Markdown tables; writes benchmarks/out/spectral.json (all results), spectral.md and the
chart docs/figures/spectral.png (time and peak memory against N).  --quick: small sizes.
"""
import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "out")
ROOT = os.path.dirname(HERE)
FIG = os.path.join(ROOT, "docs", "figures", "spectral.png")
SEEDS = {2: (1024, 1.5, "spectral_seed_2d.h5"), 3: (128, 1.1, "spectral_seed_3d.h5")}
DPHI = 1e-4
NEV = 100


# ----------------------------------------------------------------------------------------------
# seeds and tiling
# ----------------------------------------------------------------------------------------------

def seed_packing(dim):
    from ellipslepc.io import read_packing, write_packings
    N, alpha, name = SEEDS[dim]
    path = os.path.join(OUT, name)
    if not os.path.exists(path):
        from ellipslepc.relax import jam
        print(f"[spectral] jamming the {dim}D seed N={N} alpha={alpha} (cached in {path})",
              file=sys.stderr, flush=True)
        pk = jam(N, dim, alpha, dphis=(DPHI,), seed=1).packings[DPHI]
        os.makedirs(OUT, exist_ok=True)
        write_packings(path, {"/seed": pk}, overwrite=True)
    return read_packing(path, "/seed")


def reps_for(N_target, dim):
    n0 = SEEDS[dim][0]
    k = max(1, int(round((N_target / n0) ** (1.0 / dim))))
    return (k,) * dim


def tiled(N_target, dim, reps=None):
    from ellipslepc.core.packing import tile_packing
    pk = seed_packing(dim)
    reps = tuple(reps) if reps else reps_for(N_target, dim)
    return tile_packing(pk, reps) if max(reps) > 1 else pk, reps


def blas_in_use():
    """Which libblas.so.3 this process mapped (PETSc/MUMPS's BLAS, not numpy's own OpenBLAS)."""
    try:
        with open("/proc/self/maps") as f:
            libs = {line.split()[-1] for line in f if "libblas.so" in line}
    except OSError:
        return "?"
    return ",".join(sorted("openblas" if "openblas" in p else "netlib" if "/blas/" in p else p
                           for p in libs)) or "?"


def maxrss_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 ** 2


# ----------------------------------------------------------------------------------------------
# workers (run in their own process, possibly under mpirun)
# ----------------------------------------------------------------------------------------------

def build_operator(N_target, dim, comm, reps=None):
    from ellipslepc.spectra import slepc as sps
    t0 = time.perf_counter()
    pk, reps = tiled(N_target, dim, reps)
    t_tile = time.perf_counter() - t0
    t0 = time.perf_counter()
    op = sps.operator_from_packing(pk, "M", comm=comm)
    t_asm = time.perf_counter() - t0
    info = dict(N=pk.N, dim=dim, reps=list(reps), n=op.n, n_full=op.n_full, blas=blas_in_use(),
                nnz=int(op.A.getInfo()["nz_used"]), t_tile=t_tile, t_assemble=t_asm)
    return pk, op, info


def _gather_rss(comm):
    return comm.tompi4py().allgather(maxrss_gb())


def worker_lowest(args):
    from ellipslepc.parallel import init
    PETSc = init(["spectral"] + args.petsc)
    from ellipslepc.linalg import slepc as ss
    comm = PETSc.COMM_WORLD
    pk, op, info = build_operator(args.N, args.dim, comm, args.reps)
    kw = {}
    if args.ncv:
        kw["ncv"] = args.ncv
    if args.mpd:
        kw["mpd"] = args.mpd
    if args.restart:
        kw["restart"] = args.restart
    t0 = time.perf_counter()
    res = ss.lowest_modes(op.A, args.nev, deflation=op.deflation, vectors=False, tol=args.tol, **kw)
    t = time.perf_counter() - t0
    st = res.stats
    out = dict(info, ranks=comm.getSize(), nev=args.nev, t_eps=t, tol=args.tol,
               **{k: st[k] for k in ("nconv", "its", "t_factor", "n_solves", "t_solve",
                                     "solves_per_pair", "t_per_solve", "max_residual", "ncv", "t_orthogonalize",
                                     "mpd", "target") if k in st},
               factor_entries=st.get("infog29_factor_entries"),
               mumps_mem_mb_total=st.get("infog22_mem_mb_total"),
               mumps_mem_mb_max=st.get("infog21_mem_mb_max"),
               n_negative=int(np.sum(res.eigenvalues < st["target"])),
               lam=res.eigenvalues.tolist())
    out["goal_time"] = st["t_factor"] + 2 * args.nev * st["t_per_solve"]
    out["ratio_to_goal"] = t / out["goal_time"]
    out["maxrss_gb"] = _gather_rss(comm)
    if comm.getRank() == 0:
        print("RESULT " + json.dumps(out), flush=True)


def worker_scipy(args):
    """scipy eigsh with a splu OPinv on the same reduced matrix (1 process)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla
    from ellipslepc.mechanics.assembly import assemble_packing
    from ellipslepc.linalg.slepc import TARGET_REL
    t0 = time.perf_counter()
    pk, reps = tiled(args.N, args.dim)
    A = assemble_packing(pk, which=("M",), mass_weighted=True)["M"].tocsr()
    keep = np.diff(A.indptr) > 0
    keep &= np.asarray(abs(A).max(axis=1).todense()).ravel() > 0
    A = A[keep][:, keep].tocsc()
    t_asm = time.perf_counter() - t0
    sigma = -TARGET_REL * np.abs(A.diagonal()).max()
    t0 = time.perf_counter()
    lu = sla.splu((A - sigma * sp.identity(A.shape[0], format="csc")).tocsc(),
                  permc_spec="MMD_AT_PLUS_A")
    t_fac = time.perf_counter() - t0
    nsolve = [0]

    def solve(x):
        nsolve[0] += 1
        return lu.solve(np.asarray(x, dtype=float))
    n = A.shape[0]
    OPinv = sla.LinearOperator((n, n), matvec=solve, dtype=float)
    k = args.nev + args.dim          # no deflation in ARPACK: the translations come too
    t0 = time.perf_counter()
    w = sla.eigsh(A, k=k, sigma=sigma, which="LM", mode="normal", OPinv=OPinv, tol=args.tol,
                  return_eigenvectors=False, ncv=min(n, 2 * k + 1))
    t_eig = time.perf_counter() - t0
    w = np.sort(w)
    tr = np.argsort(np.abs(w))[:args.dim]
    w = np.delete(w, tr)
    out = dict(N=pk.N, dim=args.dim, n=n, nev=args.nev, t_assemble=t_asm, t_factor=t_fac,
               t_eigsh=t_eig, t_total=t_fac + t_eig, n_solves=nsolve[0],
               lu_nnz=int(lu.L.nnz + lu.U.nnz), tol=args.tol, maxrss_gb=[maxrss_gb()],
               lam=w.tolist())
    print("RESULT " + json.dumps(out), flush=True)


def worker_dos(args):
    from ellipslepc.parallel import init
    PETSc = init(["spectral"] + args.petsc)
    from ellipslepc.linalg import slepc as ss
    comm = PETSc.COMM_WORLD
    pk, op, info = build_operator(args.N, args.dim, comm)
    t0 = time.perf_counter()
    lam_max = op.A.norm(PETSc.NormType.INFINITY)          # >= the largest eigenvalue
    res = ss.lowest_modes(op.A, 4, deflation=op.deflation, vectors=False)
    t_low = time.perf_counter() - t0
    lam1 = max(res.eigenvalues[res.eigenvalues > 0][0], 1e-12 * lam_max)
    edges_w = np.logspace(np.log10(0.5 * np.sqrt(lam1)), np.log10(np.sqrt(lam_max)), args.bins + 1)
    thr = np.concatenate([[ss.default_target(op.A)], edges_w ** 2])
    t0 = time.perf_counter()
    counts, cinfo = ss.inertia_counts(op.A, thr, return_info=True)
    t_cnt = time.perf_counter() - t0
    below = counts[0]                  # eigenvalues below the small negative target
    n_counted = counts[-1]
    dens = np.diff(counts[1:]) / np.diff(edges_w) / op.n
    out = dict(info, ranks=comm.getSize(), bins=args.bins, t_counts=t_cnt, t_lowest4=t_low,
               t_first=cinfo["t_first"], t_each=cinfo["t_each"], n_below_target=int(below),
               n_below_max=int(n_counted), omega_edges=edges_w.tolist(), counts=counts.tolist(),
               D=dens.tolist(), factor_entries=cinfo.get("infog29_factor_entries"),
               maxrss_gb=_gather_rss(comm))
    if comm.getRank() == 0:
        print("RESULT " + json.dumps(out), flush=True)


def worker_analysis(args):
    """MUMPS's analysis alone (no numerical factorisation): its own memory estimate of the
    Cholesky of the mass-weighted M, in core and out of core (slepcsolve.mumps_analysis)."""
    from ellipslepc.parallel import init
    PETSc = init(["spectral"] + args.petsc)
    from ellipslepc.linalg import slepc as ss
    from ellipslepc.memory import budget
    comm = PETSc.COMM_WORLD
    pk, op, info = build_operator(args.N, args.dim, comm, args.reps)
    t0 = time.perf_counter()
    a = ss.mumps_analysis(op.A)
    t = time.perf_counter() - t0
    ncv = max(2 * args.nev, args.nev + 32)
    out = dict(info, ranks=comm.getSize(), t_analysis=t, **a,
               basis_gb=(ncv + 1) * op.n * 8 / 2.0 ** 30, budget_gb=budget() / 2.0 ** 30,
               maxrss_gb=_gather_rss(comm))
    if comm.getRank() == 0:
        print("RESULT " + json.dumps(out), flush=True)


WORKERS = {"lowest": worker_lowest, "scipy": worker_scipy, "dos": worker_dos,
           "analysis": worker_analysis}


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------

TIMEOUT = [3600.0]          # s per worker (--timeout)
PETSC_EXTRA = []            # options after --petsc in driver mode go to every worker


NETLIB = "/usr/lib/x86_64-linux-gnu/blas:/usr/lib/x86_64-linux-gnu/lapack"   # Debian's reference


def run_worker(kind, ranks, N, dim, extra=(), petsc=(), timeout=None, env_extra=None):
    extra, petsc = list(extra), list(petsc) + PETSC_EXTRA
    if petsc:                    # everything after --petsc goes to PETSc (argparse REMAINDER)
        extra += petsc if "--petsc" in extra else ["--petsc", *petsc]
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", kind, "--N", str(N),
           "--dim", str(dim), *extra]
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", OMPI_MCA_mpi_yield_when_idle="1",
               NUMBA_NUM_THREADS=os.environ.get("NUMBA_NUM_THREADS", "1" if ranks > 1 else "2"),
               **(env_extra or {}))
    if kind != "scipy":
        cmd = [shutil.which("mpirun"), "-n", str(ranks)] + cmd
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True,
                       timeout=timeout or TIMEOUT[0])
    wall = time.perf_counter() - t0
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            r = json.loads(line[7:])
            r["wall"] = wall
            r["kind"] = kind
            r["options"] = " ".join(extra)
            r.setdefault("ranks", ranks)
            return r
    print(f"[spectral] {kind} N={N} ranks={ranks} failed (rc {p.returncode}):\n"
          + p.stdout[-2000:] + p.stderr[-3000:], file=sys.stderr, flush=True)
    return dict(kind=kind, N=N, dim=dim, ranks=ranks, failed=True, rc=p.returncode,
                error=(p.stderr or p.stdout)[-500:])


def load_results():
    path = os.path.join(OUT, "spectral.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    return {"runs": []}


def save_results(db):
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "spectral.json"), "w") as f:
        json.dump(db, f, indent=1)


def record(db, r, tag):
    r["tag"] = tag
    r["load"] = os.getloadavg()[0]
    r["date"] = time.strftime("%Y-%m-%d %H:%M")
    db["runs"] = [x for x in db["runs"] if not (x.get("tag") == tag and x.get("N") == r.get("N")
                                               and x.get("ranks") == r.get("ranks")
                                               and x.get("dim") == r.get("dim"))]
    db["runs"].append(r)
    save_results(db)
    print(f"[spectral] {tag}: " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                           for k, v in r.items()
                                           if k not in ("lam", "omega_edges", "counts", "D",
                                                        "error")), file=sys.stderr, flush=True)


def fmt_rss(r):
    return "/".join(f"{x:.2f}" for x in r.get("maxrss_gb", []))


def tables(db):
    runs = db["runs"]
    lines = []
    sc = sorted([r for r in runs if r.get("tag") == "scaling" and not r.get("failed")],
                key=lambda r: (r["dim"], r["N"], r["ranks"]))
    sc += sorted([r for r in runs if r.get("tag") == "3d" and not r.get("failed")],
                 key=lambda r: (r["N"], r["ranks"]))
    if sc:
        lines += ["Lowest 100 non-trivial modes of the mass-weighted M (SLEPc Krylov-Schur, "
                  "shift-and-invert, MUMPS Cholesky, translations deflated):", "",
                  "| dim | N | n (DOFs) | ranks | assembly s | EPS s | factor s | solves | "
                  "solves/pair | s/solve | goal s | EPS/goal | factor nnz | max res | "
                  "peak RSS GB/rank | load | BLAS | options |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in sc:
            lines.append(
                f"| {r['dim']} | {r['N']} | {r['n']} | {r['ranks']} | {r['t_assemble']:.2f} | "
                f"{r['t_eps']:.2f} | {r['t_factor']:.2f} | {r['n_solves']} | "
                f"{r['solves_per_pair']:.2f} | {r['t_per_solve']:.3g} | {r['goal_time']:.2f} | "
                f"{r['ratio_to_goal']:.2f} | {r['factor_entries']:.3g} | {r['max_residual']:.1e} | "
                f"{fmt_rss(r)} | {r['load']:.1f} | {r.get('blas', 'netlib')} | "
                f"{r.get('options') or ''} |")
        lines += ["", "goal = factor + 2 solves per eigenpair (at the measured s/solve); "
                  "factor nnz = MUMPS INFOG(29).", ""]
    cmp = [r for r in runs if r.get("tag") == "scipy" and not r.get("failed")]
    for c in cmp:
        s = [r for r in runs if r.get("tag") in ("scaling", "compare") and r.get("N") == c["N"]
             and r.get("dim") == c["dim"] and r.get("ranks") == 1 and not r.get("failed")]
        if not s:
            continue
        s = s[0]
        ls, lc = np.array(s["lam"]), np.array(c["lam"])
        m = min(len(ls), len(lc))
        diff = np.max(np.abs(ls[:m] - lc[:m])) / np.max(np.abs(ls[:m]))
        lines += [f"Same matrix, 2D N = {c['N']} (n = {c['n']}), lowest {c['nev']} modes:", "",
                  "| solver | factor s | eigen s | total s | solves | peak RSS GB | load |",
                  "|---|---|---|---|---|---|---|",
                  f"| SLEPc + MUMPS (1 rank, tol {s['tol']:g}) | {s['t_factor']:.2f} | "
                  f"{s['t_eps'] - s['t_factor']:.2f} | {s['t_eps']:.2f} | {s['n_solves']} | "
                  f"{fmt_rss(s)} | {s['load']:.1f} |",
                  f"| scipy eigsh + splu(MMD_AT_PLUS_A) (tol {c['tol']:g}) | {c['t_factor']:.2f} | "
                  f"{c['t_eigsh']:.2f} | {c['t_total']:.2f} | {c['n_solves']} | {fmt_rss(c)} | "
                  f"{c['load']:.1f} |",
                  "", f"max |lambda_SLEPc - lambda_scipy| / max lambda = {diff:.1e} "
                  f"(over {m} eigenvalues); splu factor nnz {c['lu_nnz']:.3g} vs MUMPS "
                  f"{s['factor_entries']:.3g}.", ""]
    tune_all = [r for r in runs if r.get("tag", "").startswith("tune") and not r.get("failed")]
    for tN in sorted({r["N"] for r in tune_all}):
        tune = sorted([r for r in tune_all if r["N"] == tN], key=lambda r: r["tag"])
        lines += [f"Tuning at 2D N = {tN} (1 rank, 100 modes):", "",
                  "| variant | ncv | mpd | tol | restarts | solves | solves/pair | EPS s | "
                  "factor s | solve s | orth s | EPS/goal | max res | load |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in tune:
            lines.append(f"| {r['tag'][5:]} | {r['ncv']} | {r['mpd']} | {r['tol']:g} | {r['its']} | "
                         f"{r['n_solves']} | {r['solves_per_pair']:.2f} | {r['t_eps']:.2f} | "
                         f"{r['t_factor']:.2f} | {r['t_solve']:.2f} | "
                         f"{r.get('t_orthogonalize', float('nan')):.2f} | "
                         f"{r['ratio_to_goal']:.2f} | {r['max_residual']:.1e} | {r['load']:.1f} |")
        lines.append("")
    blas = sorted([r for r in runs if r.get("tag", "").startswith("blas ") and not r.get("failed")],
                  key=lambda r: r["tag"])
    if blas:
        lines += [f"The BLAS under PETSc/MUMPS, 3D N = {blas[0]['N']} (n = {blas[0]['n']}), 1 rank, "
                  "lowest 100 modes:", "",
                  "| libblas.so.3 | EPS s | factor s | solves | s/solve | orth s | EPS/goal | "
                  "max res | peak RSS GB | load |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in blas:
            lines.append(f"| {r['blas']} | {r['t_eps']:.1f} | {r['t_factor']:.1f} | {r['n_solves']} | "
                         f"{r['t_per_solve']:.3f} | {r['t_orthogonalize']:.1f} | "
                         f"{r['ratio_to_goal']:.2f} | {r['max_residual']:.1e} | {fmt_rss(r)} | "
                         f"{r['load']:.1f} |")
        lines.append("")
    fit = sorted([r for r in runs if r.get("tag") == "fit" and not r.get("failed")],
                 key=lambda r: (r["N"], r["ranks"]))
    if fit:
        avail = max(r["budget_gb"] for r in fit)     # the idle machine's (rows ran in turn)
        lines += ["Will the 3D lowest-100-modes run fit?  MUMPS's own analysis of the Cholesky of "
                  "the mass-weighted M (no numerical factorisation; PORD ordering, INFOG(7) = 4), "
                  f"budget {avail:.1f} GB (memory.budget on this machine, idle):", "",
                  "| N | n | ranks | factor entries | flops | MUMPS in-core GB | MUMPS out-of-core GB "
                  "| process GB | Krylov basis GB | in-core total GB | fits in core | fits out of core |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in fit:
            proc = sum(r["maxrss_gb"])
            tot = r["mb_total"] / 1024.0 + proc + r["basis_gb"]
            tot_ooc = r["ooc_mb_total"] / 1024.0 + proc + r["basis_gb"]
            lines.append(f"| {r['N']} | {r['n']} | {r['ranks']} | {r['factor_entries']:.3g} | "
                         f"{r['flops']:.2g} | {r['mb_total'] / 1024.0:.1f} | "
                         f"{r['ooc_mb_total'] / 1024.0:.1f} | {proc:.1f} | {r['basis_gb']:.2f} | "
                         f"{tot:.1f} | {'yes' if tot <= avail else 'no'} | "
                         f"{'yes' if tot_ooc <= avail else 'no'} ({tot_ooc:.1f}) |")
        lines += ["", "MUMPS GB = INFOG(17) (in core) and INFOG(27) (ICNTL(22) = 1, out of core), "
                  "all ranks; process GB = peak RSS of the ranks after assembly and analysis; basis "
                  "= (ncv + 1) n doubles, ncv = 200.", ""]
    for r in [r for r in runs if r.get("tag") == "dos" and not r.get("failed")]:
        lines += [f"D(omega) of 2D N = {r['N']} (n = {r['n']}, {r['ranks']} rank(s)) from "
                  f"{r['bins'] + 2} MUMPS inertia counts ({r['bins']} log bins): "
                  f"{r['t_counts']:.1f} s (first factorisation {r['t_first']:.2f} s, then "
                  f"{r['t_each']:.2f} s per threshold), peak RSS {fmt_rss(r)} GB, load "
                  f"{r['load']:.1f}; {r['n_below_target']} eigenvalue(s) below the small negative "
                  f"shift, {r['n_below_max']} of {r['n']} counted below omega_max^2.", ""]
    return lines


def plot(db):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = [r for r in db["runs"] if r.get("tag") in ("scaling", "3d") and not r.get("failed")
            and r.get("blas", "netlib") == "openblas"]
    if not runs:
        return
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    for dim, col in ((2, "C0"), (3, "C3")):
        for ranks, mk in ((1, "o-"), (2, "s--")):
            rr = sorted([r for r in runs if r["ranks"] == ranks and r["dim"] == dim],
                        key=lambda r: r["N"])
            if not rr:
                continue
            N = [r["N"] for r in rr]
            lab = f"{dim}D, {ranks} rank(s)"
            ax[0].loglog(N, [r["t_eps"] for r in rr], mk, color=col, label=f"EPS total, {lab}")
            ax[0].loglog(N, [r["t_factor"] for r in rr], mk, color=col, alpha=0.35,
                         label=f"factorisation, {lab}")
            ax[1].loglog(N, [sum(r["maxrss_gb"]) for r in rr], mk, color=col, label=lab)
    ax[0].set_xlabel("N (tiled jammed packings)")
    ax[0].set_ylabel("time (s), lowest 100 modes")
    ax[0].legend(fontsize=7)
    ax[1].set_xlabel("N")
    ax[1].set_ylabel("peak RSS, all ranks (GB)")
    ax[1].axhline(24, color="k", lw=0.8, ls=":")
    ax[1].text(1.1e3, 25, "24 GiB machine", fontsize=7)
    ax[1].legend(fontsize=7)
    fig.suptitle("SLEPc + MUMPS shift-and-invert, mass-weighted M (OpenBLAS)")
    fig.tight_layout()
    os.makedirs(os.path.dirname(FIG), exist_ok=True)
    fig.savefig(FIG, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="./run bench spectral")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--sizes", type=float, nargs="+", help="2D N targets for the scaling part")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--parts", nargs="+", default=["scaling", "scipy", "tune", "dos", "3d"])
    ap.add_argument("--n-compare", type=float, default=1e5, help="N of the scipy/tune/dos parts")
    ap.add_argument("--n-3d", type=float, default=1e5)
    ap.add_argument("--report", action="store_true", help="only print the tables and plot")
    ap.add_argument("--variants", nargs="+", help="tune: only these variants (letters a, b, ..)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="s per measurement (worker)")
    # worker options
    ap.add_argument("--worker", choices=sorted(WORKERS))
    ap.add_argument("--N", type=float)
    ap.add_argument("--reps", type=int, nargs="+", help="tiling of the seed (default: cubic, from N)")
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--nev", type=int, default=NEV)
    ap.add_argument("--tol", type=float, default=1e-10)
    ap.add_argument("--ncv", type=int, default=0)
    ap.add_argument("--mpd", type=int, default=0)
    ap.add_argument("--restart", type=float, default=0.0)
    ap.add_argument("--bins", type=int, default=30)
    ap.add_argument("--petsc", nargs=argparse.REMAINDER, default=[],
                    help="everything after goes to PETSc/SLEPc")
    args = ap.parse_args(argv)
    if args.worker:
        WORKERS[args.worker](args)
        return 0
    TIMEOUT[0] = args.timeout
    PETSC_EXTRA[:] = args.petsc
    db = load_results()
    if not args.report:
        seed_packing(2)
        sizes = args.sizes or ([1e3, 1e4] if args.quick else [1e3, 1e4, 1e5, 1e6])
        ncmp = 1e4 if args.quick else args.n_compare
        for part in args.parts:
            if part == "scaling":
                for N in sizes:
                    for ranks in args.ranks:
                        record(db, run_worker("lowest", ranks, int(N), 2), "scaling")
            elif part == "scipy":
                record(db, run_worker("scipy", 1, int(ncmp), 2), "scipy")
                if not any(r.get("tag") == "scaling" and r.get("N") == tiled_N(ncmp, 2)
                           and r.get("ranks") == 1 for r in db["runs"]):
                    record(db, run_worker("lowest", 1, int(ncmp), 2), "compare")
            elif part == "tune":
                for name, extra in TUNE.items():
                    if args.variants and name.split()[0] not in args.variants:
                        continue
                    record(db, run_worker("lowest", 1, int(ncmp), 2, extra=extra), "tune " + name)
            elif part == "dos":
                for ranks in args.ranks:
                    record(db, run_worker("dos", ranks, int(ncmp), 2), "dos")
            elif part == "blas":
                # the same 3D matrix with PETSc/MUMPS on Debian's netlib BLAS and on OpenBLAS
                seed_packing(3)
                for name, env in (("netlib", {"LD_LIBRARY_PATH": NETLIB}), ("openblas", {})):
                    record(db, run_worker("lowest", 1, int(1e4 if args.quick else 16000), 3,
                                          env_extra=env), "blas " + name)
            elif part == "fit3d":
                seed_packing(3)
                for reps in FIT_REPS:
                    for ranks in args.ranks:
                        record(db, run_worker("analysis", ranks, 0, 3,
                                              extra=["--reps", *map(str, reps)]), "fit")
            elif part == "3d":
                seed_packing(3)
                for ranks in args.ranks:
                    record(db, run_worker("lowest", ranks, int(1e4 if args.quick else args.n_3d),
                                          3), "3d")
    lines = [f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
             f"load {os.getloadavg()[0]:.1f}", ""] + tables(db)
    text = "\n".join(lines)
    print(text)
    with open(os.path.join(OUT, "spectral.md"), "w") as f:
        f.write(text + "\n")
    plot(db)
    return 0


def tiled_N(N_target, dim):
    return SEEDS[dim][0] * reps_for(N_target, dim)[0] ** dim


# 3D tilings of the 128-particle seed for the MUMPS-analysis memory table (--parts fit3d)
FIT_REPS = [(5, 5, 5), (6, 6, 6), (7, 7, 7), (8, 8, 8), (9, 9, 9), (10, 10, 8), (10, 10, 10)]

TUNE = {
    "a default": [],
    "b ncv150": ["--ncv", "150"],
    "c ncv120": ["--ncv", "120"],
    "d ncv200 mpd100": ["--ncv", "200", "--mpd", "100"],
    "e ncv200 restart0.7": ["--ncv", "200", "--restart", "0.7"],
    "f tol1e-8": ["--tol", "1e-8"],
    "g cgs1 (refine never)": ["--petsc", "-bv_orthog_refine", "never"],
    "h lanczos partial": ["--petsc", "-eps_type", "lanczos", "-eps_lanczos_reorthog", "partial"],
    "i lanczos selective": ["--petsc", "-eps_type", "lanczos", "-eps_lanczos_reorthog",
                            "selective"],
    "j lanczos periodic": ["--petsc", "-eps_type", "lanczos", "-eps_lanczos_reorthog", "periodic"],
    "k ncv300": ["--ncv", "300"],
    "l ncv300 cgs1": ["--ncv", "300", "--petsc", "-bv_orthog_refine", "never"],
}


if __name__ == "__main__":
    sys.exit(main())
