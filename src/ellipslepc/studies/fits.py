"""Study results as the paper's quantities: record selection, ensemble averages and the
log-log fits of the scaling laws (Eqs. 17-19, Figs. 9-17) that the figures draw and the report
tabulates.

Definitions (Schreck, Mailman, Chakraborty, O'Hern, Phys. Rev. E 85, 061305 (2012)):

* omega_1, omega_2, omega_3 (Sec. III A) are read off the *ensemble* D(omega) of each set of
  packings with the same (dim, N, alpha, variant, dphi), by the per-packing rule of
  :func:`ellipslepc.spectra.characteristic_frequencies` applied to the pooled modes
  (:func:`ensemble_frequencies`).  The per-packing medians of the quartic band and of the rest
  of the rotational band (:func:`band_medians`) are a second, robust estimator.
* <delta*> (Sec. III C) is the mean of delta* over every analysed mode of the quartic band of
  every packing of a set (:func:`set_delta_star`).
* 1 - e_0 . e_0^DM (Sec. I, ~ dphi^2) of a quartic-band mode is 1 - sqrt(1 - null_defect)
  (:func:`e0_deviation`); a set's value is the median over its analysed band modes
  (:func:`e0_table`).  N_r / N (Sec. II E) per aspect ratio: :func:`rattler_fraction`.
* Fit ranges: alpha_min < alpha - 1 <= alpha_max with aspect ratios compared to
  :data:`ALPHA_ATOL`; the fits in dphi (omega_1, delta*) over the paper's compression range of
  Figs. 9b / 10b (:data:`PAPER_DPHI_RANGE`, [fits] dphi_min / dphi_max), and again over every
  dphi > 0 with an offset, y = A (dphi + dphi_0)^a ... (:func:`fit_loglog_offset`): an onset
  packing at V/N ~ 1e-16 already carries a compression dphi_0 ~ 1e-8.

Contract: pure functions of :class:`~ellipslepc.studies.runner.Results` records; no drawing.
"""
from __future__ import annotations

import dataclasses
import math
from typing import List

import numpy as np

from ..core.geometry import dof_per_particle
from ..spectra import NEGATIVE_REL, characteristic_frequencies, dos_edges, dos_from_counts
from .config import FitsConfig

#: aspect ratios closer than this are the same (they are asked with at most 10 digits, and
#: 1.05 - 1 = 0.05000000000000004 must count as alpha - 1 <= 0.05)
ALPHA_ATOL = 1e-9

#: relative tolerance of the compression range's ends
DPHI_RTOL = 1e-6

#: the compression range (dphi_min, dphi_max) of the paper's fits in dphi: Fig. 9b (2D,
#: 1e-7 ... 1e-2) and Fig. 10b (3D, 1e-6 ... 1e-4)
PAPER_DPHI_RANGE = {2: (1e-7, 1e-2), 3: (1e-6, 1e-4)}

#: the compression range of the paper's Fig. 12 (2D N = 240, alpha = 1.05: dphi = 1e-6, 1e-5,
#: 1e-4, 1e-3), over which its insets show H ~ dphi^2 (low band) and -S ~ dphi (upper bands);
#: below it the onset's own compression (~1e-8) flattens both, above it the bands' shapes change
PAPER_DPHI_FIG12 = (1e-6, 1e-3)

#: the compression at which the paper reads omega_2, omega_3 (Fig. 9a: 2D at 1e-8; Fig. 10a: 3D
#: at 1e-6) and <T> (Fig. 16: 2D at 1e-7; Fig. 17: 3D at 1e-6); a study without that dphi is
#: fitted at its smallest
PAPER_DPHI_AT = {"omega_23": {2: 1e-8, 3: 1e-6}, "T": {2: 1e-7, 3: 1e-6}}
#: the paper's system sizes (Figs. 6, 9: N = 240 ellipses; Figs. 7, 10b: N = 512 ellipsoids):
#: the N of every row but omega_2 and omega_3 of a series that pools several N, when the
#: study has it
PAPER_N = {2: 240, 3: 512}
#: ... and the N of the figures read at PAPER_DPHI_AT (Figs. 9a, 10a: N = 240 in both; Figs.
#: 16, 17: PAPER_N): a row that pools several N keeps only that N when the study has it
PAPER_N_AT = {"omega_23": {2: 240, 3: 240}, "T": PAPER_N}

#: D(omega) bins of the ensemble estimator when the study file does not say ([spectra] bins)
DEFAULT_BINS = 50

#: a non-trivial eigenvalue of M with |lambda| <= ZERO_REL max|lambda| is zero to round-off
#: (about 500 eps; the dense eigensolver's error is a few eps max|lambda|): such a mode has
#: omega = 0 in the ensemble D(omega), as the paper plots zero modes not at all.  A packing of
#: alpha = 1.005, dphi = 1e-8 (2D N = 240) had one at omega = 2e-8, 180 times below the next
#: mode; binned, that single mode made the ensemble's low-band peak (D is per unit omega).
ZERO_REL = 1e-13


def alpha_in_range(alpha, lo, hi, atol=ALPHA_ATOL):
    """lo < alpha - 1 <= hi, with the aspect ratios compared to `atol`."""
    x = float(alpha) - 1.0
    return lo + atol < x <= hi + atol


def dphi_in_range(dphi, lo, hi, rtol=DPHI_RTOL):
    """lo <= dphi <= hi (relative tolerance rtol at both ends)."""
    return lo * (1.0 - rtol) <= float(dphi) <= hi * (1.0 + rtol)


