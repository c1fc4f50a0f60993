"""Markdown report of a study: every number in it is computed from the results file at hand."""
from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from ..io import atomic
from .config import expand_tasks
from ..spectra import NEGATIVE_REL
from ..spectra.nullspace import COUNT_ERROR, GAP_MIN
from .fits import (ALPHA_ATOL, PAPER_DPHI_AT, PAPER_DPHI_RANGE, PAPER_N, PAPER_N_AT,
                   VERDICT_RTOL, alpha_range,
                   compute_fits, dos_bins, dphi_range, ensemble_table, main, mean_sem,
                   n_unstable, rattler_fraction, values_of)


def _f(x, fmt=".3g"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x, fmt)


def _pm(m, e, fmt=".3g"):
    if not math.isfinite(m):
        return "–"
    return f"{m:{fmt}}" + (f" ± {e:.1g}" if math.isfinite(e) else "")


def summary_rows(res):
    """One row per (series, dim, N, alpha, variant, dphi): means over samples; omega_1..3 of
    the row's ensemble D(omega) (fits.ensemble_table), the band medians (mean ± s.e.m. over
    packings) and <delta*> (mean over every analysed quartic-band mode, ± s.e.m. over
    packings)."""
    keys = {}
    for r in res.records:
        a = r.attrs
        k = (a["series"], int(a["dim"]), int(a["N"]), float(a["alpha"]), a.get("variant", ""),
             float(a["dphi"]))
        keys.setdefault(k, []).append(r)
    bins = dos_bins(res)
    rows = []
    for k in sorted(keys):
        rr = keys[k]
        row = dict(series=k[0], dim=k[1], N=k[2], alpha=k[3], variant=k[4], dphi=k[5], n=len(rr))
        for q in ("phi_J", "z"):
            row[q] = mean_sem([float(r.attrs.get(q, math.nan)) for r in rr])[:2]
        ens, = ensemble_table(rr, bins)
        for q in ("omega_1", "omega_2", "omega_3"):
            row[q] = (ens[q], math.nan)
        row["w_low"], row["w_mid"] = ens["w_low"], ens["w_mid"]
        row["delta_star_low"] = ens["delta_star"][:2]
        row["z_iso"] = int(rr[0].attrs["z_iso"])
        row["nz_rule"] = sum(bool(r.attrs["nz_rule"]) for r in rr)
        row["n_quartic"] = mean_sem([r.attrs["n_quartic"] for r in rr])[0]
        row["n_iso_minus_nc"] = mean_sem([r.attrs["n_iso"] - r.attrs["n_contacts"]
                                          for r in rr])[0]
        rows.append(row)
    return rows


def rattler_section(res):
    """The report's lines on N_r / N vs alpha (Sec. II E): one row per (dim, N, alpha) of the
    main series, mean ± s.e.m. over the packings at onset and over those at dphi > 0."""
    L = ["## Rattlers: N_r / N vs alpha\n",
         "The paper (Sec. II E): the number of rattlers (particles with fewer than d + 1 "
         "contacts, removed recursively) falls from about 5% of the system at alpha = 1 to "
         "zero for alpha > 1.2, in 2D and 3D.  Ours: N_r / N, mean ± s.e.m. over the packings "
         "of the main series (figure extra_rattlers).\n",
         "| dim | N | alpha | packings at onset | N_r/N at onset | packings at dphi > 0 | "
         "N_r/N at dphi > 0 |",
         "|---|---|---|---|---|---|---|"]
    n = 0
    for dim in (2, 3):
        rr = main(res, dim)
        for N in sorted({int(r.attrs["N"]) for r in rr}):
            x = [r for r in rr if int(r.attrs["N"]) == N]
            on = {row[0]: row for row in rattler_fraction([r for r in x
                                                           if r.attrs["dphi"] == 0])}
            co = {row[0]: row for row in rattler_fraction([r for r in x
                                                           if r.attrs["dphi"] > 0])}
            for a in values_of(x, "alpha"):
                o = on.get(a, (a, math.nan, math.nan, 0))
                c = co.get(a, (a, math.nan, math.nan, 0))
                L.append(f"| {dim} | {N} | {a:g} | {o[3]} | {_pm(o[1], o[2], '.4f')} | "
                         f"{c[3]} | {_pm(c[1], c[2], '.4f')} |")
                n += 1
    if not n:
        return []
    L.append("")
    return L


