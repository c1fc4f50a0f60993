"""The study figures draw the paper's selection (issue 14, item 9): the system size, compressions
and aspect ratios of each caption, only the panels with data, legends beside the data, and the
two quantities the paper states without a figure (N_r / N vs alpha, 1 - e_0 . e_0^DM vs dphi).
Synthetic records with known spectra (no packings): the figures' data are read back from the
matplotlib artists they draw."""
import math
import re

import numpy as np
import pytest

from ellipslepc.studies import figures, fits
from ellipslepc.studies.report import write_report
from ellipslepc.studies.runner import Record, Results

DPHI_2D = [1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2]


def record(dim, N, alpha, dphi, seed=1, series="main", n_rattlers=0, quartic=False,
           y_e0=None, above_defect=0.5):
    """A record with a known spectrum: a quartic band (a third of the rotational modes) about
    omega_1 = 0.3 (dphi (alpha - 1))^1/2, the rest of the rotational band about 3 (alpha - 1),
    the translational modes uniform on [0.3, 2.3].  quartic: per-mode quartic data of the band
    (its lowest 3 modes) and one mode above it; y_e0: the band's 1 - e_0 . e_0^DM (stored as the
    null defect 1 - (1 - y)^2), the mode above it has defect `above_defect`."""
    df = 3 if dim == 2 else 5
    key = hash((dim, N, int(round(alpha * 1e6)), int(round(-math.log10(dphi) * 100))
                if dphi > 0 else 0, seed)) % 2**32
    rng = np.random.default_rng(key)
    nrot, ntr = N * (df - dim), N * dim - dim
    nq = nrot // 3
    am1 = max(alpha - 1.0, 1e-4)
    w1, w2 = 0.3 * math.sqrt((dphi + 1e-9) * am1), 3.0 * am1
    om = np.sort(np.concatenate([w1 * np.exp(0.15 * rng.normal(size=nq)),
                                 w2 * np.exp(0.3 * rng.normal(size=nrot - nq)),
                                 rng.uniform(0.3, 2.3, size=ntr)]))
    nan = np.full(dim, np.nan)
    triv = np.zeros(dim + len(om), bool)
    triv[:dim] = True
    data = dict(eigenvalues=np.concatenate([np.zeros(dim), om ** 2]), trivial=triv,
                translational=np.concatenate([nan, np.where(om >= 0.3, 0.9, 0.01)]),
                h_projection=np.concatenate([nan, om ** 2]),
                s_projection=np.concatenate([nan, -0.1 * om ** 2]),
                h_eigenvalues=np.concatenate([np.zeros(dim + nq), om[nq:] ** 2]))
    task = f"{series}/d{dim}_N{N}_a{alpha:g}_s{seed}"
    attrs = dict(series=series, task=task, dim=dim, N=N, alpha=alpha, dphi=dphi, seed=seed,
                 variant="v", n_quartic=nq, n_rattlers=n_rattlers, omega_unit=1.0, nz_rule=1,
                 z=5.0 if dim == 2 else 9.0, z_iso=6 if dim == 2 else 10,
                 n_iso=N * df - dim, n_contacts=N * df - dim - nq, phi_J=0.84,
                 delta_star_low=math.nan)
    if quartic:
        K = min(nq, 3) + 1
        u = 2.0                                   # delta_unit
        delta = np.logspace(-8, -2, 7)
        w = om[:K]
        c4 = 1e-2
        dV = 0.5 * w[:, None] ** 2 * delta ** 2 / N + c4 * delta ** 4
        star = w / np.sqrt(2 * N * c4)
        band = np.arange(K) < K - 1
        y = np.full(K - 1, 1e-6) if y_e0 is None else np.asarray(y_e0, float)
        defect = np.concatenate([y * (2.0 - y), [above_defect]])      # 1 - (1 - y)^2
        data.update(quartic_mode_index=dim + np.arange(K), quartic_delta=delta * u,
                    quartic_dV_fixed=dV, quartic_first_new_contact_delta=np.full(K, np.nan),
                    quartic_quartic_band=band, quartic_delta_star=star * u,
                    quartic_null_defect=defect)
        attrs.update(delta_unit=u, delta_star_low=float(np.mean(star[band])))
    return Record(f"/{task}/dphi{dphi:.3g}", attrs, data)


def results(recs):
    return Results("synthetic.h5", dict(config='name = "synthetic"\n[study]\nN = [16]\n',
                                        n_done=1, n_tasks=1, partial=0), recs)