def _fits_config(res):
    try:
        return res.config.fits
    except Exception:
        return FitsConfig()


def alpha_range(res):
    """(alpha_min, alpha_max) of the fits: the command line's, else the study's [fits]."""
    if getattr(res, "fit_range", None) is not None:
        return res.fit_range
    f = _fits_config(res)
    return float(f.alpha_min), float(f.alpha_max)


def dphi_range(res, dim):
    """(dphi_min, dphi_max) of the fits in dphi for `dim`: [fits] dphi_min / dphi_max, each
    defaulting to the paper's range (:data:`PAPER_DPHI_RANGE`)."""
    f = _fits_config(res)
    lo, hi = PAPER_DPHI_RANGE[dim]
    lo = lo if getattr(f, "dphi_min", None) is None else float(f.dphi_min)
    hi = hi if getattr(f, "dphi_max", None) is None else float(f.dphi_max)
    return lo, hi


def dos_bins(res):
    """The D(omega) bins of the study ([spectra] bins), DEFAULT_BINS without a configuration."""
    try:
        return int(res.config.spectra.bins)
    except Exception:
        return DEFAULT_BINS


def main(res, dim, series="main"):
    return [r for r in res.records if (r.attrs.get("series") == series
                                       or str(r.attrs.get("series")).startswith(series + "-"))
            and int(r.attrs["dim"]) == dim]

def omegas(r):
    ev = np.asarray(r["eigenvalues"], dtype=float)
    tr = np.asarray(r["trivial"], dtype=bool)
    return np.sqrt(np.clip(ev[~tr], 0.0, None)) * float(r["omega_unit"])


def nonzero_omegas(r):
    """omegas(r) without the modes that are zero to round-off (ZERO_REL of the largest
    eigenvalue of a record that holds them all; SLEPc records with only the lowest ones: the
    positive ones)."""
    om = omegas(r)
    if full_spectrum(r) and len(om):
        return om[om > math.sqrt(ZERO_REL) * float(om.max())]
    return om[om > 0]


def n_unstable(r):
    """The unstable modes of a packing record: its n_negative (spectra.analyse: non-trivial
    eigenvalues of M below -NEGATIVE_REL of its norm); for a record without it, the non-trivial
    eigenvalues below -NEGATIVE_REL max|lambda| (a full spectrum; else 0: not known)."""
    v = r.attrs.get("n_negative")
    if v is not None and np.isfinite(v):
        return int(v)
    if not full_spectrum(r):
        return 0
    ev = np.asarray(r["eigenvalues"], dtype=float)
    ev = ev[~np.asarray(r["trivial"], dtype=bool)]
    if not len(ev):
        return 0
    return int(np.sum(ev < -NEGATIVE_REL * float(np.abs(ev).max())))


def saddle(r):
    """Whether r was minimised to the round-off floor (stop "floor") and M still has a negative
    eigenvalue there: a saddle point of V, not a mechanically stable packing.  Packings minimised
    only to a loose tolerance (Fig. 18's stop = "vtol", damped MD's K_tol) are no minima by
    design and are never called saddles."""
    return str(r.attrs.get("stop", "floor")) == "floor" and r.attrs.get("minimizer") != "md" \
        and n_unstable(r) > 0


def without_saddles(res):
    """`res` (a studies.runner.Results) with the saddles (:func:`saddle`) moved from its
    records to its `saddles` list: the figures and the report are of stable packings only, and
    the report says which it left out."""
    keep = [r for r in res.records if not saddle(r)]
    if len(keep) == len(res.records):
        return res
    return dataclasses.replace(res, records=keep,
                               saddles=list(res.saddles) + [r for r in res.records if saddle(r)])

def pooled_dos(recs, bins=40, values=None):
    """D(omega) of the pooled modes of `recs` on log bins: (centres, D)."""
    if values is None:
        n_modes = sum(len(omegas(r)) for r in recs)
        values = [nonzero_omegas(r) for r in recs]
    else:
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
    df = dof_per_particle(dim)
    n_rot = (int(r.attrs["N"]) - int(r.attrs.get("n_rattlers", 0))) * (df - dim)
    lo = float(np.mean(tr[:nq])) if nq > 0 else math.nan
    mid = float(np.mean(tr[nq:n_rot])) if n_rot > nq else math.nan
    return lo, mid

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


def pick_N(recs, target):
    """The system size to draw when a figure of the paper is at N = `target`: target itself when
    the records have it, else the nearest in log N (the larger on a tie); None without
    records."""
    Ns = sorted({int(r.attrs["N"]) for r in recs})
    if not Ns:
        return None
    if int(target) in Ns:
        return int(target)
    return min(Ns, key=lambda n: (abs(math.log(n / target)), -n))


def at_N(recs, N):
    """The records of system size N."""
    return [r for r in recs if int(r.attrs["N"]) == int(N)]


def same_dphi(a, b):
    """Whether two compressions are the same (relative tolerance DPHI_RTOL; 0 only equals 0)."""
    return math.isclose(float(a), float(b), rel_tol=DPHI_RTOL, abs_tol=0.0)


# ------------------------------------------------------------------------------- rattlers