#: the paper's V_tol: packings minimised by the "vtol" rule with a larger one are the loose ones
#: of Fig. 18a, where the paper shows the N_z count failing
STRICT_VTOL = 1e-16


def loose_vtol(r):
    """Whether the packing record r (or a study Variant) was minimised only to a loose V_tol
    (Fig. 18a's variants: stop = "vtol" with V_tol > STRICT_VTOL)."""
    stop, vtol = ((r.stop, r.vtol) if hasattr(r, "stop")
                  else (r.attrs.get("stop"), r.attrs.get("vtol", 0.0)))
    return stop == "vtol" and float(vtol) > STRICT_VTOL


def nz_summary(res):
    """The report's N_z = N_iso - N_c count over the ellipse/ellipsoid packings (alpha > 1), and
    again without the loose-V_tol ones (loose_vtol) where there are any: the paper's claim is
    about packings minimised to V_tol = 1e-16, Fig. 18a about the others."""
    nz = [bool(r.attrs["nz_rule"]) for r in res.records if r.attrs["alpha"] > 1]
    L = [f"{sum(nz)} of {len(nz)} ellipse/ellipsoid packings "
         f"({100 * np.mean(nz) if nz else 0:.1f}%) have exactly N_z = N_iso - N_c "
         "non-trivial zero modes of H (rattlers removed; counted through the contact Gram "
         "matrix G = B B^T, where the lowest eigenvalues of G have a gap of at least "
         f"{GAP_MIN:.0e}, docs/modes.md).  Disks/spheres (alpha = 1) are left out: their "
         "rotations are trivial and the ellipse count N_iso does not apply (n/a below).\n"]
    unc = uncounted_packings(res)
    if unc:
        n_task = sum(1 for _, d in unc if d is None)
        n_pk = len(unc) - n_task
        what = ", ".join(([f"{n_pk} packing(s)"] if n_pk else [])
                         + ([f"{n_task} whole task(s), each counted as one packing"]
                            if n_task else []))
        names = "; ".join(f"{t} ({'all' if d is None else ('onset' if d == 0 else f'dphi {d:g}')})"
                          for t, d in unc[:20]) + ("; ..." if len(unc) > 20 else "")
        L.append(f"Not in these numbers: {what} left out of the study because the zero-mode "
                 f"count of H had no clear spectral gap ({names}). Counted as misses: "
                 f"{sum(nz)} of {len(nz) + len(unc)} "
                 f"({100 * sum(nz) / (len(nz) + len(unc)):.1f}%)."
                 + (f" The configurations of {len(res.left_out)} of them are kept in the "
                    "results file under /left_out/<task>/, to be counted again (docs/"
                    "studies.md, \"Results file\")." if res.left_out else "") + "\n")
    tight = [bool(r.attrs["nz_rule"]) for r in res.records
             if r.attrs["alpha"] > 1 and not loose_vtol(r)]
    if len(tight) < len(nz):
        line = (f"Without the {len(nz) - len(tight)} packings minimised only to a loose V_tol "
                f"(stop = \"vtol\" with V_tol > {STRICT_VTOL:g}, Fig. 18a, where the paper shows "
                f"the count failing): {sum(tight)} of {len(tight)} "
                f"({100 * np.mean(tight) if tight else 0:.2f}%)")
        tasks = study_tasks(res)
        unc_tight = [u for u in unc if u[0] not in tasks or not loose_vtol(tasks[u[0]].variant)]
        if unc_tight:
            n = len(tight) + len(unc_tight)
            line += (f"; with the {len(unc_tight)} left out at the count as misses: "
                     f"{sum(tight)} of {n} ({100 * sum(tight) / n:.2f}%)")
        L.append(line + ".\n")
    return L


