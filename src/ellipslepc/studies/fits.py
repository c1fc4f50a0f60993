"""Study results as the paper's quantities: record selection, ensemble averages and the
log-log fits of the scaling laws (Eqs. 17-19, Figs. 9-17) that the figures draw and the report
tabulates.

Contract: pure functions of :class:`~ellipslepc.studies.runner.Results` records; no drawing.
"""
from __future__ import annotations

import math
from typing import List

import numpy as np

from .config import FitsConfig


def main(res, dim, series="main"):
    return [r for r in res.records if (r.attrs.get("series") == series
                                       or str(r.attrs.get("series")).startswith(series + "-"))
            and int(r.attrs["dim"]) == dim]

def omegas(r):
    ev = np.asarray(r["eigenvalues"], dtype=float)
    tr = np.asarray(r["trivial"], dtype=bool)
    return np.sqrt(np.clip(ev[~tr], 0.0, None)) * float(r["omega_unit"])

def pooled_dos(recs, bins=40, values=None):
    """D(omega) of the pooled modes of `recs` on log bins: (centres, D)."""
    if values is None:
        values = [omegas(r) for r in recs]
    n_modes = sum(len(v) for v in values)
    om = np.concatenate(values) if values else np.zeros(0)
    pos = om[om > 0]
    if len(pos) < 2:
        return None, None
    edges = np.logspace(math.log10(pos.min()) - 1e-3, math.log10(pos.max()) + 1e-3, bins + 1)
    cnt = np.histogram(pos, bins=edges)[0]
    D = cnt / (n_modes * np.diff(edges))
    return np.sqrt(edges[1:] * edges[:-1]), D

def values_of(recs, key):
    return sorted(set(float(r.attrs[key]) for r in recs))

def nearest(vals, target, log_excess=True):
    """The value of `vals` nearest to target (in log(alpha - 1) when log_excess), or None."""
    vals = list(vals)
    if not vals:
        return None
    if target in vals:
        return target
    if log_excess and target > 1:
        cand = [v for v in vals if v > 1]
        if not cand:
            return None
        return min(cand, key=lambda v: abs(math.log(v - 1) - math.log(target - 1)))
    return min(vals, key=lambda v: abs(math.log(v) - math.log(target)) if v > 0 and target > 0
               else abs(v - target))

def pick_many(vals, targets, log_excess=True):
    out = []
    for t in targets:
        v = nearest(vals, t, log_excess)
        if v is not None and v not in out:
            out.append(v)
    return out

def sel(recs, **kw):
    out = []
    for r in recs:
        if all(math.isclose(float(r.attrs[k]), v, rel_tol=1e-9, abs_tol=1e-300) for k, v in
               kw.items()):
            out.append(r)
    return out

def mean_sem(x):
    x = np.asarray([v for v in x if np.isfinite(v)], dtype=float)
    if len(x) == 0:
        return math.nan, math.nan, 0
    if len(x) == 1:
        return float(x[0]), math.nan, 1
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x))), len(x)

def low_mid_T(r):
    """(<T> over the quartic band, <T> over the intermediate band) of one packing: the band is
    the lowest n_quartic non-trivial modes; the intermediate band the rest of the rotational
    modes (index n_quartic ... N'(d_f - d) - 1 among the non-trivial ones)."""
    tr = np.asarray(r["translational"], dtype=float)[~np.asarray(r["trivial"], dtype=bool)]
    nq = int(r.attrs.get("n_quartic", 0))
    dim = int(r.attrs["dim"])
    df = 3 if dim == 2 else 5
    n_rot = (int(r.attrs["N"]) - int(r.attrs.get("n_rattlers", 0))) * (df - dim)
    lo = float(np.mean(tr[:nq])) if nq > 0 else math.nan
    mid = float(np.mean(tr[nq:n_rot])) if n_rot > nq else math.nan
    return lo, mid

def band_centres(r):
    """Geometric-mean frequencies of the low (quartic) band and of the intermediate band (the
    rest of the rotational modes), as in low_mid_T; NaN when a band is empty."""
    om = omegas(r)
    nq = int(r.attrs.get("n_quartic", 0))
    dim = int(r.attrs["dim"])
    df = 3 if dim == 2 else 5
    n_rot = (int(r.attrs["N"]) - int(r.attrs.get("n_rattlers", 0))) * (df - dim)

    def gm(x):
        x = x[x > 0]
        return float(np.exp(np.mean(np.log(x)))) if len(x) else math.nan
    return gm(om[:nq]) if nq > 0 else math.nan, gm(om[nq:n_rot]) if n_rot > nq else math.nan

