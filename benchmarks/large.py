"""./run bench large: the large-N packing runs of issue 3 (docs/packing.md, "Large N").

Parts (each runs the CLI in a child process under /usr/bin/time -v, so peak RSS and CPU time are
the command's own; NUMBA_NUM_THREADS, OPENBLAS_NUM_THREADS, OMP_NUM_THREADS = 1 unless set):

  relax  --n N [--ranks R] [--minimizer M] [--start random|tiled|tile256] [--noise X]
         [--ftol F]              random 2D start at phi = 0.92 (alpha = 1.5, seed 1), or
                                 (--start tiled) the jammed 2D N = 1024 seed of the spectral
                                 bench tiled k x k (k = round(sqrt(N / 1024))) with every
                                 position moved by X B_min and every angle by X rad (Gaussian,
                                 seed 1), or (--start tile256, the scale issue's 1-vs-2-rank
                                 scene) jam(256, 2, 1.5, dphis=(1e-3,), seed=1), kept in
                                 benchmarks/data/tile256-base.h5 (as made on 2026-12-16;
                                 --base c10a0eb: as c10a0eb made it), tiled k x k
                                 (k = round(sqrt(N / 256))) and perturbed likewise (--noise
                                 0.02 in the issue), then `ellipslepc relax` to the default
                                 target or to --ftol
  pack   --n N --dphi D          `ellipslepc pack --n N --alpha 1.5 --dphi D --seed 1`
  onset  --n N [--seed S] [--protocol paper|pressure]
                                 the onset cost ratio of the scale issue: `ellipslepc pack --n N
                                 --alpha 1.5 --dphi 1e-4 --seed S` (the paper's protocol, or
                                 --protocol pressure, to onset plus dphi), then its dphi packing with every centre moved by
                                 --noise (default 0.1) B_min and every axis turned by --noise rad
                                 (Gaussian, seed 1) and `ellipslepc relax` of that: both whole
                                 processes, one after the other, and their wall-time ratio
  fire   --n N [--ranks R] [--steps S]
                                 FIRE alone for S steps (default 1000) from the tile256 start of
                                 `relax` (--noise 0.02 there), on R ranks: the wall time per
                                 step of the shared pair forces (timed inside the ranks, the
                                 start-up excluded), and whether the configuration after S steps
                                 is bitwise the one-rank one (a digest)
  protocol --dim D --n N [--alpha A] [--seed S] [--protocol paper|pressure|regrow]
                                 jam(N, D, A, dphis=the paper's ladder, seed=S, protocol=P) in
                                 one process
                                 (the 3D ladder 1e-7 .. 1e-4 of studies/paper-3d.toml, the 2D one
                                 1e-8 .. 1e-2 of paper-2d.toml; A defaults to 1.05), with FIRE and
                                 Newton counted and timed, and relax.protocol.settle (window
                                 steps and ladder packings minimised on: the calls that ran a
                                 chunk, their FIRE steps, also in the FIRE totals, and seconds): where
                                 the time goes, and
                                 its cost per particle (issue 15 item 4: 3D against 2D)
  newton --packing FILE [--tile K] [--krylov] [--handover]
                                 one Newton step's linear solve on the M of a relaxed packing
                                 (tiled K x K): MUMPS LDL^T against SuperLU (SuperLU skipped
                                 above n = 1e5); --krylov: against PETSc Krylov solvers
                                 (KRYLOV: CG / MINRES with GAMG, Jacobi, ICC) on Newton's own
                                 right-hand side F, their iterations, time and error against
                                 MUMPS; --handover: M and F of the state where relax hands FIRE
                                 over to Newton (FIRE to 1e-4 of the mean contact force first)

Each run appends a JSON record to benchmarks/out/large.jsonl and prints it.
"""
import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "benchmarks", "out")