def study_tasks(res):
    """{task name: Task} of the configuration of every pooled study ({} for a file without a
    usable configuration)."""
    if res.sources:
        return {k: t for r in res.sources for k, t in study_tasks(r).items()}
    try:
        return {t.name: t for t in expand_tasks(res.config)}
    except Exception:  # noqa: BLE001 - a file without a usable configuration
        return {}


def uncounted_packings(res):
    """[task, dphi] of every ellipse/ellipsoid packing the study left out because its
    zero-mode count of H had no clear gap (the results' `uncounted`, runner.shard_failures;
    dphi None: a whole task lost at the count).  A file merged before `uncounted` existed:
    the tasks of its `failed` list that failed at the count."""
    if res.sources:
        return [u for r in res.sources for u in uncounted_packings(r)]
    try:
        if "uncounted" in res.root:
            got = [list(u) for u in json.loads(res.root["uncounted"])]
        else:
            got = [[t, None] for t, msg in json.loads(res.root.get("failed", "[]"))
                   if str(msg).startswith(COUNT_ERROR)]
    except (TypeError, ValueError):
        return []
    tasks = study_tasks(res)
    return [u for u in got if u[0] not in tasks or tasks[u[0]].alpha > 1]


def missing_packings(res):
    """'task: dphi ...' for every packing of the study's configuration absent from the file
    (of each pooled study's configuration from its own file)."""
    if res.sources:
        return [m for r in res.sources for m in missing_packings(r)]
    try:
        tasks = expand_tasks(res.config)
    except Exception:
        return []
    have = {}
    for r in list(res.records) + list(res.saddles):
        have.setdefault(r.attrs["task"], set()).add(float(r.attrs["dphi"]))
    out = []
    for t in tasks:
        got = have.get(t.name, set())
        if not got:
            out.append(f"{t.name} (all)")
            continue
        lack = [d for d in [0.0] + list(t.dphi)
                if not any(math.isclose(d, g, rel_tol=1e-9, abs_tol=0) for g in got)]
        if lack:
            out.append(f"{t.name} (dphi {', '.join(f'{d:g}' for d in lack)})")
    return out


def _file_names(paths):
    """Short names of results files: their base names, or with as many parent directories as
    it takes to tell them apart (out/paper-2d/results.h5, out/more/results.h5 ->
    paper-2d/results.h5, more/results.h5)."""
    parts = [os.path.normpath(os.path.abspath(p)).split(os.sep) for p in paths]
    for k in range(1, max(len(x) for x in parts) + 1):
        names = ["/".join(x[-k:]) for x in parts]
        if len(set(names)) == len(names):
            return names
    return list(paths)


def saddle_lines(res):
    """The report's paragraph on the packings left out as saddles of V (fits.without_saddles):
    how many, and which (series, alpha, dphi, seed, unstable modes)."""
    if not res.saddles:
        return []
    n_all = len(res.records) + len(res.saddles)
    items = sorted(res.saddles, key=lambda r: (str(r.attrs.get("series")), int(r.attrs["dim"]),
                                               float(r.attrs["alpha"]), float(r.attrs["dphi"]),
                                               int(r.attrs.get("seed", 0))))
    desc = [f"{r.attrs.get('series')} {int(r.attrs['dim'])}D alpha {float(r.attrs['alpha']):g} "
            f"dphi {float(r.attrs['dphi']):g} seed {r.attrs.get('seed')} "
            f"({n_unstable(r)})" for r in items]
    return [f"Left out of every figure and fit below: {len(res.saddles)} of {n_all} packings "
            "were minimised to the round-off floor at a saddle of V, where the dynamical matrix "
            f"M still has negative eigenvalues (below -{NEGATIVE_REL:g} of its largest; the "
            "number in brackets), so they are not the mechanically stable packings of the "
            "paper: " + "; ".join(desc[:60]) + ("; ..." if len(desc) > 60 else "") + ".\n"]


