"""./run bench pack: wall time to onset and through a dphi ladder, and the final force residual.

For each minimiser on the same seeds: N = 64 and 240 in 2D at alpha = 1.05 and 2.0, N = 64 in 3D at
alpha = 1.1 (paper-sized systems).  The residual floor is the change of the residual when every
coordinate of the final packing moves by one ulp (random sign), median of 5 copies.
Writes a Markdown table to stdout and benchmarks/out/pack.md, and benchmarks/out/pack.png (wall
time against residual).  Options: --quick, --minimizers auto fire ..., --seeds 1 2.
"""
import argparse
import os
import platform
import sys
import time

import numpy as np

from ellipslepc.relax import jam, measured_residual
from ellipslepc.mechanics.potential import System

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "out")
DPHI = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)


def floor(pk, rng, copies=5):
    """Round-off floor of the residual: max_i of the change of (F_i, T_i/B_i) when every
    coordinate moves by one ulp (random sign), median over copies.  (A first version took the
    residual of the perturbed copy itself, which equals the residual whenever that is above
    round-off: its ratio 1.00 meant "above the floor", not "at it".)"""
    from ellipslepc.relax import force_residual
    f0 = System(pk.position, pk.orientation, pk.semi_axes, pk.box).forces().force
    vals = []
    for _ in range(copies):
        p = pk.position + np.spacing(pk.position) * rng.choice([-1.0, 1.0], pk.position.shape)
        m = pk.orientation + np.spacing(pk.orientation) * rng.choice([-1.0, 1.0], pk.orientation.shape)
        f1 = System(p, m, pk.semi_axes, pk.box).forces().force
        vals.append(force_residual(f1 - f0, pk.semi_axes, pk.dim))
    return float(np.median(vals)), None


def main(argv=None):
    ap = argparse.ArgumentParser(prog="./run bench pack")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--minimizers", nargs="+", default=["auto", "fire"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--dphi", nargs="+", type=float, default=list(DPHI))
    ap.add_argument("--tag", default="", help="suffix of the output files (pack<tag>.md/.png)")
    a = ap.parse_args(argv)
    dphis = tuple(a.dphi)
    cases = [(2, 64, 1.05), (2, 64, 2.0), (2, 240, 1.05), (2, 240, 2.0), (3, 64, 1.1)]
    if a.quick:
        cases = [(2, 32, 1.5)]
    rng = np.random.default_rng(0)
    rows = []
    for dim, N, alpha in cases:
        for mz in a.minimizers:
            for seed in a.seeds:
                t0 = time.perf_counter()
                res = jam(N, dim, alpha, dphis=dphis, seed=seed, minimizer=mz)
                wall = time.perf_counter() - t0
                t_onset = res.wall_time  # includes the ladder; split below
                worst_ratio, worst_rel = 0.0, 0.0
                for dphi, pk in res.packings.items():
                    fl, fmean = floor(pk, rng)
                    if pk.extra_attrs.get("unjammed", 0):
                        continue          # lost its contacts: flagged, never stored by `pack`
                    ratio = pk.extra_attrs["residual_abs"] / fl if fl > 0 else np.inf
                    worst_ratio = max(worst_ratio, ratio)
                    if dphi >= 1e-6:
                        worst_rel = max(worst_rel, pk.extra_attrs["residual"])
                on = res.onset
                rows.append(dict(dim=dim, N=N, alpha=alpha, minimizer=mz, seed=seed,
                                 phi_J=on.phi_J, steps=res.steps, wall=wall,
                                 res_onset=on.extra_attrs["residual"],
                                 worst_rel=worst_rel, worst_floor_ratio=worst_ratio,
                                 z=on.extra_attrs["z"], n_r=on.extra_attrs["n_rattlers"]))
                r = rows[-1]
                print(f"{dim}D N={N} alpha={alpha} {mz} seed {seed}: phi_J={r['phi_J']:.8f} "
                      f"{r['steps']} protocol steps, {wall:.1f} s, worst residual/floor "
                      f"{worst_ratio:.2f}, worst rel. residual (dphi>=1e-6) {worst_rel:.1e}",
                      flush=True)
    lines = [f"machine: {platform.machine()}, {os.cpu_count()} cores; dphi ladder {dphis}", "",
             "| dim | N | alpha | minimiser | seed | phi_J | z | N_r | protocol steps | wall (s) | "
             "rel. residual at onset | worst rel. residual, dphi >= 1e-6 | worst residual / floor |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['dim']}D | {r['N']} | {r['alpha']} | {r['minimizer']} | {r['seed']} | "
                     f"{r['phi_J']:.8f} | {r['z']:.3f} | {r['n_r']} | {r['steps']} | "
                     f"{r['wall']:.1f} | {r['res_onset']:.1e} | {r['worst_rel']:.1e} | "
                     f"{r['worst_floor_ratio']:.2f} |")
    text = "\n".join(lines)
    print(text)
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, f"pack{a.tag}.md"), "w") as fh:
        fh.write(text + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, mz in enumerate(a.minimizers):
        x = [r["worst_floor_ratio"] for r in rows if r["minimizer"] == mz]
        y = [r["wall"] for r in rows if r["minimizer"] == mz]
        ax.scatter(x, y, label=mz, color=f"C{k}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("worst final residual / round-off floor (over onset + ladder)")
    ax.set_ylabel("wall time to onset + ladder (s)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    png = os.path.join(OUT, f"pack{a.tag}.png")
    fig.savefig(png + ".tmp.png", dpi=120)
    os.replace(png + ".tmp.png", png)
    print(f"chart: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
