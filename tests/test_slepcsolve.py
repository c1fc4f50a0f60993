"""The SLEPc layer (ellipslepc.slepcsolve) against dense numpy, serial and on 2 MPI ranks.

Jammed packings are made once with jam() and cached in pytest's cache directory
(.pytest_cache/d/ellipslepc_slepcsolve/packings.h5; delete it to remake them, ~40 s).
Run as a script under mpirun (see test_two_ranks_equal_serial) this file is the MPI check.
"""
import os
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from conftest import ROOT, mpi_env  # noqa: E402
from ellipslepc.parallel import init  # noqa: E402

PETSc = init([])
from ellipslepc.linalg import slepc as ss
from ellipslepc.spectra import slepc as sps  # noqa: E402
from ellipslepc.mechanics.assembly import assemble_packing  # noqa: E402
from ellipslepc.core.contacts import rattlers  # noqa: E402
from ellipslepc.io import read_packings, write_packings  # noqa: E402
from ellipslepc.core.packing import tile_packing  # noqa: E402
from ellipslepc.mechanics.potential import system_from_packing  # noqa: E402

# name: (N, dim, alpha, phi0); dphi = 1e-4 above the onset
SPECS = {"e2": (48, 2, 1.5, 0.7), "e3": (32, 3, 1.1, 0.5), "d2": (48, 2, 1.0, 0.7)}
DPHI = 1e-4
NEV = 40
MPIRUN = shutil.which("mpirun")


def make_packings(path):
    from ellipslepc.relax import jam
    packs = {}
    for name, (N, dim, alpha, phi0) in SPECS.items():
        packs["/" + name] = jam(N, dim, alpha, dphis=(DPHI,), seed=1, phi0=phi0).packings[DPHI]
    write_packings(path, packs, overwrite=True)


@pytest.fixture(scope="session")
def packs(request):
    d = request.config.cache.mkdir("ellipslepc_slepcsolve")
    path = os.path.join(str(d), "packings.h5")
    if not os.path.exists(path):
        make_packings(path)
    return {k.strip("/"): v for k, v in read_packings(path).items()}


def dense_spectrum(pk, which="M", contacts=None):
    """Dense eigenvalues of the mass-weighted matrix without its exactly-zero rows/columns."""
    kw = {} if contacts is None else dict(contacts=contacts)
    A = assemble_packing(pk, which=(which,), mass_weighted=True, **kw)[which].toarray()
    keep = np.any(A != 0, axis=1)
    return np.linalg.eigvalsh(A[keep][:, keep]), keep, A[keep][:, keep]


def rattler_free_contacts(pk):
    system = system_from_packing(pk)
    pairs, _, lam = system.contacts()
    _, alive = rattlers(pairs, pk.N, pk.dim)
    return pairs[alive], lam[alive]


def midpoints(w, k):
    """k thresholds strictly between distinct consecutive eigenvalues (never on one)."""
    gaps = np.flatnonzero(np.diff(w) > 1e-9 * np.abs(w).max())
    pick = gaps[np.linspace(0, len(gaps) - 1, k).astype(int)]
    return 0.5 * (w[pick] + w[pick + 1])


@pytest.mark.parametrize("name", ["e2", "e3", "d2"])
def test_lowest_modes_equal_dense(packs, name):
    pk = packs[name]
    w, keep, Ad = dense_spectrum(pk)
    op = sps.operator_from_packing(pk, "M")
    assert np.array_equal(op.keep, keep)
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no round-off-level eigenvalue: deflated
        res = ss.lowest_modes(op.A, NEV, deflation=op.deflation, verify=True)
    ref = w[pk.dim:pk.dim + NEV]                # drop the d translation zeros
    assert np.all(np.abs(w[:pk.dim]) < 1e-10 * w.max())
    np.testing.assert_allclose(res.eigenvalues, ref, rtol=1e-8, atol=0)
    st = res.stats
    assert st["nconv"] >= NEV and st["verified"]
    assert st["max_residual"] < 1e-10 and st["n_solves"] > 0 and st["t_factor"] > 0
    X = res.vectors
    assert X.shape == (NEV, op.n)
    np.testing.assert_allclose(np.linalg.norm(Ad @ X.T - X.T * res.eigenvalues, axis=0), 0,
                               atol=1e-9 * w.max())
    T = np.array([v.getArray() for v in op.deflation])      # 1 rank: whole vectors
    assert np.abs(T @ X.T).max() < 1e-10