def _in_dims(by_dim):
    """'1e-08 in 2D, 1e-06 in 3D' of a {dim: value} table."""
    return ", ".join(f"{v:g} in {d}D" for d, v in sorted(by_dim.items()))


def _fits_method(res, lo, hi):
    """The paragraph above the scaling table: estimators, fit ranges and the verdict rule."""
    d2, d3 = dphi_range(res, 2), dphi_range(res, 3)
    return (
        "Each row fits one exponent of a law of the paper (Eqs. 17-19, Figs. 9, 10, 12, 15-17) "
        "by least squares in log-log; 'ours' is the exponent ± its standard error from the "
        "residuals, n the number of points fitted (sets or packings, as the estimator says), "
        "N the system sizes and seeds the number of seeds behind them "
        f"(the paper: N = {PAPER_N[2]} in 2D, {PAPER_N[3]} in 3D).\n\n"
        "* **omega_1, omega_2, omega_3** (main rows) are read off the ensemble D(omega) of each "
        "(alpha, dphi) set of packings, pooled over seeds, by the rule of Sec. III A (omega_1 "
        "the low-band peak, omega_2 the intermediate peak, omega_3 the largest omega < 1 with "
        "D < 0.15); one point per set.  The **band median** rows are the second estimator: "
        "per packing, the median frequency of the quartic band (the lowest N_z modes) and of "
        "the rest of the rotational band.\n"
        f"* **Fit ranges**: {lo:g} < alpha - 1 <= {hi:g} (aspect ratios compared to "
        f"{ALPHA_ATOL:g}).  Exponents of dphi (omega_1, delta*) are fitted over the paper's "
        f"compression range of Figs. 9b / 10b, {d2[0]:g} <= dphi <= {d2[1]:g} in 2D and "
        f"{d3[0]:g} <= dphi <= {d3[1]:g} in 3D ([fits] dphi_min, dphi_max; the paper's: "
        f"{PAPER_DPHI_RANGE[2][0]:g}..{PAPER_DPHI_RANGE[2][1]:g}, "
        f"{PAPER_DPHI_RANGE[3][0]:g}..{PAPER_DPHI_RANGE[3][1]:g}), because an onset packing at "
        "V/N ~ 1e-16 already carries a compression of order 1e-8 that bends a plain fit at "
        "small dphi.  The **offset fit** rows fit instead y = A (dphi + dphi_0)^a "
        "(alpha-1)^b over every dphi > 0, with a and dphi_0 free (dphi_0 in the range "
        "column).  omega_2 and omega_3 are fitted at the paper's dphi (Figs. 9a, 10a: "
        f"{_in_dims(PAPER_DPHI_AT['omega_23'])}) over the aspect ratios where omega_2 < omega_3 "
        f"(Sec. III A); <T> at the paper's dphi (Figs. 16, 17: {_in_dims(PAPER_DPHI_AT['T'])}); "
        "a study without that dphi at its smallest.  Where a series has several N, the rows "
        "without an N in their name keep the N of the paper's figure when the study has it "
        f"(omega_2, omega_3: {_in_dims(PAPER_N_AT['omega_23'])}; <T>: "
        f"{_in_dims(PAPER_N_AT['T'])}; every other row: {_in_dims(PAPER_N)}), and the rows "
        "named with an N give each N alone.\n"
        "* **delta\\*** is <delta*>, the mean of delta* over every analysed mode of the quartic "
        "band of every packing of a set (Sec. III C; modes with c4 <= 0 have none).\n"
        "* **1 - e_0.e_0^DM** (Sec. I: ~ dphi^2, no figure in the paper): e_0^DM a "
        "quartic-band mode of M, e_0 the unit null vector of H nearest to it, so "
        "e_0.e_0^DM = sqrt(1 - null defect); one point per (alpha, dphi) set, the median over "
        "every analysed band mode, fitted over the paper's dphi range as omega_1 (the onset's "
        "own compression flattens it below), and with an offset over every dphi > 0 with "
        "quartic data (the offset fit row).\n"
        "* **Verdict**: reproduced when |ours - paper| <= max(2 s.e., "
        f"{VERDICT_RTOL:.0%} of the paper's value); inconclusive when the s.e. exceeds a "
        "quarter of the paper's value or cannot be computed; not tested without enough "
        "points.  A fit over fewer decades than the paper's is said so.\n")


