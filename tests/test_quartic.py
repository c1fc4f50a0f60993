"""Quartic modes (issue 5): Delta V along modes, delta*, contact changes, H/S decomposition."""
import h5py
import numpy as np
import pytest

from ellipslepc.analysis import quartic as q
from ellipslepc import spectra
from ellipslepc.cli import main
from ellipslepc.io import read_packing, write_packings
from ellipslepc.relax import jam

DPHI = (1e-7, 1e-5)


@pytest.fixture(scope="module")
def packs(tmp_path_factory):
    """2D N = 32 packings at alpha = 1.1 and disks (alpha = 1), dphi = 1e-7 and 1e-5."""
    d = tmp_path_factory.mktemp("quartic")
    out = {}
    for alpha in (1.1, 1.0):
        r = jam(32, 2, alpha, dphis=DPHI, seed=1)
        path = d / f"a{alpha}.h5"
        write_packings(str(path), {f"/dphi{x:g}": r.packings[x] for x in DPHI})
        out[alpha] = (path, {x: r.packings[x] for x in DPHI})
    return out


@pytest.fixture(scope="module")
def results(packs):
    """Analyses of the low band (ellipses) and the 3 lowest non-trivial modes (disks)."""
    res = {}
    for alpha, (_, pks) in packs.items():
        for x, pk in pks.items():
            m = q.modes_of(pk)
            sel = "low" if alpha > 1 else m.nontrivial[:3]
            res[alpha, x] = (pk, m, q.analyse(pk, m, select=sel))
    return res


def even(r):
    D = r.datasets
    return 0.5 * (D["dV_fixed"] + D["dV_fixed_neg"])


def slope(r):
    return np.gradient(np.log(np.abs(even(r))), np.log(r.datasets["delta"]), axis=1)


def test_low_band_is_quadratic_below_delta_star_and_quartic_above(results):
    pk, m, r = results[1.1, 1e-7]
    D = r.datasets
    assert m.n_quartic > 0 and D["quartic_band"].all()
    assert len(D["mode_index"]) == m.n_quartic
    assert np.all(D["c4"] > 0) and np.all(D["c4_resolved"])
    d = D["delta"]
    sl = slope(r)
    quad = 0.5 * D["eigenvalue"][:, None] * d ** 2 / pk.N
    for c in range(len(D["mode_index"])):
        ds = D["delta_star"][c]
        below = (d < ds / 30) & (d >= D["delta_trusted_min"][c])
        assert below.sum() >= 4
        # the harmonic limit omega^2 delta^2 / 2N, to the size of the quartic correction
        np.testing.assert_allclose(even(r)[c, below], quad[c, below], rtol=3e-3)
        assert np.all(np.abs(sl[c, below] - 2) < 0.01)
        above = (d > 10 * ds) & (d <= 0.1 * r.attrs["b_s"])
        assert above.sum() >= 3
        assert np.all(np.abs(sl[c, above] - 4) < 0.25), sl[c, above]
    # delta* of the band ~ dphi^1/2 (paper, Fig. 15 inset): a factor 10 for 100 in dphi
    _, _, r5 = results[1.1, 1e-5]
    ratio = r5.attrs["delta_star_low"] / r.attrs["delta_star_low"]
    assert 5 < ratio < 20
    assert np.isfinite(r.attrs["delta_star_low"])


def test_disks_are_quadratic_throughout(results):
    pk, m, r = results[1.0, 1e-7]
    D = r.datasets
    assert m.n_quartic == 0 and not D["quartic_band"].any()
    d = D["delta"]
    ok = (d >= np.nanmax(D["delta_trusted_min"])) & (d < 0.05 * r.attrs["b_s"])
    assert ok.sum() > 20
    sl = slope(r)[:, ok]
    assert np.all(np.abs(sl - 2) < 0.3), sl
    # disks: the stress matrix destabilises (-S_i < 0), H_i ~ omega_i^2 (paper Fig. 13)
    assert np.all(-D["s_projection"] < 0)
    np.testing.assert_allclose(D["h_projection"], D["eigenvalue"], rtol=1e-3)