def rattler_fraction(recs):
    """N_r / N per aspect ratio (Sec. II E): [(alpha, mean, s.e.m., packings)] in increasing
    alpha, the mean and standard error over the packings of `recs` (N_r: particles with fewer
    than d + 1 contacts, removed recursively, the n_rattlers attribute)."""
    out = []
    for a in values_of(recs, "alpha"):
        x = [float(r.attrs["n_rattlers"]) / float(r.attrs["N"]) for r in sel(recs, alpha=a)
             if "n_rattlers" in r.attrs]
        m, e, n = mean_sem(x)
        out.append((a, m, e, n))
    return out


# ------------------------------------------------------------------------------- e_0 vs e_0^DM

def e0_deviation(r):
    """1 - e_0 . e_0^DM of every analysed quartic-band mode of a record (Sec. I: ~ dphi^2).

    The band mode m = e_0^DM (a unit eigenvector of the mass-weighted M) and e_0 = P0 m / |P0 m|,
    the unit vector of the null space of the mass-weighted H nearest to it (P0 its projector),
    have e_0 . e_0^DM = |P0 m| = sqrt(1 - d), where d = 1 - |P0 m|^2 is the null-space defect
    the quartic analysis stores (quartic_null_defect); computed as d / (1 + sqrt(1 - d)), without
    cancellation.  Empty without the per-mode data."""
    if "quartic_null_defect" not in r.data or "quartic_quartic_band" not in r.data:
        return np.zeros(0)
    d = np.asarray(r["quartic_null_defect"], dtype=float)
    band = np.asarray(r["quartic_quartic_band"], dtype=bool)
    d = np.clip(d[band & np.isfinite(d)], 0.0, 1.0)
    return d / (1.0 + np.sqrt(1.0 - d))


def e0_table(recs):
    """One dict per set (:func:`group_sets`) with quartic-band data: dim, N, alpha, variant,
    dphi, median (the median of 1 - e_0 . e_0^DM over every analysed band mode of every
    packing of the set, :func:`e0_deviation`), modes, packings, records."""
    out = []
    for key, rr in group_sets(recs).items():
        dim, N, alpha, variant, dphi = key
        vals = [e0_deviation(r) for r in rr]
        vals = [v for v in vals if len(v)]
        if not vals:
            continue
        allv = np.concatenate(vals)
        out.append(dict(dim=dim, N=N, alpha=alpha, variant=variant, dphi=dphi,
                        median=float(np.median(allv)), modes=int(len(allv)),
                        packings=len(vals), records=rr))
    return out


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


# ------------------------------------------------------------------------------- bands

def _sorted_omegas(r):
    return np.sort(omegas(r))


def _n_rot(r):
    """N' (d_f - d): the rotational modes of the non-rattlers."""
    dim = int(r.attrs["dim"])
    n_prime = int(r.attrs["N"]) - int(r.attrs.get("n_rattlers", 0))
    return n_prime * (dof_per_particle(int(dim)) - int(dim))


def full_spectrum(r):
    """Whether the record holds every eigenvalue (the dense path; SLEPc with nev: the lowest)."""
    n = int(r.attrs["N"]) * dof_per_particle(int(r.attrs["dim"]))
    return len(np.asarray(r["eigenvalues"])) >= n


def band_medians(r):
    """Median frequencies of the quartic band (the lowest n_quartic non-trivial modes) and of the
    rest of the rotational band (the next N'(d_f - d) - n_quartic), as in low_mid_T; NaN when a
    band is empty or not all of it is in the record."""
    if float(r.attrs["alpha"]) <= 1.0 + ALPHA_ATOL:
        return math.nan, math.nan          # disks and spheres: no rotational band
    om = _sorted_omegas(r)
    nq = int(r.attrs.get("n_quartic", 0))
    n_rot = _n_rot(r)
    low = float(np.median(om[:nq])) if 0 < nq <= len(om) else math.nan
    mid = float(np.median(om[nq:n_rot])) if nq < n_rot <= len(om) else math.nan
    return low, mid


# ------------------------------------------------------------------------------- ensembles

def set_key(r):
    """The set a packing belongs to: (dim, N, alpha, variant, dphi)."""
    a = r.attrs
    return (int(a["dim"]), int(a["N"]), float(f"{float(a['alpha']):.10g}"),
            str(a.get("variant", "")), float(a["dphi"]))


def group_sets(recs):
    """{set_key: [records]} in sorted key order."""
    out = {}
    for r in recs:
        out.setdefault(set_key(r), []).append(r)
    return {k: out[k] for k in sorted(out)}


def _cumulative(r, edges):
    """(number of non-trivial modes of r with omega below each edge, number of non-trivial
    modes): exact from the eigenvalues, or, for a record with only the lowest eigenvalues,
    interpolated from its own D(omega) (dos_edges, dos: inertia counts of the SLEPc path)."""
    if full_spectrum(r) or "dos" not in r.data:
        om = np.sort(nonzero_omegas(r))
        return np.searchsorted(om, edges, side="left").astype(float), len(omegas(r))
    e = np.asarray(r["dos_edges"], dtype=float)
    D = np.asarray(r["dos"], dtype=float)
    n = (int(r.attrs["N"]) * dof_per_particle(int(r.attrs["dim"]))
         - int(np.sum(np.asarray(r["trivial"], bool))))
    C = np.concatenate([[0.0], np.cumsum(D * np.diff(e)) * n])
    return np.interp(edges, e, C, left=0.0, right=C[-1]), n