def quartic_rows(r):
    """Quartic curves of a record: list of dicts (mode, delta [b_s], fixed, free, n_new,
    first_new [b_s], band, delta_star [b_s])."""
    if "quartic_mode_index" not in r.data:
        return []
    u = float(r.attrs.get("delta_unit", 1.0))
    d = np.asarray(r["quartic_delta"]) / u
    out = []
    for c, k in enumerate(np.asarray(r["quartic_mode_index"])):
        out.append(dict(mode=int(k), delta=d, fixed=np.asarray(r["quartic_dV_fixed"])[c],
                        free=np.asarray(r["quartic_dV_free"])[c]
                        if "quartic_dV_free" in r.data else None,
                        n_new=np.asarray(r["quartic_n_new"])[c] if "quartic_n_new" in r.data
                        else None,
                        first_new=float(np.asarray(r["quartic_first_new_contact_delta"])[c]) / u,
                        band=bool(np.asarray(r["quartic_quartic_band"])[c]),
                        delta_star=float(np.asarray(r["quartic_delta_star"])[c]) / u))
    return out

def dphis_with(recs):
    return sorted(set(float(r.attrs["dphi"]) for r in recs if float(r.attrs["dphi"]) > 0))

def fit_loglog(y, *xs):
    """log y = c + sum_k a_k log x_k by least squares: (a (k,), se (k,), n, c).  Standard
    errors from the residual variance (NaN with too few points)."""
    y = np.asarray(y, dtype=float)
    X = [np.asarray(x, dtype=float) for x in xs]
    ok = np.isfinite(y) & (y > 0)
    for x in X:
        ok &= np.isfinite(x) & (x > 0)
    n, k = int(ok.sum()), len(X)
    if n < k + 1:
        return np.full(k, math.nan), np.full(k, math.nan), n, math.nan
    A = np.column_stack([np.ones(n)] + [np.log(x[ok]) for x in X])
    b = np.log(y[ok])
    # a design with a constant column (e.g. one dphi only) cannot fit that exponent
    rank = np.linalg.matrix_rank(A)
    if rank < k + 1:
        return np.full(k, math.nan), np.full(k, math.nan), n, math.nan
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    dof = n - (k + 1)
    if dof > 0:
        s2 = float(np.sum((b - A @ coef) ** 2) / dof)
        cov = s2 * np.linalg.inv(A.T @ A)
        se = np.sqrt(np.diag(cov))[1:]
    else:
        se = np.full(k, math.nan)
    return coef[1:], se, n, float(coef[0])

def _fit_range(res):
    if getattr(res, "fit_range", None) is not None:
        return res.fit_range
    try:
        f = res.config.fits
    except Exception:
        f = FitsConfig()
    return float(f.alpha_min), float(f.alpha_max)