@pytest.fixture
def drawn(monkeypatch):
    """{figure name: matplotlib Figure} of what the figure functions draw (nothing written)."""
    figs = {}

    def save(fig, outdir, name):
        figs[name] = fig
        figures._plt().close(fig)
        return [f"{outdir}/{name}.png", f"{outdir}/{name}.pdf"]
    monkeypatch.setattr(figures, "_save", save)
    return figs


def main_axes(fig):
    """The figure's panels (not the insets)."""
    return [ax for ax in fig.axes if ax.get_label() != "inset_axes"
            and not any(ax in a.child_axes for a in fig.axes)]


def labelled(ax):
    return {ln.get_label(): ln for ln in ax.lines if not ln.get_label().startswith("_")}


# ------------------------------------------------------------------------------- selection

def study_3d(N, alphas=(1.0, 1.001, 1.005, 1.2, 1.5), dphis=(0.0, 1e-7, 1e-6, 1e-5, 1e-4),
             series="main"):
    return [record(3, N, a, d, s, series=series) for a in alphas for s in (1, 2)
            for d in dphis]


def test_fig07_draws_N_512_at_dphi_1e_6_and_the_papers_alphas(drawn):
    big = study_3d(512)
    small = study_3d(240, alphas=(1.001, 1.005, 1.2), dphis=(0.0, 1e-7, 1e-6),
                     series="main-240")
    res = results(big + small)
    files, note = figures.fig07(res, "out")
    assert "N = 512" in note and "dphi = 1e-06" in note and "the paper" not in note
    lin, log = main_axes(drawn["fig07"])
    assert lin.get_xscale() == "linear" and lin.get_yscale() == "linear"
    assert log.get_xscale() == "log" and log.get_yscale() == "log"
    lines = {k: v for k, v in labelled(log).items() if k.startswith("alpha=")}
    assert sorted(lines) == ["alpha=1 (2)", "alpha=1.001 (2)", "alpha=1.005 (2)",
                             "alpha=1.2 (2)"]              # not 1.5
    for a, scale in ((1.0, 3 / 5), (1.005, 1.0)):
        rr = [r for r in big if r.attrs["alpha"] == a and r.attrs["dphi"] == 1e-6]
        edges, D = fits.ensemble_dos(rr, fits.dos_bins(res))
        y = lines[f"alpha={a:g} (2)"].get_ydata()
        assert np.allclose(np.nan_to_num(y), np.where(D > 0, D * scale, 0.0))
    # a study without the paper's N and dphi: the nearest, and the note says so
    files, note = figures.fig07(results(study_3d(64, dphis=(0.0, 1e-7, 1e-4))), "out")
    assert "N = 64 (the paper: 512, not in the study)" in note
    assert "dphi = 1e-07 (the paper: 1e-06, not in the study)" in note


def test_fig06_linear_panel_and_dphi_1e_8(drawn):
    recs = [record(2, 240, a, d, s) for a in (1.0, 1.001, 1.05, 2.0) for d in [0.0] + DPHI_2D
            for s in (1, 2)]
    files, note = figures.fig06(results(recs), "out")
    assert "N = 240, dphi = 1e-08," in note
    lin, log = main_axes(drawn["fig06"])
    assert lin.get_xscale() == "linear" and lin.get_xlim()[0] == 0.0
    assert log.get_xscale() == "log"
    assert {"omega_1 (alpha=1.001)", "omega_2 (alpha=1.001)"} <= set(labelled(log))


def test_fig10_a_at_N_240_dphi_1e_6_b_at_N_512_over_the_papers_range(drawn):
    big = study_3d(512, alphas=(1.001, 1.005, 1.2, 1.5))
    small = study_3d(240, alphas=(1.001, 1.005, 1.2, 1.5), dphis=(1e-7, 1e-6),
                     series="main-240")
    res = results(big + small)
    files, note = figures.fig10(res, "out")
    a, b = main_axes(drawn["fig10"])
    assert a.get_title() == "(a) N = 240, dphi = 1e-06" and b.get_title() == "(b) N = 512"
    # (a): omega_1 of each N = 240, dphi = 1e-6 set's ensemble D(omega)
    sets = sorted(fits.ensemble_table([r for r in small if r.attrs["dphi"] == 1e-6]),
                  key=lambda s: s["alpha"])
    w1 = labelled(a)["omega_1"]
    assert np.allclose(w1.get_xdata(), [s["alpha"] - 1 for s in sets])
    assert np.allclose(w1.get_ydata(), [s["omega_1"] for s in sets], equal_nan=True)
    # (b): the dphi of Fig. 10b, 1e-6 ... 1e-4 (not 1e-7), at N = 512
    dl = [k for k in labelled(b) if k.startswith("dphi=")]
    assert dl == ["dphi=1e-06", "dphi=1e-05", "dphi=0.0001"]
    s5 = sorted([s for s in fits.ensemble_table(big) if s["dphi"] == 1e-5],
                key=lambda s: s["alpha"])
    assert np.allclose(labelled(b)["dphi=1e-05"].get_ydata(),
                       [s["omega_1"] / math.sqrt(1e-5) for s in s5], equal_nan=True)