def write_report(res, drawn, path, figdir):
    """Write the Markdown report to `path` (atomic); returns the path."""
    path = os.path.normpath(path)
    base = os.path.dirname(os.path.abspath(path))
    root = res.root
    L = []
    name = root.get("name", "study")
    partial = bool(int(root.get("partial", 0)))
    L.append(f"# Study `{name}`: results\n")
    files = _file_names([r.path for r in res.sources] or [res.path])
    L.append(("Results file: " if len(files) == 1 else "Results files (pooled): ")
             + ", ".join(f"`{x}`" for x in files) + f"; {len(res.records)} packings from "
             f"{root.get('n_done')} of {root.get('n_tasks')} tasks"
             + (" (**partial**: the study was still running; later tasks are missing)"
                if partial else "") + ". ")
    wall = root.get("wall_time")
    if wall is not None:
        L.append(f"Wall time of the last run/merge: {float(wall):.0f} s"
                 + (" (summed over the pooled files). " if res.sources else ". "))
    missing = missing_packings(res)
    if missing:
        L.append(f"Packings the configuration asks for but the file lacks (minimisation did not "
                 f"converge, the packing unjammed, or the task failed): {len(missing)}: "
                 + "; ".join(missing[:40]) + ("; ..." if len(missing) > 40 else "") + ". ")
    L.extend(saddle_lines(res))
    L.append(f"Report generated {time.strftime('%Y-%m-%d %H:%M')} by `ellipslepc figures`; "
             "every number below is computed from this results file. Units: omega in "
             "sqrt(eps/(m b_s^2)), delta in b_s sqrt(m).\n")
    try:
        cfgs = [r.config for r in res.sources] or [res.config]
        L.append("Configuration: " + "; then ".join(", ".join(
            f"{s.name}: dims {s.dims}, N {s.N}, alpha {s.alpha}, dphi {s.dphi}, "
            f"{s.samples} sample(s) (seeds {s.seed0}-{s.seed0 + s.samples - 1}), "
            f"{len(s.variants)} variant(s)" for s in cfg.series) for cfg in cfgs) + ".\n")
    except Exception:
        pass
    # ---------------------------------------------------------------- counting summary
    L.append("## Zero modes of H: N_z = N_iso - N_c\n")
    L.extend(nz_summary(res))
    L.append("| dim | alpha | packings | N_z = N_iso - N_c | z at onset | phi_J |")
    L.append("|---|---|---|---|---|---|")
    for dim in (2, 3):
        rr = main(res, dim)
        for a in values_of(rr, "alpha"):
            x = [r for r in rr if r.attrs["alpha"] == a]
            on = [r for r in x if r.attrs["dphi"] == 0]
            rule = "n/a" if a == 1 else \
                f"{sum(bool(r.attrs['nz_rule']) for r in x)}/{len(x)}"
            L.append(f"| {dim} | {a:g} | {len(x)} | {rule} | {_pm(*mean_sem([r.attrs['z'] for r in on])[:2], '.4f')} | "
                     f"{_pm(*mean_sem([r.attrs['phi_J'] for r in on])[:2], '.5f')} |")
    L.append("")
    # ---------------------------------------------------------------- rattlers
    L.extend(rattler_section(res))
    # ---------------------------------------------------------------- fits
    fits = compute_fits(res)
    L.append("## Scaling laws: ours vs the paper\n")
    lo_a, hi_a = alpha_range(res)
    if getattr(res, "fit_range", None) is not None:
        L.append(f"Fit range set on the command line: {res.fit_range[0]:g} < alpha - 1 <= "
                 f"{res.fit_range[1]:g}.\n")
    if fits:
        L.append(_fits_method(res, lo_a, hi_a))
        L.append("| quantity | law | exponent | paper | ours | n | N | seeds | range | verdict |")
        L.append("|---|---|---|---|---|---|---|---|---|---|")
        for f in fits:
            ours = "–" if not math.isfinite(f["ours"]) else (
                f"{f['ours']:.3f}" + (f" ± {f['se']:.3f}" if math.isfinite(f["se"]) else ""))
            Ns = ", ".join(str(n) for n in f["N"]) or "–"
            L.append(f"| {f['quantity']} | {f['law']} | {f['variable']} | {f['paper']:g} | "
                     f"{ours} | {f['n']} | {Ns} | {f['seeds'] or '–'} | {f['note']} | "
                     f"{f['verdict']} |")
        L.append("")
        est = {}
        for f in fits:
            q = f["quantity"].replace(" (2D", " (").replace(" (3D", " (").replace(" ()", "")
            q = q.replace(" (, ", " (")
            est.setdefault((q, f["estimator"]), None)
        L.append("Estimators: " + "; ".join(f"`{q}`: {e}" for q, e in est) + ".\n")
    else:
        L.append("No ellipse packings in the fit range: no fits.")
    L.append("")
    # ---------------------------------------------------------------- table
    L.append("## Per (series, N, alpha, variant, dphi): means ± s.e.m.\n")
    L.append("omega_1, omega_2, omega_3: read off the ensemble D(omega) of the row's packings "
             "(one value per row); median low / mid: per-packing medians of the quartic band and "
             "of the rest of the rotational band; delta*: mean over every analysed quartic-band "
             "mode (± s.e.m. over packings).\n")
    L.append("| series | dim | N | alpha | variant | dphi | n | phi_J | z | z_iso | N_z rule | "
             "N_z | N_iso-N_c | omega_1 | omega_2 | omega_3 | median low | median mid | "
             "delta* |")
    L.append("|" + "---|" * 19)
    for r in summary_rows(res):
        L.append(f"| {r['series']} | {r['dim']} | {r['N']} | {r['alpha']:g} | {r['variant']} | "
                 f"{r['dphi']:g} | {r['n']} | {_pm(*r['phi_J'], '.6f')} | {_pm(*r['z'], '.3f')} "
                 f"| {r['z_iso']} | {'n/a' if r['alpha'] == 1 else str(r['nz_rule']) + '/' + str(r['n'])} | {r['n_quartic']:.1f} | "
                 f"{r['n_iso_minus_nc']:.1f} | {_pm(*r['omega_1'])} | {_pm(*r['omega_2'])} | "
                 f"{_pm(*r['omega_3'])} | {_pm(*r['w_low'])} | {_pm(*r['w_mid'])} | "
                 f"{_pm(*r['delta_star_low'])} |")
    L.append("")
    # ---------------------------------------------------------------- figures
    L.append("## Figures\n")
    skipped = []
    for name, d in drawn.items():
        if not d["files"]:
            skipped.append(f"- {name}: {d['note']}")
            continue
        png = [p for p in d["files"] if p.endswith(".png")][0]
        pdf = [p for p in d["files"] if p.endswith(".pdf")][0]
        rel = os.path.relpath(png, base)
        L.append(f"### {name}\n\n{d['caption']} ({d['note']}; "
                 f"[PDF]({os.path.relpath(pdf, base)}))\n\n![{name}]({rel})\n")
    if skipped:
        L.append("### Not drawn\n")
        L.extend(skipped)
        L.append("")
    text = "\n".join(L) + "\n"
    os.makedirs(base, exist_ok=True)
    atomic.write_text(path, text)
    return path