def ensemble_dos(recs, bins=DEFAULT_BINS):
    """(edges, D) of the pooled modes of `recs` on `bins` log bins from the lowest to the
    highest non-zero frequency: D(omega) = (N(omega + d omega) - N(omega)) / (N_modes d omega)
    with every packing's modes counted (spectra.dos_edges, spectra.dos_from_counts, the
    per-packing definitions).  (None, None) without two positive frequencies."""
    lo, hi = math.inf, 0.0
    for r in recs:
        pos = nonzero_omegas(r)
        if len(pos):
            lo, hi = min(lo, float(pos.min())), max(hi, float(pos.max()))
        if not full_spectrum(r) and "dos_edges" in r.data:
            e = np.asarray(r["dos_edges"], dtype=float)
            lo, hi = min(lo, float(e[0])), max(hi, float(e[-1]))
    if not (math.isfinite(lo) and hi > lo):
        return None, None
    edges = dos_edges(lo, hi, bins)
    counts = np.zeros(len(edges))
    n_modes = 0
    for r in recs:
        c, n = _cumulative(r, edges)
        counts += c
        n_modes += n
    return edges, dos_from_counts(edges, counts, n_modes)


def pooled_band_top(recs):
    """The top of the quartic band in the pooled spectrum: geometrically halfway between the
    median (over packings) of the band's highest mode and the median of the next mode; the
    band's highest mode when the two overlap; None without a band."""
    tops, nexts = [], []
    for r in recs:
        nq = int(r.attrs.get("n_quartic", 0))
        om = _sorted_omegas(r)
        if 0 < nq < len(om):
            tops.append(float(om[nq - 1]))
            nexts.append(float(om[nq]))
        elif 0 < nq == len(om):
            tops.append(float(om[-1]))
    if not tops:
        return None
    top = float(np.median(tops))
    nxt = float(np.median(nexts)) if nexts else math.nan
    if math.isfinite(nxt) and nxt > top > 0:
        return math.sqrt(top * nxt)
    return top * 1.0000001


def ensemble_frequencies(recs, bins=DEFAULT_BINS):
    """(omega_1, omega_2, omega_3) of the paper (Sec. III A) read off the ensemble D(omega) of
    `recs` (:func:`ensemble_dos`) by spectra.characteristic_frequencies, the per-packing rule:
    omega_1 the low-band peak, omega_2 the intermediate peak, omega_3 the largest omega < 1 with
    D < 0.15.  One record gives the per-packing values."""
    edges, D = ensemble_dos(recs, bins)
    if edges is None:
        return math.nan, math.nan, math.nan
    return characteristic_frequencies(edges, D, pooled_band_top(recs))


def set_delta_star(recs):
    """<delta*> of a set (b_s sqrt(m)): the mean of delta* over every analysed mode of the
    quartic band of every packing (modes with c4 <= 0 have no delta* and are left out), with the
    s.e.m. over the packings' own means, the number of modes and of packings.  Records without
    the per-mode data contribute their delta_star_low."""
    vals, per = [], []
    for r in recs:
        if "quartic_delta_star" in r.data:
            u = float(r.attrs.get("delta_unit", 1.0))
            ds = np.asarray(r["quartic_delta_star"], dtype=float) / u
            band = np.asarray(r["quartic_quartic_band"], dtype=bool)
            x = ds[band & np.isfinite(ds)]
        else:
            x = np.asarray([float(r.attrs.get("delta_star_low", math.nan))])
            x = x[np.isfinite(x)]
        if len(x):
            vals.append(x)
            per.append(float(np.mean(x)))
    if not vals:
        return math.nan, math.nan, 0, 0
    allv = np.concatenate(vals)
    return float(np.mean(allv)), mean_sem(per)[1], int(len(allv)), len(per)


def ensemble_table(recs, bins=DEFAULT_BINS):
    """One dict per set (:func:`group_sets`): dim, N, alpha, variant, dphi, records, packings,
    seeds, omega_1..3 (ensemble D), w_low / w_mid (band medians: mean, s.e.m.), delta_star
    (mean over the band modes, s.e.m., modes), T_low / T_mid (mean <T>)."""
    out = []
    for key, rr in group_sets(recs).items():
        dim, N, alpha, variant, dphi = key
        w1, w2, w3 = ensemble_frequencies(rr, bins)
        bm = np.array([band_medians(r) for r in rr]).reshape(-1, 2)
        ds, ds_se, n_modes, _ = set_delta_star(rr)
        T = np.array([low_mid_T(r) for r in rr]).reshape(-1, 2)
        out.append(dict(dim=dim, N=N, alpha=alpha, variant=variant, dphi=dphi, records=rr,
                        packings=len(rr), seeds=len({r.attrs.get("seed") for r in rr}),
                        omega_1=w1, omega_2=w2, omega_3=w3,
                        w_low=mean_sem(bm[:, 0])[:2], w_mid=mean_sem(bm[:, 1])[:2],
                        delta_star=(ds, ds_se, n_modes),
                        T_low=mean_sem(T[:, 0])[0], T_mid=mean_sem(T[:, 1])[0]))
    return out


# ------------------------------------------------------------------------------- fits

