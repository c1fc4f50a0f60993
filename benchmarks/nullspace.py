"""./run bench nullspace: the count of the zero modes of H at scale (issue 18).

Counts n_quartic (the zero modes of H from the rattler-free contacts on the non-rattler DOFs,
minus the d translations and the trivial rotations) and n_zero_h on periodic copies of a jammed
cell, whose exact count is known (the tiled packing's own N_iso - N_c, core.packing.tile_packing),
and on given packing files, by several methods:

  gram-slepc    the kept method (spectra.nullspace, the SLEPc path of `modes`): G = B B^T of the
                contact Jacobian, its lowest eigenvalues by Krylov-Schur + MUMPS
                shift-and-invert, n_zero = n' - N_c + n_ss from the gap test (GAP_MIN)
  gram-scipy    the same G, scipy eigsh shift-and-invert (SuperLU), 1 process only
  gram-inertia  the same G, MUMPS LDL^T inertia of G - t I at t = 1e-12 and 1e-6 ||G||_inf
                (n_ss when both counts agree): no eigenvalues, so no measured gap
  h-inertia     the former rule: MUMPS inertia of H itself at 1e-12 and 1e-8 max diag H (the
                unreliable one: its null space is n/10 .. n/3 of its dimension)

Cells (jammed once, cached in benchmarks/out/): 2D N = 240, alpha = 1.2, dphi = 1e-5, seed 1
(the issue's kind of cell) and 3D N = 128, alpha = 1.2, dphi = 1e-5, seed 1.  Every
measurement runs in its own process (mpirun -n R), so its peak RSS (getrusage, per rank) is its
own.  Appends one JSON record per run to benchmarks/out/nullspace.jsonl and prints a Markdown
table (--report: only the table of what is there).

  ./run py benchmarks/nullspace.py --quick                       # smoke: 2x2, 4x4, 2x2x2
  ./run py benchmarks/nullspace.py --parts 2d --reps 2 4 6 10 20 --ranks 1 2
  ./run py benchmarks/nullspace.py --parts 2d --reps 65 --ranks 2 --methods gram-slepc
  ./run py benchmarks/nullspace.py --parts 3d --reps 2 3 4 5 6 --ranks 1 2
  ./run py benchmarks/nullspace.py --parts file --packing big.h5 [--group /g] --ranks 1 2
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
ROOT = os.path.dirname(HERE)
OUT = os.path.join(HERE, "out")
DB = os.path.join(OUT, "nullspace.jsonl")
CELLS = {2: (240, 1.2, "nullspace_cell_2d.h5"), 3: (128, 1.2, "nullspace_cell_3d.h5")}
DPHI = 1e-5
METHODS = ("gram-slepc", "gram-scipy", "gram-inertia", "h-inertia")


def maxrss_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 ** 2


def cell(dim):
    from ellipslepc.io import read_packing, write_packings
    N, alpha, name = CELLS[dim]
    path = os.path.join(OUT, name)
    if not os.path.exists(path):
        from ellipslepc.relax import jam
        print(f"[nullspace] jamming the {dim}D cell N={N} alpha={alpha} dphi={DPHI} "
              f"(cached in {path})", file=sys.stderr, flush=True)
        pk = jam(N, dim, alpha, dphis=(DPHI,), seed=1).packings[DPHI]
        os.makedirs(OUT, exist_ok=True)
        write_packings(path, {"/cell": pk}, overwrite=True)
    return read_packing(path, "/cell")


# ----------------------------------------------------------------------------------------------
# worker (its own process, under mpirun)
# ----------------------------------------------------------------------------------------------

def _inertia_count(A, ts, ss):
    c = ss.inertia_counts(A, ts)
    return int(c[0]), bool(c[0] == c[1])


def worker(args):
    from ellipslepc.parallel import init
    PETSc = init(["nullspace"] + args.petsc)
    import warnings
    from ellipslepc import spectra
    from ellipslepc.core.contacts import trivial_dofs
    from ellipslepc.core.packing import tile_packing
    from ellipslepc.io import read_packing
    from ellipslepc.linalg import slepc as ss
    from ellipslepc.mechanics.assembly import contact_order
    from ellipslepc.mechanics.potential import system_from_packing
    from ellipslepc.spectra import nullspace as ns
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    t0 = time.perf_counter()
    if args.packing:
        pk = read_packing(args.packing, args.group)
        reps, source = [], f"{os.path.basename(args.packing)}:{args.group or ''}"
    else:
        pk = cell(args.dim)
        reps = list(args.reps) * (args.dim if len(args.reps) == 1 else 1)
        pk = tile_packing(pk, tuple(reps)) if max(reps) > 1 else pk
        source = "cell"
    t_tile = time.perf_counter() - t0
    t0 = time.perf_counter()
    system = system_from_packing(pk)
    pairs, _, lam = system.contacts()
    cnt = spectra.counting(pk, contacts=(pairs, lam))
    t_contacts = time.perf_counter() - t0
    # exact for tilings (one state of self-stress, the cell's, at q = 0); the paper's rule else
    expect = cnt["n_iso"] - cnt["n_contacts"] - cnt["n_trivial_rotations"]
    out = dict(dim=pk.dim, N=pk.N, reps=reps, source=source, ranks=comm.getSize(),
               method=args.method, n_contacts=cnt["n_contacts"], n_rattlers=cnt["n_rattlers"],
               n_iso=cnt["n_iso"], expected=int(expect), t_tile=t_tile, t_contacts=t_contacts,
               host=platform.node())
    alive = cnt["alive"]
    df = pk.d_f
    t0 = time.perf_counter()
    try:
        if args.method in ("gram-slepc", "gram-scipy"):
            z = ns.h_zero_modes(pk, system, cnt, method=args.method.split("-")[1], comm=comm)
            q = z["quartic"]
            out.update(n_quartic=z["n_quartic"], n_zero_h=z["n_zero_h"], h_gap=z["h_gap"],
                       n_self_stress=z["n_self_stress"], lowest=[float(x) for x in q.lowest],
                       gram_scale=q.scale, used=q.method,
                       **{k: v for k, v in q.timings.items()})
        elif args.method == "gram-inertia":
            keep = ~trivial_dofs(pairs[alive], pk.N, pk.dim, pk.semi_axes) \
                & np.repeat(~cnt["rattler"], df)
            cp, perm = contact_order(pairs[alive])
            t1 = time.perf_counter()
            G, scale = ns.gram_petsc(pk, system, cp, lam[alive][perm], keep, comm)
            out["t_gram"] = time.perf_counter() - t1
            nss, agree = _inertia_count(G, np.array([1e-12, 1e-6]) * scale, ss)
            G.destroy()
            out.update(n_self_stress=nss, counts_agree=agree,
                       n_quartic=int(keep.sum()) - len(cp) + nss - pk.dim,
                       h_gap=1e6 if agree else float("nan"))
        elif args.method == "h-inertia":
            from ellipslepc.spectra.slepc import operator_from_packing
            op = operator_from_packing(pk, "H", comm=comm, contacts=(pairs[alive], lam[alive]),
                                       system=system)
            scale = ss.diag_scale(op.A)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                nz, agree = _inertia_count(op.A, np.array([1e-12, 1e-8]) * scale, ss)
            n_drop = int((~op.keep).sum()) - int(cnt["rattler"].sum()) * df
            op.A.destroy()
            out.update(n_quartic=nz + n_drop - pk.dim - cnt["n_trivial_rotations"],
                       counts_agree=agree, h_gap=1e4 if agree else float("nan"))
        else:
            raise SystemExit(f"unknown method {args.method}")
        out["ok"] = bool(out["n_quartic"] == expect)
    except Exception as e:               # a refusal (SolveError) or a failure: recorded
        out.update(error=f"{type(e).__name__}: {e}", ok=False)
    out["t_count"] = time.perf_counter() - t0
    out["maxrss_gb"] = mpi.allgather(maxrss_gb())
    if comm.getRank() == 0:
        print("RESULT " + json.dumps(out), flush=True)


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------

def run(method, ranks, dim=2, reps=(1,), packing=None, group=None, petsc=(), timeout=3600):
    if method == "gram-scipy" and ranks != 1:
        return None
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--method", method,
           "--dim", str(dim), "--reps", *map(str, reps)]
    if packing:
        cmd += ["--packing", packing] + (["--group", group] if group else [])
    if petsc:
        cmd += ["--petsc", *petsc]
    cmd = [shutil.which("mpirun"), "-n", str(ranks)] + cmd
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", OMPI_MCA_mpi_yield_when_idle="1",
               NUMBA_NUM_THREADS=os.environ.get("NUMBA_NUM_THREADS", "1" if ranks > 1 else "2"))
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        rec = dict(method=method, ranks=ranks, dim=dim, reps=list(reps), error="timeout", ok=False)
    else:
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
        if p.returncode == 0 and lines:
            rec = json.loads(lines[-1][7:])
        else:
            rec = dict(method=method, ranks=ranks, dim=dim, reps=list(reps), ok=False,
                       error=f"exit {p.returncode}: {(p.stderr or p.stdout).strip()[-400:]}")
    rec["wall"] = time.perf_counter() - t0
    rec["date"] = time.strftime("%Y-%m-%d %H:%M:%S")
    os.makedirs(OUT, exist_ok=True)
    with open(DB, "a") as f:
        f.write(json.dumps(rec) + "\n")
    print(row(rec), flush=True)
    return rec


HEADER = ("| dim | N | tiling | ranks | method | N_c | expected | n_quartic | ok | n_ss | h_gap | "
          "lowest/||G|| | t_gram s | t_factor s | t_count s | peak RSS/rank GB | note |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def row(r):
    def f(x, fmt="{:.3g}"):
        return "-" if x is None else fmt.format(x)
    low = r.get("lowest") or []
    sc = r.get("gram_scale") or 0
    lows = ", ".join(f"{x / sc:.2g}" for x in low[:2]) if sc else "-"
    rss = "/".join(f"{x:.2f}" for x in r.get("maxrss_gb", [])) or "-"
    tiling = "x".join(map(str, r.get("reps") or [])) or r.get("source", "-")
    return (f"| {r.get('dim', '-')} | {r.get('N', '-')} | {tiling} | {r.get('ranks', '-')} | "
            f"{r.get('method')} | "
            f"{r.get('n_contacts', '-')} | {r.get('expected', '-')} | {r.get('n_quartic', '-')} | "
            f"{'yes' if r.get('ok') else 'NO'} | {r.get('n_self_stress', '-')} | "
            f"{f(r.get('h_gap'), '{:.2g}')} | {lows} | {f(r.get('t_gram'))} | "
            f"{f(r.get('t_factor'))} | {f(r.get('t_count'))} | {rss} | "
            f"{(r.get('error') or '')[:120]} |")


def report():
    if not os.path.exists(DB):
        print("no results yet:", DB)
        return
    print(HEADER)
    with open(DB) as f:
        for line in f:
            print(row(json.loads(line)))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="./run bench nullspace")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2x2, 4x4 and 2x2x2")
    ap.add_argument("--parts", nargs="+", default=["2d", "3d"], choices=["2d", "3d", "file"])
    ap.add_argument("--reps", type=int, nargs="+", help="tilings k (k x k, k x k x k)")
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--packing", help="part file: a packing file (e.g. the relaxed large packings)")
    ap.add_argument("--group", help="part file: the group (default: the file's only one)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each case (run to run)")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--report", action="store_true")
    ap.add_argument("--worker", action="store_true")
    ap.add_argument("--method", choices=METHODS)
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--petsc", nargs=argparse.REMAINDER, default=[],
                    help="everything after goes to PETSc/SLEPc (e.g. -gram_st_mat_mumps_icntl_22 1)")
    args = ap.parse_args(argv)
    if args.worker:
        if not args.reps:
            args.reps = [1]
        worker(args)
        return 0
    if args.report:
        report()
        return 0
    print(HEADER, flush=True)
    for part in args.parts:
        if part == "file":
            if not args.packing:
                ap.error("part file needs --packing")
            cases = [dict(packing=os.path.abspath(args.packing), group=args.group)]
        else:
            dim = 2 if part == "2d" else 3
            cell(dim)                        # jam it once, before the timed runs
            ks = args.reps or ([2, 4] if dim == 2 else [2]) if args.quick else \
                args.reps or ([2, 4, 6, 10, 20] if dim == 2 else [2, 3, 4])
            cases = [dict(dim=dim, reps=(k,)) for k in ks]
        for case in cases:
            for method in args.methods:
                for ranks in args.ranks:
                    for _ in range(args.repeat):
                        run(method, ranks, petsc=args.petsc, timeout=args.timeout, **case)
    return 0


if __name__ == "__main__":
    sys.exit(main())
