"""Benchmark of ellipslepc.neighbours: cKDTree vs numba cell lists.

Run:  .venv/bin/python benchmarks/neighbours.py      (or ./run bench neighbours)

Configurations: random centres (uniform, deliberately spread over [-L, 2L) so the
wrap step does real work), bidisperse 50:50 bounding radii A in {1.0, 1.4}, at
packing-like density for aspect ratio 2 (B = 0.5 A):
  2D ellipses:   phi_ellipse 0.75  -> bounding-disc fraction 1.5
  3D ellipsoids: phi_ellipsoid 0.70 -> bounding-sphere fraction 2.8
skin = 0.2 (in units of the small A).

1. candidate_pairs(method) wall time, best of 3 after a numba warm-up
   (includes validation, wrapping, candidate search, exact test and sort).
2. "minimisation loop" proxy: 200 steps of random displacements (uniform,
   amplitude 0.01*A_k per coordinate) with VerletList.update after each step;
   the time of the update() calls only (not the random numbers), per method.

Threads: every kernel is serial (production runs one MPI rank per core), and
NUMBA_NUM_THREADS / OMP_NUM_THREADS / OPENBLAS_NUM_THREADS default to 1 here.
"""
from __future__ import annotations

import os

for _v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

try:
    from ellipslepc.core import neighbours as nb  # noqa: E402
except ImportError:  # running from a checkout without an installed package
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
    from ellipslepc.core import neighbours as nb  # noqa: E402

PHI_BOUND = {2: 1.5, 3: 2.8}
SKIN = 0.2
A_SMALL, A_LARGE = 1.0, 1.4


def config(d, n, seed=0):
    rng = np.random.default_rng(seed)
    r = np.where(np.arange(n) % 2 == 0, A_SMALL, A_LARGE)
    rng.shuffle(r)
    if d == 2:
        vol = np.pi * np.sum(r**2)
    else:
        vol = 4.0 / 3.0 * np.pi * np.sum(r**3)
    box = (vol / PHI_BOUND[d]) ** (1.0 / d)
    x = rng.random((n, d)) * 3.0 * box - box
    return x, r, box


def best_of(fn, repeat=3):
    best = np.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def verlet_loop(x0, r, box, method, steps, seed):
    rng = np.random.default_rng(seed)
    vl = nb.VerletList(r, box, SKIN, method=method)
    x = x0.copy()
    t = 0.0
    t0 = time.perf_counter()
    vl.update(x)
    t += time.perf_counter() - t0
    amp = 0.01 * r[:, None]
    for _ in range(steps):
        x += amp * rng.uniform(-1.0, 1.0, size=x.shape)
        t0 = time.perf_counter()
        vl.update(x)
        t += time.perf_counter() - t0
    return t, vl


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000, 100000])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--brute-max", type=int, default=10000, help="largest N timed with brute force")
    args = ap.parse_args(argv)

    # numba warm-up (compile or load the cache) for every kernel
    t0 = time.perf_counter()
    for d in (2, 3):
        x, r, box = config(d, 400)
        for m in ("brute", "cells", "kdtree"):
            nb.candidate_pairs(x, r, box, SKIN, m)
        vl = nb.VerletList(r, box, SKIN)
        vl.update(x)
        vl.update(x)  # the displacement check
        nb.adjacency(nb.candidate_pairs(x, r, box, SKIN), len(x))
    warm = time.perf_counter() - t0

    threads = {v: os.environ.get(v) for v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS")}
    print(f"# neighbours benchmark: {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} logical cores, python {platform.python_version()}, numpy {np.__version__}")
    print(f"# threads: {threads}; numba warm-up {warm:.2f} s; skin {SKIN}; "
          f"bounding fraction {PHI_BOUND}; auto = {nb.AUTO_METHOD!r}")
    print()
    print("| dim | N | box L | partners/particle | brute [ms] | kdtree [ms] | cells [ms] "
          "| kdtree/cells | loop kdtree [s] | loop cells [s] | builds |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for d in (2, 3):
        for n in args.sizes:
            x, r, box = config(d, n, seed=n + d)
            times = {}
            res = {}
            for m in ("kdtree", "cells"):
                times[m], res[m] = best_of(lambda m=m: nb.candidate_pairs(x, r, box, SKIN, m),
                                           repeat=3 if n > 20000 else 5)
            if n <= args.brute_max:
                times["brute"], res["brute"] = best_of(
                    lambda: nb.candidate_pairs(x, r, box, SKIN, "brute"), repeat=1 if n > 2000 else 3)
            ref = res["cells"]
            for m, p in res.items():
                if not np.array_equal(p, ref):
                    raise SystemExit(f"mismatch: {m} differs from cells at d={d}, N={n}")
            loop = {}
            builds = {}
            final = {}
            for m in ("kdtree", "cells"):
                loop[m], vl = verlet_loop(x, r, box, m, args.steps, seed=7)
                builds[m] = vl.n_builds
                final[m] = vl.pairs
            if builds["kdtree"] != builds["cells"] or not np.array_equal(final["kdtree"], final["cells"]):
                raise SystemExit(f"Verlet loop mismatch at d={d}, N={n}")
            brute = f"{1e3 * times['brute']:.3g}" if "brute" in times else "-"
            print(f"| {d}D | {n} | {box:.1f} | {2 * len(ref) / n:.1f} | {brute} "
                  f"| {1e3 * times['kdtree']:.3g} | {1e3 * times['cells']:.3g} "
                  f"| {times['kdtree'] / times['cells']:.1f} "
                  f"| {loop['kdtree']:.3g} | {loop['cells']:.3g} | {builds['cells']} |", flush=True)
    print()
    print(f"partners/particle: mean candidates (both directions) within A_i+A_j+skin; "
          f"builds: Verlet (re)builds in {args.steps} steps (identical for both methods).")


if __name__ == "__main__":
    main()