def test_fixed_network_cubic_term_scales_with_dphi(results):
    """Odd part of Delta V: c3 ~ dphi (the first-order overlap changes of a quartic mode are
    O(dphi)), so the cubic term at delta* is only ~dphi^1/2 of the quadratic one."""
    c3 = {}
    for x in DPHI:
        pk, m, r = results[1.1, x]
        D = r.datasets
        c3[x] = np.median(np.abs(D["c3"]))
        rel = np.abs(D["c3"]) * D["delta_star"] / (0.5 * D["eigenvalue"] / pk.N)
        assert np.median(rel) < 10 * np.sqrt(x)
        # the odd linear term is the residual force along the mode (to the accuracy of the
        # force itself, ~1e-16 of the contact forces)
        fscale = np.abs(pk.extra_attrs["pressure"]) * np.prod(pk.box) / pk.N
        np.testing.assert_allclose(D["c1"], D["residual_force"] / pk.N, rtol=0.05,
                                   atol=1e-13 * fscale * r.attrs["b_s"])
    assert 20 < c3[1e-5] / c3[1e-7] < 500


def test_decomposition_low_band_stress_stabilised(results):
    H, S, dfc = {}, {}, {}
    for x in DPHI:
        pk, m, r = results[1.1, x]
        D = r.datasets
        w2 = D["eigenvalue"]
        np.testing.assert_allclose(-D["s_projection"], w2, rtol=2e-3)   # -S_i ~ omega_i^2
        assert np.all(D["h_projection"] < 2e-3 * w2)
        H[x] = np.median(D["h_projection"])
        dfc[x] = np.median(D["null_defect"])
    assert 1e3 < H[1e-5] / H[1e-7] < 1e5        # H_i ~ dphi^2
    assert 1e3 < dfc[1e-5] / dfc[1e-7] < 1e5    # 1 - |P0 m_i|^2 ~ dphi^2
    # upper bands: H_i ~ omega_i^2, -S_i ~ dphi
    pk, m, _ = results[1.1, 1e-7]
    up = m.nontrivial[m.n_quartic: m.n_quartic + 10]
    col = {int(k): c for c, k in enumerate(m.vector_index)}
    E = np.stack([m.vectors[:, col[k]] for k in up], axis=1)
    hp, sp_, _, _, _ = q.decomposition(pk, E)
    np.testing.assert_allclose(hp, m.eigenvalues[up], rtol=1e-4)
    pk5, m5, _ = results[1.1, 1e-5]
    up5 = m5.nontrivial[m5.n_quartic: m5.n_quartic + 10]
    col5 = {int(k): c for c, k in enumerate(m5.vector_index)}
    _, sp5, _, _, _ = q.decomposition(pk5, np.stack([m5.vectors[:, col5[k]] for k in up5], 1))
    assert 20 < np.median(np.abs(sp5)) / np.median(np.abs(sp_)) < 500


def test_overlap_method_against_decimal_reference_and_direct_difference(results):
    pk, m, r = results[1.1, 1e-7]
    ref = q.Reference(pk, reach=0.01)
    col = {int(k): c for c, k in enumerate(m.vector_index)}
    bs = r.attrs["b_s"]
    for k in (m.nontrivial[0], m.nontrivial[m.n_quartic + 3]):
        ue = ref.mode_displacement(m.vectors[:, col[k]])
        # the size of the quadratic term at x, from x = 1e-5 where it dominates: at x = 1e-9 the
        # linear term of the floor residual can cancel most of it (the lowest mode of one
        # packing gave Delta V = -2.2e-28 from terms of +-6e-27), so |exact| is no scale there
        c2 = abs(q.reference_energy_change(ref, 1e-5 * bs * ue)) / 1e-10
        for x in (1e-9, 1e-7, 1e-5, 1e-3):
            u = x * bs * ue
            exact = q.reference_energy_change(ref, u)
            dV, err, _, _ = ref.energy_change(u, "fixed")
            assert abs(dV - exact) <= err          # the error estimate bounds the error
            # 1e-5 of it from x = 1e-7 on; at 1e-9 the method's own error estimate is 2e-4 of it
            # (1.4e-30 against 6.5e-27), and the error was 1.8e-5 .. 1e-6 on two packings
            assert abs(dV - exact) < (1e-5 if x >= 1e-7 else 1e-3) * max(abs(exact), c2 * x * x)
            direct = q.direct_energy_change(pk, u, "fixed")
            if x >= 1e-3:       # both accurate: they agree
                assert abs(direct - dV) < 1e-8 * abs(dV)
            if x <= 1e-7 and k == m.nontrivial[0]:
                # the difference of totals has lost most digits, we have not
                assert abs(direct - exact) > 100 * abs(dV - exact)
    # the free network equals the fixed one while no contact changes
    D = r.datasets
    same = (D["n_new"] == 0) & (D["n_broken"] == 0)
    assert np.all(np.abs(D["dV_free"] - D["dV_fixed"])[same]
                  <= D["dV_error"][same] + 1e-12 * np.abs(D["dV_fixed"][same]))