def test_fig09_b_over_1e_7_to_1e_2(drawn):
    recs = [record(2, 240, a, d, 1) for a in (1.002, 1.01, 1.05) for d in DPHI_2D]
    figures.fig09(results(recs), "out")
    a, b = main_axes(drawn["fig09"])
    assert a.get_title() == "(a) N = 240, dphi = 1e-08"
    assert [k for k in labelled(b) if k.startswith("dphi=")] == [
        f"dphi={d:g}" for d in DPHI_2D[1:]]


def quartic_2d(dphis=(1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3), alphas=(1.0, 1.02, 1.1), N=30):
    return [record(2, N, a, d, s, quartic=d in dphis) for a in alphas
            for d in (0.0,) + tuple(DPHI_2D) for s in (1, 2)]


def quartic_3d(N=24):
    return [record(3, N, a, d, 1, quartic=True) for a in (1.0, 1.02, 1.1)
            for d in (1e-7, 1e-6, 1e-5, 1e-4)]


def test_figs_14_15_at_dphi_1e_7_with_the_papers_inset_compressions(drawn):
    res = results(quartic_2d(N=240) + quartic_3d(N=512))
    files, note = figures.fig14(res, "out")
    a, b = main_axes(drawn["fig14"])
    assert a.get_title() == "(a) 2D, N = 240, dphi = 1e-07"
    assert b.get_title() == "(b) 3D, N = 512, dphi = 1e-07"
    assert {k.split(" (")[0] for k in labelled(a)} >= {"disks", "alpha=1.1"}
    assert {k.split(" (")[0] for k in labelled(b)} >= {"spheres", "alpha=1.1"}
    files, note = figures.fig15(res, "out")
    fig = drawn["fig15"]
    a, b = main_axes(fig)
    assert a.get_title() == "(a) 2D, N = 240, alpha = 1.1, dphi = 1e-07"
    ins_a, ins_b = a.child_axes[0], b.child_axes[0]
    # five dphi in 2D (not 1e-3), three in 3D (not 1e-7), the paper's markers
    assert [ln.get_marker() for ln in ins_a.lines[:5]] == ["o", "s", "D", "^", "+"]
    assert len(ins_a.lines) == 6                        # + the slope -1/4 line
    assert [ln.get_marker() for ln in ins_b.lines[:3]] == ["D", "^", "+"]
    assert len(ins_b.lines) == 4
    assert [k for k in labelled(b) if k.startswith("inset")] == [
        "inset: dphi=1e-06", "inset: dphi=1e-05", "inset: dphi=0.0001"]
    # <delta*> / dphi^1/2 of the 1e-5 sets
    qp = [r for r in res.records if r.attrs["dim"] == 2 and r.attrs["dphi"] == 1e-5
          and r.attrs["alpha"] > 1]
    want = [fits.set_delta_star([r for r in qp if r.attrs["alpha"] == x])[0] / math.sqrt(1e-5)
            for x in (1.02, 1.1)]
    assert np.allclose(ins_a.lines[3].get_ydata(), want)


def test_figs_16_17_at_the_papers_dphi(drawn):
    recs2 = [record(2, 240, a, d, 1) for a in (1.001, 1.05, 1.2) for d in DPHI_2D]
    recs3 = [record(3, 512, a, d, 1) for a in (1.001, 1.05, 1.2) for d in (1e-7, 1e-6, 1e-5)]
    res = results(recs2 + recs3)
    figures.fig16(res, "out")
    figures.fig17(res, "out")
    assert main_axes(drawn["fig16"])[0].get_title() == "(a) 2D, N = 240, dphi = 1e-07"
    assert main_axes(drawn["fig17"])[0].get_title() == "(a) 3D, N = 512, dphi = 1e-06"


