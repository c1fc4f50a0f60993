"""Analysis definitions of the study report (issue 14): fit ranges, omega_1..3 of the ensemble
D(omega), compression fits with an onset offset, <delta*> over the whole quartic band, and the
report's scaling table.  Synthetic records only (no packings): every test runs in well under a
second, and each one fails on the definition it replaced."""
import dataclasses
import math
import re

import numpy as np
import pytest

from ellipslepc.spectra import characteristic_frequencies, dos_edges, dos_from_counts
from ellipslepc.studies import fits
from ellipslepc.studies.report import write_report
from ellipslepc.studies.runner import Record, Results

TOML = """name = "synthetic"
[study]
dims = [2]
N = [60]
alpha = [1.002, 1.005, 1.01, 1.02, 1.05]
dphi = [1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2]
samples = 2
[spectra]
bins = 50
[fits]
alpha_max = 0.05
"""


def synth(alpha, dphi, seed, N=30, w1=1e-3, w2=3e-2, edge=0.3, top=2.3, delta_star=None):
    """A 2D record with a known spectrum: n_quartic = N/3 modes log-normal about w1 (the
    quartic band), the other N - N/3 rotational modes about w2, and 2N - 2 translational modes
    uniform on [edge, top] (a plateau D = (2N - 2) / (3N (top - edge)) ~ 0.33 that starts at
    `edge`: omega_3 = edge).  delta_star: per-mode delta* of the band (quartic datasets)."""
    key = (seed * 7919 + int(round(-math.log10(dphi) * 100)) + int(round(alpha * 1e6))) % 2**32
    rng = np.random.default_rng(key)
    nq = N // 3
    om = np.sort(np.concatenate([w1 * np.exp(0.15 * rng.normal(size=nq)),
                                 w2 * np.exp(0.3 * rng.normal(size=N - nq)),
                                 rng.uniform(edge, top, size=2 * N - 2)]))
    triv = np.zeros(3 * N, bool)
    triv[:2] = True
    nan2 = [np.nan, np.nan]
    data = dict(eigenvalues=np.concatenate([[0.0, 0.0], om ** 2]), trivial=triv,
                translational=np.concatenate([nan2, np.where(om >= edge, 0.9, 0.01)]),
                h_projection=np.concatenate([nan2, om ** 2]),
                s_projection=np.concatenate([nan2, np.zeros_like(om)]))
    attrs = dict(series="main", task=f"main/d2_N{N}_a{alpha:.6g}_v0_s{seed}", dim=2, N=N,
                 alpha=alpha, dphi=dphi, seed=seed, variant="v", n_quartic=nq, n_rattlers=0,
                 omega_unit=1.0, nz_rule=1, z=4.5, z_iso=6, n_iso=3 * N - 2,
                 n_contacts=3 * N - 2 - nq, phi_J=0.84, delta_star_low=math.nan)
    if delta_star is not None:
        ds = np.concatenate([np.asarray(delta_star, float), [np.nan]])
        data.update(quartic_delta_star=ds * 2.0,                   # delta_unit = 2
                    quartic_quartic_band=np.arange(len(ds)) < len(ds) - 1,
                    quartic_mode_index=2 + np.arange(len(ds)))
        attrs.update(delta_unit=2.0, delta_star_low=float(np.nanmean(delta_star)))
    return Record(f"/{attrs['task']}/dphi{dphi:.3g}", attrs, data)


AM1 = [2e-3, 5e-3, 1e-2, 2e-2, 5e-2]         # alpha - 1 of the small study
DPHI = [1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2]
DPHI0 = 1e-8                                 # the onset's own compression