def test_disks_drop_rotations(packs):
    """alpha = 1: every rotation is contact-free (exactly zero rows), so is a rattler with none."""
    pk = packs["d2"]
    op = sps.operator_from_packing(pk, "M")
    dropped = ~op.keep.reshape(pk.N, pk.d_f)
    assert dropped[:, 2].all()                   # all rotations
    free = ~np.isin(np.arange(pk.N), system_from_packing(pk).contacts()[0])
    assert np.array_equal(dropped[:, 0], free) and np.array_equal(dropped[:, 1], free)
    # the full matrix (no dropping) has N zero eigenvalues more: deflation alone cannot cope
    full = sps.operator_from_packing(pk, "M", drop_zero=False)
    assert full.n == pk.N * pk.d_f


@pytest.mark.parametrize("name", ["e2", "e3"])
def test_inertia_counts_equal_dense(packs, name):
    pk = packs[name]
    w, _, _ = dense_spectrum(pk)
    op = sps.operator_from_packing(pk, "M")
    t = np.concatenate([[-1.0, 1e-12 * w.max()], midpoints(w, 25), [2 * w.max()]])
    counts, info = ss.inertia_counts(op.A, t, return_info=True)
    expect = np.searchsorted(w, t)              # #{w < t}
    assert np.array_equal(counts, expect)
    assert counts[1] == pk.dim                  # only the translations below a tiny t
    assert not info["n_zero"].any()


@pytest.mark.parametrize("name", ["e2", "e3"])
def test_inertia_zero_modes_of_H(packs, name):
    """#{eigenvalues of H < t in the gap} = n - rank(H) (dense SVD) = d + N_iso - N_c."""
    pk = packs[name]
    cont = rattler_free_contacts(pk)
    w, _, Hd = dense_spectrum(pk, "H", contacts=cont)
    sv = np.linalg.svd(Hd, compute_uv=False)
    ratios = sv[:-1] / np.maximum(sv[1:], 1e-300)
    rank = int(np.argmax(ratios)) + 1           # the largest gap in the singular values
    assert ratios[rank - 1] > 1e6
    n_zero = Hd.shape[0] - rank
    op = sps.operator_from_packing(pk, "H", contacts=cont)
    assert op.n == Hd.shape[0]
    lo, hi = sv[rank], sv[rank - 1]             # gap (lo, hi)
    t = np.sqrt(lo * hi) * np.array([1e-2, 1.0, 1e2]) if hi / lo > 1e6 else [np.sqrt(lo * hi)]
    counts = ss.inertia_counts(op.A, t)
    assert np.all(counts == n_zero)
    ea = pk.extra_attrs
    assert n_zero - pk.dim == ea["n_iso"] - ea["n_contacts"]


def test_target_exactly_zero_and_roundoff(packs):
    pk = packs["e2"]
    w, _, _ = dense_spectrum(pk)
    op = sps.operator_from_packing(pk, "M")
    ref = ss.lowest_modes(op.A, 10, deflation=op.deflation, vectors=False).eigenvalues
    with pytest.warns(RuntimeWarning, match="target 0"):
        r0 = ss.lowest_modes(op.A, 10, deflation=op.deflation, target=0.0, vectors=False)
    assert r0.stats["target"] < 0
    np.testing.assert_allclose(r0.eigenvalues, ref, rtol=1e-10)
    # without deflation the translations come back as round-off-level eigenvalues, flagged
    with pytest.warns(RuntimeWarning, match="round-off"):
        r1 = ss.lowest_modes(op.A, 10, vectors=False)
    assert r1.numerically_zero.sum() == pk.dim and not r1.numerically_zero[pk.dim:].any()
    np.testing.assert_allclose(r1.eigenvalues[pk.dim:], ref[:10 - pk.dim], rtol=1e-10)