def test_fig19_every_N_at_dphi_1e_7_with_the_seeds(drawn):
    recs = [record(2, N, 1.05, d, s, series="fig19") for N in (30, 120, 240, 960)
            for d in (0.0, 1e-7, 1e-5) for s in range(1, 11)]
    files, note = figures.fig19(results(recs), "out")
    ax, = main_axes(drawn["fig19"])
    assert ax.get_title() == "2D, alpha = 1.05, dphi = 1e-07"
    assert sorted(labelled(ax)) == sorted(f"N={N} (10)" for N in (30, 120, 240, 960))
    assert "N = 30: 10 seeds" in note and "N = 960: 10 seeds" in note


# ------------------------------------------------------------------------------- panels

def test_a_2d_only_study_draws_2d_only_figures(drawn):
    recs = quartic_2d() + [record(2, 30, 1.05, 1e-7, s, series="fig18a") for s in (1, 2)]
    out = figures.draw_all(results(recs), "out", only=[
        "fig05", "fig07", "fig10", "fig14", "fig15", "fig17", "fig18", "extra_rattlers",
        "extra_e0"])
    for name in ("fig07", "fig10", "fig17"):
        assert out[name]["files"] == [] and "no 3D" in out[name]["note"], name
    for name in ("fig05", "fig14", "fig15", "fig18", "extra_e0"):
        assert out[name]["files"], (name, out[name]["note"])
        axes = main_axes(drawn[name])
        assert len(axes) == 1, name
        assert "no data" not in axes[0].get_title()
    assert "2D" in main_axes(drawn["fig14"])[0].get_title()
    assert "no series fig18b" in out["fig18"]["note"]
    # the fallbacks are said: N = 30 for the paper's 240
    assert "N = 30 (the paper: 240, not in the study)" in out["fig14"]["note"]


def test_a_3d_only_study_keeps_the_papers_panel_b(drawn):
    out = figures.draw_all(results(quartic_3d(N=512)), "out",
                           only=["fig06", "fig14", "fig15", "extra_e0"])
    assert out["fig06"]["files"] == [] and "no 2D" in out["fig06"]["note"]
    for name in ("fig14", "fig15", "extra_e0"):
        ax, = main_axes(drawn[name])
        assert ax.get_title().startswith("(b) 3D, N = 512"), name


def test_legends_sit_beside_the_data(drawn, tmp_path):
    """Rendered: no legend overlaps the axes it belongs to."""
    res = results(quartic_2d(N=240) + quartic_3d(N=512))
    names = ["fig05", "fig06", "fig07", "fig08", "fig09", "fig10", "fig12", "fig14", "fig15",
             "fig16", "fig17", "extra_rattlers", "extra_e0"]
    out = figures.draw_all(res, str(tmp_path), only=names)
    for name in names:
        assert out[name]["files"], (name, out[name]["note"])
        fig = drawn[name]
        fig.canvas.draw()
        legends = [(ax, ax.get_legend()) for ax in main_axes(fig) if ax.get_legend()]
        assert legends, name
        for ax, leg in legends:
            lb, ab = leg.get_window_extent(), ax.get_window_extent()
            assert lb.x0 >= ab.x1 - 1 or lb.y1 <= ab.y0 + 1, (name, ax.get_title())


# ------------------------------------------------------------------------------- new quantities