def scaling_study():
    """omega_1 = 0.3 (dphi + dphi_0)^1/2 (alpha - 1)^1/2, omega_2 = 3 (alpha - 1) and
    <delta*> = 0.1 (dphi + dphi_0)^1/2 (alpha - 1)^-1/4 (at dphi 1e-8, 1e-6, 1e-4), two seeds;
    alpha = 1 + 0.05 is in it (1.05 - 1 = 0.05000000000000004 > alpha_max = 0.05)."""
    recs = []
    rng = np.random.default_rng(5)
    for a in AM1:
        for d in DPHI:
            for s in (1, 2):
                ds = None
                if d in (1e-8, 1e-6, 1e-4):
                    ds = 0.1 * math.sqrt(d + DPHI0) * a ** -0.25 * np.exp(
                        0.05 * rng.normal(size=5 + s))
                recs.append(synth(1 + a, d, s, N=60, w1=0.3 * math.sqrt((d + DPHI0) * a),
                                  w2=3 * a, delta_star=ds))
    return Results("synthetic.h5", dict(config=TOML, n_done=10, n_tasks=10, partial=0), recs)


def rows_of(rows, quantity):
    return {r["variable"]: r for r in rows if r["quantity"] == quantity}


# ------------------------------------------------------------------------------- 1. fit ranges

def test_alpha_range_compares_aspect_ratios_with_a_tolerance():
    assert 1.05 - 1 > 0.05                     # the defect: a plain comparison drops it
    assert fits.alpha_in_range(1.05, 0.0, 0.05)
    assert fits.alpha_in_range(1 + 0.05, 0.0, 0.05)
    assert fits.alpha_in_range(1.0499999999999998, 0.0, 0.05)   # A/B of a packing asked at 1.05
    assert not fits.alpha_in_range(1.0500001, 0.0, 0.05)
    assert not fits.alpha_in_range(1.0, 0.0, 0.05)             # disks: alpha - 1 = 0 > 0 is false
    assert not fits.alpha_in_range(1.001, 0.001, 0.05)         # the lower end stays exclusive
    assert fits.alpha_in_range(1.002, 0.001, 0.05)
    assert fits.dphi_in_range(1e-7 * (1 - 1e-12), 1e-7, 1e-2)
    assert not fits.dphi_in_range(1e-8, 1e-7, 1e-2)


def test_fits_keep_alpha_1_05_at_alpha_max_0_05():
    res = scaling_study()
    rows = fits.compute_fits(res)
    w1 = rows_of(rows, "omega_1 (2D)")
    # 5 aspect ratios x the 6 dphi of Fig. 9b (1e-7 ... 1e-2): the alpha = 1.05 sets are in
    assert w1["a (dphi)"]["n"] == 5 * 6 and w1["b (alpha-1)"]["n"] == 30
    assert w1["b (alpha-1)"]["span"] == pytest.approx(math.log10(5e-2 / 2e-3))
    assert "0 < alpha-1 <= 0.05" in w1["a (dphi)"]["note"]
    assert "1e-07 <= dphi <= 0.01" in w1["a (dphi)"]["note"]
    # the command line's range (figures --fit-alpha-max) still overrides the study's
    res.fit_range = (0.0, 0.02)
    assert rows_of(fits.compute_fits(res), "omega_1 (2D)")["a (dphi)"]["n"] == 4 * 6


def test_dphi_range_defaults_to_the_papers_and_follows_fits_config():
    res = scaling_study()
    assert fits.dphi_range(res, 2) == (1e-7, 1e-2) and fits.dphi_range(res, 3) == (1e-6, 1e-4)
    res.root["config"] = TOML + "dphi_min = 1e-6\n"
    assert fits.dphi_range(res, 2) == (1e-6, 1e-2)
    assert rows_of(fits.compute_fits(res), "omega_1 (2D)")["a (dphi)"]["n"] == 5 * 5


# ------------------------------------------------------------------------------- 3. omega_1..3

