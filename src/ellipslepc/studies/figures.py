"""The paper's Figs. 5-20 from a study results file (the fits are in :mod:`.fits`).

One function per figure (fig05 ... fig20, extra_*) takes the :class:`study.Results` and a
directory and returns (files, note); a figure without data raises :class:`Skip` (the report
says why).  Units are the paper's: omega in sqrt(eps / (m b_s^2)) (sqrt(eigenvalue) x
omega_unit), H_i, S_i, omega^2 in eps / (m b_s^2), delta in b_s sqrt(m).

Each figure draws the paper's selection, as its caption states: the system size (N = 240 in
2D, 512 in 3D; Fig. 10a: 240), the compressions and the aspect ratios; a study without the
paper's value gets the nearest one it has, and the figure's note says so ("N = 64 (the paper:
240, not in the study)").  Only panels with data are drawn (a 2D-only study gets 2D-only
figures); legends sit beside the axes, never over the data.
"""
from __future__ import annotations

import math
import os
from typing import Dict

import numpy as np

from .. import spectra
from ..analysis import quartic
from ..io import atomic
from .pictures import draw_packing, mode_vector, record_packing
from .fits import (PAPER_N, at_N, dos_bins, dphi_range, dphi_in_range, dphis_with,
                   e0_table, ensemble_dos, ensemble_frequencies, ensemble_table, low_mid_T,
                   main, mean_sem, nearest, omegas, pick_N, pick_many, pooled_dos,
                   quartic_rows, rattler_fraction, same_dphi, sel, set_delta_star, values_of)

FIGURES = [f"fig{k:02d}" for k in range(5, 21)] + ["extra_phij_nz", "extra_packings",
                                                   "extra_rattlers", "extra_e0"]

#: the picture of the packings: dense modes up to this many degrees of freedom
PICTURE_DENSE_MAX = 3000


class Skip(Exception):
    """The study has no data for a figure (message: what is missing)."""


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plt.rcParams.update({"font.size": 9, "axes.titlesize": 9, "legend.fontsize": 7,
                         "figure.dpi": 110})
    return plt


def _save(fig, outdir, name):
    os.makedirs(outdir, exist_ok=True)
    files = []
    for ext in ("png", "pdf"):
        p = os.path.join(outdir, f"{name}.{ext}")
        with atomic.atomic_path(p, suffix="." + ext) as tmp:
            fig.savefig(tmp, bbox_inches="tight")
        files.append(p)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return files


STYLES = ["-", ":", "--", "-.", (0, (3, 1, 1, 1, 1, 1)), (0, (5, 1)), (0, (1, 1))]
COLORS = ["k", "tab:red", "tab:green", "tab:blue", "tab:purple", "tab:cyan", "tab:orange"]
MARKERS = ["o", "s", "D", "^", "v", "x", "+", "*"]
#: the paper's panel of each dimension in the 2D / 3D figures (Figs. 5, 14, 15): (a) 2D, (b) 3D
PANEL = {2: "a", 3: "b"}


# ------------------------------------------------------------------------------- data helpers


def _no_minor_labels(ax):
    from matplotlib.ticker import NullFormatter
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())


def _legend(ax, **kw):
    """The legend of `ax` to the right of its axes (constrained layout makes room): it never
    covers the data."""
    h, _ = ax.get_legend_handles_labels()
    if h:
        kw.setdefault("fontsize", 6)
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                  frameon=False, **kw)


def _figure(ncols=1, nrows=1, width=4.6, height=3.0, **kw):
    """A figure of nrows x ncols panels (width, height per panel, inches), constrained layout
    (room for the legends beside the axes); axes as a flat list."""
    plt = _plt()
    fig, axes = plt.subplots(nrows, ncols, figsize=(width * ncols, height * nrows),
                             squeeze=False, layout="constrained", **kw)
    return fig, list(axes.reshape(-1))


def _choice(what, got, want, fmt="g"):
    """'what = got', with the paper's value when the study lacks it (the figure's fallback)."""
    if got is None:
        return f"{what}: none"
    same = math.isclose(float(got), float(want), rel_tol=1e-6, abs_tol=0.0)
    return f"{what} = {got:{fmt}}" + ("" if same else f" (the paper: {want:{fmt}}, not in the "
                                                    "study)")


def _paper_N(recs, dim, want=None):
    """(N, records at N, note): the paper's system size of a figure (`want`, default PAPER_N of
    `dim`) or the study's nearest."""
    want = PAPER_N[dim] if want is None else want
    N = pick_N(recs, want)
    if N is None:
        return None, [], ""
    return N, at_N(recs, N), _choice("N", N, want)


def _paper_dphi(recs, want):
    """(dphi, note): the paper's compression `want` among the dphi > 0 of recs, else the
    nearest in log dphi."""
    d = nearest(dphis_with(recs), want, log_excess=False)
    return d, _choice("dphi", d, want)


def _paper_dphis(vals, wants):
    """The values of `vals` that are the paper's `wants` (every one of vals when none is), and
    a note."""
    got = [v for v in vals if any(same_dphi(v, w) for w in wants)]
    if got:
        miss = [w for w in wants if not any(same_dphi(v, w) for v in vals)]
        return got, "dphi " + ", ".join(f"{v:g}" for v in got) + (
            f" (the paper also {', '.join(f'{w:g}' for w in miss)}: not in the study)"
            if miss else "")
    return list(vals), "dphi " + ", ".join(f"{v:g}" for v in vals) + \
        f" (the paper: {', '.join(f'{w:g}' for w in wants)}, not in the study)"


def _slope_line(ax, x, y0, slope, style="k-", label=None, xr=None):
    """A reference line of `slope` through (x0, y0) on a log-log axis."""
    x = np.asarray(xr if xr is not None else x, dtype=float)
    x0 = x[0]
    ax.plot(x, y0 * (x / x0) ** slope, style, lw=0.8, label=label)


# ------------------------------------------------------------------------------- fits


# ------------------------------------------------------------------------------- figures

#: Figs. 6a, 7a (linear axes): the D(omega) scale is that of omega > this
LINEAR_OMEGA_MIN = 0.05