def fit_loglog_offset(y, dphi, *xs):
    """log y = c + a log(dphi + dphi_0) + sum_k b_k log x_k by least squares with dphi_0 >= 0
    free (profiled over dphi_0, then refined); standard errors from the residual variance and
    the Jacobian in (c, a, b..., log dphi_0).

    Returns dict(coef = (a, b...), se, n, c, dphi_0, dphi_0_se); coef NaN with fewer than
    len(xs) + 4 points or fewer than 3 distinct dphi."""
    from scipy.optimize import minimize_scalar
    y = np.asarray(y, dtype=float)
    dp = np.asarray(dphi, dtype=float)
    X = [np.asarray(x, dtype=float) for x in xs]
    ok = np.isfinite(y) & (y > 0) & np.isfinite(dp) & (dp > 0)
    for x in X:
        ok &= np.isfinite(x) & (x > 0)
    n, k = int(ok.sum()), 1 + len(X)
    nan = dict(coef=np.full(k, math.nan), se=np.full(k, math.nan), n=n, c=math.nan,
               dphi_0=math.nan, dphi_0_se=math.nan)
    if n < k + 3 or len(set(np.round(np.log10(dp[ok]), 6))) < 3:
        return nan
    b = np.log(y[ok])
    dp = dp[ok]
    L = [np.log(x[ok]) for x in X]

    def design(d0):
        return np.column_stack([np.ones(n), np.log(dp + d0)] + L)

    def solve(d0):
        A = design(d0)
        coef, *_ = np.linalg.lstsq(A, b, rcond=None)
        return coef, float(np.sum((b - A @ coef) ** 2))

    if np.linalg.matrix_rank(design(0.0)) < k + 1:
        return nan
    t_lo, t_hi = math.log(dp.min()) - 8 * math.log(10), math.log(dp.max())
    grid = np.linspace(t_lo, t_hi, 81)
    sse = [solve(math.exp(t))[1] for t in grid]
    j = int(np.argmin(sse))
    if solve(0.0)[1] <= sse[j]:
        d0 = 0.0
    else:
        a_, b_ = grid[max(j - 1, 0)], grid[min(j + 1, len(grid) - 1)]
        r = minimize_scalar(lambda t: solve(math.exp(t))[1], bounds=(a_, b_),
                            method="bounded", options=dict(xatol=1e-6))
        d0 = math.exp(float(r.x)) if r.fun <= sse[j] else math.exp(grid[j])
    coef, s = solve(d0)
    dof = n - (k + 2)
    se, d0_se = np.full(k, math.nan), math.nan
    if dof > 0:
        s2 = s / dof
        if d0 > 0 and d0 < dp.max():
            J = np.column_stack([design(d0), coef[1] * d0 / (dp + d0)])
            cov = s2 * np.linalg.pinv(J.T @ J)
            se = np.sqrt(np.abs(np.diag(cov)))[1:k + 1]
            d0_se = d0 * float(np.sqrt(abs(cov[-1, -1])))
        else:                   # dphi_0 at its bound: the plain fit's errors
            A = design(d0)
            se = np.sqrt(np.abs(np.diag(s2 * np.linalg.pinv(A.T @ A))))[1:]
    return dict(coef=coef[1:], se=se, n=n, c=float(coef[0]), dphi_0=float(d0),
                dphi_0_se=float(d0_se))


def _decades(x):
    x = np.asarray([v for v in x if np.isfinite(v) and v > 0], dtype=float)
    return float(math.log10(x.max() / x.min())) if len(x) >= 2 else 0.0


#: the ranges of the paper's claims, in decades (Sec. III A: "over at least two orders of
#: magnitude in alpha - 1 and five orders of magnitude in dphi")
PAPER_DECADES = {"alpha": 2.0, "dphi": 5.0}


def at_paper_n(sets, n):
    """The sets (dicts with "N", or records) whose packings have N = n, or all of them when
    none has."""
    def N_of(s):
        return int(s["N"] if isinstance(s, dict) else s.attrs["N"])
    got = [s for s in sets if N_of(s) == n]
    return got or list(sets)


def paper_or_smallest(dphis, want):
    """The dphi among `dphis` equal to the paper's `want` (to DPHI_RTOL), else the smallest."""
    for d in sorted(set(dphis)):
        if math.isclose(d, want, rel_tol=DPHI_RTOL, abs_tol=0.0):
            return d
    return min(dphis)

#: an exponent is reproduced when it is within 2 s.e. of the paper's or within this fraction of
#: it (the paper quotes simple fractions read off log-log plots)
VERDICT_RTOL = 0.1


def verdict(row):
    """'reproduced (...)', 'not reproduced: ...' or 'not tested: ...' / 'inconclusive: ...' for
    a fit row: |ours - paper| <= max(2 s.e., VERDICT_RTOL |paper|) reproduces the paper's
    exponent, unless the s.e. is larger than a quarter of it."""
    ours, se, paper = row["ours"], row["se"], row["paper"]
    var = "dphi" if row["variable"].startswith("a (dphi") else "alpha"
    span = row.get("span", math.nan)
    want = row.get("paper_span") or PAPER_DECADES[var]
    short = ""
    if math.isfinite(span) and span < want - 0.05:
        short = (f"the fit spans {span:.1f} decades of {'dphi' if var == 'dphi' else 'alpha-1'}"
                 f" (paper: {want:.2g})")
    if not math.isfinite(ours):
        return "not tested: " + (row.get("why") or f"too few points ({row['n']})")
    if not math.isfinite(se):
        return f"inconclusive: no standard error ({row['n']} points)"
    if 2 * se > 0.5 * abs(paper):
        return f"inconclusive: s.e. {se:.2g} too large" + (f"; {short}" if short else "")
    diff = ours - paper
    z = abs(diff) / se if se > 0 else math.inf
    tail = f"; {short}" if short else ""
    if abs(diff) <= 2 * se:
        return "reproduced (within 2 s.e.)" + tail
    if abs(diff) <= VERDICT_RTOL * abs(paper):
        return (f"reproduced (within {VERDICT_RTOL:.0%} of the paper's value; {z:.1f} s.e.)"
                + tail)
    why = [f"off by {diff:+.2f} ({z:.1f} s.e.)"]
    if short:
        why.append(short)
    return "not reproduced: " + "; ".join(why)