def test_ensemble_omega_3_finds_the_plateau_edge_where_single_packings_fail():
    """At N = 30 a plateau bin holds a handful of modes: a random dip below D = 0.15 decides a
    single packing's omega_3.  The ensemble D(omega) of the set finds the edge."""
    recs = [synth(1.01, 1e-6, s, N=30, w1=1e-3, w2=3e-2, edge=0.3) for s in range(10)]
    w1, w2, w3 = fits.ensemble_frequencies(recs, 50)
    bin_ratio = (2.3 / 6e-4) ** (1 / 50)       # one log bin
    assert abs(math.log(w3 / 0.3)) < math.log(bin_ratio) * 1.5
    assert abs(math.log(w1 / 1e-3)) < math.log(bin_ratio) * 1.5
    assert abs(math.log(w2 / 3e-2)) < math.log(bin_ratio) * 2.5
    single = np.array([fits.ensemble_frequencies([r], 50)[2] for r in recs])
    assert np.sum(np.abs(np.log(single / 0.3)) > math.log(1.5)) >= 5, single
    # the ensemble estimator of one packing is the per-packing rule of spectra
    r = recs[0]
    om = fits.omegas(r)
    edges = dos_edges(om.min(), om.max(), 50)
    D = dos_from_counts(edges, np.searchsorted(np.sort(om), edges), len(om))
    w_one = fits.ensemble_frequencies([r], 50)
    assert w_one[2] == characteristic_frequencies(edges, D, fits.pooled_band_top([r]))[2]


def test_band_medians_are_the_second_estimator():
    r = synth(1.01, 1e-6, 1, N=30, w1=1e-3, w2=3e-2)
    om = np.sort(fits.omegas(r))
    low, mid = fits.band_medians(r)
    assert low == pytest.approx(np.median(om[:10])) and mid == pytest.approx(np.median(om[10:30]))
    r.attrs["alpha"] = 1.0
    assert all(math.isnan(x) for x in fits.band_medians(r))    # disks have no rotational band
    rows = fits.compute_fits(scaling_study())
    bm = rows_of(rows, "omega_1 band median (2D)")
    assert bm["a (dphi)"]["n"] == 60                           # per packing: 30 sets x 2 seeds
    assert abs(bm["b (alpha-1)"]["ours"] - 0.5) < 0.03
    assert abs(rows_of(rows, "omega_2 band median (2D)")["b (alpha-1)"]["ours"] - 1.0) < 0.1


def test_partial_spectra_pool_their_own_dos():
    """A SLEPc record holds only its lowest eigenvalues; its D(omega) (inertia counts) enters
    the ensemble through its cumulative counts, so omega_3 is still the plateau edge."""
    full = [synth(1.01, 1e-6, s, N=30) for s in range(10)]
    part = []
    for r in full:
        om = np.sort(fits.omegas(r))
        edges = np.logspace(math.log10(om.min()) - 1e-3, math.log10(om.max()) + 1e-3, 51)
        D = np.histogram(om, edges)[0] / (len(om) * np.diff(edges))
        data = dict(r.data, eigenvalues=r.data["eigenvalues"][:25], trivial=r.data["trivial"][:25],
                    dos_edges=edges, dos=D)
        part.append(Record(r.group, dict(r.attrs), data))
    assert not fits.full_spectrum(part[0]) and fits.full_spectrum(full[0])
    w_full, w_part = fits.ensemble_frequencies(full), fits.ensemble_frequencies(part)
    assert abs(math.log(w_part[2] / w_full[2])) < math.log(1.3)
    assert w_part[0] == pytest.approx(w_full[0], rel=0.3)


# ------------------------------------------------------------------------------- 4. compression

