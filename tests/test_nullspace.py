"""The null space of H through the Gram matrix of the contact Jacobian (issue 18) and the trivial
DOFs decided by shape (issue 14, item 2).

Periodic copies are the exact test: a k^d tiling of a static cell keeps d_f N' - N_c zero modes
of H in every Bloch block q != 0 and the cell's own d + (N_iso - N_c) at q = 0, so its quartic
count is K (N_iso - N_c)_cell + (K - 1)(d - 1), which is the tiled packing's own N_iso - N_c.

Jammed packings are made once with jam() and cached in pytest's cache directory
(.pytest_cache/d/ellipslepc_nullspace/packings.h5; delete it to remake them, ~40 s).
"""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, mpi_env
from ellipslepc import spectra
from ellipslepc.core.contacts import trivial_dofs
from ellipslepc.core.packing import tile_packing
from ellipslepc.errors import SolveError
from ellipslepc.io import read_packings, write_packings
from ellipslepc.mechanics.assembly import assemble, assemble_packing, contact_jacobian, contact_order
from ellipslepc.mechanics.potential import system_from_packing
from ellipslepc.spectra import nullspace as ns
from ellipslepc.spectra.dense import h_zero_modes_eigvalsh

MPIRUN = shutil.which("mpirun")
HELPER = os.path.join(ROOT, "tests", "mpi_nullspace_check.py")

# name: (N, dim, alpha, seed) at dphi = 1e-5
SPECS = {"e2": (32, 2, 1.2, 5),        # no rattlers
         "r2": (32, 2, 1.02, 1),       # ellipses with rattlers
         "e3": (20, 3, 1.2, 2),
         "d2": (32, 2, 1.0, 4),        # disks
         "s3": (24, 3, 1.0, 3)}        # spheres
DPHI = 1e-5


@pytest.fixture(scope="session")
def packs(request):
    d = request.config.cache.mkdir("ellipslepc_nullspace")
    path = os.path.join(str(d), "packings.h5")
    if not os.path.exists(path):
        from ellipslepc.relax import jam
        out = {}
        for name, (N, dim, alpha, seed) in SPECS.items():
            out["/" + name] = jam(N, dim, alpha, dphis=(DPHI,), seed=seed).packings[DPHI]
        write_packings(path, out, overwrite=True)
    return {k.strip("/"): v for k, v in read_packings(path).items()}


def zero_modes(pk, method="auto", comm=None):
    system = system_from_packing(pk)
    pairs, _, lam = system.contacts()
    cnt = spectra.counting(pk, contacts=(pairs, lam))
    return ns.h_zero_modes(pk, system, cnt, method=method, comm=comm), cnt


def bloch_count(cell_cnt, K, dim):
    """K (N_iso - N_c)_cell + (K - 1)(d - 1): the exact quartic count of a K-fold tiling."""
    return K * (cell_cnt["n_iso"] - cell_cnt["n_contacts"] - cell_cnt["n_trivial_rotations"]) \
        + (K - 1) * (dim - 1)


def test_jacobian_reproduces_H(packs):
    for name in ("e2", "e3", "s3"):
        pk = packs[name]
        system = system_from_packing(pk)
        pairs, _, lam = system.contacts()
        H = assemble(system, which=("H",), mass=pk.mass, inertia=pk.inertia, mass_weighted=True,
                     contacts=(pairs, lam))["H"]
        B = contact_jacobian(system, (pairs, lam), pk.mass, pk.inertia, mass_weighted=True)
        assert B.shape == (len(pairs), pk.N * pk.d_f)
        assert abs(B.T @ B - H).max() <= 1e-14 * abs(H).max()


def test_trivial_dofs_by_shape():
    sa = np.array([[1.0, 1.0], [1.2, 1.0], [1.0 + 1e-12, 1.0], [0.5, 0.5]])
    pairs = np.array([[0, 1], [1, 2]])
    t = trivial_dofs(pairs, 4, 3, sa).reshape(4, 5)
    assert t[0].tolist() == [False] * 3 + [True] * 2          # a sphere: its rotations
    assert not t[1].any() and not t[2].any()                   # alpha = 1 + 1e-12 is kept
    assert t[3].all()                                          # no contact at all
    t2 = trivial_dofs(pairs, 4, 2, sa).reshape(4, 3)
    assert t2[0].tolist() == [False, False, True] and t2[3].all()


