"""./run bench quartic: precision of Delta V along modes, and the quartic response (issue 5).

1. Precision chart (docs/figures/quartic_precision.png): relative error of Delta V against delta
   for the overlap method (ellipslepc.quartic) and for the naive difference of totals, both
   against a 50-digit decimal evaluation of the same configurations, with the error estimate
   dV_error; a low-band and an upper-band mode of a 2D alpha = 1.1 packing at dphi = 1e-7.
2. Response chart (docs/figures/quartic_response.png): Delta V / N (fixed network, even part)
   against delta for the low band and some upper modes of the alpha = 1.1 packing and the lowest
   modes of a disk packing, and the free network for the low band.
3. Numbers (stdout and benchmarks/out/quartic.md): delta* over the low band for a dphi ladder,
   fitted local exponents, the cubic term, the H/S decomposition.
Options: --n 32 (particles), --seed 1.
"""
import argparse
import os
import sys
import time

import numpy as np

from ellipslepc.analysis import quartic as q
from ellipslepc.relax import jam

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "benchmarks", "out")
FIG = os.path.join(ROOT, "docs", "figures")
DPHI = (1e-7, 1e-6, 1e-5, 1e-4)


def even(D):
    return 0.5 * (D["dV_fixed"] + D["dV_fixed_neg"])


def local_slope(D):
    return np.gradient(np.log(np.abs(even(D))), np.log(D["delta"]), axis=1)


def precision(pk, m, lines):
    ref = q.Reference(pk, reach=0.05)
    bs = ref.delta_unit
    col = {int(k): c for c, k in enumerate(m.vector_index)}
    xs = np.logspace(-10, -2, 17)
    curves = {}
    for label, k in (("low band (mode %d)" % m.nontrivial[0], m.nontrivial[0]),
                     ("upper band (mode %d)" % m.nontrivial[m.n_quartic + 5],
                      m.nontrivial[m.n_quartic + 5])):
        ue = ref.mode_displacement(m.vectors[:, col[k]])
        eo, ed, ee = [], [], []
        for x in xs:
            u = x * bs * ue
            exact = q.reference_energy_change(ref, u)
            dV, err, _, _ = ref.energy_change(u, "fixed")
            dd = q.direct_energy_change(pk, u, "fixed")
            eo.append(abs(dV - exact) / abs(exact))
            ed.append(abs(dd - exact) / abs(exact))
            ee.append(err / abs(exact))
        curves[label] = (np.array(eo), np.array(ed), np.array(ee))
    lines.append("\n## Precision (alpha = 1.1, N = %d, dphi = 1e-7; vs 50-digit decimal)\n" % pk.N)
    lines.append("| delta / b_s | " + " | ".join(
        f"{lab}: overlap | direct | estimate" for lab in curves) + " |")
    lines.append("|---" * (1 + 3 * len(curves)) + "|")
    for t, x in enumerate(xs):
        row = [f"{x:.0e}"]
        for lab, (eo, ed, ee) in curves.items():
            row += [f"{eo[t]:.1e}", f"{ed[t]:.1e}", f"{ee[t]:.1e}"]
        lines.append("| " + " | ".join(row) + " |")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for (lab, (eo, ed, ee)), c in zip(curves.items(), ("C0", "C3")):
        ax.loglog(xs, np.maximum(eo, 1e-17), "o-", color=c, label=f"overlap method, {lab}")
        ax.loglog(xs, np.maximum(ed, 1e-17), "s--", color=c, mfc="none",
                  label=f"difference of totals, {lab}")
        ax.loglog(xs, ee, ":", color=c, label=f"error estimate dV_error, {lab}")
    ax.axhline(q.TRUST_RTOL, color="k", lw=0.6)
    ax.text(xs[0], q.TRUST_RTOL * 1.5, "trust threshold", fontsize=7)
    ax.set_xlabel(r"$\delta / (b_s\sqrt{m})$")
    ax.set_ylabel(r"relative error of $\Delta V$")
    ax.set_title(r"$\Delta V$ along modes, 2D $\alpha=1.1$, $\Delta\phi=10^{-7}$", fontsize=9)
    ax.legend(fontsize=6)
    fig.tight_layout()
    os.makedirs(FIG, exist_ok=True)
    fig.savefig(os.path.join(FIG, "quartic_precision.png"), dpi=120)
    plt.close(fig)
    return curves