def test_offset_fit_recovers_the_exponent_the_naive_fit_misses():
    """omega_1 = A (dphi + dphi_0)^1/2 on the quartic ladder 1e-8 ... 1e-4, dphi_0 = 2e-8."""
    rng = np.random.default_rng(2)
    ladder, d0 = DPHI[:5], 2e-8
    dp = np.repeat(ladder, len(AM1))
    am1 = np.tile(AM1, len(ladder))
    y = 0.3 * (dp + d0) ** 0.5 * am1 ** 0.5 * np.exp(0.01 * rng.normal(size=len(dp)))
    a_naive, se_naive, _, _ = fits.fit_loglog(y, dp, am1)
    assert a_naive[0] < 0.46                   # bent below 1/2 by the points at dphi <= 1e-7
    assert abs(a_naive[0] - 0.5) > 5 * se_naive[0]
    f = fits.fit_loglog_offset(y, dp, am1)
    assert abs(f["coef"][0] - 0.5) < 3 * f["se"][0] + 0.005 and f["se"][0] < 0.01
    assert abs(f["coef"][1] - 0.5) < 3 * f["se"][1] + 0.005
    assert f["dphi_0"] == pytest.approx(d0, rel=0.3) and f["n"] == len(y)
    assert f["dphi_0_se"] < f["dphi_0"]
    # no offset in the data: dphi_0 ~ 0 and the plain exponent
    y0 = 0.3 * dp ** 0.5 * am1 ** 0.5
    f0 = fits.fit_loglog_offset(y0, dp, am1)
    assert a_naive[0] != pytest.approx(fits.fit_loglog(y0, dp, am1)[0][0], abs=0.02)
    assert abs(f0["coef"][0] - 0.5) < 1e-6 and f0["dphi_0"] < 1e-12
    # too few dphi for an offset: no fit
    assert math.isnan(fits.fit_loglog_offset(y[:10], dp[:10], am1[:10])["coef"][0])


def test_compute_fits_omega_1_and_delta_star_exponents_are_the_papers():
    rows = fits.compute_fits(scaling_study())
    w1 = rows_of(rows, "omega_1 (2D)")
    assert abs(w1["a (dphi)"]["ours"] - 0.5) < 0.02 and abs(w1["b (alpha-1)"]["ours"] - 0.5) < 0.05
    off = rows_of(rows, "omega_1 offset fit (2D)")
    assert off["a (dphi)"]["n"] == 35 and abs(off["a (dphi)"]["ours"] - 0.5) < 0.02
    assert "dphi_0 = " in off["a (dphi)"]["note"]
    ds = rows_of(rows, "delta* (2D)")
    # in the paper's dphi range only 1e-6 and 1e-4 carry quartic data: 5 alphas x 2 dphi sets
    assert ds["a (dphi)"]["n"] == 10
    assert abs(ds["a (dphi)"]["ours"] - 0.5) < 0.03
    assert abs(ds["b (alpha-1)"]["ours"] + 0.25) < 0.05
    dso = rows_of(rows, "delta* offset fit (2D)")
    assert dso["a (dphi)"]["n"] == 15 and abs(dso["a (dphi)"]["ours"] - 0.5) < 0.05
    for r in list(w1.values()) + list(ds.values()):
        assert r["verdict"].startswith("reproduced"), r
        assert r["N"] == [60] and r["seeds"] == 2


# ------------------------------------------------------------------------------- 5. <delta*>

def test_set_delta_star_averages_every_analysed_band_mode():
    """<delta*> of a set is the mean over every band mode of every packing: not the mean of the
    packings' means, without the modes above the band, without modes with no delta*."""
    a = synth(1.05, 1e-6, 1, delta_star=[1.0, 1.0, 1.0, np.nan])
    b = synth(1.05, 1e-6, 2, delta_star=[3.0])
    mean, sem, n_modes, n_pk = fits.set_delta_star([a, b])
    assert n_modes == 4 and n_pk == 2
    assert mean == pytest.approx(1.5)          # (1 + 1 + 1 + 3) / 4; packing means give 2
    assert sem == pytest.approx(1.0)           # s.e.m. of the packings' means (1, 3)
    # the above-band mode (stored last, delta* = NaN * 2 here) is not in it either way
    b.data["quartic_delta_star"][-1] = 200.0
    assert fits.set_delta_star([a, b])[0] == pytest.approx(1.5)
    # a record without per-mode data (an older results file) contributes its delta_star_low
    old = synth(1.05, 1e-6, 3)
    old.attrs["delta_star_low"] = 5.0
    assert fits.set_delta_star([old]) == (5.0, math.nan, 1, 1)


