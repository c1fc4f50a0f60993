"""./run bench contact: cost and accuracy of the contact function, and assembly time of M.

Measures (single thread for per-pair costs, all threads for assembly):
  * pair evaluations per second, PW exact (cold and warm-started lambda) and Gay-Berne, 2D and 3D,
    for s + gradient (energy and forces) and s + gradient + Hessian (matrices);
  * Gay-Berne's relative error in sigma over random orientations and directions (mean, max),
    monodisperse and 1.4-bidisperse;
  * assembly time of M for N = 1e4 and 1e5 random dense configurations, 2D and 3D.
Writes a Markdown table to stdout and benchmarks/out/contact.md, and the chart
benchmarks/out/contact.png (speed against error).  Options: --quick (smaller sizes).
"""
import argparse
import os
import platform
import sys
import time

import numba
import numpy as np
from numba import njit

from ellipslepc.core import geometry as geo
from ellipslepc.mechanics.assembly import assemble
from ellipslepc.mechanics.potential import System
from ellipslepc.core.packing import random_packing

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "out")


def _make_loop(d, dr):
    n = 2 * (d + dr)

    @njit
    def loop(pos, box, Q, dQ, d2Q, pairs, lam, model, order):
        W = np.empty((5, d, d))
        V = np.empty((6 + 2 * dr, d))
        wf = np.empty(n)
        g = np.empty((1, n))
        h = np.empty((n, n))
        acc = 0.0
        for k in range(pairs.shape[0]):
            geo.load_separation(pos, box, pairs[k, 0], pairs[k, 1], V, d)
            s, lk, _ = geo.pair_kernel_d(pairs[k, 0], pairs[k, 1], Q, dQ, d2Q, lam[k], model,
                                         order, np.inf, g, 0, h, W, V, wf, d, dr)
            lam[k] = lk
            acc += s + g[0, 0] + h[0, 0]
        return acc

    return loop


LOOPS = {2: _make_loop(2, 1), 3: _make_loop(3, 2)}


def best(f, repeat=3):
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return min(t)


def pair_throughput(dim, N, rng):
    pk = random_packing(N, dim, 1.5, 0.8, seed=3)
    system = System(pk.position, pk.orientation, pk.semi_axes, pk.box)
    pairs = system.pairs
    # keep pairs that are close enough to matter (0.5 < s < 1.5)
    _, s, _ = system.contact_values()
    pairs = np.ascontiguousarray(pairs[(s > 0.5) & (s < 1.5)])
    fr = system.frames
    # a slightly moved configuration, as in a minimisation step, for the warm start
    pos2 = system.position + 1e-4 * pk.semi_axes[:, 1:2] * rng.normal(size=system.position.shape)
    dr = geo.dof_per_particle(dim) - dim
    mu2 = geo.rotate_orientation(system.orientation, 1e-4 * rng.normal(size=(N, dr)))
    fr2 = geo.particle_frames(mu2, pk.semi_axes)
    loop = LOOPS[dim]
    rows = []
    for order, label in ((1, "s + grad"), (2, "s + grad + hess")):
        for name, model, warm in (("PW cold", geo.PW, False), ("PW warm", geo.PW, True),
                                  ("GB", geo.GB, False)):
            lam0 = np.full(len(pairs), -1.0)
            loop(system.position, system.box, fr.Q, fr.dQ, fr.d2Q, pairs[:10], lam0[:10].copy(),
                 model, order)  # compile

            def run():
                lam = np.full(len(pairs), -1.0)
                if warm:
                    loop(system.position, system.box, fr.Q, fr.dQ, fr.d2Q, pairs, lam, model, 0)
                    t0 = time.perf_counter()
                    loop(pos2, system.box, fr2.Q, fr2.dQ, fr2.d2Q, pairs, lam, model, order)
                    return time.perf_counter() - t0
                t0 = time.perf_counter()
                loop(system.position, system.box, fr.Q, fr.dQ, fr.d2Q, pairs, lam, model, order)
                return time.perf_counter() - t0
            t = min(run() for _ in range(3))
            rows.append((dim, label, name, len(pairs) / t, t / len(pairs) * 1e9))
    return rows


def gb_error(dim, rng, n=20000):
    """Relative error of the Gay-Berne sigma over random orientations and directions."""
    rows = []
    cases = [("mono", a, 1.0) for a in (1.05, 1.5, 2.0, 4.0)] + [("bi 1.4", a, 1.4) for a in (1.05, 2.0, 4.0)]
    for label, alpha, ratio in cases:
        errs = np.empty(n)
        for k in range(n):
            r = rng.normal(size=dim)
            mi, mj = rng.normal(size=dim), rng.normal(size=dim)
            Bi, Bj = (0.5, 0.5 * ratio) if rng.random() < 0.5 else (0.5 * ratio, 0.5)
            si = (alpha * Bi, Bi)
            sj = (alpha * Bj, Bj)
            spw = geo.pair_contact(r, mi, si, mj, sj, model="pw", order=0).sigma
            sgb = geo.pair_contact(r, mi, si, mj, sj, model="gb", order=0).sigma
            errs[k] = abs(sgb / spw - 1.0)
        rows.append((dim, label, alpha, errs.mean(), errs.max()))
    return rows