def compute_fits(res) -> List[dict]:
    """The scaling laws of the paper, fitted to this study: list of dicts (quantity, law,
    variable, paper, ours, se, n, note)."""
    lo, hi = _fit_range(res)
    rows = []

    def add(q, law, var, paper, a, se, n, note=""):
        rows.append(dict(quantity=q, law=law, variable=var, paper=paper, ours=float(a),
                         se=float(se), n=int(n), note=note))

    for dim in (2, 3):
        recs = [r for r in main(res, dim) if lo < r.attrs["alpha"] - 1 <= hi]
        if not recs:
            continue
        D = f"{dim}D"
        pk = [r for r in recs if r.attrs["dphi"] > 0]
        am1 = np.array([r.attrs["alpha"] - 1 for r in pk])
        dp = np.array([r.attrs["dphi"] for r in pk])
        rng = f"{lo:g} < alpha-1 <= {hi:g}"
        w1 = np.array([r.attrs["omega_1"] for r in pk], dtype=float)
        if len(set(dp)) > 1:
            a, se, n, _ = fit_loglog(w1, dp, am1)
            add(f"omega_1 ({D})", "omega_1 ~ dphi^a (alpha-1)^b", "a (dphi)", 0.5, a[0], se[0], n,
                rng)
            add(f"omega_1 ({D})", "omega_1 ~ dphi^a (alpha-1)^b", "b (alpha-1)", 0.5, a[1], se[1],
                n, rng)
        else:
            a, se, n, _ = fit_loglog(w1, am1)
            add(f"omega_1 ({D})", "omega_1 ~ (alpha-1)^b", "b (alpha-1)", 0.5, a[0], se[0], n,
                rng + f", dphi={dp[0]:g}" if len(dp) else rng)
        # the same with band centres: geometric means of the low and intermediate bands
        bands = np.array([band_centres(r) for r in pk]) if pk else np.zeros((0, 2))
        if len(set(dp)) > 1 and len(pk):
            a, se, n, _ = fit_loglog(bands[:, 0], dp, am1)
            add(f"omega_1 band centre ({D})", "<omega>_low ~ dphi^a (alpha-1)^b", "a (dphi)",
                0.5, a[0], se[0], n, rng)
            add(f"omega_1 band centre ({D})", "<omega>_low ~ dphi^a (alpha-1)^b",
                "b (alpha-1)", 0.5, a[1], se[1], n, rng)
        small = [r for r in pk if r.attrs["dphi"] <= max(1e-5, min(dp) if len(dp) else 0)]
        am1s = np.array([r.attrs["alpha"] - 1 for r in small])
        for key, paper in (("omega_2", 1.0), ("omega_3", 0.5)):
            y = np.array([r.attrs[key] for r in small], dtype=float)
            a, se, n, _ = fit_loglog(y, am1s)
            add(f"{key} ({D})", f"{key} ~ (alpha-1)^b", "b (alpha-1)", paper, a[0], se[0], n,
                rng + ", dphi <= 1e-5")
        if small:
            y = np.array([band_centres(r)[1] for r in small])
            a, se, n, _ = fit_loglog(y, am1s)
            add(f"omega_2 band centre ({D})", "<omega>_mid ~ (alpha-1)^b", "b (alpha-1)", 1.0,
                a[0], se[0], n, rng + ", dphi <= 1e-5")
        qs = [r for r in pk if np.isfinite(r.attrs.get("delta_star_low", math.nan))]
        if qs:
            y = np.array([r.attrs["delta_star_low"] for r in qs])
            xd = np.array([r.attrs["dphi"] for r in qs])
            xa = np.array([r.attrs["alpha"] - 1 for r in qs])
            if len(set(xd)) > 1:
                a, se, n, _ = fit_loglog(y, xd, xa)
                add(f"delta* ({D})", "delta* ~ dphi^a (alpha-1)^b", "a (dphi)", 0.5, a[0], se[0],
                    n, rng)
                add(f"delta* ({D})", "delta* ~ dphi^a (alpha-1)^b", "b (alpha-1)", -0.25, a[1],
                    se[1], n, rng)
            else:
                a, se, n, _ = fit_loglog(y, xa)
                add(f"delta* ({D})", "delta* ~ (alpha-1)^b", "b (alpha-1)", -0.25, a[0], se[0],
                    n, rng)
        if pk:
            d0 = min(dp)
            tr = [r for r in pk if math.isclose(r.attrs["dphi"], d0, rel_tol=1e-9)]
            T = np.array([low_mid_T(r)[0] for r in tr])
            a, se, n, _ = fit_loglog(T, [r.attrs["alpha"] - 1 for r in tr])
            add(f"<T> low band ({D})", "<T> ~ (alpha-1)^b", "b (alpha-1)",
                1.5 if dim == 2 else 1.25, a[0], se[0], n, rng + f", dphi={d0:g}")
        # Fig. 12 insets: low band H ~ dphi^2, intermediate/high band -S ~ dphi
        for a_ in values_of(pk, "alpha"):
            rr = [r for r in pk if r.attrs["alpha"] == a_]
            if len(set(r.attrs["dphi"] for r in rr)) < 3:
                continue
            Hl, Sh, xs = [], [], []
            for r in rr:
                nt = ~np.asarray(r["trivial"], dtype=bool)
                nq = int(r.attrs["n_quartic"])
                if nq < 1:
                    continue
                u2 = float(r.attrs["omega_unit"]) ** 2
                hp = np.asarray(r["h_projection"])[nt] * u2
                spj = np.asarray(r["s_projection"])[nt] * u2
                Hl.append(np.median(hp[:nq]))
                Sh.append(np.median(spj[nq:]))
                xs.append(r.attrs["dphi"])
            if len(xs) >= 3 and a_ == nearest(values_of(pk, "alpha"), 1.05):
                a, se, n, _ = fit_loglog(Hl, xs)
                add(f"H_i low band ({D}, alpha={a_:g})", "H ~ dphi^a (median)", "a (dphi)", 2.0,
                    a[0], se[0], n)
                a, se, n, _ = fit_loglog(Sh, xs)
                add(f"-S_i upper bands ({D}, alpha={a_:g})", "-S ~ dphi^a (median)", "a (dphi)",
                    1.0, a[0], se[0], n)
    return rows