def _span(var, x_alpha, x_dphi):
    return _decades(x_dphi) if var.startswith("a (dphi") else _decades(x_alpha)


def compute_fits(res) -> List[dict]:
    """The scaling laws of the paper, fitted to this study: list of dicts (quantity, law,
    variable, paper, ours, se, n, note = the fit range, estimator, N, seeds, packings, span
    [decades], verdict).  The main estimator keeps the row names omega_1 (2D), omega_2 (2D),
    omega_3 (2D), delta* (2D), ...; the others have rows of their own (band median, offset
    fit)."""
    lo, hi = alpha_range(res)
    bins = dos_bins(res)
    rows = []

    def add(q, law, var, paper, a, se, n, note, recs, xa, xd, estimator, why="",
            paper_span=None):
        row = dict(quantity=q, law=law, variable=var, paper=paper, ours=float(a), se=float(se),
                   n=int(n), note=note, estimator=estimator,
                   N=sorted({int(r.attrs["N"]) for r in recs}),
                   seeds=len({r.attrs.get("seed") for r in recs}), packings=len(recs),
                   span=_span(var, xa, xd), paper_span=paper_span, why=why)
        row["verdict"] = verdict(row)
        rows.append(row)

    for dim in (2, 3):
        recs_dim = [r for r in main(res, dim) if alpha_in_range(r.attrs["alpha"], lo, hi)]
        Ns = sorted({int(r.attrs["N"]) for r in recs_dim})
        # every N together (the paper's rows), and each N alone where there are several (a
        # finite-size series: does a gap to the paper close with N?)
        groups = [(f"{dim}D", recs_dim)]
        if len(Ns) > 1:
            groups += [(f"{dim}D, N = {N}", [r for r in recs_dim if int(r.attrs["N"]) == N])
                       for N in Ns]
        for D, recs in groups:
            if not recs:
                continue
            pk_all = [r for r in recs if r.attrs["dphi"] > 0]
            if not pk_all:
                continue
            dlo, dhi = dphi_range(res, dim)
            arng = f"{lo:g} < alpha-1 <= {hi:g}"
            drng = f"{dlo:g} <= dphi <= {dhi:g}"
            sets_all = ensemble_table(pk_all, bins)
            d0 = paper_or_smallest([s["dphi"] for s in sets_all],
                                   PAPER_DPHI_AT["omega_23"][dim])
            at_d0 = at_paper_n([s for s in sets_all if s["dphi"] == d0],
                               PAPER_N_AT["omega_23"][dim])
            dT = paper_or_smallest([s["dphi"] for s in sets_all], PAPER_DPHI_AT["T"][dim])
            # every other row at the paper's N (Figs. 9b, 10b, 12, 15) where the rows pool
            # several N and the study has it; the rows of each N alone follow
            pk = at_paper_n(pk_all, PAPER_N[dim])
            sets = at_paper_n(sets_all, PAPER_N[dim])
            in_d = [s for s in sets if dphi_in_range(s["dphi"], dlo, dhi)]

            def srecs(ss):
                return [r for s in ss for r in s["records"]]

            def fit_sets(q, law1, law2, ss, key, pa, pb, est, rng, pspan=None):
                """a (dphi), b (alpha-1) of y over the sets ss (b only with one dphi)."""
                y = np.array([s[key] if np.isscalar(s[key]) else s[key][0] for s in ss], float)
                xd = np.array([s["dphi"] for s in ss])
                xa = np.array([s["alpha"] - 1 for s in ss])
                rr = srecs(ss)
                if len(set(xd)) > 1:
                    a, se, n, _ = fit_loglog(y, xd, xa)
                    add(q, law1, "a (dphi)", pa, a[0], se[0], n, rng, rr, xa, xd, est,
                        paper_span=pspan)
                    add(q, law1, "b (alpha-1)", pb, a[1], se[1], n, rng, rr, xa, xd, est)
                else:
                    a, se, n, _ = fit_loglog(y, xa)
                    add(q, law2, "b (alpha-1)", pb, a[0], se[0], n,
                        rng + (f", dphi={xd[0]:g}" if len(xd) else ""), rr, xa, xd, est,
                        why="" if len(xd) else f"no sets with {drng}")

            def fit_offset(q, law, ss, key, pa, pb, est, pspan=None, where="all dphi > 0"):
                """a (dphi) and, unless pb is None, b (alpha-1) rows of an offset fit."""
                y = np.array([s[key] if np.isscalar(s[key]) else s[key][0] for s in ss], float)
                xd = np.array([s["dphi"] for s in ss])
                xa = np.array([s["alpha"] - 1 for s in ss])
                f = fit_loglog_offset(y, xd, xa)
                note = f"{arng}, {where}"
                if math.isfinite(f["dphi_0"]):
                    note += f", dphi_0 = {f['dphi_0']:.2g}" + (
                        f" ± {f['dphi_0_se']:.1g}" if math.isfinite(f["dphi_0_se"]) else "")
                why = "" if len(set(xd)) >= 3 else "fewer than 3 dphi"
                rr = srecs(ss)
                add(q, law, "a (dphi)", pa, f["coef"][0], f["se"][0], f["n"], note, rr, xa, xd,
                    est, why, paper_span=pspan)
                if pb is not None:
                    add(q, law, "b (alpha-1)", pb, f["coef"][1], f["se"][1], f["n"], note, rr,
                        xa, xd, est, why)

            # omega_1: the ensemble D(omega) peak (main), with an offset, and the band medians
            ens = "low-band peak of the ensemble D(omega) of each (alpha, dphi) set (Sec. III A)"
            span_w1 = _decades(PAPER_DPHI_RANGE[dim])           # Figs. 9b, 10b
            span_ds = 4.0 if dim == 2 else 2.0                  # Fig. 15 insets: 1e-8 (1e-6)..1e-4
            fit_sets(f"omega_1 ({D})", "omega_1 ~ dphi^a (alpha-1)^b", "omega_1 ~ (alpha-1)^b",
                     in_d, "omega_1", 0.5, 0.5, ens + "; the paper's dphi range (Figs. 9b, 10b)",
                     f"{arng}, {drng}", pspan=span_w1)
            fit_offset(f"omega_1 offset fit ({D})", "omega_1 = A (dphi + dphi_0)^a (alpha-1)^b",
                       sets, "omega_1", 0.5, 0.5, ens + "; every dphi > 0, dphi_0 fitted",
                       pspan=span_w1)
            med = [r for r in pk if dphi_in_range(r.attrs["dphi"], dlo, dhi)]
            bm = np.array([band_medians(r) for r in med]).reshape(-1, 2)
            xd = np.array([r.attrs["dphi"] for r in med])
            xa = np.array([r.attrs["alpha"] - 1 for r in med])
            est = "median frequency of the quartic band, per packing"
            law = "median_low ~ dphi^a (alpha-1)^b"
            if len(set(xd)) > 1:
                a, se, n, _ = fit_loglog(bm[:, 0], xd, xa)
                add(f"omega_1 band median ({D})", law, "a (dphi)", 0.5, a[0], se[0], n,
                    f"{arng}, {drng}", med, xa, xd, est)
                add(f"omega_1 band median ({D})", law, "b (alpha-1)", 0.5, a[1], se[1], n,
                    f"{arng}, {drng}", med, xa, xd, est)
            else:
                a, se, n, _ = fit_loglog(bm[:, 0], xa)
                add(f"omega_1 band median ({D})", "median_low ~ (alpha-1)^b", "b (alpha-1)", 0.5,
                    a[0], se[0], n, f"{arng}, {drng}", med, xa, xd, est)
            # omega_2, omega_3 at the paper's dphi (Figs. 9a, 10a), where omega_2 < omega_3
            tracked = [s for s in at_d0 if np.isfinite(s["omega_2"]) and np.isfinite(s["omega_3"])
                       and s["omega_2"] < s["omega_3"]]
            xa = np.array([s["alpha"] - 1 for s in tracked])
            for key, paper in (("omega_2", 1.0), ("omega_3", 0.5)):
                y = np.array([s[key] for s in tracked], dtype=float)
                a, se, n, _ = fit_loglog(y, xa)
                add(f"{key} ({D})", f"{key} ~ (alpha-1)^b", "b (alpha-1)", paper, a[0], se[0], n,
                    f"{arng}, dphi={d0:g}, where omega_2 < omega_3", srecs(tracked), xa, [d0],
                    ens.replace("low-band peak", "intermediate peak" if key == "omega_2" else
                                "largest omega < 1 with D < 0.15"),
                    why=f"omega_2 < omega_3 at fewer than 2 alpha (dphi={d0:g})")
            r0 = srecs(at_d0)
            y = np.array([band_medians(r)[1] for r in r0])
            xa = np.array([r.attrs["alpha"] - 1 for r in r0])
            a, se, n, _ = fit_loglog(y, xa)
            add(f"omega_2 band median ({D})", "median_mid ~ (alpha-1)^b", "b (alpha-1)", 1.0, a[0],
                se[0], n, f"{arng}, dphi={d0:g}", r0, xa, [d0],
                "median frequency of the rest of the rotational band, per packing")
            # <delta*>: mean over every analysed quartic-band mode of each set
            qs = [s for s in sets if s["delta_star"][2] > 0]
            if qs:
                est = "<delta*>: mean over every analysed quartic-band mode of each set"
                fit_sets(f"delta* ({D})", "delta* ~ dphi^a (alpha-1)^b", "delta* ~ (alpha-1)^b",
                         [s for s in qs if dphi_in_range(s["dphi"], dlo, dhi)], "delta_star",
                         0.5, -0.25, est + "; the paper's dphi range (Figs. 9b, 10b)",
                         f"{arng}, {drng}", pspan=span_ds)
                if len({s["dphi"] for s in qs}) >= 3:
                    fit_offset(f"delta* offset fit ({D})",
                               "delta* = A (dphi + dphi_0)^a (alpha-1)^b", qs, "delta_star", 0.5,
                               -0.25, est + "; every dphi > 0, dphi_0 fitted", pspan=span_ds)
            # 1 - e_0 . e_0^DM of the quartic band (Sec. I: ~ dphi^2; no figure in the paper)
            # fitted over the paper's dphi range, as omega_1 and delta* (the onset's own
            # compression of ~1e-8 flattens it below), and again over every dphi with an offset
            e_all = [s for s in e0_table(pk) if s["median"] > 0]
            es = [s for s in e_all if dphi_in_range(s["dphi"], dlo, dhi)]
            e_est = ("median of 1 - e_0.e_0^DM = 1 - sqrt(1 - null_defect) over the analysed "
                     "quartic-band modes of each (alpha, dphi) set")
            if es:
                ey = np.array([s["median"] for s in es], dtype=float)
                exd = np.array([s["dphi"] for s in es])
                exa = np.array([s["alpha"] - 1 for s in es])
                if len(set(exa)) > 1:
                    a, se, n, _ = fit_loglog(ey, exd, exa)
                else:
                    a, se, n, _ = fit_loglog(ey, exd)
                law = "1 - e_0.e_0^DM ~ dphi^a" + (" (alpha-1)^b" if len(set(exa)) > 1 else "")
                add(f"1 - e_0.e_0^DM ({D})", law,
                    "a (dphi)", 2.0, a[0], se[0], n, f"{arng}, {drng}, quartic data",
                    srecs(es), exa, exd, e_est + "; the paper's dphi range (Figs. 9b, 10b)",
                    why="" if len(set(exd)) > 1 else "quartic-band data at fewer than 2 dphi",
                    paper_span=span_w1)
            if len({s["dphi"] for s in e_all}) >= 3 and len({s["alpha"] for s in e_all}) > 1:
                fit_offset(f"1 - e_0.e_0^DM offset fit ({D})",
                           "1 - e_0.e_0^DM = A (dphi + dphi_0)^a (alpha-1)^b", e_all, "median",
                           2.0, None, e_est + "; every dphi > 0, dphi_0 fitted", pspan=span_w1,
                           where="all dphi > 0 with quartic data")
            # <T> of the low and intermediate bands at the paper's dphi (Figs. 16b, 17 insets)
            rT = srecs(at_paper_n([s for s in sets_all if s["dphi"] == dT],
                                  PAPER_N_AT["T"][dim]))
            xT = np.array([r.attrs["alpha"] - 1 for r in rT])
            T = np.array([low_mid_T(r) for r in rT]).reshape(-1, 2)
            for j, band in ((0, "low"), (1, "intermediate")):
                a, se, n, _ = fit_loglog(T[:, j], xT)
                add(f"<T> {band} band ({D})", "<T> ~ (alpha-1)^b", "b (alpha-1)",
                    1.5 if dim == 2 else 1.25, a[0], se[0], n, f"{arng}, dphi={dT:g}", rT, xT,
                    [dT], f"mean translational content of the {band} band, per packing",
                    paper_span=_decades([1e-3, 5e-2]))           # Figs. 16b, 17: 1.001..1.05
            # Fig. 12 insets: low band H ~ dphi^2, intermediate/high band -S ~ dphi, per
            # packing at alpha = 1.05, fitted over the paper's Fig. 12 range and again over every
            # dphi > 0 with an offset (the onset's own compression)
            a_ = nearest(values_of(pk, "alpha"), 1.05)
            rr = sel(pk, alpha=a_) if a_ is not None else []
            Hl, Sh, xs, used = [], [], [], []
            for r in rr:
                nq = int(r.attrs["n_quartic"])
                if nq < 1:
                    continue
                nt = ~np.asarray(r["trivial"], dtype=bool)
                u2 = float(r.attrs["omega_unit"]) ** 2
                Hl.append(np.median(np.asarray(r["h_projection"])[nt][:nq] * u2))
                Sh.append(np.median(np.asarray(r["s_projection"])[nt][nq:] * u2))
                xs.append(r.attrs["dphi"])
                used.append(r)
            Hl, Sh, xs = np.array(Hl, float), np.array(Sh, float), np.array(xs, float)
            f12 = np.array([dphi_in_range(d, *PAPER_DPHI_FIG12) for d in xs], bool)
            if len(set(xs)) >= 3:
                est = "median over the band's modes, per packing"
                span12 = _decades(PAPER_DPHI_FIG12)
                r12 = [r for r, k in zip(used, f12) if k]
                rng12 = f"alpha={a_:g}, {PAPER_DPHI_FIG12[0]:g} <= dphi <= {PAPER_DPHI_FIG12[1]:g}"
                for q, law, paper, y in (("H_i low band", "H ~ dphi^a (median)", 2.0, Hl),
                                         ("-S_i upper bands", "-S ~ dphi^a (median)", 1.0, Sh)):
                    a, se, n, _ = fit_loglog(y[f12], xs[f12])
                    add(f"{q} ({D}, alpha={a_:g})", law, "a (dphi)", paper, a[0], se[0], n,
                        rng12, r12, [], xs[f12], est + "; the paper's dphi range (Fig. 12)",
                        why=f"fewer than 2 dphi in {rng12}", paper_span=span12)
                    f = fit_loglog_offset(y, xs)
                    note = f"alpha={a_:g}, all dphi > 0"
                    if math.isfinite(f["dphi_0"]):
                        note += f", dphi_0 = {f['dphi_0']:.2g}"
                    add(f"{q} offset fit ({D}, alpha={a_:g})",
                        law.replace("dphi^a", "(dphi + dphi_0)^a"), "a (dphi)", paper,
                        f["coef"][0], f["se"][0], f["n"], note, used, [], xs,
                        est + "; every dphi > 0, dphi_0 fitted", paper_span=span12)
    return rows
