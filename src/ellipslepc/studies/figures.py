"""The paper's Figs. 5-20 from a study results file (the fits are in :mod:`.fits`).

One function per figure (fig05 ... fig20) takes the :class:`study.Results` and a directory and
returns a dict (files, caption, note); a figure without data raises :class:`Skip` (the report
says why).  Units are the paper's: omega in sqrt(eps / (m b_s^2)) (sqrt(eigenvalue) x
omega_unit), H_i, S_i, omega^2 in eps / (m b_s^2), delta in b_s sqrt(m).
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
from .fits import (dos_bins, dphis_with, ensemble_dos, ensemble_frequencies, ensemble_table,
                   low_mid_T, main, mean_sem, nearest, omegas, pick_many, pooled_dos,
                   quartic_rows, sel, set_delta_star, values_of)

FIGURES = [f"fig{k:02d}" for k in range(5, 21)] + ["extra_phij_nz", "extra_packings"]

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


# ------------------------------------------------------------------------------- data helpers


def _no_minor_labels(ax):
    from matplotlib.ticker import NullFormatter
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())


def _slope_line(ax, x, y0, slope, style="k-", label=None, xr=None):
    """A reference line of `slope` through (x0, y0) on a log-log axis."""
    x = np.asarray(xr if xr is not None else x, dtype=float)
    x0 = x[0]
    ax.plot(x, y0 * (x / x0) ** slope, style, lw=0.8, label=label)


# ------------------------------------------------------------------------------- fits


# ------------------------------------------------------------------------------- figures

def _dos_panels(res, dim, targets, scale_disk, name, title, outdir):
    plt = _plt()
    recs = main(res, dim)
    if not recs:
        raise Skip(f"no {dim}D packings in the main series")
    dps = dphis_with(recs)
    if not dps:
        raise Skip(f"no {dim}D packings above onset")
    d0 = dps[0]
    recs = sel(recs, dphi=d0)
    alphas = pick_many(values_of(recs, "alpha"), targets)
    bins = dos_bins(res)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for k, a in enumerate(alphas):
        rr = sel(recs, alpha=a)
        edges, D = ensemble_dos(rr, bins)     # the D(omega) omega_1..3 are read off
        if edges is None:
            continue
        w = np.sqrt(edges[1:] * edges[:-1])
        if a == 1.0:
            D = D * scale_disk
        for ax in axes:
            ax.plot(w, np.where(D > 0, D, np.nan) if ax is axes[1] else D, ls=STYLES[k % 7],
                    color=COLORS[k % 7], label=f"alpha={a:g} ({len(rr)})")
    inset_a = nearest(values_of(recs, "alpha"), 1.001)
    axes[0].set_xscale("log")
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
    axes[0].legend(loc="upper left")
    axes[1].legend(loc="lower right")
    fig.suptitle(title + f", dphi = {d0:g}")
    return _save(fig, outdir, name), f"dphi = {d0:g}, alpha = {', '.join(f'{a:g}' for a in alphas)}"


def fig05(res, outdir):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    any_ = False
    for ax, dim, lab in zip(axes, (2, 3), "ab"):
        rr = [r for r in main(res, dim) if r.attrs["dphi"] == 0]
        zi = 6 if dim == 2 else 10
        ax.axhline(zi, ls="--", color="k", lw=0.8, label=f"z_iso = {zi}")
        xs, ms, es = [], [], []
        for a in values_of(rr, "alpha"):
            m, e, _ = mean_sem([r.attrs["z"] for r in sel(rr, alpha=a)])
            xs.append(a)
            ms.append(m)
            es.append(0 if not np.isfinite(e) else e)
        if xs:
            any_ = True
            ax.errorbar(xs, ms, yerr=es, fmt="o-", ms=4, color="tab:blue", label="onset")
        ax.set_xlabel("alpha")
        ax.set_ylabel("z")
        ax.set_title(f"({lab}) {dim}D" + ("" if xs else ": no data"))
        ax.legend()
    if not any_:
        plt.close(fig)
        raise Skip("no onset packings in the main series")
    return _save(fig, outdir, "fig05"), "z at jamming onset vs alpha (mean +- s.e.m.)"


def fig06(res, outdir):
    return _dos_panels(res, 2, [1.0, 1.001, 1.05, 2.0], 2 / 3, "fig06",
                       "D(omega), 2D ellipses (alpha = 1 scaled by 2/3)", outdir)


def fig07(res, outdir):
    return _dos_panels(res, 3, [1.0, 1.001, 1.005, 1.2], 3 / 5, "fig07",
                       "D(omega), 3D prolate ellipsoids (alpha = 1 scaled by 3/5)", outdir)


def fig08(res, outdir):
    plt = _plt()
    recs = main(res, 2)
    if not recs or not dphis_with(recs):
        raise Skip("no 2D packings above onset")
    alphas = pick_many(values_of(recs, "alpha"), [1.05, 2.0])
    alphas = [a for a in alphas if a > 1]
    if not alphas:
        raise Skip("no 2D ellipse packings")
    fig, axes = plt.subplots(1, len(alphas), figsize=(4 * len(alphas), 3.2), squeeze=False)
    for ax, a, lab in zip(axes[0], alphas, "ab"):
        rr = sel(recs, alpha=a)
        dps = pick_many(dphis_with(rr), [1e-7, 1e-5, 1e-3, 1e-2], log_excess=False)
        for k, d in enumerate(dps):
            w, D = pooled_dos(sel(rr, dphi=d))
            if w is not None:
                ax.plot(w, np.where(D > 0, D, np.nan), ls=STYLES[k], color=COLORS[k], label=f"dphi={d:g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("omega")
        ax.set_ylabel("D(omega)")
        ax.set_title(f"({lab}) alpha = {a:g}")
        ax.legend()
    return _save(fig, outdir, "fig08"), f"alpha = {', '.join(f'{a:g}' for a in alphas)}"


def _freq_panels(res, dim, name, outdir):
    plt = _plt()
    recs = [r for r in main(res, dim) if r.attrs["alpha"] > 1 and r.attrs["dphi"] > 0]
    if not recs:
        raise Skip(f"no {dim}D ellipse packings above onset")
    d0 = dphis_with(recs)[0]
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    # one point per (alpha, dphi) set: omega_1..3 of the set's ensemble D(omega) (Sec. III A)
    sets = ensemble_table(recs, dos_bins(res))
    s0 = sorted([s for s in sets if s["dphi"] == d0], key=lambda s: s["alpha"])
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
    axes[0].set_title(f"(a) dphi = {d0:g}")
    for k, d in enumerate(dphis_with(recs)):
        ss = sorted([s for s in sets if s["dphi"] == d], key=lambda s: s["alpha"])
        axes[1].plot([s["alpha"] - 1 for s in ss], [s["omega_1"] / math.sqrt(d) for s in ss],
                     MARKERS[k % 8], mfc="none", ms=4, label=f"dphi={d:g}")
    if fin.any():
        m1 = [s["omega_1"] / math.sqrt(s["dphi"]) for s in sets]
        y0 = np.nanmedian(m1) if np.isfinite(np.nanmedian(m1)) else 1.0
        _slope_line(axes[1], xr, y0 * (xr[0] / xr[1]) ** 0.25, 0.5, "k-", "slope 1/2", xr)
    axes[1].set_title("(b)")
    axes[0].set_ylabel("omega_1, omega_2, omega_3")
    axes[1].set_ylabel("omega_1 / dphi^1/2")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("alpha - 1")
        ax.legend(fontsize=6)
    return _save(fig, outdir, name), f"{dim}D, {len(recs)} packings in {len(sets)} " \
                                     "(alpha, dphi) sets; omega_k of each set's ensemble D(omega)"


def fig09(res, outdir):
    return _freq_panels(res, 2, "fig09", outdir)


def fig10(res, outdir):
    return _freq_panels(res, 3, "fig10", outdir)


def fig11(res, outdir):
    plt = _plt()
    recs = main(res, 2)
    a = nearest([v for v in values_of(recs, "alpha") if v > 1], 1.05)
    if a is None:
        raise Skip("no 2D ellipse packings")
    rr = [r for r in sel(recs, alpha=a) if r.attrs["dphi"] > 0 and "h_eigenvalues" in r.data]
    if not rr:
        raise Skip("no H eigenvalues")
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    dps = pick_many(dphis_with(rr), [1e-5, 1e-3, 1e-2], log_excess=False)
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
            ax.plot(w, np.where(D > 0, D, np.nan), ls=STYLES[k + 1], color=COLORS[k + 1], label=f"dphi={d:g}")
    d0 = dphis_with(rr)[0]
    wtol = min(float(np.min(omegas(r)[omegas(r) > 0])) for r in sel(rr, dphi=d0))
    ax.axvline(wtol, color="k", lw=1, label=f"omega_tol (dphi={d0:g})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("omega_h")
    ax.set_ylabel("D(omega_h)")
    ax.set_title(f"stiffness matrix H, 2D, alpha = {a:g}")
    ax.legend(fontsize=6)
    return _save(fig, outdir, "fig11"), f"alpha = {a:g}; exact zeros of H pinned at 1e-12 max"


def _hs(r):
    nt = ~np.asarray(r["trivial"], dtype=bool)
    u2 = float(r.attrs["omega_unit"]) ** 2
    w2 = np.asarray(r["eigenvalues"])[nt] * u2
    return w2, np.asarray(r["h_projection"])[nt] * u2, -np.asarray(r["s_projection"])[nt] * u2


def fig12(res, outdir):
    plt = _plt()
    recs = main(res, 2)
    a = nearest([v for v in values_of(recs, "alpha") if v > 1], 1.05)
    if a is None:
        raise Skip("no 2D ellipse packings")
    rr = [r for r in sel(recs, alpha=a) if r.attrs["dphi"] > 0 and "h_projection" in r.data]
    if not rr:
        raise Skip("no H/S projections")
    dps = pick_many(dphis_with(rr), [1e-6, 1e-5, 1e-4, 1e-3], log_excess=False)
    fig, axes = plt.subplots(2, 2, figsize=(8, 6.4))
    for k, d in enumerate(dps):
        for r in sel(rr, dphi=d):
            w2, H, mS = _hs(r)
            nq = int(r.attrs["n_quartic"])
            kw = dict(marker=MARKERS[k], ls="none", ms=3, mfc="none", color=COLORS[k])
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
        ax.legend(fontsize=6)
    fig.suptitle(f"2D, alpha = {a:g}")
    fig.tight_layout()
    return _save(fig, outdir, "fig12"), f"alpha = {a:g}"


def fig13(res, outdir):
    plt = _plt()
    rr = [r for r in sel(main(res, 2), alpha=1.0) if r.attrs["dphi"] > 0]
    if not rr:
        raise Skip("no 2D disk packings (alpha = 1) above onset")
    dps = pick_many(dphis_with(rr), [1e-6, 1e-5, 1e-4, 1e-3], log_excess=False)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for k, d in enumerate(dps):
        for j, r in enumerate(sel(rr, dphi=d)):
            w2, H, mS = _hs(r)
            kw = dict(marker=MARKERS[k], ls="none", ms=3, mfc="none", color=COLORS[k],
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
        ax.set_title(f"({lab}) disks, 2D")
        ax.legend(fontsize=6)
    n_neg = sum(int(np.sum(_hs(r)[2] < 0)) for r in rr)
    n_all = sum(len(_hs(r)[2]) for r in rr)
    return _save(fig, outdir, "fig13"), f"-S_i < 0 for {n_neg} of {n_all} modes"


def _quartic_recs(res, dim):
    return [r for r in main(res, dim) if "quartic_mode_index" in r.data]


def _qd0(recs):
    """The smallest dphi > 0 among recs (0 = onset if there is no other)."""
    pos = [r.attrs["dphi"] for r in recs if r.attrs["dphi"] > 0]
    return min(pos) if pos else 0.0


def fig14(res, outdir):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    drawn = []
    for ax, dim, lab in zip(axes, (2, 3), "ab"):
        qr = _quartic_recs(res, dim)
        if not qr:
            ax.set_title(f"({lab}) {dim}D: no data")
            continue
        d0 = _qd0(qr)
        qr = [r for r in qr if r.attrs["dphi"] == d0]
        choices = [1.0] + pick_many([v for v in values_of(qr, "alpha") if v > 1], [1.1])
        for k, a in enumerate(a for a in choices if sel(qr, alpha=a)):
            r = sel(qr, alpha=a)[0]
            rows = quartic_rows(r)
            q = min(rows, key=lambda x: x["mode"])
            ok = q["fixed"] > 0
            ax.plot(q["delta"][ok], q["fixed"][ok], ["-", "--"][k % 2], color="k",
                    label=("disks" if a == 1 else f"alpha={a:g}") + f" (mode {q['mode']})")
            drawn.append(f"{dim}D alpha={a:g}")
        ax.set_title(f"({lab}) {dim}D, dphi = {d0:g}")
        xr = np.array([1e-8, 1e-3])
        _slope_line(ax, xr, 1e-20, 2, "k-.", "slope 2", xr)
        _slope_line(ax, xr, 1e-28, 4, "k:", "slope 4", xr)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("delta")
        ax.set_ylabel("Delta V / N")
        ax.legend(fontsize=6)
    if not drawn:
        plt.close(fig)
        raise Skip("no quartic response in the study")
    return _save(fig, outdir, "fig14"), "lowest non-trivial mode, fixed contact network: " + \
        ", ".join(drawn)


def fig15(res, outdir):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    drawn = []
    for ax, dim, lab in zip(axes, (2, 3), "ab"):
        qr = [r for r in _quartic_recs(res, dim) if r.attrs["alpha"] > 1]
        if not qr:
            ax.set_title(f"({lab}) {dim}D: no data")
            continue
        a = nearest(values_of(qr, "alpha"), 1.1)
        d0 = _qd0(sel(qr, alpha=a))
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
        ax.set_title(f"({lab}) {dim}D, alpha = {a:g}, dphi = {d0:g}")
        ax.legend(fontsize=6, loc="upper left")
        ins = ax.inset_axes([0.62, 0.1, 0.35, 0.35])
        qr = [x for x in qr if x.attrs["dphi"] > 0]
        for k, d in enumerate(sorted(set(x.attrs["dphi"] for x in qr))):
            rr = [x for x in qr if x.attrs["dphi"] == d]
            al = values_of(rr, "alpha")
            # <delta*>: the mean over every analysed quartic-band mode of the set
            m = [set_delta_star(sel(rr, alpha=b))[0] / math.sqrt(d) for b in al]
            ins.plot(np.array(al) - 1, m, MARKERS[k % 8], ms=3, mfc="none", label=f"{d:g}")
        allx = np.array([x.attrs["alpha"] - 1 for x in qr])
        ally = np.array([x.attrs["delta_star_low"] / math.sqrt(x.attrs["dphi"]) for x in qr])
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
        drawn.append(f"{dim}D alpha={a:g}")
    if not drawn:
        plt.close(fig)
        raise Skip("no quartic response of ellipse/ellipsoid packings")
    return _save(fig, outdir, "fig15"), ", ".join(drawn)


def _T_panels(res, dim, sets, slope, name, outdir):
    plt = _plt()
    recs = [r for r in main(res, dim) if r.attrs["dphi"] > 0 and r.attrs["alpha"] > 1]
    if not recs:
        raise Skip(f"no {dim}D ellipse packings above onset")
    d0 = dphis_with(recs)[0]
    recs = sel(recs, dphi=d0)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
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
        ax.set_title(f"({lab}) {dim}D, dphi = {d0:g}")
        ax.legend(fontsize=6, loc="lower right")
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
    return _save(fig, outdir, name), f"dphi = {d0:g}; inset: low band (squares), " \
                                     f"intermediate band (circles), slope {slope:g}"


def fig16(res, outdir):
    return _T_panels(res, 2, ([1.05, 1.2, 1.5, 2.0, 4.0], [1.001, 1.002, 1.005, 1.01, 1.02, 1.05]),
                     1.5, "fig16", outdir)


def fig17(res, outdir):
    return _T_panels(res, 3, ([1.01, 1.05, 1.1, 1.2, 1.5], [1.001, 1.002, 1.005, 1.01, 1.02, 1.05]),
                     1.25, "fig17", outdir)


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
    ax.legend(fontsize=6)


def fig18(res, outdir):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    notes = []
    for ax, s, lab in zip(axes, ("fig18a", "fig18b"), "ab"):
        rr = [r for r in res.records if r.attrs.get("series") == s and r.attrs["dphi"] > 0]
        if not rr:
            ax.set_title(f"({lab}) no data (series {s})")
            continue
        N, a, d = rr[0].attrs["N"], rr[0].attrs["alpha"], rr[0].attrs["dphi"]
        _variant_dos(ax, rr, f"({lab}) N = {N}, alpha = {a:g}, dphi = {d:g}")
        notes.append(f"{s}: {len(rr)} packings")
    if not notes:
        plt.close(fig)
        raise Skip("no series fig18a / fig18b in the study")
    return _save(fig, outdir, "fig18"), "; ".join(notes)


def fig19(res, outdir):
    plt = _plt()
    rr = [r for r in res.records if r.attrs.get("series") == "fig19" and r.attrs["dphi"] > 0]
    if not rr:
        raise Skip("no series fig19 in the study")
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    for k, N in enumerate(sorted(set(int(r.attrs["N"]) for r in rr))):
        x = [r for r in rr if int(r.attrs["N"]) == N]
        w, D = pooled_dos(x, bins=30)
        if w is not None:
            ax.plot(w, np.where(D > 0, D, np.nan), ls=STYLES[k % 7], color=COLORS[k % 7], label=f"N={N} ({len(x)})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("omega")
    ax.set_ylabel("D(omega)")
    ax.set_title(f"2D, alpha = {rr[0].attrs['alpha']:g}, dphi = {rr[0].attrs['dphi']:g}")
    ax.legend(fontsize=6)
    return _save(fig, outdir, "fig19"), f"{len(rr)} packings"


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
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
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
        ax.legend(fontsize=6)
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
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    any_ = False
    for dim, mk in ((2, "o"), (3, "s")):
        rr = main(res, dim)
        on = [r for r in rr if r.attrs["dphi"] == 0]
        if not rr:
            continue
        any_ = True
        al = values_of(on, "alpha")
        m = [mean_sem([r.attrs["phi_J"] for r in sel(on, alpha=a)]) for a in al]
        axes[0].errorbar(al, [x[0] for x in m], yerr=[0 if not np.isfinite(x[1]) else x[1]
                                                      for x in m], fmt=mk + "-", ms=4,
                         label=f"{dim}D")
        al = [a for a in values_of(rr, "alpha") if a > 1]
        fr = [np.mean([bool(r.attrs["nz_rule"]) for r in sel(rr, alpha=a)]) for a in al]
        axes[1].plot(al, fr, mk + "-", ms=4, label=f"{dim}D (all dphi)")
    if not any_:
        plt.close(fig)
        raise Skip("no packings in the main series")
    axes[0].set_ylabel("phi_J")
    axes[1].set_ylabel("fraction with N_z = N_iso - N_c")
    axes[1].set_ylim(-0.05, 1.05)
    for ax, lab in zip(axes, "ab"):
        ax.set_xlabel("alpha")
        ax.set_title(f"({lab})")
        ax.legend(fontsize=6)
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


CAPTIONS = {
    "fig05": "Fig. 5: z vs alpha at jamming onset, (a) 2D, (b) 3D; dashed: z_iso.",
    "fig06": "Fig. 6: ensemble D(omega) (all seeds pooled) of 2D ellipse packings for several "
             "alpha, (a) log omega, (b) log-log; vertical lines: omega_1, omega_2, omega_3 read "
             "off that D(omega) at alpha near 1.001.",
    "fig07": "Fig. 7: D(omega) of 3D prolate ellipsoids for several alpha.",
    "fig08": "Fig. 8: D(omega) of 2D packings vs compression, (a) alpha near 1.05, (b) near 2.",
    "fig09": "Fig. 9: (a) omega_1, omega_2, omega_3 of the ensemble D(omega) of each "
             "(alpha, dphi) set vs alpha - 1 (2D; omega_2, omega_3 where omega_2 < omega_3); "
             "lines slope 1/2, 1. (b) omega_1 / dphi^1/2 for each dphi; line slope 1/2.",
    "fig10": "Fig. 10: the same as Fig. 9 in 3D.",
    "fig11": "Fig. 11: D(omega_h) of the stiffness matrix H vs dphi (2D, alpha near 1.05); "
             "vertical line: omega_tol, the lowest frequency of M at the smallest dphi.",
    "fig12": "Fig. 12: H_i and -S_i vs omega^2 (2D, alpha near 1.05): (a) upper bands H_i with "
             "inset -S_i/dphi, (b) low band -S_i with inset H_i/dphi^2 vs omega^2/dphi.",
    "fig13": "Fig. 13: disks: (a) H_i vs omega^2, (b) -S_i/dphi vs omega^2 (symlog).",
    "fig14": "Fig. 14: Delta V/N vs delta along the lowest non-trivial mode, disks vs ellipses "
             "(alpha near 1.1), (a) 2D, (b) 3D; lines slope 2 and 4.",
    "fig15": "Fig. 15: Delta V/N along quartic (solid) and other (dashed) modes, alpha near 1.1; "
             "vertical line: delta* averaged over the quartic modes; insets: <delta*>/dphi^1/2 "
             "(the mean over every analysed quartic-band mode of each set) vs alpha - 1 for "
             "each dphi (line slope -1/4).",
    "fig16": "Fig. 16: translational content T vs omega (2D), (a) larger, (b) small alpha; inset: "
             "<T> of the low (squares) and intermediate (circles) bands vs alpha - 1, slope 1.5.",
    "fig17": "Fig. 17: the same as Fig. 16 in 3D; inset slope 1.25.",
    "fig18": "Fig. 18: D(omega) for (a) Perram-Wertheim vs Gay-Berne at V_tol = 1e-16, 1e-8, "
             "(b) CG vs damped MD with K_tol = 1e-16, 1e-24.",
    "fig19": "Fig. 19: D(omega) vs system size N (2D, alpha = 1.05, dphi = 1e-7).",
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
        except Exception as e:  # a broken figure must not lose the others
            import traceback
            traceback.print_exc()
            out[name] = dict(files=[], caption=CAPTIONS[name],
                             note=f"failed: {type(e).__name__}: {e}")
            msg = f"figures: {name} FAILED ({type(e).__name__}: {e})"
        if progress:
            progress(msg)
    return out