def test_gap_rule():
    s = 100.0
    assert ns.gap_count([1e-17 * s, 1e-4 * s, 2e-4 * s], s)[0] == 1
    k, gap, thr = ns.gap_count([-3e-16 * s, 1e-4 * s, 2e-4 * s, 3e-4 * s], s)
    assert k == 1 and gap == pytest.approx(1e-4 / 3e-16) and 3e-16 * s < thr < 1e-4 * s
    # no zero: the smallest eigenvalue against the round-off floor eps ||G||
    k, gap, _ = ns.gap_count([1e-4 * s, 2e-4 * s], s)
    assert k == 0 and gap == pytest.approx(1e-4 / np.finfo(float).eps)
    # two zeros, the second a little larger
    assert ns.gap_count([1e-17 * s, 1e-15 * s, 1e-5 * s], s)[0] == 2
    # every computed one is a zero and there are more: compute more
    assert ns.gap_count([1e-17 * s, 1e-16 * s], s, n_rows=10) is None
    # no gap, or two gaps (is 1e-9 a zero?): refused, one line
    with pytest.raises(SolveError, match="no gap") as e:
        ns.gap_count([1e-17 * s, 1e-13 * s, 1e-11 * s, 1e-7 * s], s)
    assert "\n" not in str(e.value)
    with pytest.raises(SolveError, match="ratios above"):
        ns.gap_count([1e-17 * s, 1e-9 * s, 1e-2 * s], s)
    # near-disks at the floor (2D N = 960, alpha = 1.001, seed 1's onset; docs/modes.md, "Gap"):
    # the zero is the packing's own residual, the next eigenvalue the rotational band, 8.06e5
    # above it; counted (n_ss = 1), while "no zero" (r_0 = 3.3e3) is not a candidate
    g = 8.53e3
    k, gap, _ = ns.gap_count([6.19e-9, 4.99e-3, 5.71e-3, 6.01e-3], g)
    assert k == 1 and gap == pytest.approx(4.99e-3 / 6.19e-9)
    with pytest.raises(SolveError, match="largest ratio"):     # a decade less: refused
        ns.gap_count([6.19e-8, 4.99e-3, 5.71e-3, 6.01e-3], g)


@pytest.mark.parametrize("name", list(SPECS))
def test_gram_count_equals_dense_eigenvalues_of_H(packs, name):
    """The new count and the former dense rule (eigvalsh of H, largest ratio gap) agree, on the
    cell and its 2^d tiling; n_zero_h also equals n - rank(H) from numpy's SVD rank."""
    for reps in (1, 2):
        pk = packs[name] if reps == 1 else tile_packing(packs[name], (2,) * packs[name].dim)
        if pk.N * pk.d_f > 2500:
            continue
        z, cnt = zero_modes(pk)
        nzh, nq, gap = h_zero_modes_eigvalsh(pk)
        assert (z["n_zero_h"], z["n_quartic"]) == (nzh, nq)
        assert z["h_gap"] >= ns.GAP_MIN and gap > 1e6
        if reps == 1:
            Hf = assemble_packing(pk, ("H",), mass_weighted=True)["H"].toarray()
            assert z["n_zero_h"] == Hf.shape[0] - np.linalg.matrix_rank(Hf)
        for method in ("dense", "scipy", "slepc"):
            zm, _ = zero_modes(pk, method)
            assert (zm["n_zero_h"], zm["n_quartic"]) == (nzh, nq), method


@pytest.mark.parametrize("k", [2, 3, 4, 6])
def test_2d_tilings_exact_count(packs, k):
    cell = packs["e2"]
    z0, c0 = zero_modes(cell)
    assert z0["nz_rule"] and z0["n_self_stress"] == 1
    pk = tile_packing(cell, (k, k))
    z, cnt = zero_modes(pk, "slepc")
    assert z["quartic"].method == "slepc"
    assert z["n_quartic"] == bloch_count(c0, k * k, 2) == cnt["n_iso"] - cnt["n_contacts"]
    assert z["nz_rule"] and z["n_self_stress"] == 1
    assert z["h_gap"] >= ns.GAP_MIN
    # the smallest non-zero eigenvalue of H is resolved and the threshold lies across the gap
    q = z["quartic"]
    assert q.lowest[0] < z["h_zero_threshold"] < q.lowest[1]
    assert z["n_zero_h"] == z["n_quartic"] + 2     # no rattlers: plus the translations


@pytest.mark.parametrize("name", ["e3", "s3"])
def test_3d_tiling_exact_count(packs, name):
    cell = packs[name]
    _, c0 = zero_modes(cell)
    pk = tile_packing(cell, (2, 2, 2))
    z, cnt = zero_modes(pk, "slepc")
    assert z["n_quartic"] == bloch_count(c0, 8, 3)
    assert z["nz_rule"] == (name == "e3")          # spheres: N_iso counts d_f = 5
    assert z["h_gap"] >= ns.GAP_MIN