# ------------------------------------------------------------------------------- report

def test_verdicts():
    base = dict(quantity="q", law="l", variable="a (dphi)", paper=0.5, n=20, span=5.0)
    assert fits.verdict(dict(base, ours=0.52, se=0.02)).startswith("reproduced (within 2 s.e.)")
    assert fits.verdict(dict(base, ours=0.46, se=0.005)).startswith("reproduced (within 10%")
    v = fits.verdict(dict(base, ours=0.21, se=0.02, span=1.3))
    assert v.startswith("not reproduced") and "off by -0.29" in v and "1.3 decades" in v
    assert fits.verdict(dict(base, ours=0.5, se=0.3)).startswith("inconclusive")
    # the paper's span is said as the paper would: log10(0.05 / 0.001) = 1.69897 is "1.7"
    v = fits.verdict(dict(base, ours=0.5, se=0.01, span=1.4, paper_span=math.log10(50)))
    assert v.endswith("the fit spans 1.4 decades of dphi (paper: 1.7)"), v
    assert fits.verdict(dict(base, ours=math.nan, se=math.nan, n=1)).startswith("not tested")


def test_report_scaling_table(tmp_path):
    res = scaling_study()
    path = write_report(res, {}, str(tmp_path / "report.md"), str(tmp_path / "figures"))
    text = open(path).read()
    header = [line for line in text.splitlines() if line.startswith("| quantity |")]
    assert len(header) == 1
    cols = [c.strip() for c in header[0].strip("|").split("|")]
    assert cols[:5] == ["quantity", "law", "exponent", "paper", "ours"]
    assert {"N", "seeds", "range", "verdict"} <= set(cols[5:])
    rows = {}
    for line in text.splitlines():
        m = re.match(r"^\| (.+?) \| .+? \| (a \(dphi\)|b \(alpha-1\)) \| ", line)
        if m:
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[m.group(1), m.group(2)] = dict(zip(cols, cells))
    for name, var in (("omega_1 (2D)", "a (dphi)"), ("omega_1 (2D)", "b (alpha-1)"),
                      ("omega_2 (2D)", "b (alpha-1)"), ("omega_3 (2D)", "b (alpha-1)"),
                      ("delta* (2D)", "a (dphi)"), ("delta* (2D)", "b (alpha-1)"),
                      ("omega_1 band median (2D)", "a (dphi)"),
                      ("omega_1 offset fit (2D)", "a (dphi)")):
        assert (name, var) in rows, name
    w1 = rows["omega_1 (2D)", "a (dphi)"]
    assert re.fullmatch(r"0\.\d{3} ± 0\.\d{3}", w1["ours"]) and w1["paper"] == "0.5"
    assert w1["N"] == "60" and w1["seeds"] == "2" and w1["verdict"].startswith("reproduced")
    assert "1e-07 <= dphi <= 0.01" in w1["range"]
    assert "offset fit" in text and "dphi_0" in text      # the report says how dphi is fitted
    # the per-set table shows the ensemble omega_1 of the set, not a mean of packings' values
    ens = fits.ensemble_frequencies([r for r in res.records
                                     if r.attrs["alpha"] == 1.05 and r.attrs["dphi"] == 1e-6])
    line = [x for x in text.splitlines() if x.startswith("| main | 2 | 60 | 1.05 | v | 1e-06 |")]
    assert len(line) == 1 and f"| {ens[0]:.3g} |" in line[0]