def _dos_panels(res, dim, targets, scale_disk, N_paper, dphi_paper, name, title, outdir):
    """Figs. 6, 7: the ensemble D(omega) at the paper's N and dphi for the paper's aspect
    ratios, (a) on linear axes, (b) log-log with omega_1, omega_2, omega_3 of alpha near
    1.001."""
    recs = main(res, dim)
    if not recs:
        raise Skip(f"no {dim}D packings in the main series")
    if not dphis_with(recs):
        raise Skip(f"no {dim}D packings above onset")
    N, recs, nN = _paper_N([r for r in recs if r.attrs["dphi"] > 0], dim, N_paper)
    d0, nd = _paper_dphi(recs, dphi_paper)
    recs = sel(recs, dphi=d0)
    alphas = pick_many(values_of(recs, "alpha"), targets)
    bins = dos_bins(res)
    fig, axes = _figure(2, width=4.4)
    plateau = []
    for k, a in enumerate(alphas):
        rr = sel(recs, alpha=a)
        edges, D = ensemble_dos(rr, bins)     # the D(omega) omega_1..3 are read off
        if edges is None:
            continue
        w = np.sqrt(edges[1:] * edges[:-1])
        if a == 1.0:
            D = D * scale_disk
        plateau.append(float(np.max(D[w > LINEAR_OMEGA_MIN], initial=0.0)))
        for ax in axes:
            ax.plot(w, np.where(D > 0, D, np.nan) if ax is axes[1] else D, ls=STYLES[k % 7],
                    color=COLORS[k % 7], label=f"alpha={a:g} ({len(rr)})")
    inset_a = nearest(values_of(recs, "alpha"), 1.001)
    axes[0].set_xlim(left=0.0)
    if plateau and max(plateau) > 0:
        # (a) on linear axes: D(omega) above LINEAR_OMEGA_MIN sets the scale (the low-frequency
        # peak of the ellipses, omega_1 ~ (dphi (alpha - 1))^1/2, goes off it)
        axes[0].set_ylim(0.0, 1.15 * max(plateau))
    axes[1].set_xscale("log")
    axes[1].set_yscale("log")
    for ax, lab in zip(axes, "ab"):
        ax.set_xlabel("omega")
        ax.set_ylabel("D(omega)")
        ax.set_title(f"({lab})")
    if inset_a is not None:
        wk = ensemble_frequencies(sel(recs, alpha=inset_a), bins)
        for key, m, ls in zip(("omega_1", "omega_2", "omega_3"), wk, (":", "--", "-.")):
            if np.isfinite(m):
                axes[1].axvline(m, color="0.5", ls=ls, lw=0.8,
                                label=f"{key} (alpha={inset_a:g})")
    for ax in axes:
        _legend(ax)
    fig.suptitle(title + f", N = {N}, dphi = {d0:g}")
    return _save(fig, outdir, name), f"{nN}, {nd}, alpha = {', '.join(f'{a:g}' for a in alphas)}"


def fig05(res, outdir):
    panels = []
    for dim in (2, 3):
        rr = [r for r in main(res, dim) if r.attrs["dphi"] == 0]
        if rr:
            panels.append((dim,) + _paper_N(rr, dim))
    if not panels:
        raise Skip("no onset packings in the main series")
    fig, axes = _figure(len(panels), width=4.2)
    notes = []
    for ax, (dim, N, rr, nN) in zip(axes, panels):
        lab = PANEL[dim]
        zi = 6 if dim == 2 else 10
        ax.axhline(zi, ls="--", color="k", lw=0.8, label=f"z_iso = {zi}")
        xs, ms, es = [], [], []
        for a in values_of(rr, "alpha"):
            m, e, _ = mean_sem([r.attrs["z"] for r in sel(rr, alpha=a)])
            xs.append(a)
            ms.append(m)
            es.append(0 if not np.isfinite(e) else e)
        ax.errorbar(xs, ms, yerr=es, fmt="o-", ms=4, color="tab:blue", label="onset")
        ax.set_xlabel("alpha")
        ax.set_ylabel("z")
        ax.set_title(f"({lab}) {dim}D, N = {N}")
        _legend(ax)
        notes.append(f"{dim}D {nN}")
    return _save(fig, outdir, "fig05"), "z at jamming onset vs alpha (mean +- s.e.m.); " + \
        "; ".join(notes)


def fig06(res, outdir):
    # Fig. 6: N = 240, dphi = 1e-8, alpha = 1, 1.001, 1.05, 2
    return _dos_panels(res, 2, [1.0, 1.001, 1.05, 2.0], 2 / 3, 240, 1e-8, "fig06",
                       "D(omega), 2D ellipses (alpha = 1 scaled by 2/3)", outdir)


def fig07(res, outdir):
    # Fig. 7: N = 512, dphi = 1e-6, alpha = 1, 1.001, 1.005, 1.2
    return _dos_panels(res, 3, [1.0, 1.001, 1.005, 1.2], 3 / 5, 512, 1e-6, "fig07",
                       "D(omega), 3D prolate ellipsoids (alpha = 1 scaled by 3/5)", outdir)