def test_rattler_fraction_against_alpha(drawn, tmp_path):
    """N_r / N per alpha: mean and s.e.m. over packings, at onset and at dphi > 0."""
    recs = []
    for a, nr in ((1.0, (12, 24)), (1.1, (3, 3)), (1.5, (0, 0))):
        for s, n in zip((1, 2), nr):
            recs.append(record(2, 240, a, 0.0, s, n_rattlers=n))
            recs.append(record(2, 240, a, 1e-6, s, n_rattlers=n // 3))
    recs += [record(3, 40, 1.0, 0.0, 1, n_rattlers=2)]
    t = fits.rattler_fraction([r for r in recs if r.attrs["dphi"] == 0 and r.attrs["dim"] == 2])
    assert [row[0] for row in t] == [1.0, 1.1, 1.5]
    assert t[0][1] == pytest.approx(0.075) and t[0][2] == pytest.approx(0.025)
    assert t[1][1:] == (pytest.approx(0.0125), 0.0, 2) and t[2][1] == 0.0
    files, note = figures.extra_rattlers(results(recs), "out")
    ax, = main_axes(drawn["extra_rattlers"])
    cont = {c.get_label(): c for c in ax.containers}
    on = cont["2D, N = 240, onset"]
    assert np.allclose(on.lines[0].get_xdata(), [0.0, 0.1, 0.5])
    assert np.allclose(on.lines[0].get_ydata(), [0.075, 0.0125, 0.0])
    seg = on.lines[2][0].get_segments()[0]               # the alpha = 1 error bar
    assert np.allclose(seg[:, 1], [0.05, 0.1])
    comp = cont["2D, N = 240, dphi > 0"]
    assert np.allclose(comp.lines[0].get_ydata(), [(4 + 8) / 2 / 240, 1 / 240, 0.0])
    assert np.allclose(cont["3D, N = 40, onset"].lines[0].get_ydata(), [2 / 40])
    assert "3D N = 40 (the paper: 512, not in the study)" in note
    text = open(write_report(results(recs), {}, str(tmp_path / "r.md"), str(tmp_path))).read()
    assert "## Rattlers: N_r / N vs alpha" in text
    assert re.search(r"\| 2 \| 240 \| 1 \| 2 \| 0\.0750 ± 0\.0[23] \| 2 \| 0\.0250 ± 0\.008 \|",
                     text), text


def e0_study(noise=0.0):
    """1 - e_0 . e_0^DM = 1e3 dphi^2 (alpha - 1)^1/2 for every band mode (times a spread)."""
    rng = np.random.default_rng(4)
    recs = []
    for a in (1.002, 1.01, 1.05):
        for d in (1e-8, 1e-7, 1e-6, 1e-5, 1e-4):
            for s in (1, 2):
                y = 1e3 * d ** 2 * (a - 1) ** 0.5 * np.exp(noise * rng.normal(size=3))
                recs.append(record(2, 30, a, d, s, quartic=True, y_e0=y))
    return recs


def test_e0_deviation_is_the_null_defect_of_the_band(drawn):
    r = record(2, 30, 1.05, 1e-6, quartic=True, y_e0=[1e-14, 2e-3, 0.3])
    assert np.allclose(fits.e0_deviation(r), [1e-14, 2e-3, 0.3], rtol=1e-9, atol=0)
    recs = e0_study(noise=0.1)
    t = fits.e0_table(recs)
    assert len(t) == 15 and all(s["modes"] == 6 and s["packings"] == 2 for s in t)
    s = [x for x in t if x["alpha"] == 1.01 and x["dphi"] == 1e-6][0]
    rr = [x for x in recs if x.attrs["alpha"] == 1.01 and x.attrs["dphi"] == 1e-6]
    want = np.median(np.concatenate([fits.e0_deviation(x) for x in rr]))
    assert s["median"] == pytest.approx(want)
    assert s["median"] < 1e-3                       # the mode above the band (0.5) is not in it
    files, note = figures.extra_e0(results(recs), "out")
    ax, = main_axes(drawn["extra_e0"])
    ln = labelled(ax)
    assert np.allclose(ln["alpha=1.01"].get_xdata(), [1e-8, 1e-7, 1e-6, 1e-5, 1e-4])
    assert np.allclose(ln["alpha=1.01"].get_ydata(),
                       [x["median"] for x in sorted(t, key=lambda x: x["dphi"])
                        if x["alpha"] == 1.01])
    g = ln["dphi^2"]
    x, y = g.get_xdata(), g.get_ydata()
    assert math.log(y[-1] / y[0]) / math.log(x[-1] / x[0]) == pytest.approx(2.0)


def test_e0_exponent_row_in_the_scaling_table(tmp_path):
    res = results(e0_study())
    row, = [r for r in fits.compute_fits(res) if r["quantity"] == "1 - e_0.e_0^DM (2D)"]
    assert row["variable"] == "a (dphi)" and row["paper"] == 2.0
    # the paper's dphi range (1e-7 ... 1e-2 in 2D): the sets at 1e-8 are left out
    assert row["ours"] == pytest.approx(2.0, abs=1e-6) and row["n"] == 12
    assert row["verdict"].startswith("reproduced")
    # every dphi with an offset (here none: exactly dphi^2)
    off, = [r for r in fits.compute_fits(res)
            if r["quantity"] == "1 - e_0.e_0^DM offset fit (2D)"]
    assert off["ours"] == pytest.approx(2.0, abs=1e-3) and off["n"] == 15
    text = open(write_report(res, {}, str(tmp_path / "r.md"), str(tmp_path))).read()
    header = [ln for ln in text.splitlines() if ln.startswith("| quantity |")][0]
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert cols[:5] == ["quantity", "law", "exponent", "paper", "ours"]
    line, = [ln for ln in text.splitlines() if ln.startswith("| 1 - e_0.e_0^DM (2D) |")]
    assert re.search(r"\| a \(dphi\) \| 2 \| 2\.000", line)
    # the existing rows keep their names
    assert any(ln.startswith("| omega_1 (2D) | ") for ln in text.splitlines())