def assembly_times(dim, N):
    pk = random_packing(N, dim, 1.5, 0.9, seed=5)
    system = System(pk.position, pk.orientation, pk.semi_axes, pk.box)
    assemble(system, which=("M",))  # warm-up (compiled already, first-touch memory)
    t_full = best(lambda: assemble(system, which=("M",)))
    contacts = system.contacts()
    t_given = best(lambda: assemble(system, which=("M",), contacts=(contacts[0], contacts[2])))
    M = assemble(system, which=("M",))["M"]
    return (dim, N, len(contacts[0]), M.shape[0], M.nnz, t_full, t_given)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="./run bench contact")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    os.makedirs(OUT, exist_ok=True)
    nthreads = numba.get_num_threads()
    lines = [f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
             f"numba {numba.__version__}, {nthreads} numba threads for assembly; "
             f"per-pair costs on 1 thread", ""]

    numba.set_num_threads(1)
    thr = []
    for dim in (2, 3):
        thr += pair_throughput(dim, 2000 if a.quick else 20000, rng)
    lines += ["| dim | derivatives | model | pairs/s | ns/pair |", "|---|---|---|---|---|"]
    lines += [f"| {d}D | {lab} | {name} | {ps:.3g} | {ns:.0f} |" for d, lab, name, ps, ns in thr]
    ratio = {}
    for d, lab, name, ps, ns in thr:
        ratio[(d, lab, name)] = ns
    lines.append("")
    for d in (2, 3):
        for lab in ("s + grad", "s + grad + hess"):
            lines.append(f"- {d}D {lab}: PW warm / GB cost ratio = "
                         f"{ratio[(d, lab, 'PW warm')] / ratio[(d, lab, 'GB')]:.2f}")
    lines.append("")

    err = []
    for dim in (2, 3):
        err += gb_error(dim, rng, n=2000 if a.quick else 20000)
    lines += ["| dim | sizes | alpha | GB mean rel. error | GB max rel. error |", "|---|---|---|---|---|"]
    lines += [f"| {d}D | {lab} | {al:g} | {m:.2e} | {mx:.2e} |" for d, lab, al, m, mx in err]
    lines.append("")

    numba.set_num_threads(nthreads)
    sizes = (1000, 10000) if a.quick else (10000, 100000)
    asm = [assembly_times(dim, N) for dim in (2, 3) for N in sizes]
    lines += ["| dim | N | contacts | rows | nnz(M) | assemble M (s), incl. contact search | "
              "given contacts (s) |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {d}D | {N} | {nc} | {nr} | {nnz} | {t1:.3f} | {t2:.3f} |"
              for d, N, nc, nr, nnz, t1, t2 in asm]
    text = "\n".join(lines)
    print(text)
    with open(os.path.join(OUT, "contact.md"), "w") as fh:
        fh.write(text + "\n")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, dim in zip(axes, (2, 3)):
        for lab, mk in (("s + grad", "o"), ("s + grad + hess", "s")):
            for name, col in (("PW cold", "C0"), ("PW warm", "C1"), ("GB", "C2")):
                ps = [p for d, l2, n2, p, ns in thr if d == dim and l2 == lab and n2 == name][0]
                if name != "GB":
                    ax.scatter(1e-15, ps, marker=mk, color=col, label=f"{name}, {lab}")
                    continue
                # one point per size mix and alpha: GB's mean error there, at GB's speed
                for (d, sizes, al, m, mx) in err:
                    if d != dim:
                        continue
                    ax.scatter(m, ps, marker=mk, color=col if sizes == "mono" else "C3",
                               label=(f"GB ({sizes}), {lab}" if al == 2.0 else None))
                    if lab == "s + grad":
                        ax.annotate(f"{al:g}", (m, ps), fontsize=6, textcoords="offset points",
                                    xytext=(2, 3))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("GB mean rel. error of sigma (labels: alpha); PW at 1e-15")
        ax.set_ylabel("pair evaluations per second (1 thread)")
        ax.set_title(f"{dim}D contact function: speed vs error")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    png = os.path.join(OUT, "contact.png")
    fig.savefig(png + ".tmp.png", dpi=120)
    os.replace(png + ".tmp.png", png)
    print(f"\nchart: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