def with_rattler_contact(pk, n_contacts=1):
    """The packing with one of its contact-free rattlers grown (both semi-axes by one factor,
    mass and inertia kept) until it touches `n_contacts` neighbours: a rattler whose contacts
    reach non-rattlers (not force balanced, which the count of zero modes does not need)."""
    import dataclasses
    system = system_from_packing(pk)
    pairs = system.contacts()[0]
    cnt = spectra.counting(pk, contacts=(pairs, system.contacts()[2]))
    deg = np.bincount(pairs.reshape(-1), minlength=pk.N)
    r = int(np.nonzero(cnt["rattler"] & (deg == 0))[0][0])

    def grown(f):
        sa = pk.semi_axes.copy()
        sa[r] *= f
        q = dataclasses.replace(pk, semi_axes=sa)
        new = system_from_packing(q).contacts()[0]
        return q, int((new == r).any(axis=1).sum())

    lo, hi = 1.0, 1.0
    while grown(hi)[1] < n_contacts:
        lo, hi = hi, hi * 1.05
    for _ in range(60):                       # the smallest growth with n_contacts contacts
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if grown(mid)[1] < n_contacts else (lo, mid)
    q, c = grown(hi * (1 + 1e-9))
    assert c == n_contacts
    return q, r


def test_rattlers(packs):
    """Ellipses with rattlers, one of them with a contact: both counts, both solvers, and the
    count of all contacts against numpy's SVD rank of the full H."""
    pk, r = with_rattler_contact(packs["r2"])
    z, cnt = zero_modes(pk)
    assert cnt["rattler"][r] and cnt["n_rattlers"] > 0 and not cnt["alive"].all()
    Hf = assemble_packing(pk, ("H",), mass_weighted=True)["H"].toarray()
    assert z["n_zero_h"] == Hf.shape[0] - np.linalg.matrix_rank(Hf)
    assert (z["n_zero_h"], z["n_quartic"]) == h_zero_modes_eigvalsh(pk)[:2]
    assert z["all"] is not z["quartic"]            # the count of all contacts is its own
    assert z["nz_rule"]
    d = spectra.analyse(pk, solver="dense")
    s = spectra.analyse(pk, solver="slepc", nev=10)
    for key in ("n_zero_h", "n_quartic", "n_self_stress", "nz_rule", "n_trivial", "n_dropped"):
        assert d.attrs[key] == s.attrs[key], key
    assert d.attrs["n_self_stress"] == 1 and d.attrs["h_gap"] >= ns.GAP_MIN
    t = tile_packing(pk, (3, 3))
    zt, ct = zero_modes(t, "slepc")
    assert zt["n_quartic"] == ct["n_iso"] - ct["n_contacts"]


def test_disks_trivial_rotations(packs):
    pk = packs["d2"]
    d = spectra.analyse(pk, solver="dense")
    cnt = spectra.counting(pk)
    rot = np.arange(pk.N) * 3 + 2
    assert np.isin(rot, d["dropped_dofs"]).all()
    assert d.attrs["n_quartic"] == 0 and cnt["n_trivial_rotations"] == pk.N - cnt["n_rattlers"]
    s = spectra.analyse(pk, solver="slepc", nev=10)
    for key in ("n_zero_h", "n_quartic", "n_trivial", "n_dropped", "h_gap"):
        assert d.attrs[key] == pytest.approx(s.attrs[key], rel=1e-6), key


def test_spheres_no_spurious_modes(packs):
    """3D spheres: the rotations are decided by shape, dropped, all 2N of them reported
    trivial, and no mode sits near zero (issue 14)."""
    pk = packs["s3"]
    d = spectra.analyse(pk, solver="dense")
    rot = (np.arange(pk.N)[:, None] * 5 + np.array([3, 4])).reshape(-1)
    assert np.isin(rot, d["dropped_dofs"]).all()
    assert d.attrs["n_trivial"] == d.attrs["n_dropped"] + 3 >= 2 * pk.N + 3
    w = d.nontrivial()
    assert len(w) == pk.N * 5 - d.attrs["n_trivial"]
    assert w.min() > 1e-8 * w.max()              # no round-off rotation modes near zero
    # decided by shape: the same DOFs as the exactly-zero rows of today's kernels (whose dQ and
    # d2Q carry the factor A^2 - B^2 = 0; the former matrix-product d2Q carried round-off)
    M = assemble_packing(pk, ("M",), mass_weighted=True)["M"]
    assert np.array_equal(np.nonzero(spectra.zero_rows(M))[0], d["dropped_dofs"])
    s = spectra.analyse(pk, solver="slepc", nev=20)
    assert s.attrs["n_trivial"] == d.attrs["n_trivial"]
    assert np.allclose(s.nontrivial(), w[:20], rtol=1e-8)
    assert d.attrs["n_quartic"] == s.attrs["n_quartic"] == 0
    assert d.attrs["n_zero_h"] == s.attrs["n_zero_h"] == 3 + 2 * (pk.N - d.attrs["n_rattlers"]) \
        + 5 * d.attrs["n_rattlers"]