def _with_modes(r, extra, stop="floor"):
    """Record r with the non-trivial eigenvalues `extra` added (and the trivial flags kept)."""
    ev = np.concatenate([r["eigenvalues"], np.asarray(extra, float)])
    triv = np.concatenate([r["trivial"], np.zeros(len(extra), bool)])
    nan = np.full(len(extra), np.nan)
    data = dict(r.data, eigenvalues=ev, trivial=triv,
                translational=np.concatenate([r["translational"], nan]),
                h_projection=np.concatenate([r["h_projection"], nan]),
                s_projection=np.concatenate([r["s_projection"], nan]))
    # the extra modes replace as many of the top translational ones: the mode count stays 3N
    order = np.argsort(np.where(triv, -np.inf, ev), kind="stable")
    keep = np.sort(order[:len(r["eigenvalues"])])
    data = {k: (v[keep] if k in ("eigenvalues", "trivial", "translational", "h_projection",
                                  "s_projection") else v) for k, v in data.items()}
    return Record(r.group, dict(r.attrs, stop=stop), data)


def test_a_mode_zero_to_round_off_does_not_make_the_low_band_peak():
    """One packing of ten with an extra mode at omega = 1e-8 of the largest (a zero mode of M to
    round-off: omega^2 = 1e-16 max omega^2): binned, its single mode made the ensemble's low-band
    peak, because D is per unit omega and the lowest log bins are narrow (2D N = 240, alpha =
    1.005, dphi = 1e-8: omega_1 = 2e-8 against a band median of 5e-5)."""
    recs = [synth(1.01, 1e-6, s, N=60, w1=1e-3, w2=3e-2, edge=0.3) for s in range(10)]
    clean = fits.ensemble_frequencies(recs, 50)
    assert abs(math.log(clean[0] / 1e-3)) < math.log(2.0)
    top = float(fits.omegas(recs[3]).max())
    recs[3] = _with_modes(recs[3], [(1e-8 * top) ** 2])
    w = fits.ensemble_frequencies(recs, 50)
    assert abs(math.log(w[0] / 1e-3)) < math.log(2.0), w
    assert len(fits.nonzero_omegas(recs[3])) == len(fits.omegas(recs[3])) - 1
    assert abs(math.log(w[2] / clean[2])) < math.log(1.5)
    # a real soft mode far above round-off is binned
    recs[3] = _with_modes(recs[3], [(1e-5 * top) ** 2])
    assert len(fits.nonzero_omegas(recs[3])) == len(fits.omegas(recs[3])) - 1


def test_saddles_are_left_out_and_named_in_the_report(tmp_path):
    """A packing minimised to the floor where M has a negative eigenvalue is a saddle of V: the
    figures and fits leave it out and the report says which; a loose-V_tol packing (Fig. 18a)
    with one is no minimum by design and stays."""
    res = scaling_study()
    recs = list(res.records)
    top = float(np.abs(recs[0]["eigenvalues"]).max())
    recs[0] = _with_modes(recs[0], [-1e-6 * top])                   # a saddle
    recs[1] = _with_modes(recs[1], [-1e-6 * top], stop="vtol")      # loose: kept
    recs[2] = _with_modes(recs[2], [-1e-14 * top])                  # round-off: stable
    assert [fits.n_unstable(r) for r in recs[:3]] == [1, 1, 0]
    assert [fits.saddle(r) for r in recs[:3]] == [True, False, False]
    stored = Record(recs[4].group, dict(recs[4].attrs, n_negative=2), recs[4].data)
    assert fits.n_unstable(stored) == 2 and fits.saddle(stored)
    recs[4] = stored
    res = Results("synthetic.h5", res.root, recs)
    out = fits.without_saddles(res)
    assert len(out.records) == len(recs) - 2 and len(out.saddles) == 2
    assert {r.group for r in out.saddles} == {recs[0].group, recs[4].group}
    assert fits.without_saddles(out).saddles == out.saddles
    text = open(write_report(out, {}, str(tmp_path / "r.md"), str(tmp_path / "f"))).read()
    line = [x for x in text.splitlines() if x.startswith("Left out of every figure")]
    assert len(line) == 1 and f"2 of {len(recs)} packings" in line[0]
    a0 = recs[0].attrs
    assert f"alpha {a0['alpha']:g} dphi {a0['dphi']:g} seed {a0['seed']} (1)" in line[0]
    # a saddle is not reported missing: the file has it
    from ellipslepc.studies.report import missing_packings
    assert missing_packings(out) == missing_packings(res)
    assert missing_packings(dataclasses.replace(out, saddles=[])) != missing_packings(res)