def test_modes_in_interval(packs):
    pk = packs["e3"]
    w, _, Ad = dense_spectrum(pk)
    op = sps.operator_from_packing(pk, "M")
    b = midpoints(w, 8)[2]
    with pytest.warns(RuntimeWarning, match="a = 0"):
        lam, X = ss.modes_in_interval(op.A, 0.0, b)
    ref = w[w < b]                              # includes the d translations (~0)
    assert len(lam) == len(ref)
    np.testing.assert_allclose(lam[pk.dim:], ref[pk.dim:], rtol=1e-8)
    assert np.abs(lam[:pk.dim]).max() < 1e-10 * w.max()
    assert np.linalg.norm(Ad @ X.T - X.T * lam, axis=0).max() < 1e-9 * w.max()


def test_tiled_packing_static_and_spectrum_contains_original(packs):
    pk = packs["e2"]
    t = tile_packing(pk, (2, 2))
    assert t.N == 4 * pk.N and np.allclose(t.box, 2 * pk.box) and t.phi == pytest.approx(pk.phi)
    system = system_from_packing(t)
    f = system.forces().force
    assert np.abs(f).max() < 1e-12                        # residual at the round-off floor
    from ellipslepc.relax import measured_residual
    assert measured_residual(system)[1] < 1e-9
    pairs = system.contacts()[0]
    assert len(pairs) == 4 * len(system_from_packing(pk).contacts()[0])
    ea, te = pk.extra_attrs, t.extra_attrs
    assert te["n_contacts"] == 4 * ea["n_contacts"]
    # quartic count of the tiled packing: K (N_iso - N_c) + (K - 1)(d - 1)
    assert te["n_iso"] - te["n_contacts"] == 4 * (ea["n_iso"] - ea["n_contacts"]) + 3
    w, _, _ = dense_spectrum(pk)
    op = sps.operator_from_packing(t, "M")
    with pytest.warns(RuntimeWarning, match="below the target"):
        res = ss.lowest_modes(op.A, 80, deflation=op.deflation, vectors=False, verify=True)
    assert res.stats["verified"]                 # no missed copy of a degenerate eigenvalue
    wt, _, _ = dense_spectrum(t)
    # the tiled packing is static but need not be stable: here M has a negative eigenvalue
    # (a Bloch mode at q != 0 of the original cell); drop only the 2 translations
    trans = np.argsort(np.abs(wt))[:2]
    assert np.abs(wt[trans]).max() < 1e-10 * wt.max()
    wt = np.delete(wt, trans)
    assert res.stats["n_below_target"] == np.sum(wt < res.stats["target"])
    np.testing.assert_allclose(res.eigenvalues, wt[:80], rtol=1e-8)
    orig = w[2:][w[2:] <= res.eigenvalues[-1]]
    assert len(orig) > 0
    assert np.abs(orig[:, None] - res.eigenvalues[None, :]).min(axis=1).max() < 1e-9 * w.max()