def test_gram_rows_bitwise_independent_of_the_split(packs):
    pk = tile_packing(packs["e2"], (3, 3))
    system = system_from_packing(pk)
    pairs, _, lam = system.contacts()
    cp, perm = contact_order(pairs)
    keep = ~trivial_dofs(pairs, pk.N, 2, pk.semi_axes)
    G = ns.gram_rows(pk, system, cp, lam[perm], keep, 0, len(cp))
    assert (G != G.T).nnz == 0                   # exactly symmetric
    cut = len(cp) // 3
    parts = [ns.gram_rows(pk, system, cp, lam[perm], keep, a, b)
             for a, b in ((0, cut), (cut, len(cp)))]
    import scipy.sparse as sp
    G2 = sp.vstack(parts).tocsr()
    G2.sort_indices()
    assert np.array_equal(G.indptr, G2.indptr) and np.array_equal(G.indices, G2.indices)
    assert np.array_equal(G.data, G2.data)


def _results(pk_map):
    out = {}
    for name, pk in pk_map.items():
        z, _ = zero_modes(pk, "slepc")
        out[name] = [z["n_zero_h"], z["n_quartic"], z["n_self_stress"], z["h_gap"]]
    return out


def _mpi_set(packs):
    return {"e2x4": tile_packing(packs["e2"], (4, 4)), "r2x3": tile_packing(packs["r2"], (3, 3)),
            "e3x2": tile_packing(packs["e3"], (2, 2, 2)), "s3x2": tile_packing(packs["s3"], (2, 2, 2))}


@pytest.mark.mpi
@pytest.mark.skipif(MPIRUN is None, reason="mpirun not installed")
def test_one_and_two_ranks_and_run_to_run(packs, tmp_path):
    """The same integers, bitwise, from run to run and on 1 and 2 ranks."""
    from ellipslepc.parallel import init
    init([])
    sets = _mpi_set(packs)
    a, b = _results(sets), _results(sets)
    assert {k: v[:3] for k, v in a.items()} == {k: v[:3] for k, v in b.items()}
    path = str(tmp_path / "tiles.h5")
    write_packings(path, {"/" + k: v for k, v in sets.items()})
    out = {}
    for n in (1, 2):
        js = str(tmp_path / f"r{n}.json")
        p = subprocess.run([MPIRUN, "-n", str(n), sys.executable, HELPER, path, js],
                           env=mpi_env(), capture_output=True, text=True, timeout=600, cwd=ROOT)
        assert p.returncode == 0, p.stdout + p.stderr
        with open(js) as f:
            out[n] = json.load(f)
    for name, v in a.items():
        for n in (1, 2):
            r = out[n][name]
            assert r["counts"] == v[:3], (name, n)
            assert r["ranks"] == n
            assert r["gram_sha256"] == out[1][name]["gram_sha256"]     # G itself, bitwise
            assert r["h_gap"] >= ns.GAP_MIN


@pytest.mark.parametrize("solver", ["dense", "slepc"])
def test_zero_count_tried_keeps_the_modes(packs, monkeypatch, solver):
    """zero_count="try" (packings minimised only to V_tol): a count without a gap is stored as
    n_quartic = -1 with its reason and the spectrum and D(omega) are kept; "require" refuses."""
    from ellipslepc.errors import InputError, SolveError
    pk = packs["e2"]
    ref = spectra.analyse(pk, solver=solver, nev=10 if solver == "slepc" else None)

    def no_gap(*a, **k):
        raise SolveError("zero modes of H: no gap (test)")
    monkeypatch.setattr(ns, "h_zero_modes", no_gap)
    with pytest.raises(SolveError, match="no gap"):
        spectra.analyse(pk, solver=solver, nev=10 if solver == "slepc" else None)
    r = spectra.analyse(pk, solver=solver, nev=10 if solver == "slepc" else None,
                        zero_count="try")
    assert r.attrs["n_quartic"] == -1 and r.attrs["n_self_stress"] == -1
    assert not r.attrs["nz_rule"] and "no gap" in r.attrs["zero_count_error"]
    assert np.array_equal(r.datasets["eigenvalues"], ref.datasets["eigenvalues"])
    assert len(r.datasets["dos"]) == len(ref.datasets["dos"]) and r.datasets["dos"].sum() > 0
    with pytest.raises(InputError, match="zero_count"):
        spectra.analyse(pk, solver=solver, zero_count="maybe")