def test_a_finite_size_series_gets_rows_of_each_N():
    """Main-series packings of several N: the paper's rows pool them, and every N gets rows of
    its own (quantity "... (2D, N = 60)"), fitted on its packings alone; one N, no such rows."""
    one = fits.compute_fits(scaling_study())
    assert not [r for r in one if ", N = " in r["quantity"]]
    recs = []
    for a in AM1:
        for d in (1e-8, 1e-6, 1e-4):
            for N, w in ((60, 0.3), (120, 0.6)):
                recs.append(synth(1 + a, d, 1, N=N, w1=w * math.sqrt((d + DPHI0) * a),
                                  w2=3 * a))
    res = Results("synthetic.h5", dict(config=TOML, n_done=1, n_tasks=1, partial=0), recs)
    rows = fits.compute_fits(res)
    pooled = rows_of(rows, "omega_1 band median (2D)")
    assert pooled["a (dphi)"]["N"] == [60, 120]
    for N in (60, 120):
        own = rows_of(rows, f"omega_1 band median (2D, N = {N})")
        assert own["a (dphi)"]["N"] == [N]
        assert own["a (dphi)"]["n"] == len(AM1) * 2      # its packings in the dphi range
        assert abs(own["b (alpha-1)"]["ours"] - 0.5) < 0.05


def test_pooled_results_files_are_named_apart():
    from ellipslepc.studies.report import _file_names
    assert _file_names(["/x/a.h5", "/x/b.h5"]) == ["a.h5", "b.h5"]
    assert _file_names(["out/paper-2d/results.h5", "out/more/results.h5"]) == \
        ["paper-2d/results.h5", "more/results.h5"]
    assert _file_names(["/a/s/r.h5", "/b/s/r.h5"]) == ["a/s/r.h5", "b/s/r.h5"]


@pytest.mark.parametrize("dim, want", [(2, 1e-7), (3, 1e-6)])
def test_characteristic_dphi_is_the_papers_when_the_study_has_it(dim, want):
    """<T> and omega_2/omega_3 are read at the paper's dphi (Figs. 9a/10a: 1e-8 / 1e-6;
    Figs. 16/17: 1e-7 / 1e-6) when the study has it, else at its smallest."""
    assert fits.paper_or_smallest([1e-8, 1e-7, 1e-6, 1e-5], want) == want
    assert fits.paper_or_smallest([1e-8, want * (1 + 1e-9), 1e-4], want) == want * (1 + 1e-9)
    assert fits.paper_or_smallest([3e-6, 1e-5], want) == 3e-6
    assert fits.PAPER_DPHI_AT["T"][dim] == want
    assert fits.PAPER_DPHI_AT["omega_23"] == {2: 1e-8, 3: 1e-6}
    sets = [dict(N=240, dphi=want), dict(N=512, dphi=want), dict(N=512, dphi=want)]
    assert [s["N"] for s in fits.at_paper_n(sets, 512)] == [512, 512]
    assert len(fits.at_paper_n(sets, 1024)) == 3            # the paper's N absent: all of them