@pytest.mark.mpi
@pytest.mark.skipif(MPIRUN is None, reason="mpirun not installed")
def test_two_ranks_equal_serial(packs, tmp_path):
    path = str(tmp_path / "packs.h5")
    write_packings(path, {"/" + k: packs[k] for k in ("e2", "e3")})
    ref = {}
    for name in ("e2", "e3"):
        pk = packs[name]
        op = sps.operator_from_packing(pk, "M")
        ref[name + "_lam"] = ss.lowest_modes(op.A, NEV, deflation=op.deflation,
                                             vectors=False).eigenvalues
        w, _, _ = dense_spectrum(pk)
        ref[name + "_t"] = midpoints(w, 12)
        ref[name + "_count"] = ss.inertia_counts(op.A, ref[name + "_t"])
    np.savez(str(tmp_path / "ref.npz"), **ref)
    p = subprocess.run([MPIRUN, "-n", "2", sys.executable, os.path.abspath(__file__), path,
                        str(tmp_path / "ref.npz")], env=mpi_env(), capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "MPI-SLEPC ranks=2 ok" in p.stdout, p.stdout + p.stderr


def _mpi_main(path, refpath):
    """Under mpirun: lowest modes, inertia counts and vectors on all ranks equal serial."""
    comm = PETSc.COMM_WORLD
    rank = comm.getRank()
    ref = np.load(refpath)
    packs = {k.strip("/"): v for k, v in read_packings(path).items()}
    worst, ok = 0.0, True
    for name, pk in packs.items():
        op = sps.operator_from_packing(pk, "M", comm=comm)
        lo, hi = op.A.getOwnershipRange()
        assert hi - lo < op.n or comm.getSize() == 1
        res = ss.lowest_modes(op.A, NEV, deflation=op.deflation)
        # eigenvalues carry an absolute round-off error ~ eps ||A|| (both runs): compare
        # relative to the largest eigenvalue compared
        scale = ref[name + "_lam"].max()
        worst = max(worst, float(np.max(np.abs(res.eigenvalues - ref[name + "_lam"])) / scale))
        counts = ss.inertia_counts(op.A, ref[name + "_t"])
        ok &= bool(np.array_equal(counts, ref[name + "_count"]))
        if rank == 0:
            X = res.vectors
            ok &= X.shape == (NEV, op.n)
        lam, _ = ss.modes_in_interval(op.A, -1e-6, ref[name + "_lam"][9] * (1 + 1e-6),
                                      vectors=False)
        ok &= len(lam) == 10 + pk.dim
        worst = max(worst, float(np.max(np.abs(lam[pk.dim:] - ref[name + "_lam"][:10])) / scale))
    ok &= worst < 1e-10
    if rank == 0:
        print(f"MPI-SLEPC ranks={comm.getSize()} {'ok' if ok else 'FAILED'} "
              f"max relative eigenvalue difference {worst:.2e}", flush=True)
    return 0 if ok else 1


def test_out_of_core_factorisation_same_modes_and_its_own_check(packs, monkeypatch, tmp_path):
    """-st_mat_mumps_icntl_22 1: the same eigenvalues as in core; the memory check then uses the
    out-of-core estimate INFOG(27), and the in-core refusal points to it when it would fit."""
    from ellipslepc import memory
    op = sps.operator_from_packing(tile_packing(packs["e2"], (8, 8)), "M")
    a = ss.mumps_analysis(op.A, prefix="st_")
    inc = ss.lowest_modes(op.A, 30, deflation=op.deflation, vectors=False)
    monkeypatch.setenv("MUMPS_OOC_TMPDIR", str(tmp_path))
    opts = PETSc.Options()
    opts.setValue("st_mat_mumps_icntl_22", "1")
    try:
        assert ss.out_of_core_requested("st_") and not ss.out_of_core_requested()
        ooc = ss.lowest_modes(op.A, 30, deflation=op.deflation, vectors=False)
        monkeypatch.setenv(memory.ENV, "100G")
        assert ss.check_factor_memory(op.A, force=True, prefix="st_") == pytest.approx(
            1.1 * a["ooc_mb_total"] * 2**20)
    finally:
        opts.delValue("st_mat_mumps_icntl_22")
    assert not ss.out_of_core_requested("st_")
    # the factors really went to disk: MUMPS's memory in use (INFOG(22)) is smaller
    assert ooc.stats["infog22_mem_mb_total"] < inc.stats["infog22_mem_mb_total"]
    assert (np.abs(inc.eigenvalues) > 1e3 * inc.stats["zero_tol"]).sum() >= 10   # not zero modes
    np.testing.assert_allclose(ooc.eigenvalues, inc.eigenvalues, rtol=1e-9,
                               atol=1e-12 * inc.stats["norm_inf"])
    # a budget between the two estimates: in core refused, with the out-of-core hint
    monkeypatch.setenv(memory.ENV, str(int(1.2 * a["ooc_mb_total"] * 2**20)))
    with pytest.raises(MemoryError, match=r"out of core it needs .*-st_mat_mumps_icntl_22 1"):
        ss.check_factor_memory(op.A, force=True, prefix="st_")


def test_mumps_analysis_reads_the_solver_prefix(packs):
    """-st_mat_mumps_icntl_7 4 (PORD) reaches the analysis made with the EPS PC prefix only."""
    op = sps.operator_from_packing(tile_packing(packs["e2"], (4, 4)), "M")
    opts = PETSc.Options()
    opts.setValue("st_mat_mumps_icntl_7", "4")
    try:
        assert ss.mumps_analysis(op.A, prefix="st_")["ordering"] == 4
        assert ss.mumps_analysis(op.A)["ordering"] != 4          # auto: AMD here
    finally:
        opts.delValue("st_mat_mumps_icntl_7")


if __name__ == "__main__":
    sys.exit(_mpi_main(sys.argv[1], sys.argv[2]))
