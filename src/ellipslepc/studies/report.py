"""Markdown report of a study: every number in it is computed from the results file at hand."""
from __future__ import annotations

import math
import os
import time

import numpy as np

from ..io import atomic
from .config import expand_tasks
from .fits import compute_fits, main, mean_sem, values_of


def _f(x, fmt=".3g"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x, fmt)


def _pm(m, e, fmt=".3g"):
    if not math.isfinite(m):
        return "–"
    return f"{m:{fmt}}" + (f" ± {e:.1g}" if math.isfinite(e) else "")


def summary_rows(res):
    """One row per (series, dim, N, alpha, variant, dphi): means over samples."""
    keys = {}
    for r in res.records:
        a = r.attrs
        k = (a["series"], int(a["dim"]), int(a["N"]), float(a["alpha"]), a.get("variant", ""),
             float(a["dphi"]))
        keys.setdefault(k, []).append(r)
    rows = []
    for k in sorted(keys):
        rr = keys[k]
        row = dict(series=k[0], dim=k[1], N=k[2], alpha=k[3], variant=k[4], dphi=k[5], n=len(rr))
        for q in ("phi_J", "z", "omega_1", "omega_2", "omega_3", "delta_star_low"):
            row[q] = mean_sem([float(r.attrs.get(q, math.nan)) for r in rr])[:2]
        row["z_iso"] = int(rr[0].attrs["z_iso"])
        row["nz_rule"] = sum(bool(r.attrs["nz_rule"]) for r in rr)
        row["n_quartic"] = mean_sem([r.attrs["n_quartic"] for r in rr])[0]
        row["n_iso_minus_nc"] = mean_sem([r.attrs["n_iso"] - r.attrs["n_contacts"]
                                          for r in rr])[0]
        rows.append(row)
    return rows


def missing_packings(res):
    """'task: dphi ...' for every packing of the study's configuration absent from the file."""
    try:
        tasks = expand_tasks(res.config)
    except Exception:
        return []
    have = {}
    for r in res.records:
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


def write_report(res, drawn, path, figdir):
    """Write the Markdown report to `path` (atomic); returns the path."""
    path = os.path.normpath(path)
    base = os.path.dirname(os.path.abspath(path))
    root = res.root
    L = []
    name = root.get("name", "study")
    partial = bool(int(root.get("partial", 0)))
    L.append(f"# Study `{name}`: results\n")
    L.append(f"Results file: `{os.path.basename(res.path)}`; {len(res.records)} packings from "
             f"{root.get('n_done')} of {root.get('n_tasks')} tasks"
             + (" (**partial**: the study was still running; later tasks are missing)"
                if partial else "") + ". ")
    wall = root.get("wall_time")
    if wall is not None:
        L.append(f"Wall time of the last run/merge: {float(wall):.0f} s. ")
    missing = missing_packings(res)
    if missing:
        L.append(f"Packings the configuration asks for but the file lacks (minimisation did not "
                 f"converge, the packing unjammed, or the task failed): {len(missing)}: "
                 + "; ".join(missing[:40]) + ("; ..." if len(missing) > 40 else "") + ". ")
    L.append(f"Report generated {time.strftime('%Y-%m-%d %H:%M')} by `ellipslepc figures`; "
             "every number below is computed from this results file. Units: omega in "
             "sqrt(eps/(m b_s^2)), delta in b_s sqrt(m).\n")
    try:
        cfg = res.config
        L.append("Configuration: " + ", ".join(
            f"{s.name}: dims {s.dims}, N {s.N}, alpha {s.alpha}, dphi {s.dphi}, "
            f"{s.samples} sample(s), {len(s.variants)} variant(s)" for s in cfg.series)
            + ".\n")
    except Exception:
        pass
    # ---------------------------------------------------------------- counting summary
    nz = [bool(r.attrs["nz_rule"]) for r in res.records if r.attrs["alpha"] > 1]
    L.append("## Zero modes of H: N_z = N_iso - N_c\n")
    L.append(f"{sum(nz)} of {len(nz)} ellipse/ellipsoid packings "
             f"({100 * np.mean(nz) if nz else 0:.1f}%) have exactly N_z = N_iso - N_c "
             "non-trivial zero modes of H (rattlers removed, zero threshold at the largest "
             "spectral gap).  Disks/spheres (alpha = 1) are left out: their rotations are "
             "trivial and the ellipse count N_iso does not apply (n/a below).\n")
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
    # ---------------------------------------------------------------- fits
    fits = compute_fits(res)
    L.append("## Scaling laws: ours vs the paper\n")
    if getattr(res, "fit_range", None) is not None:
        L.append(f"Fit range set on the command line: {res.fit_range[0]:g} < alpha - 1 <= "
                 f"{res.fit_range[1]:g}.\n")
    if fits:
        L.append("Least squares in log-log (per packing), standard errors from the residuals; "
                 "'–' where the study has too few points.\n")
        L.append("| quantity | law | exponent | paper | ours | n | range |")
        L.append("|---|---|---|---|---|---|---|")
        for f in fits:
            ours = "–" if not math.isfinite(f["ours"]) else (
                f"{f['ours']:.3f}" + (f" ± {f['se']:.3f}" if math.isfinite(f["se"]) else ""))
            L.append(f"| {f['quantity']} | {f['law']} | {f['variable']} | {f['paper']:g} | "
                     f"{ours} | {f['n']} | {f['note']} |")
    else:
        L.append("No ellipse packings in the fit range: no fits.")
    L.append("")
    # ---------------------------------------------------------------- table
    L.append("## Per (series, N, alpha, variant, dphi): means ± s.e.m.\n")
    L.append("| series | dim | N | alpha | variant | dphi | n | phi_J | z | z_iso | N_z rule | "
             "N_z | N_iso-N_c | omega_1 | omega_2 | omega_3 | delta* |")
    L.append("|" + "---|" * 17)
    for r in summary_rows(res):
        L.append(f"| {r['series']} | {r['dim']} | {r['N']} | {r['alpha']:g} | {r['variant']} | "
                 f"{r['dphi']:g} | {r['n']} | {_pm(*r['phi_J'], '.6f')} | {_pm(*r['z'], '.3f')} "
                 f"| {r['z_iso']} | {'n/a' if r['alpha'] == 1 else str(r['nz_rule']) + '/' + str(r['n'])} | {r['n_quartic']:.1f} | "
                 f"{r['n_iso_minus_nc']:.1f} | {_pm(*r['omega_1'])} | {_pm(*r['omega_2'])} | "
                 f"{_pm(*r['omega_3'])} | {_pm(*r['delta_star_low'])} |")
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