def response_chart(r11, r10, m11):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axs = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    D = r11.datasets
    bs = r11.attrs["delta_unit_bs"]
    x = D["delta"] / bs
    ax = axs[0]
    for c in range(len(D["mode_index"])):
        ax.loglog(x, even(D)[c], "-", color="C0", lw=0.8,
                  label="quartic band (fixed network)" if c == 0 else None)
    for c in range(len(D["mode_index"])):
        ok = D["dV_free"][c] > 0
        ax.loglog(x[ok], D["dV_free"][c][ok], ":", color="C2", lw=0.8,
                  label="quartic band, free network (+delta)" if c == 0 else None)
    Du = r11.extra.datasets
    for c in range(len(Du["mode_index"])):
        ax.loglog(x, even(Du)[c], "--", color="C1", lw=0.8,
                  label="other modes (fixed network)" if c == 0 else None)
    ds = r11.attrs["delta_star_low"] / bs
    ax.axvline(ds, color="k", lw=0.8)
    y0 = np.nanmedian(even(D)[:, 0])
    ax.loglog(x, y0 * (x / x[0]) ** 2, "k-.", lw=0.6, label="slope 2")
    ax.loglog(x[x > ds], np.nanmedian(even(D)[:, -1]) * (x[x > ds] / x[-1]) ** 4, "k:", lw=0.8,
              label="slope 4")
    ax.set_title(rf"ellipses $\alpha=1.1$, N={r11.attrs['N']}, $\Delta\phi=10^{{-7}}$; "
                 rf"$\langle\delta^*\rangle$={ds:.2g} $b_s$", fontsize=9)
    ax.set_xlabel(r"$\delta / (b_s\sqrt{m})$")
    ax.set_ylabel(r"$\Delta V / N$ ($\epsilon$)")
    ax.legend(fontsize=7)
    ax = axs[1]
    D0 = r10.datasets
    x0 = D0["delta"] / r10.attrs["delta_unit_bs"]
    for c in range(len(D0["mode_index"])):
        ax.loglog(x0, even(D0)[c], "-", color="C3", lw=0.8,
                  label="disks, lowest modes (fixed network)" if c == 0 else None)
    ax.loglog(x0, np.nanmedian(even(D0)[:, 0]) * (x0 / x0[0]) ** 2, "k-.", lw=0.6,
              label="slope 2")
    ax.set_title(rf"disks, N={r10.attrs['N']}, $\Delta\phi=10^{{-7}}$", fontsize=9)
    ax.set_xlabel(r"$\delta / (b_s\sqrt{m})$")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(FIG, "quartic_response.png"), dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="./run bench quartic")
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    j11 = jam(a.n, 2, 1.1, dphis=DPHI, seed=a.seed)
    j10 = jam(a.n, 2, 1.0, dphis=(1e-7,), seed=a.seed)
    t_jam = time.perf_counter() - t0
    lines = [f"# ./run bench quartic (N = {a.n}, seed {a.seed}; jamming {t_jam:.0f} s)"]
    res = {}
    lines.append("\n## Low band against dphi (alpha = 1.1, fixed network)\n")
    lines.append("| dphi | n_quartic | <delta*>/b_s | <delta*>/(b_s dphi^1/2) | slope below delta*/30 "
                 "| slope 10..100 delta* | median c4 | median abs c3 | cubic/quadratic at delta* "
                 "| median H_i/omega_i^2 | median 1-abs(P0 m)^2 | median first opening / delta* "
                 "| modes with a new contact below 0.1 b_s | time (s) |")
    lines.append("|---" * 14 + "|")
    for x in DPHI:
        pk = j11.packings[x]
        m = q.modes_of(pk)
        t = time.perf_counter()
        r = q.analyse(pk, m, select="low")
        tt = time.perf_counter() - t
        res[x] = (pk, m, r)
        D = r.datasets
        bs = r.attrs["delta_unit_bs"]
        sl = local_slope(D)
        d = D["delta"]
        lo = [np.median(sl[c, (d < D["delta_star"][c] / 30) & (d >= D["delta_trusted_min"][c])])
              for c in range(len(D["mode_index"]))]
        hi = [np.median(sl[c, (d > 10 * D["delta_star"][c]) & (d < 100 * D["delta_star"][c])
                           & (d <= 0.1 * bs)])
              for c in range(len(D["mode_index"]))]
        cub = np.abs(D["c3"]) * D["delta_star"] / (0.5 * D["eigenvalue"] / pk.N)
        nnew = int(np.sum(np.isfinite(D["first_new_contact_delta"])))
        ds = r.attrs["delta_star_low"] / bs
        lines.append(
            f"| {x:g} | {r.attrs['n_quartic']} | {ds:.3g} | {ds / np.sqrt(x):.3g} "
            f"| {np.nanmedian(lo):.3f} | {np.nanmedian(hi):.3f} | {np.median(D['c4']):.3g} "
            f"| {np.median(np.abs(D['c3'])):.3g} | {np.median(cub):.2g} "
            f"| {np.median(D['h_projection'] / D['eigenvalue']):.2g} "
            f"| {np.median(D['null_defect']):.2g} "
            f"| {np.median(D['first_open_delta'] / D['delta_star']):.2g} | {nnew}/{len(lo)} "
            f"| {tt:.1f} |")
        print(lines[-1], file=sys.stderr, flush=True)
    pk, m, r11 = res[1e-7]
    # upper modes for contrast and their decomposition
    up = m.nontrivial[m.n_quartic: m.n_quartic + 40: 8]
    ru = q.analyse(pk, m, select=up)
    r11.extra = ru
    Du = ru.datasets
    lines.append("\n## Upper modes (alpha = 1.1, dphi = 1e-7)\n")
    lines.append("| mode | omega^2 | H_i/omega^2 | -S_i | delta*/b_s | first opening/b_s |")
    lines.append("|---|---|---|---|---|---|")
    bs = r11.attrs["delta_unit_bs"]
    for c in range(len(up)):
        lines.append(f"| {Du['mode_index'][c]} | {Du['eigenvalue'][c]:.3g} "
                     f"| {Du['h_projection'][c] / Du['eigenvalue'][c]:.6f} "
                     f"| {-Du['s_projection'][c]:.3g} | {Du['delta_star'][c] / bs:.3g} "
                     f"| {Du['first_open_delta'][c] / bs:.3g} |")
    pk5, m5, _ = res[1e-5]
    up5 = m5.nontrivial[m5.n_quartic: m5.n_quartic + 40: 8]
    col5 = {int(k): c for c, k in enumerate(m5.vector_index)}
    _, s5, _, _, _ = q.decomposition(pk5, np.stack([m5.vectors[:, col5[k]] for k in up5], 1))
    lines.append(f"\n-S_i of the upper modes: median {np.median(-Du['s_projection']):.3g} at "
                 f"dphi = 1e-7, {np.median(-s5):.3g} at 1e-5 (ratio "
                 f"{np.median(s5) / np.median(Du['s_projection']):.3g}; -S ~ dphi).")
    # disks
    pk0 = j10.packings[1e-7]
    m0 = q.modes_of(pk0)
    r10 = q.analyse(pk0, m0, select=m0.nontrivial[:6])
    D0 = r10.datasets
    sl0 = local_slope(D0)
    ok = (D0["delta"] >= np.nanmax(D0["delta_trusted_min"])) & (D0["delta"] <= 0.1 * r10.attrs["b_s"])
    lines.append("\n## Disks (alpha = 1, dphi = 1e-7, 6 lowest non-trivial modes)\n")
    lines.append(f"n_quartic = {m0.n_quartic}; local exponent over the trusted range up to 0.1 b_s: "
                 f"min {sl0[:, ok].min():.3f}, max {sl0[:, ok].max():.3f}; "
                 f"-S_i: max {(-D0['s_projection']).max():.3g} (all < 0: "
                 f"{bool(np.all(-D0['s_projection'] < 0))}); H_i/omega_i^2 median "
                 f"{np.median(D0['h_projection'] / D0['eigenvalue']):.4f}; first opening / b_s "
                 f"median {np.median(D0['first_open_delta']) / r10.attrs['b_s']:.2g}; first new "
                 f"contact / b_s median {np.nanmedian(D0['first_new_contact_delta']) / r10.attrs['b_s']:.2g}")
    response_chart(r11, r10, m)
    precision(pk, m, lines)
    lines.append(f"\nTotal wall time {time.perf_counter() - t0:.0f} s.")
    text = "\n".join(lines) + "\n"
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "quartic.md"), "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