def fig08(res, outdir):
    # Fig. 8: N = 240, alpha = 1.05 and 2, dphi = 1e-7, 1e-5, 1e-3, 1e-2
    recs = [r for r in main(res, 2) if r.attrs["dphi"] > 0]
    if not recs:
        raise Skip("no 2D packings above onset")
    N, recs, nN = _paper_N(recs, 2)
    alphas = pick_many(values_of(recs, "alpha"), [1.05, 2.0])
    alphas = [a for a in alphas if a > 1]
    if not alphas:
        raise Skip("no 2D ellipse packings")
    fig, axes = _figure(len(alphas), width=4.2)
    notes = []
    for ax, a, lab in zip(axes, alphas, "ab"):
        rr = sel(recs, alpha=a)
        dps, nd = _paper_dphis(dphis_with(rr), [1e-7, 1e-5, 1e-3, 1e-2])
        for k, d in enumerate(dps):
            w, D = pooled_dos(sel(rr, dphi=d))
            if w is not None:
                ax.plot(w, np.where(D > 0, D, np.nan), ls=STYLES[k % 7], color=COLORS[k % 7],
                        label=f"dphi={d:g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("omega")
        ax.set_ylabel("D(omega)")
        ax.set_title(f"({lab}) N = {N}, alpha = {a:g}")
        _legend(ax)
        notes.append(f"alpha = {a:g}: {nd}")
    return _save(fig, outdir, "fig08"), f"{nN}; " + "; ".join(notes)


def _freq_panels(res, dim, N_a, dphi_a, N_b, name, outdir):
    """Figs. 9, 10: (a) omega_1..3 of each set at (N_a, dphi_a) vs alpha - 1; (b)
    omega_1 / dphi^1/2 at N_b for each dphi of the paper's range (fits.dphi_range)."""
    recs = [r for r in main(res, dim) if r.attrs["alpha"] > 1 and r.attrs["dphi"] > 0]
    if not recs:
        raise Skip(f"no {dim}D ellipse packings above onset")
    fig, axes = _figure(2, width=4.3)
    bins = dos_bins(res)
    # (a) one point per (alpha, dphi) set: omega_1..3 of the set's ensemble D(omega) (Sec. III A)
    Na, ra, nNa = _paper_N(recs, dim, N_a)
    d0, nda = _paper_dphi(ra, dphi_a)
    s0 = sorted(ensemble_table(sel(ra, dphi=d0), bins), key=lambda s: s["alpha"])
    x = np.array([s["alpha"] - 1 for s in s0])
    for key, mk in (("omega_1", "o"), ("omega_2", "s"), ("omega_3", "D")):
        y = np.array([s[key] for s in s0])
        if key != "omega_1":   # tracked only where omega_2 < omega_3 (Sec. III A)
            y = np.where([s["omega_2"] < s["omega_3"] for s in s0], y, np.nan)
        axes[0].plot(x, y, mk, ms=4, mfc="none", label=key)
    fin = np.isfinite(x) & (x > 0)
    if fin.any():
        xr = np.array([x[fin].min(), x[fin].max()])
        w3 = [s["omega_3"] for s in s0]
        y0 = np.nanmax(w3) if np.isfinite(np.nanmax(w3 + [np.nan])) else 1e-1
        _slope_line(axes[0], xr, y0 * (xr[0] / xr[1]) ** 0.5, 0.5, "k-", "slope 1/2", xr)
        _slope_line(axes[0], xr, y0 * 0.3 * xr[0] / xr[1], 1.0, "k--", "slope 1", xr)
    axes[0].set_title(f"(a) N = {Na}, dphi = {d0:g}")
    # (b) omega_1 / dphi^1/2 for each dphi of the paper's range
    Nb, rb, nNb = _paper_N(recs, dim, N_b)
    lo, hi = dphi_range(res, dim)
    dps = [d for d in dphis_with(rb) if dphi_in_range(d, lo, hi)]
    ndb = f"dphi {lo:g} ... {hi:g}"
    if not dps:
        dps = dphis_with(rb)
        ndb = f"every dphi (none in the paper's {lo:g} ... {hi:g})"
    sets = ensemble_table([r for r in rb if any(same_dphi(r.attrs["dphi"], d) for d in dps)],
                          bins)
    for k, d in enumerate(dps):
        ss = sorted([s for s in sets if same_dphi(s["dphi"], d)], key=lambda s: s["alpha"])
        axes[1].plot([s["alpha"] - 1 for s in ss], [s["omega_1"] / math.sqrt(d) for s in ss],
                     MARKERS[k % 8], mfc="none", ms=4, label=f"dphi={d:g}")
    xb = np.array([s["alpha"] - 1 for s in sets])
    m1 = np.array([s["omega_1"] / math.sqrt(s["dphi"]) for s in sets])
    okb = np.isfinite(m1) & (m1 > 0) & (xb > 0)
    if okb.any():
        xr = np.array([xb[okb].min(), xb[okb].max()])
        y0 = float(np.median(m1[okb]))
        _slope_line(axes[1], xr, y0 * (xr[0] / xr[1]) ** 0.25, 0.5, "k-", "slope 1/2", xr)
    axes[1].set_title(f"(b) N = {Nb}")
    axes[0].set_ylabel("omega_1, omega_2, omega_3")
    axes[1].set_ylabel("omega_1 / dphi^1/2")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("alpha - 1")
        _legend(ax)
    return _save(fig, outdir, name), (f"{dim}D; (a) {nNa}, {nda}, {len(s0)} sets; (b) {nNb}, "
                                      f"{ndb}, {len(sets)} (alpha, dphi) sets; omega_k of "
                                      "each set's ensemble D(omega)")


def fig09(res, outdir):
    # Fig. 9: (a) N = 240, dphi = 1e-8; (b) N = 240, dphi = 1e-7 ... 1e-2
    return _freq_panels(res, 2, 240, 1e-8, 240, "fig09", outdir)


def fig10(res, outdir):
    # Fig. 10: (a) N = 240, dphi = 1e-6; (b) N = 512, dphi = 1e-6 ... 1e-4
    return _freq_panels(res, 3, 240, 1e-6, 512, "fig10", outdir)


def fig11(res, outdir):
    # Fig. 11: N = 240, alpha = 1.05, dphi = 1e-5, 1e-3, 1e-2; omega_tol: the lowest frequency
    # of M at alpha = 1.05 and the smallest compression (dphi = 1e-8)
    recs = [r for r in main(res, 2) if r.attrs["dphi"] > 0 and "h_eigenvalues" in r.data]
    a = nearest([v for v in values_of(recs, "alpha") if v > 1], 1.05)
    if a is None:
        raise Skip("no 2D ellipse packings with H eigenvalues")
    N, rr, nN = _paper_N(sel(recs, alpha=a), 2)
    fig, axes = _figure(1, width=4.6)
    ax = axes[0]
    dps, nd = _paper_dphis(dphis_with(rr), [1e-5, 1e-3, 1e-2])
    for k, d in enumerate(dps):
        vals = []
        for r in sel(rr, dphi=d):
            h = np.asarray(r["h_eigenvalues"], dtype=float)
            vals.append(np.sqrt(np.clip(h, 0, None)) * r.attrs["omega_unit"])
        allv = np.concatenate(vals)
        top = allv.max()
        vals = [np.maximum(v, 1e-12 * top) for v in vals]   # exact zeros: pinned at 1e-12 max
        w, D = pooled_dos(None, values=vals)
        if w is not None:
            ax.plot(w, np.where(D > 0, D, np.nan), ls=STYLES[(k + 1) % 7],
                    color=COLORS[(k + 1) % 7], label=f"dphi={d:g}")
    d0 = dphis_with(rr)[0]
    wtol = min(float(np.min(omegas(r)[omegas(r) > 0])) for r in sel(rr, dphi=d0))
    ax.axvline(wtol, color="k", lw=1, label=f"omega_tol (dphi={d0:g})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("omega_h")
    ax.set_ylabel("D(omega_h)")
    ax.set_title(f"stiffness matrix H, 2D, N = {N}, alpha = {a:g}")
    _legend(ax)
    return _save(fig, outdir, "fig11"), (f"{_choice('alpha', a, 1.05)}, {nN}, {nd}; "
                                         f"omega_tol at {_choice('dphi', d0, 1e-8)}; exact "
                                         "zeros of H pinned at 1e-12 max")


def _hs(r):
    nt = ~np.asarray(r["trivial"], dtype=bool)
    u2 = float(r.attrs["omega_unit"]) ** 2
    w2 = np.asarray(r["eigenvalues"])[nt] * u2
    return w2, np.asarray(r["h_projection"])[nt] * u2, -np.asarray(r["s_projection"])[nt] * u2


def fig12(res, outdir):
    recs = main(res, 2)
    a = nearest([v for v in values_of(recs, "alpha") if v > 1], 1.05)
    if a is None:
        raise Skip("no 2D ellipse packings")
    rr = [r for r in sel(recs, alpha=a) if r.attrs["dphi"] > 0 and "h_projection" in r.data]
    if not rr:
        raise Skip("no H/S projections")
    # Fig. 12: N = 240, alpha = 1.05, dphi = 1e-6, 1e-5, 1e-4, 1e-3
    N, rr, nN = _paper_N(rr, 2)
    dps, nd = _paper_dphis(dphis_with(rr), [1e-6, 1e-5, 1e-4, 1e-3])
    fig, axes = _figure(2, 2, width=4.3)
    axes = np.array(axes).reshape(2, 2)
    for k, d in enumerate(dps):
        for r in sel(rr, dphi=d):
            w2, H, mS = _hs(r)
            nq = int(r.attrs["n_quartic"])
            kw = dict(marker=MARKERS[k % 8], ls="none", ms=3, mfc="none", color=COLORS[k % 7])
            lab = f"dphi={d:g}" if r is sel(rr, dphi=d)[0] else None
            axes[0, 0].plot(w2[nq:], H[nq:], label=lab, **kw)
            axes[0, 1].plot(w2[nq:], mS[nq:] / d, label=lab, **kw)
            axes[1, 0].plot(w2[:nq], mS[:nq], label=lab, **kw)
            axes[1, 1].plot(w2[:nq] / d, H[:nq] / d ** 2, label=lab, **kw)
    for ax in (axes[0, 0], axes[1, 0]):
        lim = np.array(ax.get_xlim())
        ax.plot(lim, lim, "k-", lw=0.8, label="y = omega^2")
    axes[0, 0].set_ylabel("H_i")
    axes[0, 1].set_ylabel("-S_i / dphi")
    axes[1, 0].set_ylabel("-S_i")
    axes[1, 1].set_ylabel("H_i / dphi^2")
    axes[0, 0].set_title("(a) intermediate + high bands")
    axes[0, 1].set_title("(a, inset) intermediate + high bands")
    axes[1, 0].set_title("(b) low band")
    axes[1, 1].set_title("(b, inset) low band")
    for ax, xl in zip(axes.flat, ["omega^2", "omega^2", "omega^2", "omega^2 / dphi"]):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xl)
        _legend(ax)
    fig.suptitle(f"2D, N = {N}, alpha = {a:g}")
    return _save(fig, outdir, "fig12"), f"{_choice('alpha', a, 1.05)}, {nN}, {nd}"


def fig13(res, outdir):
    # Fig. 13: N = 240 disks, dphi = 1e-6, 1e-5, 1e-4, 1e-3
    rr = [r for r in sel(main(res, 2), alpha=1.0) if r.attrs["dphi"] > 0]
    if not rr:
        raise Skip("no 2D disk packings (alpha = 1) above onset")
    N, rr, nN = _paper_N(rr, 2)
    dps, nd = _paper_dphis(dphis_with(rr), [1e-6, 1e-5, 1e-4, 1e-3])
    rr = [r for r in rr if any(same_dphi(r.attrs["dphi"], d) for d in dps)]
    fig, axes = _figure(2, width=4.2)
    for k, d in enumerate(dps):
        for j, r in enumerate(sel(rr, dphi=d)):
            w2, H, mS = _hs(r)
            kw = dict(marker=MARKERS[k % 8], ls="none", ms=3, mfc="none", color=COLORS[k % 7],
                      label=f"dphi={d:g}" if j == 0 else None)
            axes[0].plot(w2, H, **kw)
            axes[1].plot(w2, mS / d, **kw)
    lim = np.array(axes[0].get_xlim())
    axes[0].plot(lim, lim, "k-", lw=0.8, label="H = omega^2")
    axes[0].set_yscale("log")
    axes[1].set_yscale("symlog", linthresh=1e-2)
    axes[0].set_ylabel("H_i")
    axes[1].set_ylabel("-S_i / dphi")
    for ax, lab in zip(axes, "ab"):
        ax.set_xscale("log")
        ax.set_xlabel("omega^2")
        ax.set_title(f"({lab}) disks, 2D, N = {N}")
        _legend(ax)
    n_neg = sum(int(np.sum(_hs(r)[2] < 0)) for r in rr)
    n_all = sum(len(_hs(r)[2]) for r in rr)
    return _save(fig, outdir, "fig13"), f"{nN}, {nd}; -S_i < 0 for {n_neg} of {n_all} modes"


def _quartic_recs(res, dim):
    return [r for r in main(res, dim) if "quartic_mode_index" in r.data]


def _qd0(recs):
    """The smallest dphi > 0 among recs (0 = onset if there is no other)."""
    pos = [r.attrs["dphi"] for r in recs if r.attrs["dphi"] > 0]
    return min(pos) if pos else 0.0


def _quartic_panels(res, alpha_ok):
    """[(dim, N, records, note)] of the dims with quartic data (records with alpha_ok(alpha)),
    at the paper's N (Figs. 14, 15: 240 in 2D, 512 in 3D)."""
    out = []
    for dim in (2, 3):
        qr = [r for r in _quartic_recs(res, dim) if alpha_ok(r.attrs["alpha"])]
        if qr:
            out.append((dim,) + _paper_N(qr, dim))
    return out


def fig14(res, outdir):
    # Fig. 14: (a) N = 240 disks and ellipses, (b) N = 512 spheres and prolate ellipsoids,
    # alpha = 1.1, dphi = 1e-7
    panels = _quartic_panels(res, lambda a: True)
    if not panels:
        raise Skip("no quartic response in the study")
    fig, axes = _figure(len(panels), width=4.4)
    drawn, notes = [], []
    for ax, (dim, N, qr, nN) in zip(axes, panels):
        lab = PANEL[dim]
        d0, nd = _paper_dphi(qr, 1e-7)
        if d0 is None:
            d0, nd = 0.0, "dphi = 0 (the paper: 1e-07, not in the study)"
        qr = sel(qr, dphi=d0)
        choices = [1.0] + pick_many([v for v in values_of(qr, "alpha") if v > 1], [1.1])
        for k, a in enumerate(a for a in choices if sel(qr, alpha=a)):
            r = sel(qr, alpha=a)[0]
            rows = quartic_rows(r)
            q = min(rows, key=lambda x: x["mode"])
            ok = q["fixed"] > 0
            ax.plot(q["delta"][ok], q["fixed"][ok], ["-", "--"][k % 2], color="k",
                    label=(("disks" if dim == 2 else "spheres") if a == 1 else f"alpha={a:g}")
                    + f" (mode {q['mode']})")
            drawn.append(f"{dim}D alpha={a:g}")
        ax.set_title(f"({lab}) {dim}D, N = {N}, dphi = {d0:g}")
        xr = np.array([1e-8, 1e-3])
        _slope_line(ax, xr, 1e-20, 2, "k-.", "slope 2", xr)
        _slope_line(ax, xr, 1e-28, 4, "k:", "slope 4", xr)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("delta")
        ax.set_ylabel("Delta V / N")
        _legend(ax)
        notes.append(f"{dim}D {nN}, {nd}")
    return _save(fig, outdir, "fig14"), "lowest non-trivial mode, fixed contact network: " + \
        ", ".join(drawn) + "; " + "; ".join(notes)


#: Fig. 15 insets: the compressions of the paper, 2D (1e-8 ... 1e-4) and 3D (1e-6 ... 1e-4)
FIG15_INSET_DPHI = {2: [1e-8, 1e-7, 1e-6, 1e-5, 1e-4], 3: [1e-6, 1e-5, 1e-4]}
#: and their markers (circles, squares, diamonds, triangles, pluses)
FIG15_MARKERS = {1e-8: "o", 1e-7: "s", 1e-6: "D", 1e-5: "^", 1e-4: "+"}


def fig15(res, outdir):
    # Fig. 15: (a) N = 240 ellipses, (b) N = 512 prolate ellipsoids, alpha = 1.1, dphi = 1e-7;
    # insets: <delta*> / dphi^1/2 vs alpha - 1 at the paper's dphi (FIG15_INSET_DPHI)
    panels = _quartic_panels(res, lambda a: a > 1)
    if not panels:
        raise Skip("no quartic response of ellipse/ellipsoid packings")
    fig, axes = _figure(len(panels), width=4.8, height=3.3)
    drawn = []
    for ax, (dim, N, qr, nN) in zip(axes, panels):
        lab = PANEL[dim]
        a = nearest(values_of(qr, "alpha"), 1.1)
        d0, nd = _paper_dphi(sel(qr, alpha=a), 1e-7)
        if d0 is None:
            d0, nd = 0.0, "dphi = 0 (the paper: 1e-07, not in the study)"
        r = sel(qr, alpha=a, dphi=d0)[0]
        for q in quartic_rows(r):
            ok = q["fixed"] > 0
            ax.plot(q["delta"][ok], q["fixed"][ok], "-" if q["band"] else "--", lw=0.8,
                    color="k" if q["band"] else "tab:red")
        ax.plot([], [], "k-", label="quartic modes")
        ax.plot([], [], "--", color="tab:red", label="other modes")
        ds = r.attrs.get("delta_star_low", math.nan)
        if np.isfinite(ds):
            ax.axvline(ds, color="k", lw=1.2, label=f"delta* = {ds:.2g}")
        xr = np.array([1e-8, 1e-3])
        _slope_line(ax, xr, 1e-20, 2, "k:", "slope 2", xr)
        _slope_line(ax, xr, 1e-28, 4, "k-.", "slope 4", xr)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("delta")
        ax.set_ylabel("Delta V / N")
        ax.set_title(f"({lab}) {dim}D, N = {N}, alpha = {a:g}, dphi = {d0:g}")
        ins = ax.inset_axes([0.62, 0.1, 0.35, 0.35])
        qp = [x for x in qr if x.attrs["dphi"] > 0]
        dps, ndi = _paper_dphis(dphis_with(qp), FIG15_INSET_DPHI[dim])
        qp = [x for x in qp if any(same_dphi(x.attrs["dphi"], d) for d in dps)]
        for k, d in enumerate(dps):
            rr = sel(qp, dphi=d)
            al = values_of(rr, "alpha")
            # <delta*>: the mean over every analysed quartic-band mode of the set
            m = [set_delta_star(sel(rr, alpha=b))[0] / math.sqrt(d) for b in al]
            mk = next((v for w, v in FIG15_MARKERS.items() if same_dphi(w, d)),
                      MARKERS[k % 8])
            ins.plot(np.array(al) - 1, m, mk, ms=3, mfc="none", color="k")
            ax.plot([], [], mk, ms=3, mfc="none", color="k", ls="none",
                    label=f"inset: dphi={d:g}")
        allx = np.array([x.attrs["alpha"] - 1 for x in qp])
        ally = np.array([x.attrs["delta_star_low"] / math.sqrt(x.attrs["dphi"]) for x in qp])
        ok = np.isfinite(ally) & (ally > 0)
        if ok.any() and len(allx):
            xr2 = np.array([allx.min(), allx.max()])
            _slope_line(ins, xr2, np.nanmedian(ally[ok]), -0.25, "k-", None, xr2)
        ins.set_xscale("log")
        ins.set_yscale("log")
        ins.set_xlabel("alpha-1", fontsize=6)
        ins.set_ylabel("delta*/dphi^1/2", fontsize=6)
        ins.tick_params(labelsize=5)
        _no_minor_labels(ins)
        _legend(ax)
        drawn.append(f"{dim}D {nN}, {_choice('alpha', a, 1.1)}, {nd}; inset {ndi}")
    return _save(fig, outdir, "fig15"), "; ".join(drawn)


def _T_panels(res, dim, sets, slope, N_paper, dphi_paper, name, outdir):
    """Figs. 16, 17: T vs omega at the paper's N and dphi for two sets of aspect ratios; inset
    <T> of the low and intermediate bands vs alpha - 1."""
    recs = [r for r in main(res, dim) if r.attrs["dphi"] > 0 and r.attrs["alpha"] > 1]
    if not recs:
        raise Skip(f"no {dim}D ellipse packings above onset")
    N, recs, nN = _paper_N(recs, dim, N_paper)
    d0, nd = _paper_dphi(recs, dphi_paper)
    recs = sel(recs, dphi=d0)
    fig, axes = _figure(2, width=4.4)
    for ax, targets, lab in zip(axes, sets, "ab"):
        for k, a in enumerate(pick_many(values_of(recs, "alpha"), targets)):
            rr = sel(recs, alpha=a)
            om = np.concatenate([omegas(r) for r in rr])
            T = np.concatenate([np.asarray(r["translational"])[~np.asarray(r["trivial"],
                                                                           dtype=bool)]
                                for r in rr])
            o = np.argsort(om)
            om, T = om[o], T[o]
            pos = om > 0
            edges = np.logspace(np.log10(om[pos].min()), np.log10(om.max()) + 1e-9, 41)
            idx = np.digitize(om, edges) - 1
            c = [(math.sqrt(edges[i] * edges[i + 1]), T[idx == i].mean()) for i in range(40)
                 if np.any(idx == i)]
            c = np.array(c)
            ax.plot(c[:, 0], c[:, 1], ls=STYLES[k % 7], color=COLORS[k % 7], label=f"alpha={a:g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("omega")
        ax.set_ylabel("T")
        ax.set_title(f"({lab}) {dim}D, N = {N}, dphi = {d0:g}")
    ins = axes[1].inset_axes([0.1, 0.55, 0.35, 0.4])
    al = values_of(recs, "alpha")
    lo = [mean_sem([low_mid_T(r)[0] for r in sel(recs, alpha=a)])[0] for a in al]
    mid = [mean_sem([low_mid_T(r)[1] for r in sel(recs, alpha=a)])[0] for a in al]
    x = np.array(al) - 1
    ins.plot(x, lo, "s", ms=3, mfc="none", color="k")
    ins.plot(x, mid, "o", ms=3, mfc="none", color="tab:red")
    lo = np.array(lo)
    if np.isfinite(lo).any() and (x > 0).any():
        xr = np.array([x.min(), x.max()])
        _slope_line(ins, xr, np.nanmin(lo[lo > 0]) if (lo > 0).any() else 1e-6, slope, "k-",
                    None, xr)
    ins.set_xscale("log")
    ins.set_yscale("log")
    ins.set_xlabel("alpha-1", fontsize=6)
    ins.set_ylabel("<T>", fontsize=6)
    ins.tick_params(labelsize=5)
    _no_minor_labels(ins)
    axes[1].plot([], [], "s", ms=3, mfc="none", color="k", label="inset: low band")
    axes[1].plot([], [], "o", ms=3, mfc="none", color="tab:red",
                 label="inset: intermediate band")
    axes[1].plot([], [], "k-", lw=0.8, label=f"inset: slope {slope:g}")
    for ax in axes:
        _legend(ax)
    return _save(fig, outdir, name), f"{nN}, {nd}; inset: low band (squares), " \
                                     f"intermediate band (circles), slope {slope:g}"


def fig16(res, outdir):
    # Fig. 16: N = 240 ellipses, dphi = 1e-7
    return _T_panels(res, 2, ([1.05, 1.2, 1.5, 2.0, 4.0], [1.001, 1.002, 1.005, 1.01, 1.02, 1.05]),
                     1.5, 240, 1e-7, "fig16", outdir)


def fig17(res, outdir):
    # Fig. 17: N = 512 prolate ellipsoids, dphi = 1e-6
    return _T_panels(res, 3, ([1.01, 1.05, 1.1, 1.2, 1.5], [1.001, 1.002, 1.005, 1.01, 1.02, 1.05]),
                     1.25, 512, 1e-6, "fig17", outdir)


def _variant_dos(ax, recs, title):
    labels = []
    for r in recs:
        if r.attrs["variant"] not in labels:
            labels.append(r.attrs["variant"])
    for k, lab in enumerate(labels):
        rr = [r for r in recs if r.attrs["variant"] == lab]
        w, D = pooled_dos(rr, bins=30)
        if w is not None:
            ax.plot(w, np.where(D > 0, D, np.nan), ls=STYLES[k % 7], color=COLORS[k % 7], label=f"{lab} ({len(rr)})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("omega")
    ax.set_ylabel("D(omega)")
    ax.set_title(title)
    _legend(ax)


def fig18(res, outdir):
    # Fig. 18: (a) series fig18a (N = 30, alpha = 1.05, dphi = 1e-7), (b) series fig18b
    # (N = 12, alpha = 1.05, dphi = 1e-5); only the panels whose series the study has
    panels = []
    for s, lab in (("fig18a", "a"), ("fig18b", "b")):
        rr = [r for r in res.records if r.attrs.get("series") == s and r.attrs["dphi"] > 0]
        if rr:
            panels.append((s, lab, rr))
    if not panels:
        raise Skip("no series fig18a / fig18b in the study")
    fig, axes = _figure(len(panels), width=4.6)
    notes = []
    for ax, (s, lab, rr) in zip(axes, panels):
        N, a, d = rr[0].attrs["N"], rr[0].attrs["alpha"], rr[0].attrs["dphi"]
        _variant_dos(ax, rr, f"({lab}) N = {N}, alpha = {a:g}, dphi = {d:g}")
        notes.append(f"{s}: {len(rr)} packings")
        for v in sorted({r.attrs["variant"] for r in rr}):
            kn = [float(r.attrs.get("md_kinetic", math.nan)) for r in rr
                  if r.attrs["variant"] == v]
            kn = [k for k in kn if math.isfinite(k)]
            if kn:     # damped MD: the K/N reached, and the stops at the round-off floor
                nf = sum(int(r.attrs.get("md_floor", 0)) for r in rr if r.attrs["variant"] == v)
                notes.append(f"{v}: K/N reached {min(kn):.1e}..{max(kn):.1e}"
                             + (f", {nf} of {len(kn)} at the round-off floor (K_tol not "
                                "reachable in double precision)" if nf else ""))
    missing = [s for s in ("fig18a", "fig18b") if s not in [p[0] for p in panels]]
    if missing:
        notes.append(f"no series {', '.join(missing)} in the study")
    return _save(fig, outdir, "fig18"), "; ".join(notes)


def fig19(res, outdir):
    # Fig. 19: alpha = 1.05, dphi = 1e-7, N = 30, 120, 240, 960 (series fig19)
    rr = [r for r in res.records if r.attrs.get("series") == "fig19" and r.attrs["dphi"] > 0]
    if not rr:
        raise Skip("no series fig19 in the study")
    a = nearest(values_of(rr, "alpha"), 1.05)
    rr = sel(rr, alpha=a)
    d, nd = _paper_dphi(rr, 1e-7)
    rr = sel(rr, dphi=d)
    fig, axes = _figure(1, width=4.6)
    ax = axes[0]
    counts = []
    for k, N in enumerate(sorted(set(int(r.attrs["N"]) for r in rr))):
        x = [r for r in rr if int(r.attrs["N"]) == N]
        ns = len({r.attrs.get("seed") for r in x})
        counts.append(f"N = {N}: {ns} seed{'s' if ns != 1 else ''}")
        w, D = pooled_dos(x, bins=30)
        if w is not None:
            ax.plot(w, np.where(D > 0, D, np.nan), ls=STYLES[k % 7], color=COLORS[k % 7], label=f"N={N} ({len(x)})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("omega")
    ax.set_ylabel("D(omega)")
    ax.set_title(f"2D, alpha = {a:g}, dphi = {d:g}")
    _legend(ax)
    return _save(fig, outdir, "fig19"), (f"{_choice('alpha', a, 1.05)}, {nd}; "
                                         + ", ".join(counts))


def fig20(res, outdir):
    """Fig. 20 (App. A): the series "fig20" (the paper's N = 240, alpha = 1.002, dphi = 1e-8,
    with modes spread across the quartic band, quartic_spread), else the main series nearest
    to it.  Four of the analysed band modes: those whose first new contact forms below their
    delta* (evenly spaced among them), filled up with the others; the note says how many."""
    plt = _plt()
    qr = [r for r in main(res, 2, series="fig20") if "quartic_mode_index" in r.data]
    qr = qr or [r for r in _quartic_recs(res, 2) if r.attrs["alpha"] > 1]
    if not qr:
        raise Skip("no 2D quartic response")
    a = nearest(values_of(qr, "alpha"), 1.002)
    d0 = _qd0(sel(qr, alpha=a))
    r = sel(qr, alpha=a, dphi=d0)[0]
    band = [q for q in quartic_rows(r) if q["band"]]
    # App. A: the modes whose first new contact forms below delta* (where Eq. 22 fails),
    # evenly spaced among them, then the other band modes if there are fewer than four
    early = [q for q in band if q["first_new"] < q["delta_star"]]
    rows = _spread_rows(early, 4)
    taken = {q["mode"] for q in rows}
    rows += _spread_rows([q for q in band if q["mode"] not in taken], 4 - len(rows))
    rows = sorted(rows, key=lambda q: q["mode"]) or quartic_rows(r)[:4]
    if rows[0]["free"] is None:
        raise Skip("no free-network response (quartic.free = false)")
    fig, axes = _figure(3, 1, width=3.6, height=3.2)
    notes = []
    for k, q in enumerate(rows):
        kw = dict(ls=STYLES[k], color=COLORS[k], label=f"mode {q['mode']}")
        for ax, key in ((axes[0], "fixed"), (axes[1], "free")):
            ok = q[key] > 0
            ax.plot(q["delta"][ok], q[key][ok], **kw)
            if np.isfinite(q["delta_star"]):
                ax.axvline(q["delta_star"], color=COLORS[k], lw=0.6, ls=":")
        axes[2].plot(q["delta"], q["n_new"], **kw)
        if np.isfinite(q["first_new"]):
            axes[2].axvline(q["first_new"], color=COLORS[k], lw=0.8)
        notes.append(f"{q['mode']} (first new contact {q['first_new']:.2g}, "
                     f"delta* {q['delta_star']:.2g})")
    for ax, lab in zip(axes[:2], ("(a) fixed network", "(b) contacts may form")):
        xr = np.array([1e-8, 1e-3])
        _slope_line(ax, xr, 1e-28, 4, "k:", "slope 4", xr)
        _slope_line(ax, xr, 1e-20, 2, "k-.", "slope 2", xr)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylabel("Delta V / N")
        ax.set_title(lab)
    axes[2].set_xscale("log")
    axes[2].set_ylabel("N'_c (new contacts)")
    axes[2].set_title("(c)")
    for ax in axes:
        ax.set_xlabel("delta")
        _legend(ax)
    fig.suptitle(f"2D, N = {r.attrs['N']}, alpha = {a:g}, dphi = {d0:g}")
    return _save(fig, outdir, "fig20"), f"series {r.attrs.get('series')}, alpha = {a:g}, " \
        f"dphi = {d0:g}; {len(early)} of {len(band)} analysed band modes form a new contact " \
        f"below delta*; modes " + "; ".join(notes)


def _spread_rows(rows, k):
    """At most k of the quartic rows, evenly spaced in mode (quartic.band_spread)."""
    if k <= 0 or not rows:
        return []
    pick = set(int(m) for m in quartic.band_spread([q["mode"] for q in rows], len(rows), k))
    return [q for q in rows if q["mode"] in pick]


def extra_phij_nz(res, outdir):
    if not main(res, 2) and not main(res, 3):
        raise Skip("no packings in the main series")
    fig, axes = _figure(2, width=4.2)
    for dim, mk in ((2, "o"), (3, "s")):
        rr = main(res, dim)
        on = [r for r in rr if r.attrs["dphi"] == 0]
        if not rr:
            continue
        al = values_of(on, "alpha")
        m = [mean_sem([r.attrs["phi_J"] for r in sel(on, alpha=a)]) for a in al]
        axes[0].errorbar(al, [x[0] for x in m], yerr=[0 if not np.isfinite(x[1]) else x[1]
                                                      for x in m], fmt=mk + "-", ms=4,
                         label=f"{dim}D")
        al = [a for a in values_of(rr, "alpha") if a > 1]
        fr = [np.mean([bool(r.attrs["nz_rule"]) for r in sel(rr, alpha=a)]) for a in al]
        axes[1].plot(al, fr, mk + "-", ms=4, label=f"{dim}D (all dphi)")
    axes[0].set_ylabel("phi_J")
    axes[1].set_ylabel("fraction with N_z = N_iso - N_c")
    axes[1].set_ylim(-0.05, 1.05)
    for ax, lab in zip(axes, "ab"):
        ax.set_xlabel("alpha")
        ax.set_title(f"({lab})")
        _legend(ax)
    return _save(fig, outdir, "extra_phij_nz"), "phi_J at onset and the zero-mode count rule"


def extra_packings(res, outdir):
    """One panel per aspect ratio of the main series: the most compressed packing of the first
    seed, drawn to scale (studies.pictures), with its lowest non-trivial mode (the lowest of the
    quartic band where there is one) as arrows."""
    plt = _plt()
    panels = []
    for dim in (2, 3):
        rr = main(res, dim)
        for a in values_of(rr, "alpha"):
            recs = sel(rr, alpha=a)
            r = min(recs, key=lambda r: (-float(r.attrs["dphi"]), int(r.attrs["seed"])))
            panels.append((dim, a, r))
    if not panels:
        raise Skip("no packings in the main series")
    ncol = min(3, len(panels))
    nrow = -(-len(panels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 3.4 * nrow), squeeze=False)
    for ax in axes.reshape(-1)[len(panels):]:
        ax.set_visible(False)
    for ax, (dim, a, r) in zip(axes.reshape(-1), panels):
        pk = record_packing(r)
        vec, title = None, f"{dim}D alpha = {a:g}, dphi = {float(r.attrs['dphi']):.0e}"
        if pk.N * pk.d_f <= PICTURE_DENSE_MAX:
            m = spectra.analyse(pk, solver="dense", vectors=True, dos=False, quantities="m")
            got = mode_vector(m, 1)
            if got is not None:
                vec = got[0]
                title += f"\nmode 1, omega = {got[1]:.2g}"
        draw_packing(ax, pk, vector=vec, title=title)
        ax.title.set_fontsize(7)
    return (_save(fig, outdir, "extra_packings"),
            f"{len(panels)} packing(s): the most compressed of the first seed per alpha")


def extra_rattlers(res, outdir):
    """N_r / N vs alpha (Sec. II E, no figure in the paper): per aspect ratio the mean and
    standard error over the packings of the main series at the paper's N, at jamming onset and
    over every dphi > 0."""
    curves, notes = [], []
    for dim, color in ((2, "tab:blue"), (3, "tab:red")):
        rr = main(res, dim)
        if not rr:
            continue
        N, rr, nN = _paper_N(rr, dim)
        for part, mfc, ls in (("onset", color, "-"), ("dphi > 0", "none", ":")):
            x = [r for r in rr if (r.attrs["dphi"] == 0) == (part == "onset")]
            t = [row for row in rattler_fraction(x) if row[3] > 0]
            if t:
                curves.append((t, dict(color=color, mfc=mfc, linestyle=ls,
                                       label=f"{dim}D, N = {N}, {part}")))
        notes.append(f"{dim}D {nN}")
    if not curves:
        raise Skip("no packings in the main series")
    fig, axes = _figure(1, width=4.8)
    ax = axes[0]
    for t, kw in curves:
        ax.errorbar(np.array([row[0] for row in t]) - 1, np.array([row[1] for row in t]),
                    yerr=np.array([row[2] if np.isfinite(row[2]) else 0.0 for row in t]),
                    marker="o", ms=4, capsize=2, lw=0.8, **kw)
    ax.axhline(0.05, color="0.5", ls="--", lw=0.8, label="5% (Sec. II E, alpha = 1)")
    ax.axvline(0.2, color="0.5", ls="-.", lw=0.8, label="alpha = 1.2")
    ax.set_xscale("symlog", linthresh=1e-3, linscale=0.5)
    ax.set_xlim(left=-2e-4)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("alpha - 1")
    ax.set_ylabel("N_r / N")
    ax.set_title("rattler fraction")
    _legend(ax)
    return _save(fig, outdir, "extra_rattlers"), "mean ± s.e.m. over packings; " + \
        "; ".join(notes)


def extra_e0(res, outdir):
    """1 - e_0 . e_0^DM vs dphi (Sec. I: ~ dphi^2, no figure in the paper): per (alpha, dphi)
    set at the paper's N the median over every analysed quartic-band mode (fits.e0_table), one
    curve per aspect ratio, a dphi^2 guide line; one panel per dimension with data."""
    panels = []
    for dim in (2, 3):
        rr = [r for r in _quartic_recs(res, dim) if r.attrs["alpha"] > 1
              and r.attrs["dphi"] > 0 and "quartic_null_defect" in r.data]
        t = e0_table(rr)
        if t:
            N = pick_N([r for s in t for r in s["records"]], PAPER_N[dim])
            panels.append((dim, N, [s for s in t if s["N"] == N]))
    if not panels:
        raise Skip("no quartic-band null defects (quartic_null_defect) above onset")
    fig, axes = _figure(len(panels), width=4.4)
    notes = []
    for ax, (dim, N, t) in zip(axes, panels):
        lab = PANEL[dim]
        al = sorted({s["alpha"] for s in t})
        for k, a in enumerate(al):
            ss = sorted([s for s in t if s["alpha"] == a], key=lambda s: s["dphi"])
            ax.plot([s["dphi"] for s in ss], [s["median"] for s in ss],
                    marker=MARKERS[k % 8], ls=STYLES[k % 7], color=COLORS[k % 7], ms=4,
                    mfc="none", lw=0.8, label=f"alpha={a:g}")
        y = np.array([s["median"] for s in t])
        x = np.array([s["dphi"] for s in t])
        ok = y > 0
        if ok.any():
            xr = np.array([x.min(), x.max()])
            y0 = float(np.exp(np.median(np.log(y[ok]) - 2 * np.log(x[ok] / xr[0]))))
            _slope_line(ax, xr, y0, 2.0, "k-", "dphi^2", xr)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("dphi")
        ax.set_ylabel("1 - e_0 . e_0^DM")
        ax.set_title(f"({lab}) {dim}D, N = {N}: quartic band")
        _legend(ax)
        notes.append(f"{dim}D {_choice('N', N, PAPER_N[dim])}, {len(al)} alpha, "
                     f"{len({s['dphi'] for s in t})} dphi, "
                     f"{sum(s['modes'] for s in t)} band modes")
    return _save(fig, outdir, "extra_e0"), "band median per (alpha, dphi); " + "; ".join(notes)


CAPTIONS = {
    "fig05": "Fig. 5: z vs alpha at jamming onset, (a) 2D, (b) 3D; dashed: z_iso.",
    "fig06": "Fig. 6: ensemble D(omega) (all seeds pooled) of N = 240 ellipse packings at "
             "dphi = 1e-8 for alpha = 1, 1.001, 1.05, 2 (alpha = 1 scaled by 2/3), (a) linear "
             "axes, (b) log-log; vertical lines: omega_1, omega_2, omega_3 read off that "
             "D(omega) at alpha near 1.001.",
    "fig07": "Fig. 7: the same for N = 512 prolate ellipsoids at dphi = 1e-6, alpha = 1, "
             "1.001, 1.005, 1.2 (alpha = 1 scaled by 3/5).",
    "fig08": "Fig. 8: D(omega) of N = 240 ellipse packings at dphi = 1e-7, 1e-5, 1e-3, 1e-2, "
             "(a) alpha = 1.05, (b) alpha = 2.",
    "fig09": "Fig. 9: (a) omega_1, omega_2, omega_3 of the ensemble D(omega) of each "
             "(alpha, dphi) set vs alpha - 1 (2D, N = 240, dphi = 1e-8; omega_2, omega_3 where "
             "omega_2 < omega_3); lines slope 1/2, 1. (b) omega_1 / dphi^1/2 for each dphi of "
             "1e-7 ... 1e-2 (N = 240); line slope 1/2.",
    "fig10": "Fig. 10: the same as Fig. 9 in 3D: (a) N = 240 at dphi = 1e-6, (b) N = 512 at "
             "dphi = 1e-6, 1e-5, 1e-4.",
    "fig11": "Fig. 11: D(omega_h) of the stiffness matrix H of N = 240 ellipse packings at "
             "alpha = 1.05, dphi = 1e-5, 1e-3, 1e-2; vertical line: omega_tol, the lowest "
             "frequency of M at the smallest dphi (the paper: 1e-8).",
    "fig12": "Fig. 12: H_i and -S_i vs omega^2 (2D, N = 240, alpha = 1.05, dphi = 1e-6 ... "
             "1e-3): (a) upper bands H_i with inset -S_i/dphi, (b) low band -S_i with inset "
             "H_i/dphi^2 vs omega^2/dphi.",
    "fig13": "Fig. 13: N = 240 disks at dphi = 1e-6 ... 1e-3: (a) H_i vs omega^2, (b) "
             "-S_i/dphi vs omega^2 (symlog).",
    "fig14": "Fig. 14: Delta V/N vs delta along the lowest non-trivial mode at dphi = 1e-7, "
             "(a) N = 240 disks vs ellipses (alpha near 1.1), (b) N = 512 spheres vs prolate "
             "ellipsoids; lines slope 2 and 4.",
    "fig15": "Fig. 15: Delta V/N along quartic (solid) and other (dashed) modes, (a) N = 240 "
             "ellipses, (b) N = 512 ellipsoids, alpha near 1.1, dphi = 1e-7; vertical line: "
             "delta* averaged over the quartic modes; insets: <delta*>/dphi^1/2 (the mean over "
             "every analysed quartic-band mode of each set) vs alpha - 1 at dphi = 1e-8 "
             "(circles), 1e-7 (squares) in 2D and 1e-6 (diamonds), 1e-5 (triangles), 1e-4 "
             "(pluses) in 2D and 3D (line slope -1/4).",
    "fig16": "Fig. 16: translational content T vs omega (2D, N = 240, dphi = 1e-7), (a) "
             "larger, (b) small alpha; inset: <T> of the low (squares) and intermediate "
             "(circles) bands vs alpha - 1, slope 1.5.",
    "fig17": "Fig. 17: the same as Fig. 16 in 3D (N = 512, dphi = 1e-6); inset slope 1.25.",
    "fig18": "Fig. 18: D(omega) for (a) Perram-Wertheim vs Gay-Berne at V_tol = 1e-16, 1e-8 "
             "(the minimiser's stopping tolerance where the variant has stop = 'vtol'), "
             "(b) CG vs damped MD with K_tol = 1e-16, 1e-24.",
    "fig19": "Fig. 19: D(omega) vs system size N = 30, 120, 240, 960 (2D, alpha = 1.05, "
             "dphi = 1e-7).",
    "fig20": "Fig. 20: Delta V/N along quartic modes (a) fixed network, (b) contacts may form "
             "(dotted vertical lines: each mode's delta*); (c) the number of new contacts N'_c; "
             "vertical lines: the delta of each mode's first new contact.  Modes: of the band "
             "modes analysed (spread across the band), up to four whose first new contact "
             "forms below delta*, then others.",
    "extra_phij_nz": "Extra: (a) phi_J vs alpha; (b) fraction of packings with "
                     "N_z = N_iso - N_c vs alpha.",
    "extra_packings": "Extra: the packings, to scale (3D: the section by the mid-plane), with "
                      "the contact network (line width: contact force), rattlers (grey, "
                      "crossed) and the lowest non-trivial mode (red: translations, blue: "
                      "rotations as the displacement of the axis tip).",
    "extra_rattlers": "Extra (Sec. II E, no figure in the paper): the rattler fraction N_r/N "
                      "vs alpha - 1 (symlog; mean ± s.e.m. over packings) at jamming onset "
                      "(filled) and over every dphi > 0 (open); the paper: about 5% at "
                      "alpha = 1, none for alpha > 1.2.",
    "extra_e0": "Extra (Sec. I, no figure in the paper): 1 - e_0 . e_0^DM vs dphi for the "
                "quartic band, e_0 the unit null vector of H nearest to the band mode e_0^DM "
                "of M (the median over every analysed band mode of each (alpha, dphi) set); "
                "line: dphi^2, the paper's scaling.",
}


def draw_all(res, outdir, progress=None, only=None) -> Dict[str, dict]:
    """Every figure: {name: dict(files, caption, note)} (files empty and note = the reason when
    skipped).  A figure that fails for another reason is reported the same way, with the error."""
    out = {}
    for name in FIGURES:
        if only and name not in only:
            continue
        fn = globals()[name]
        try:
            files, note = fn(res, outdir)
            out[name] = dict(files=files, caption=CAPTIONS[name], note=note)
            msg = f"figures: {name} -> {files[0]}"
        except Skip as e:
            out[name] = dict(files=[], caption=CAPTIONS[name], note=f"skipped: {e}")
            msg = f"figures: {name} skipped ({e})"
        except OSError:         # writing failed (disk full, read-only): the whole run fails
            raise
        except Exception as e:  # a broken figure must not lose the others
            import traceback
            traceback.print_exc()
            out[name] = dict(files=[], caption=CAPTIONS[name],
                             note=f"failed: {type(e).__name__}: {e}")
            msg = f"figures: {name} FAILED ({type(e).__name__}: {e})"
        if progress:
            progress(msg)
    return out