def timed(cmd, env):
    """Run cmd under /usr/bin/time -v: (returncode, stdout, stderr, wall s, cpu s, peak RSS MB).
    Its stderr (the progress lines) is echoed as it comes, so that a run stopped by a timeout
    still shows where its time went."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile(mode="w+") as out:
        p = subprocess.Popen(["/usr/bin/time", "-v", *cmd], env=env, stdout=out,
                             stderr=subprocess.PIPE, text=True)
        lines, echo = [], True
        for line in p.stderr:
            lines.append(line)
            if "Command being timed:" in line:
                echo = False                # /usr/bin/time's own report follows: kept quiet
            elif echo:
                sys.stderr.write("  | " + line)
                sys.stderr.flush()
        returncode = p.wait()
        out.seek(0)
        stdout = out.read()
    wall = time.perf_counter() - t0
    err = "".join(lines)

    def field(name):
        m = re.search(rf"{re.escape(name)}: *([0-9.]+)", err)
        return float(m.group(1)) if m else float("nan")
    cpu = field("User time (seconds)") + field("System time (seconds)")
    rss = field("Maximum resident set size (kbytes)") / 1024.0
    return returncode, stdout, err, wall, cpu, rss


def perturbed(pk, noise, seed=1):
    """pk (2D) with every centre moved by a Gaussian of noise B_min and every axis turned by a
    Gaussian of noise rad (numpy default_rng(seed))."""
    import numpy as np
    rng = np.random.default_rng(seed)
    b = float(pk.semi_axes[:, 1].min())
    pk.position = np.mod(pk.position + noise * b * rng.standard_normal(pk.position.shape), pk.box)
    th = np.arctan2(pk.orientation[:, 1], pk.orientation[:, 0])
    th += noise * rng.standard_normal(pk.N)
    pk.orientation = np.stack([np.cos(th), np.sin(th)], axis=1)
    return pk


#: the scale issue's N = 256 packing, jam(256, 2, 1.5, dphis=(1e-3,), seed=1) as the code of
#: 2026-12-16 made it (phi_J = 0.8894118118, z = 5.617; recovered from that day's perturbed
#: 10 x 10 tiling; re-made, that start has the same centres modulo the box and axes within
#: 8e-16): every 1-vs-2-rank row of the scale issue
#: was measured on its tilings.  Kept, because jam's output changes with the code; c10a0eb's
#: jam gave another packing (TILE256_C10A0EB, phi_J = 0.8878984451, z = 5.586), whose perturbed
#: tilings rearrange far (docs/benchmarks.md): `--base c10a0eb` tiles that one
TILE256_BASE = os.path.join(ROOT, "benchmarks", "data", "tile256-base.h5")
TILE256_C10A0EB = os.path.join(ROOT, "benchmarks", "data", "tile256-base-c10a0eb.h5")
TILE256_BASES = {"20261216": TILE256_BASE, "c10a0eb": TILE256_C10A0EB}


def tile256_start(path, n, noise, base=TILE256_BASE):
    """The scale issue's start: `base` (TILE256_BASE) tiled k x k (k = round(sqrt(n / 256))),
    then perturbed(noise)."""
    from ellipslepc.core.packing import tile_packing
    from ellipslepc.io import read_packings, write_packings
    seed, = read_packings(base).values()
    k = max(1, int(round((n / 256) ** 0.5)))
    write_packings(path, {"/tiled": perturbed(tile_packing(seed, (k, k)), noise)},
                   overwrite=True)


def fire_child(path, steps):
    """Inside the ranks (part fire): FIRE for `steps` steps, timed after the start-up."""
    import hashlib
    from ellipslepc.io import read_packings
    from ellipslepc.mechanics.potential import system_from_packing
    from ellipslepc.parallel import mpi_comm
    from ellipslepc.relax import fire_minimize
    comm = mpi_comm()
    pk = next(iter(read_packings(path).values()))
    system = system_from_packing(pk)
    fire_minimize(system, pk.mass, pk.inertia, maxsteps=2, comm=comm)   # compile, warm up
    system = system_from_packing(pk)
    if comm is not None:
        comm.Barrier()
    t0 = time.perf_counter()
    r = fire_minimize(system, pk.mass, pk.inertia, ftol=0.0, maxsteps=steps, comm=comm)
    dt = time.perf_counter() - t0
    if comm is None or comm.Get_rank() == 0:
        h = hashlib.sha1(system.position.tobytes() + system.orientation.tobytes()).hexdigest()
        print(f"FIRE {r.steps} steps in {dt:.3f} s, digest {h[:16]}")
    return 0


DPHI_LADDER = {2: (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2), 3: (1e-7, 1e-6, 1e-5, 1e-4)}


def protocol_child(dim, n, alpha, seed, protocol="paper"):
    """Inside the process (part protocol): jam with FIRE and Newton wrapped to count and time."""
    import ellipslepc.relax.driver as drv
    import ellipslepc.relax.protocol as prot
    from ellipslepc.relax import jam
    tally = {"fire_calls": 0, "fire_steps": 0, "fire_s": 0.0, "rebuilds": 0,
             "newton_calls": 0, "newton_its": 0, "newton_s": 0.0,
             "settle_calls": 0, "settle_fire_steps": 0, "settle_s": 0.0}

    def wrap(f, kind, counts):
        """f, adding its wall time, calls and the result fields `counts` to tally[kind_*]."""
        def g(*args, **kw):
            t0 = time.perf_counter()
            r = f(*args, **kw)
            tally[f"{kind}_s"] += time.perf_counter() - t0
            tally[f"{kind}_calls"] += 1
            for key, field in counts.items():
                tally[key] += int(getattr(r, field))
            return r
        return g

    for mod in (drv, prot):
        mod.fire_minimize = wrap(mod.fire_minimize, "fire",
                                 {"fire_steps": "steps", "rebuilds": "rebuilds"})
        mod.newton_polish = wrap(mod.newton_polish, "newton", {"newton_its": "iterations"})
    settle = prot.settle

    def counted_settle(*args, **kw):
        t0 = time.perf_counter()
        r, steps = settle(*args, **kw)
        if steps:
            tally["settle_calls"] += 1
            tally["settle_fire_steps"] += steps
            tally["settle_s"] += time.perf_counter() - t0
        return r, steps
    prot.settle = counted_settle
    find_onset = prot.find_onset

    def timed_onset(*args, **kw):
        t0 = time.perf_counter()
        out = find_onset(*args, **kw)
        tally["onset_s"] = time.perf_counter() - t0
        tally["onset_fire_steps"] = tally["fire_steps"]
        return out
    prot.find_onset = timed_onset
    jam(32, dim, alpha, dphis=(1e-6,), seed=seed)         # compile outside the timing
    for k in tally:
        tally[k] = 0 if isinstance(tally[k], int) else 0.0
    t0 = time.perf_counter()
    res = jam(n, dim, alpha, dphis=DPHI_LADDER[dim], seed=seed, protocol=protocol)
    wall = time.perf_counter() - t0
    onset = res.onset
    tally.update(wall_s=wall, protocol_steps=res.steps, phi_J=onset.phi_J,
                 z=float(onset.extra_attrs.get("z", float("nan"))),
                 us_per_particle_step=1e6 * tally["fire_s"] / max(tally["fire_steps"], 1) / n)
    print("PROTOCOL " + json.dumps(tally))
    return 0


#: the Krylov solvers of `newton --krylov`: (KSP type, PC type, relative tolerance)
KRYLOV = (("cg", "gamg", 1e-2), ("cg", "gamg", 1e-4), ("cg", "gamg", 1e-8),
          ("minres", "gamg", 1e-4), ("cg", "jacobi", 1e-4), ("cg", "icc", 1e-4))


def krylov_rows(A, b, x_direct, dim):
    """One row per KRYLOV solver on A x = b (one rank, at most 5000 iterations): iterations,
    PETSc's converged reason (negative: failed; -10 / -8: an indefinite matrix or
    preconditioner), seconds (the preconditioner's set-up included), the error against the
    direct solution x_direct and F.x / F.x_direct (Newton's decrement, 1 when exact)."""
    import numpy as np
    from ellipslepc.parallel import init
    PETSc = init()
    P = PETSc.Mat().createAIJ(size=A.shape, comm=PETSc.COMM_SELF,
                              csr=(A.indptr.astype(PETSc.IntType),
                                   A.indices.astype(PETSc.IntType), A.data))
    P.setBlockSize(3 if dim == 2 else 5)       # one block per particle for GAMG
    P.assemble()
    rhs, sol = P.createVecLeft(), P.createVecRight()
    rhs.setArray(b)
    rows = []
    for kind, pc, rtol in KRYLOV:
        ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
        ksp.setOperators(P)
        ksp.setType(kind)
        ksp.getPC().setType(pc)
        ksp.setTolerances(rtol=rtol, max_it=5000)
        sol.set(0.0)
        t0 = time.perf_counter()
        ksp.solve(rhs, sol)
        dt = time.perf_counter() - t0
        y = sol.getArray().copy()
        rows.append(dict(ksp=kind, pc=pc, rtol=rtol, iterations=ksp.getIterationNumber(),
                         reason=int(ksp.getConvergedReason()), seconds=dt,
                         error=float(np.linalg.norm(y - x_direct) / np.linalg.norm(x_direct)),
                         decrement_ratio=float((b @ y) / (b @ x_direct))))
        print(json.dumps(rows[-1]), flush=True)
        ksp.destroy()
    P.destroy()
    return rows


def load():
    return os.getloadavg()[0]


def record(rec):
    os.makedirs(OUT, exist_ok=True)
    rec.update(machine=platform.processor() or platform.machine(), date=time.strftime("%F %T"))
    with open(os.path.join(OUT, "large.jsonl"), "a") as fh:
        fh.write(json.dumps(rec) + "\n")
    print(json.dumps(rec, indent=1))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="./run bench large")
    ap.add_argument("part", choices=("relax", "pack", "newton", "onset", "fire", "protocol"))
    ap.add_argument("--dim", type=int, default=2)
    ap.add_argument("--protocol", choices=("paper", "pressure", "regrow"), default="paper",
                    help="parts onset and protocol: the onset protocol")
    ap.add_argument("--alpha", type=float, default=1.05)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--dphi", type=float, default=1e-4)
    ap.add_argument("--ranks", type=int, default=1)
    ap.add_argument("--packing", default=None)
    ap.add_argument("--tile", type=int, default=1)
    ap.add_argument("--krylov", action="store_true")
    ap.add_argument("--handover", action="store_true")
    ap.add_argument("--workdir", default=None, help="keep the files here (default: a temp dir)")
    ap.add_argument("--minimizer", default="auto")
    ap.add_argument("--start", choices=("random", "tiled", "tile256"), default="random")
    ap.add_argument("--ftol", type=float, default=None)
    ap.add_argument("--noise", type=float, default=0.1)
    ap.add_argument("--base", choices=sorted(TILE256_BASES), default="20261216",
                    help="--start tile256: the N = 256 packing tiled (default: 2026-12-16's)")
    a = ap.parse_args(argv)
    env = dict(os.environ)
    for var in ("NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        env.setdefault(var, "1")       # one thread per rank (MUMPS's BLAS included)
    env.setdefault("OMPI_MCA_mpi_yield_when_idle", "1")
    py = [sys.executable, "-m", "ellipslepc"]
    if a.ranks > 1:
        py = ["mpirun", "-n", str(a.ranks), sys.executable, "-m", "ellipslepc"]
    work = a.workdir or tempfile.mkdtemp(prefix="bench-large-")
    os.makedirs(work, exist_ok=True)
    load0 = load()
    base_tag = "" if a.base == "20261216" else f"-{a.base}"   # a start file per base
    if a.part == "fire":
        raw = os.path.join(work, f"r{a.n}-tile256{base_tag}-{a.noise:g}.h5")
        if not os.path.exists(raw):
            tile256_start(raw, a.n, a.noise, TILE256_BASES[a.base])
        cmd = py[:-2] + [os.path.abspath(__file__), "_fire", raw, str(a.steps)]
        rc, so, se, wall, cpu, rss = timed(cmd, env)
        m = re.search(r"FIRE (\d+) steps in ([0-9.]+) s, digest (\w+)", so)
        record(dict(part="fire", N=a.n, ranks=a.ranks, steps=int(m.group(1)) if m else None,
                    fire_s=float(m.group(2)) if m else None,
                    ms_per_step=1e3 * float(m.group(2)) / int(m.group(1)) if m else None,
                    digest=m.group(3) if m else None, returncode=rc, wall_s=wall, cpu_s=cpu,
                    peak_rss_mb=rss, load=[load0, load()]))
    elif a.part == "protocol":
        cmd = [sys.executable, os.path.abspath(__file__), "_protocol", str(a.dim), str(a.n),
               repr(a.alpha), str(a.seed), a.protocol]
        rc, so, se, wall, cpu, rss = timed(cmd, env)
        m = re.search(r"PROTOCOL (\{.*\})", so)
        rec = dict(part="protocol", dim=a.dim, N=a.n, alpha=a.alpha, seed=a.seed,
                   protocol=a.protocol,
                   dphis=list(DPHI_LADDER[a.dim]), returncode=rc, process_wall_s=wall,
                   cpu_s=cpu, peak_rss_mb=rss)
        if m:
            rec.update(json.loads(m.group(1)))
        rec["load"] = [load0, load()]
        record(rec)
    elif a.part == "relax":
        raw = os.path.join(work, f"r{a.n}-{a.start}{base_tag if a.start == 'tile256' else ''}"
                                 f"-{a.noise:g}.h5")
        if a.start == "tile256" and not os.path.exists(raw):
            tile256_start(raw, a.n, a.noise, TILE256_BASES[a.base])
        elif a.start == "tiled" and not os.path.exists(raw):

            import numpy as np
            sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
            from spectral import seed_packing
            from ellipslepc.io import write_packings
            from ellipslepc.core.packing import tile_packing
            seed = seed_packing(2)
            k = max(1, int(round((a.n / seed.N) ** 0.5)))
            pk = tile_packing(seed, (k, k)) if k > 1 else seed
            write_packings(raw, {"/tiled": perturbed(pk, a.noise)}, overwrite=True)
        elif not os.path.exists(raw):
            subprocess.run([sys.executable, "-m", "ellipslepc", "random", "--n", str(a.n),
                            "--alpha", "1.5", "--phi", "0.92", "--seed", "1", "--out", raw],
                           env=env, check=True)
        out = os.path.join(work, f"o{a.n}.h5")
        ftol = [] if a.ftol is None else ["--ftol", repr(a.ftol)]
        rc, so, se, wall, cpu, rss = timed(py + ["relax", raw, "--out", out, "--force",
                                                 "--minimizer", a.minimizer] + ftol, env)
        m = re.search(r"V/N = ([0-9.e+-]+), residual ([0-9.e+-]+) \(relative ([0-9.e+-]+)\), "
                      r"(\d+) steps", so)
        with open(os.path.join(work, f"relax-{a.n}-{a.ranks}.log"), "w") as fh:
            fh.write(so + se)                   # the progress lines, for where the time went
        record(dict(part="relax", N=a.n, start=a.start, noise=a.noise, minimizer=a.minimizer,
                    ftol=a.ftol,
                    ranks=a.ranks, returncode=rc, wall_s=wall, cpu_s=cpu,
                    peak_rss_mb=rss, load=[load0, load()],
                    v_per_n=float(m.group(1)) if m else None,
                    residual=float(m.group(2)) if m else None,
                    residual_rel=float(m.group(3)) if m else None,
                    fire_steps=int(m.group(4)) if m else None,
                    newton_lines=se.count(": newton step"), tail=se.strip().splitlines()[-3:]))
    elif a.part == "pack":
        out = os.path.join(work, f"p{a.n}.h5")
        rc, so, se, wall, cpu, rss = timed(
            py + ["pack", "--n", str(a.n), "--alpha", "1.5", "--dphi", str(a.dphi), "--seed", "1",
                  "--out", out, "--force"], env)
        m = re.search(r"phi_J = ([0-9.]+), (\d+) packings", se)
        steps = re.findall(r"step (\d+) (?:compress|decompress)", se)
        rec = dict(part="pack", N=a.n, dphi=a.dphi, ranks=a.ranks, returncode=rc, wall_s=wall,
                   cpu_s=cpu, peak_rss_mb=rss, load=[load0, load()],
                   phi_J=float(m.group(1)) if m else None,
                   protocol_steps=int(steps[-1]) + 1 if steps else None)
        if rc == 0:
            from ellipslepc.io import read_packings
            for g, pk in read_packings(out).items():
                rec[g] = dict(dphi=pk.dphi, residual_rel=pk.extra_attrs.get("residual"),
                              residual_abs=pk.extra_attrs.get("residual_abs"),
                              v_per_n=pk.energy / pk.N)
        record(rec)
    elif a.part == "onset":
        from ellipslepc.io import read_packings, write_packings
        packed = os.path.join(work, f"p{a.n}-s{a.seed}.h5")
        rc, so, se, wall, cpu, rss = timed(
            py + ["pack", "--n", str(a.n), "--alpha", "1.5", "--dphi", "1e-4", "--seed",
                  str(a.seed), "--protocol", a.protocol, "--out", packed, "--force"], env)
        steps = re.findall(r"step (\d+) (?:compress|decompress)", se)
        rec = dict(part="onset", N=a.n, seed=a.seed, noise=a.noise, ranks=a.ranks,
                   protocol=a.protocol,
                   pack=dict(returncode=rc, wall_s=wall, cpu_s=cpu, peak_rss_mb=rss,
                             protocol_steps=int(steps[-1]) + 1 if steps else None))
        if rc == 0:
            pks = {pk.dphi: pk for pk in read_packings(packed).values()}
            rec["pack"].update(phi_J=pks[0.0].phi_J, z=pks[0.0].extra_attrs["z"],
                               onset_residual_rel=pks[0.0].extra_attrs["residual"],
                               residual_rel=pks[1e-4].extra_attrs["residual"])
            raw = os.path.join(work, f"pert{a.n}-s{a.seed}.h5")
            write_packings(raw, {"/perturbed": perturbed(pks[1e-4], a.noise)}, overwrite=True)
            out = os.path.join(work, f"relaxed{a.n}-s{a.seed}.h5")
            rc2, so2, se2, wall2, cpu2, rss2 = timed(py + ["relax", raw, "--out", out, "--force"],
                                                     env)
            rec["relax"] = dict(returncode=rc2, wall_s=wall2, cpu_s=cpu2, peak_rss_mb=rss2)
            rec["ratio"] = wall / wall2
        rec["load"] = [load0, load()]
        record(rec)
    else:
        import numpy as np
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla
        from ellipslepc.mechanics.assembly import assemble
        from ellipslepc.io import read_packings
        from ellipslepc.relax.newton import NEWTON_MUMPS_MIN_N
        from ellipslepc.core.packing import tile_packing
        from ellipslepc.mechanics.potential import system_from_packing
        import ellipslepc.relax.newton as mn
        pk = list(read_packings(a.packing).values())[0]
        if a.tile > 1:
            pk = tile_packing(pk, a.tile)
        system = system_from_packing(pk)
        fire_steps = 0
        if a.handover:
            from ellipslepc.relax.driver import SKIN
            from ellipslepc.relax.fire import fire_minimize
            system = system_from_packing(pk, skin=SKIN * float(pk.semi_axes[:, 1].min()))
            fire_steps = fire_minimize(system, pk.mass, pk.inertia, ftol=1e-12,
                                       ftol_rel=1e-4).steps
        M = assemble(system, which=("M",))["M"]
        n = M.shape[0]
        A = (M + 1e-12 * abs(M.diagonal()).max() * sp.identity(n)).tocsr()
        A.sort_indices()
        if a.krylov or a.handover:
            b = system.forces().force.reshape(-1)      # Newton's own right-hand side
        else:
            b = np.random.default_rng(0).standard_normal(n)
        mn.NEWTON_MUMPS_MIN_N = 0
        t0 = time.perf_counter()
        x, neg = mn._solve(A, b)
        t_mumps = time.perf_counter() - t0
        rec = dict(part="newton", N=pk.N, n=n, nnz=int(A.nnz), mumps_s=t_mumps,
                   mumps_rel_residual=float(np.linalg.norm(A @ x - b) / np.linalg.norm(b)),
                   negative_pivots=int(neg), handover=bool(a.handover), fire_steps=fire_steps,
                   threshold=NEWTON_MUMPS_MIN_N, load=[load0])
        if a.krylov:
            rec["krylov"] = krylov_rows(A, b, x, pk.dim)
            rec["load"].append(load())
        elif n <= 100_000:
            t0 = time.perf_counter()
            y = spla.spsolve(A.tocsc(), b)
            rec.update(superlu_s=time.perf_counter() - t0,
                       superlu_rel_residual=float(np.linalg.norm(A @ y - b) / np.linalg.norm(b)),
                       max_rel_difference=float(np.abs(x - y).max() / np.abs(y).max()))
        record(rec)
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["_fire"]:
        sys.exit(fire_child(sys.argv[2], int(sys.argv[3])))
    if sys.argv[1:2] == ["_protocol"]:
        sys.exit(protocol_child(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]),
                                int(sys.argv[5]), sys.argv[6]))
    sys.exit(main())