def test_network_changes_and_first_new_contact(results):
    pk, m, r = results[1.0, 1e-7]
    D = r.datasets
    d = D["delta"]
    for c in range(len(D["mode_index"])):
        f = D["first_new_contact_delta"][c]
        if np.isfinite(f):
            assert np.all(D["n_new"][c, d < f * (1 - 1e-6)] == 0)
            assert D["n_new"][c, d >= f][0] >= 1 if (d >= f).any() else True
        o = D["first_open_delta"][c]
        assert np.isfinite(o)
        assert np.all(D["n_broken_fixed"][c, d < o * (1 - 1e-6)] == 0)
        assert D["n_broken_fixed"][c, d >= o * (1 + 1e-6)].min() >= 1


def test_relaxed_energy_is_below_unrelaxed(results):
    pk, m, _ = results[1.1, 1e-7]
    bs = 2 * pk.semi_axes[:, 1].min()
    r = q.analyse(pk, m, select=[m.nontrivial[0]], deltas=np.array([1e-5, 1e-3]) * bs,
                  networks=("fixed",), relax=True)
    D = r.datasets
    assert np.all(D["dV_relaxed"] <= D["dV_fixed"] * (1 + 1e-9))
    assert np.all(D["dV_relaxed"] > 0)


def test_cli_roundtrip_and_bad_input(packs, tmp_path, capsys):
    path, pks = packs[1.1]
    modes = tmp_path / "m.h5"
    assert main(["modes", str(path), "--vectors", "--out", str(modes), "--quiet"]) == 0
    out = tmp_path / "q.h5"
    assert main(["quartic", str(path), "--modes-file", str(modes), "--group", "/dphi1e-07",
                 "--deltas", "1e-8:1e-2:7", "--out", str(out), "--quiet"]) == 0
    got = q.read_quartic(str(out), packing=pks[1e-7])
    r = got["/dphi1e-07"]
    for name in ("mode_index", "eigenvalue", "c4", "delta_star", "delta", "dV_fixed", "dV_free",
                 "first_new_contact_delta"):
        assert name in r.datasets
    assert r["dV_fixed"].shape == (r.attrs["n_quartic"], 7)
    np.testing.assert_allclose(r["delta"] / r.attrs["delta_unit_bs"], np.logspace(-8, -2, 7),
                               rtol=1e-12)
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "ellipslepc-quartic"
    # bad input: one line, exit 2, nothing written
    other = tmp_path / "other.h5"
    dpath, _ = packs[1.0]
    assert main(["modes", str(dpath), "--vectors", "--out", str(other), "--quiet"]) == 0
    capsys.readouterr()
    bad = tmp_path / "bad.h5"
    for extra in (["--modes-file", str(other)],
                  ["--modes-file", str(modes), "--modes", "100000"],
                  ["--modes-file", str(modes), "--modes", "0"],
                  ["--modes-file", str(modes), "--deltas", "0"],
                  ["--modes-file", str(modes), "--deltas", "-1e-3"],
                  ["--modes-file", str(modes), "--deltas", "1e-5:0:3"]):
        assert main(["quartic", str(path), *extra, "--out", str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert not bad.exists()


@pytest.mark.parametrize("d", [2, 3])
def test_small_inverse_is_the_inverse(d):
    """quartic._inv_into (adjugate, for the overlap differences) inverts SPD matrices."""
    rng = np.random.default_rng(d)
    A = rng.standard_normal((200, d, d))
    C = A @ A.transpose(0, 2, 1) + 0.05 * np.eye(d)
    G = np.empty_like(C)
    for k in range(len(C)):
        q._inv_into(C[k], G[k], d)
    assert np.abs(np.einsum("pij,pjk->pik", C, G) - np.eye(d)).max() < 1e-10
    assert np.allclose(G, np.linalg.inv(C), rtol=1e-10, atol=1e-12 * np.abs(G).max())


@pytest.mark.parametrize("below", [True, False])
def test_first_crossing_brackets_the_crossing_in_few_evaluations(below):
    """_first_crossing returns the first grid crossing to 1e-6, past it (not before), with far
    fewer evaluations than the bisection it replaced (about 20 per grid interval)."""
    x0 = 3.7e-4
    calls = []

    def fun(x):                                 # 1 at x0, smooth in x; decreasing or not
        calls.append(x)
        return 1.0 + (1.0 if below else -1.0) * (1.0 - (x / x0) ** 2)
    deltas = np.logspace(-9, -1, 17)
    vals = np.array([fun(x) for x in deltas])
    calls.clear()
    hi = q._first_crossing(fun, deltas, vals, below=below)
    assert x0 <= hi <= x0 * (1 + 1e-6)
    v = fun(hi)
    assert (v < 1.0) if below else (v >= 1.0)
    assert len(calls) <= 12, len(calls)        # bisection: 21 for a factor sqrt(10) to 1e-6
    # first grid point already past: halving from 0, still to 1e-6
    calls.clear()
    hi = q._first_crossing(fun, np.array([1e-3, 1e-2]), np.array([fun(1e-3), fun(1e-2)]),
                           below=below)
    assert x0 <= hi <= x0 * (1 + 1e-6)


def test_scan_gives_each_single_quantity_bitwise(results):
    """Reference.scan (two kernel passes) returns exactly what the one-quantity methods give."""
    pk, m, r = results[1.1, 1e-5]
    ref = q.Reference(pk, reach=0.3 * 2 * pk.semi_axes[:, 1].min())
    for k in m.nontrivial[:3]:
        ue = ref.mode_displacement(m.vectors[:, list(m.vector_index).index(k)])
        for dl in np.array([1e-6, 1e-3, 3e-2]) * ref.delta_unit:
            u = dl * ue
            fp, fm, fr, gap, s_open = ref.scan(u)
            assert fp == ref.energy_change(u, "fixed")
            assert fm == ref.energy_change(-u, "fixed")
            assert fr == ref.energy_change(u, "free")
            g_all = ref.min_gap_new(u)
            assert (gap < 1.0) == (g_all < 1.0) and (gap == g_all if gap < 1.0 else gap >= 1.0)
            assert s_open == max(ref.min_s_open(u), ref.min_s_open(-u))


@pytest.mark.parametrize("alpha", [1.0, 1.1])
def test_first_events_are_the_first_crossings_to_1e6(results, alpha):
    """first_open / first_new_contact: at the value a pair is past s = 1 (opened on either
    sign, or a new contact), 2e-6 below it none is, on a fine scan of the bracket none is
    earlier, and each refinement evaluates few pairs (only the pairs crossing)."""
    pk, m, r = results[alpha, 1e-7]
    D = r.datasets
    ref = q.Reference(pk, reach=0.3 * 2 * pk.semi_axes[:, 1].min())
    col = {int(k): c for c, k in enumerate(m.vector_index)}
    checked = 0
    for c, k in enumerate(D["mode_index"]):
        ue = ref.mode_displacement(m.vectors[:, col[int(k)]] / np.linalg.norm(
            m.vectors[:, col[int(k)]]))
        o = D["first_open_delta"][c]

        def s_open(x):
            return max(ref.min_s_open(x * ue), ref.min_s_open(-x * ue))
        if np.isfinite(o):
            assert s_open(o) >= 1.0 and s_open(o * (1 - 2e-6)) < 1.0
            assert all(s_open(x) < 1.0 for x in np.geomspace(o / 3.2, o * (1 - 2e-6), 40))
            checked += 1
        f = D["first_new_contact_delta"][c]
        if np.isfinite(f):
            assert ref.min_gap_new(f * ue) < 1.0 <= ref.min_gap_new(f * (1 - 2e-6) * ue)
            checked += 1
    assert checked >= 2
    # the refinement follows only the crossing pairs
    pairs_seen = []
    real = ref.delta_s

    def counting(u, sel=None):
        out = real(u, sel)
        pairs_seen.append(len(out[3]))
        return out
    ref.delta_s = counting
    k = int(D["mode_index"][0])
    ue = ref.mode_displacement(m.vectors[:, col[k]] / np.linalg.norm(m.vectors[:, col[k]]))
    deltas = D["delta"]
    opens = np.array([ref.scan(x * ue)[4] for x in deltas])
    pairs_seen.clear()
    contacts = np.nonzero(ref.contact)[0]
    got = q._first_event(ref, ue, deltas, opens, contacts, (1.0, -1.0), below=False)
    assert got == pytest.approx(D["first_open_delta"][0], rel=2e-6)
    assert len(pairs_seen) >= 3 and max(pairs_seen[2:]) <= max(2, len(contacts) // 4)


@pytest.mark.parametrize("dim, alpha", [(2, 1.5), (3, 1.2), (3, 2.0)])
def test_pairs_left_out_of_the_free_network_stay_open(dim, alpha):
    """Reference._closable: every non-contact it leaves out has s >= 1 after the displacement
    (the gap bound is a bound), over random rigid moves of every size up to a few tenths of
    B, and it does leave pairs out at small amplitudes (so the free network is cheaper)."""
    from ellipslepc.core.packing import random_packing
    pk = random_packing(60, dim, alpha, 0.5 if dim == 2 else 0.35, seed=3)
    ref = q.Reference(pk, reach=0.5 * 2 * pk.semi_axes[:, 1].min())
    rng = np.random.default_rng(dim)
    assert (~ref.contact).sum() > 50
    b = pk.semi_axes[:, 1].min()
    left_out = []
    for scale in np.geomspace(1e-6, 0.4, 12):
        u = scale * b * rng.standard_normal((pk.N, ref.d_f))
        u[:, dim:] /= pk.semi_axes[:, :1]           # rotations of the same size at the tip
        keep = ref._closable(u)
        out = np.setdiff1d(np.arange(len(ref.pairs)), keep)
        assert np.all(np.isin(np.nonzero(ref.contact)[0], keep))
        if len(out):
            s1 = ref.delta_s(u, out)[1]
            assert s1.min() >= 1.0, (scale, s1.min())
        left_out.append(len(out))
        fixed = ref.energy_change(u, "free")
        ds, s1, err, idx = ref.delta_s(u)          # every pair: the same energy and counts
        full = ref._energy_of(ds, s1, err, idx)
        assert fixed[0] == full[0] and fixed[2:] == full[2:]
        assert fixed[1] == pytest.approx(full[1], rel=1e-12)
    assert left_out[0] >= 0.5 * (~ref.contact).sum() and left_out[-1] < left_out[0]


def test_gap_bound_is_tight_side_by_side():
    """The gap bound where it is nearly tight: two ellipses side by side (A = 2, B = 1) a gap
    g = 1e-3 apart.  Moved together by 1.5 g, or one turned by 0.05 rad (its width grows by
    about 3.7 g), the pair closes and must be kept; moved by 0.9 g it stays open."""
    from ellipslepc.core.packing import Packing
    g = 1e-3
    pk = Packing(position=np.array([[5.0, 5.0], [5.0, 7.0 + g]]),
                 orientation=np.array([[1.0, 0.0], [1.0, 0.0]]),
                 semi_axes=np.array([[2.0, 1.0], [2.0, 1.0]]), box=np.array([20.0, 20.0]))
    ref = q.Reference(pk, reach=0.5)
    assert len(ref.pairs) == 1 and not ref.contact[0]
    for dy, turn, closes in ((0.75 * g, 0.0, True), (0.0, 0.05, True), (0.45 * g, 0.0, False)):
        u = np.zeros((2, 3))
        u[0, 1], u[1, 1], u[0, 2] = dy, -dy, turn
        s1 = ref.delta_s(u)[1][0]
        assert (s1 < 1.0) == closes, (dy, turn, s1)
        if closes:
            assert len(ref._closable(u)) == 1
