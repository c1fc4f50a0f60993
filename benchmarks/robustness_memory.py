"""Peak memory of every command at several N (issue 7, load): `./run bench robustness_memory`.

Each point is its own process under `/usr/bin/time -f %M` (peak RSS of the largest process),
NUMBA_NUM_THREADS=1, warm numba cache.  The points go to benchmarks/out/memory.json; the fitted
models live in src/ellipslepc/memory.py (the constants there come from these points) and the
table in docs/robustness.md ("Limits").  `--parts` picks some of: base random relax pack dense
slepc2 slepc3 matrix quartic study.  Keep each run below the machine's share (2D slepc at
N = 3e4 is ~0.5 GB, 3D N = 4000 ~ 0.6 GB).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "benchmarks", "out", "memory.json")


def env():
    e = dict(os.environ)
    e.update(NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
             OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    e.pop("ELLIPSLEPC_MEMORY_LIMIT", None)
    e["PYTHONPATH"] = os.path.join(ROOT, "src") + os.pathsep + e.get("PYTHONPATH", "")
    return e


def peak(args, timeout=3600):
    """(peak RSS bytes, seconds, status) of `python -m ellipslepc ARGS`."""
    t0 = time.time()
    p = subprocess.run(["/usr/bin/time", "-f", "PEAK %M", sys.executable, "-m", "ellipslepc",
                        *args], capture_output=True, text=True, env=env(), timeout=timeout)
    kb = [ln for ln in p.stderr.splitlines() if ln.startswith("PEAK ")]
    if p.returncode != 0:
        print(p.stderr[-600:], file=sys.stderr)
    return (int(kb[-1].split()[1]) * 1024 if kb else None), time.time() - t0, p.returncode


def random_file(d, name, N, phi=0.9):
    """d/name: a 2D random (overlapping) configuration of N particles at phi."""
    raw = os.path.join(d, name)
    subprocess.run([sys.executable, "-m", "ellipslepc", "random", "--n", str(N), "--phi",
                    str(phi), "--out", raw, "--force"], env=env(), check=True, capture_output=True)
    return raw


def ensure_relaxed(d, dim, N, phi, relax=True):
    """A packing file: random at phi, relaxed (FIRE + Newton) unless relax=False (the memory of
    modes / matrix does not depend on force balance; an overlapping start has more contacts
    than a jammed packing, so its MUMPS factor is, if anything, larger)."""
    raw = os.path.join(d, f"raw{dim}_{N}.h5")
    rl = os.path.join(d, f"rl{dim}_{N}.h5")
    if not os.path.exists(raw):
        subprocess.run([sys.executable, "-m", "ellipslepc", "random", "--dim", str(dim), "--n",
                        str(N), "--phi", str(phi), "--out", raw, "--force"], env=env(),
                       check=True, capture_output=True)
    if not relax:
        return raw
    if not os.path.exists(rl):
        subprocess.run([sys.executable, "-m", "ellipslepc", "relax", raw, "--out", rl, "--force",
                        "--ftol", "1e-9"], env=env(), check=True, capture_output=True)
    return rl


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", nargs="+", default=["base", "random", "dense", "slepc2", "slepc3",
                                                   "matrix", "quartic", "relax", "pack", "study"])
    ap.add_argument("--dir", default=None)
    a = ap.parse_args()
    d = a.dir or tempfile.mkdtemp(prefix="memory-")
    os.makedirs(d, exist_ok=True)
    data = json.load(open(OUT)) if os.path.exists(OUT) else {}

    def rec(part, key, args):
        b, s, rc = peak(args)
        data.setdefault(part, {})[str(key)] = dict(peak=b, seconds=round(s, 1), status=rc,
                                                   args=" ".join(args).replace(d, "D"))
        print(f"{part:8s} {key!s:>10}: {b / 2**20 if b else float('nan'):9.1f} MiB {s:7.1f} s "
              f"status {rc}", flush=True)
        os.makedirs(os.path.dirname(OUT), exist_ok=True)
        with open(OUT, "w") as fh:
            json.dump(data, fh, indent=1, sort_keys=True)

    small = ensure_relaxed(d, 2, 64, 0.95)
    if "base" in a.parts:
        rec("base", "info", ["info", small])
        rec("base", "modes", ["modes", small, "--out", os.path.join(d, "b.h5"), "--force",
                              "--quiet", "--solver", "slepc", "--nev", "10"])
    if "random" in a.parts:
        for N in (100000, 1000000, 3000000):
            rec("random", N, ["random", "--n", str(N), "--phi", "0.5", "--out",
                              os.path.join(d, "rnd.h5"), "--force"])
    if "dense" in a.parts:
        for N in (300, 600, 1000):
            pk = ensure_relaxed(d, 2, N, 0.95, relax=False)
            rec("dense", N * 3, ["modes", pk, "--out", os.path.join(d, "m.h5"), "--force",
                                 "--quiet", "--solver", "dense", "--dos"])
    if "slepc2" in a.parts:
        for N in (3000, 10000):     # (N = 3e4 of a random start: > 12 min, stopped)
            pk = ensure_relaxed(d, 2, N, 0.95, relax=False)
            rec("slepc2", N * 3, ["modes", pk, "--out", os.path.join(d, "m.h5"), "--force",
                                  "--quiet", "--solver", "slepc"])
    if "slepc3" in a.parts:
        for N in (1000, 2000):
            pk = ensure_relaxed(d, 3, N, 0.7, relax=False)
            rec("slepc3", N * 6, ["modes", pk, "--out", os.path.join(d, "m.h5"), "--force",
                                  "--quiet", "--solver", "slepc"])
    if "matrix" in a.parts:
        for N in (100000, 300000):
            raw = random_file(d, f"mx{N}.h5", N)
            rec("matrix", N, ["matrix", raw, "--out", os.path.join(d, "mx.npz"), "--force"])
    if "quartic" in a.parts:
        for N in (1000, 3000):
            pk = ensure_relaxed(d, 2, N, 0.95)
            mf = os.path.join(d, f"qm{N}.h5")
            subprocess.run([sys.executable, "-m", "ellipslepc", "modes", pk, "--out", mf,
                            "--force", "--quiet", "--solver", "slepc", "--nev", "10",
                            "--vectors"], env=env(), check=True, capture_output=True)
            rec("quartic", N, ["quartic", pk, "--modes-file", mf, "--out",
                               os.path.join(d, "q.h5"), "--force", "--quiet", "--modes", "3-5",
                               "--deltas", "1e-6:1e-2:5"])
    if "relax" in a.parts:
        for N in (2500, 5000):
            raw = random_file(d, f"rr{N}.h5", N)
            rec("relax", N, ["relax", raw, "--out", os.path.join(d, "rl.h5"), "--force"])
    if "pack" in a.parts:
        for N in (256, 1024):
            rec("pack", N, ["pack", "--n", str(N), "--dphi", "1e-4", "--out",
                            os.path.join(d, "pk.h5"), "--force", "--quiet"])
    if "study" in a.parts:
        cfg = os.path.join(d, "s.toml")
        with open(cfg, "w") as fh:
            fh.write('name = "mem"\n[study]\ndims = [2]\nN = [256]\nalpha = [1.5]\n'
                     'dphi = [1e-4]\nsamples = 1\nquartic = true\n')
        rec("study", 256, ["study", cfg, "--out", os.path.join(d, "st.h5"), "--no-figures",
                           "--quiet"])
    print(f"points in {OUT}")


if __name__ == "__main__":
    main()