def test_rows_of_a_series_with_several_N_keep_the_papers_N():
    """A finite-size series pools N: the rows without an N in their name are the paper's rows
    and are read at the paper's N (2D: 240, Fig. 9) when the study has it; the rows named with
    an N give each N alone.  Here N = 240 follows the paper's omega_1 ~ (alpha-1)^1/2 and
    N = 60 goes as (alpha-1)^1: pooled, the main row would come out in between."""
    recs = []
    for a in AM1:
        for d in (1e-7, 1e-6, 1e-5, 1e-4):
            for s in (1, 2):
                recs.append(synth(1 + a, d, s, N=240, w1=0.3 * math.sqrt(d * a), w2=3 * a))
                recs.append(synth(1 + a, d, s, N=60, w1=3.0 * math.sqrt(d) * a, w2=3 * a))
    rows = fits.compute_fits(Results("fs.h5", dict(config=TOML, n_done=1, n_tasks=1,
                                                    partial=0), recs))
    main_b = rows_of(rows, "omega_1 (2D)")["b (alpha-1)"]
    assert main_b["N"] == [240] and abs(main_b["ours"] - 0.5) < 0.05
    assert rows_of(rows, "omega_1 band median (2D)")["b (alpha-1)"]["N"] == [240]
    assert abs(rows_of(rows, "omega_1 (2D, N = 60)")["b (alpha-1)"]["ours"] - 1.0) < 0.05
    assert rows_of(rows, "omega_1 (2D, N = 240)")["b (alpha-1)"]["ours"] == main_b["ours"]
    # a study without the paper's N: every N together, as before
    rows = fits.compute_fits(Results("fs.h5", dict(config=TOML, n_done=1, n_tasks=1, partial=0),
                                     [r for r in recs if r.attrs["N"] == 60]
                                     + [synth(1 + a, 1e-6, 3, N=120, w1=3.0 * math.sqrt(1e-6) * a,
                                              w2=3 * a) for a in AM1]))
    assert rows_of(rows, "omega_1 (2D)")["b (alpha-1)"]["N"] == [60, 120]


def test_fig12_rows_fit_the_papers_dphi_range_and_an_offset():
    """H of the low band ~ dphi^2 and -S of the upper bands ~ dphi (Fig. 12 insets) are read
    over the paper's 1e-6 <= dphi <= 1e-3 (the onset's own compression dphi_0 = 1e-8 flattens
    both below it), and the offset fit rows recover the exponents from every dphi."""
    recs = []
    for d in DPHI:
        for s in (1, 2, 3):
            r = synth(1.05, d, s, N=60)
            nq = int(r.attrs["n_quartic"])
            h = np.array(r.data["h_projection"], float)
            sp = np.array(r.data["s_projection"], float)
            jitter = np.exp(0.02 * np.random.default_rng(s).normal(size=len(h)))
            h[2:2 + nq] = 5.0 * (d + DPHI0) ** 2 * jitter[2:2 + nq]
            sp[2 + nq:] = 0.6 * (d + DPHI0) * jitter[2 + nq:]
            r.data.update(h_projection=h, s_projection=sp)
            recs.append(r)
    rows = fits.compute_fits(Results("f12.h5", dict(config=TOML, n_done=1, n_tasks=1,
                                                     partial=0), recs))
    H = rows_of(rows, "H_i low band (2D, alpha=1.05)")["a (dphi)"]
    S = rows_of(rows, "-S_i upper bands (2D, alpha=1.05)")["a (dphi)"]
    assert abs(H["ours"] - 2.0) < 0.03 and abs(S["ours"] - 1.0) < 0.02
    assert "1e-06 <= dphi <= 0.001" in H["note"] and H["n"] == 4 * 3
    assert H["verdict"].startswith("reproduced")
    Ho = rows_of(rows, "H_i low band offset fit (2D, alpha=1.05)")["a (dphi)"]
    So = rows_of(rows, "-S_i upper bands offset fit (2D, alpha=1.05)")["a (dphi)"]
    assert Ho["n"] == len(DPHI) * 3 and abs(Ho["ours"] - 2.0) < 0.03
    assert abs(So["ours"] - 1.0) < 0.02
    # over every dphi without the offset the exponent would be well below 2 (why the range)
    x = np.array([r.attrs["dphi"] for r in recs])
    y = np.array([5.0 * (d + DPHI0) ** 2 for d in x])
    assert fits.fit_loglog(y, x)[0][0] < 1.95
