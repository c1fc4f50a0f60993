"""Spectra (issue 4, dense path): M = H - S, H and S, the zero modes of H, D(omega), the CLI."""
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import ROOT, mpi_env
from ellipslepc import spectra
from ellipslepc.mechanics.assembly import assemble_packing, mass_metric
from ellipslepc.io import write_packings
from ellipslepc.relax import jam
from ellipslepc.mechanics.potential import system_from_packing


@pytest.fixture(scope="module")
def jammed():
    """2D alpha = 1.1 at dphi 1e-7 and 1e-4, 3D alpha = 1.2, 2D disks (alpha = 1)."""
    r2 = jam(32, 2, 1.1, dphis=(1e-7, 1e-4), seed=3)
    r3 = jam(20, 3, 1.2, dphis=(1e-5,), seed=2)
    rd = jam(32, 2, 1.0, dphis=(1e-5,), seed=4)
    return {"2d_1e-7": r2.packings[1e-7], "2d_1e-4": r2.packings[1e-4],
            "3d": r3.packings[1e-5], "disk": rd.packings[1e-5]}


@pytest.fixture(scope="module")
def packfile(jammed, tmp_path_factory):
    path = tmp_path_factory.mktemp("modes") / "p.h5"
    write_packings(str(path), {f"/{k}": v for k, v in jammed.items()})
    return path


def _fd_dynamical(pk, h=1e-7):
    """Mass-weighted finite-difference Hessian (central differences of the generalised forces)."""
    from ellipslepc.relax import apply_displacement
    system = system_from_packing(pk)
    n = pk.N * pk.d_f
    J = np.empty((n, n))
    for k in range(n):
        cols = []
        for sgn in (1.0, -1.0):
            u = np.zeros(n)
            u[k] = sgn * h
            system.set_configuration(pk.position, pk.orientation)
            apply_displacement(system, u.reshape(pk.N, pk.d_f))
            cols.append(system.forces().force.reshape(-1))
        J[:, k] = -(cols[0] - cols[1]) / (2 * h)
    g = 1.0 / np.sqrt(mass_metric(pk.mass, pk.inertia, pk.dim))
    return 0.5 * (J + J.T) * g[:, None] * g[None, :]


@pytest.mark.parametrize("key", ["2d_1e-4", "3d"])
def test_spectrum_equals_finite_difference_hessian(jammed, key):
    pk = jammed[key]
    r = spectra.analyse(pk, solver="dense")
    w_fd = np.linalg.eigvalsh(_fd_dynamical(pk))
    scale = np.abs(w_fd).max()
    # all n eigenvalues (trivial zeros included) agree to the FD error
    assert np.abs(np.sort(r["eigenvalues"]) - w_fd).max() < 1e-6 * scale


@pytest.mark.parametrize("key", ["2d_1e-7", "2d_1e-4", "3d"])
def test_projections_content_and_residuals(jammed, key):
    pk = jammed[key]
    r = spectra.analyse(pk, solver="dense", vectors=True)
    nt = ~r["trivial"]
    w = r["eigenvalues"][nt]
    # omega_i^2 = H_i - S_i (Sec. III B)
    assert np.allclose(r["h_projection"][nt] - r["s_projection"][nt], w,
                       rtol=1e-9, atol=1e-13 * w.max())
    assert np.allclose(r["translational"][nt] + r["rotational"][nt], 1.0)
    assert np.all((r["translational"][nt] >= -1e-15) & (r["translational"][nt] <= 1 + 1e-15))
    assert r.attrs["max_residual"] < 1e-12
    assert r.attrs["translation_residual"] < 1e-12
    # stored vectors are orthonormal eigenvectors of the mass-weighted M
    M = assemble_packing(pk, ("M",), mass_weighted=True)["M"]
    V = r["eigenvectors"]
    lam = r["eigenvalues"][r["vector_index"]]
    assert np.abs(V.T @ V - np.eye(V.shape[1])).max() < 1e-10
    assert np.abs(M @ V - V * lam).max() < 1e-10 * w.max()
    # a stable packing: non-trivial eigenvalues are positive
    assert w.min() > 0


@pytest.mark.parametrize("key", ["2d_1e-7", "2d_1e-4", "3d"])
def test_h_zero_modes_equal_n_minus_rank(jammed, key):
    """n_quartic from the spectral gap equals n' - rank(H') from a dense SVD (numpy's default
    rank tolerance), minus the d translations; and the paper's N_z = N_iso - N_c holds."""
    pk = jammed[key]
    r = spectra.analyse(pk, solver="dense")
    cnt = spectra.counting(pk)
    system = system_from_packing(pk)
    from ellipslepc.mechanics.assembly import assemble
    H = assemble(system, which=("H",), mass=pk.mass, inertia=pk.inertia, mass_weighted=True,
                 contacts=(cnt["pairs"][cnt["alive"]], cnt["lam"][cnt["alive"]]))["H"]
    keep = np.repeat(~cnt["rattler"], pk.d_f)
    Hd = H[keep][:, keep].toarray()
    rank = np.linalg.matrix_rank(Hd)
    assert r.attrs["n_quartic"] == Hd.shape[0] - rank - pk.dim
    assert r.attrs["h_gap"] > 1e6
    assert r.attrs["nz_rule"]
    assert r.attrs["n_quartic"] == r.attrs["n_iso"] - r.attrs["n_contacts"]
    # all zero modes of the full H (rattlers included) from its own SVD
    Hf = assemble_packing(pk, ("H",), mass_weighted=True)["H"].toarray()
    assert r.attrs["n_zero_h"] == Hf.shape[0] - np.linalg.matrix_rank(Hf)
    # the Gram count (docs/modes.md) keeps the former dense rule's numbers
    assert (r.attrs["n_zero_h"], r.attrs["n_quartic"]) == spectra.h_zero_modes_eigvalsh(pk)[:2]


def test_disks_drop_rotations_and_have_no_quartic_modes(jammed):
    pk = jammed["disk"]
    r = spectra.analyse(pk, solver="dense", vectors=True)
    # disk rotations feel no contact: exact zero rows, dropped, trivial
    assert r.attrs["n_dropped"] >= pk.N - r.attrs["n_rattlers"]
    assert r.attrs["n_trivial"] == r.attrs["n_dropped"] + pk.dim
    assert r.attrs["n_quartic"] == 0
    nt = ~r["trivial"]
    assert np.all(r["translational"][nt] > 1 - 1e-12)
    # the stress matrix destabilises disk packings (paper Fig. 13): -S_i < 0 in the low modes
    low = np.nonzero(nt)[0][:10]
    assert np.all(r["s_projection"][low] > 0)


def test_quartic_band_is_stabilised_by_stress(jammed):
    """Low band: -S_i ~ omega_i^2 and H_i << omega_i^2 (paper Fig. 12)."""
    pk = jammed["2d_1e-7"]
    r = spectra.analyse(pk, solver="dense")
    nt = np.nonzero(~r["trivial"])[0]
    low = nt[: r.attrs["n_quartic"]]
    w = r["eigenvalues"][low]
    assert np.all(np.abs(-r["s_projection"][low] - w) < 1e-3 * w)
    assert np.all(r["h_projection"][low] < 1e-3 * w)
    # the band is separated from the rest
    assert r["eigenvalues"][nt[len(low)]] > 10 * w.max()


def test_dos_normalised_and_characteristic_frequencies(jammed):
    pk = jammed["2d_1e-4"]
    r = spectra.analyse(pk, solver="dense", dos=True, bins=40)
    e, D = r["dos_edges"], r["dos"]
    assert len(D) == 40 and np.all(D >= 0)
    assert abs(np.sum(D * np.diff(e)) - 1.0) < 1e-12
    unit = r.attrs["omega_unit"]
    om = np.sqrt(r.nontrivial()) * unit
    assert e[0] < om.min() and e[-1] > om.max()
    w1, w3 = r.attrs["omega_1"], r.attrs["omega_3"]
    top = np.sort(om)[r.attrs["n_quartic"] - 1]
    assert om.min() / 1.5 <= w1 <= top * 1.5
    assert w3 < 1.0 and w3 > w1


def test_zero_count_gap():
    w = np.concatenate([np.full(5, 1e-17), np.logspace(-3, 0, 20)])
    n, gap, thr = spectra.zero_count(np.random.default_rng(1).permutation(w))
    assert n == 5 and gap > 1e13 and 1e-17 < thr < 1e-3
    assert spectra.zero_count(np.logspace(-3, 0, 20))[0] == 0


def test_modes_file_roundtrip_and_digest(jammed, tmp_path):
    pk = jammed["2d_1e-4"]
    r = spectra.analyse(pk, solver="dense", vectors=True, nev=5, dos=True)
    path = tmp_path / "m.h5"
    spectra.write_modes(str(path), {"/a": r})
    back = spectra.read_modes(str(path), packing=pk)["/a"]
    for k, v in r.datasets.items():
        assert np.array_equal(back[k], v, equal_nan=v.dtype.kind == "f"), k
    assert back.attrs["n_quartic"] == r.attrs["n_quartic"]
    assert back["eigenvectors"].shape == (pk.N * pk.d_f, 5)
    from ellipslepc.io.results import ResultsFormatError
    with pytest.raises(ResultsFormatError, match="another packing"):
        spectra.read_modes(str(path), packing=jammed["2d_1e-7"])


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "ellipslepc", *args], capture_output=True,
                          text=True, env=mpi_env(), **kw)


def test_modes_cli(packfile, tmp_path):
    out = tmp_path / "m.h5"
    p = _cli("modes", str(packfile), "--dos", "--vectors", "--nev", "8", "--out", str(out))
    assert p.returncode == 0, p.stderr
    with h5py.File(out) as f:
        assert f.attrs["format"] == "ellipslepc-modes"
        g = f["2d_1e-4"]
        assert g["eigenvectors"].shape[1] == 8
        for name in ("eigenvalues", "h_eigenvalues", "s_eigenvalues", "dos", "dos_edges",
                     "h_projection", "s_projection", "translational", "rotational"):
            assert name in g, name
        for name in ("n_contacts", "n_rattlers", "n_zero_h", "n_iso", "n_quartic", "z",
                     "omega_1", "omega_2", "omega_3", "nz_rule", "h_gap"):
            assert name in g.attrs, name
    # --quantities m: only M's eigenpairs
    out2 = tmp_path / "m2.h5"
    p = _cli("modes", str(packfile), "--quantities", "m", "--group", "/3d", "--out", str(out2))
    assert p.returncode == 0, p.stderr
    with h5py.File(out2) as f:
        assert list(f) == ["3d"] and "h_eigenvalues" not in f["3d"]


@pytest.mark.parametrize("case", ["missing", "corrupt", "notpacking", "nev", "suffix"])
def test_modes_cli_bad_input(packfile, tmp_path, case):
    out = tmp_path / "m.h5"
    args = ["modes", str(packfile), "--out", str(out)]
    if case == "missing":
        args[1] = str(tmp_path / "nope.h5")
    elif case == "corrupt":
        bad = tmp_path / "bad.h5"
        bad.write_bytes(open(packfile, "rb").read()[:700])
        args[1] = str(bad)
    elif case == "notpacking":
        args += ["--group", "/nothing"]
    elif case == "nev":
        args += ["--nev", "100000"]
    elif case == "suffix":
        out = tmp_path / "m.txt"
        args[3] = str(out)
    p = _cli(*args)
    assert p.returncode == 2, p.stdout + p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    assert not out.exists()
    assert not [f for f in os.listdir(tmp_path) if ".tmp-" in f]


@pytest.mark.mpi
def test_modes_cli_two_ranks_equal_serial(packfile, tmp_path):
    import shutil
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not installed")
    o1, o2 = tmp_path / "s.h5", tmp_path / "p.h5"
    assert _cli("modes", str(packfile), "--dos", "--out", str(o1)).returncode == 0
    p = subprocess.run([mpirun, "-n", "2", sys.executable, "-m", "ellipslepc", "modes",
                        str(packfile), "--dos", "--out", str(o2)], env=mpi_env(),
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    a, b = spectra.read_modes(str(o1)), spectra.read_modes(str(o2))
    assert list(a) == list(b)
    for g in a:
        w1, w2 = a[g]["eigenvalues"], b[g]["eigenvalues"]
        assert np.allclose(w1, w2, rtol=1e-10, atol=1e-14 * np.abs(w1).max())
        assert a[g].attrs["n_quartic"] == b[g].attrs["n_quartic"]


@pytest.mark.parametrize("key", ["2d_1e-4", "3d", "disk"])
def test_slepc_path_equals_dense(jammed, key):
    """Both paths solve the same matrix: lowest 40 non-trivial modes to 1e-8 relative, the same
    trivial modes, zero-mode counts of H, projections, and D(omega) within a bin."""
    pk = jammed[key]
    d = spectra.analyse(pk, solver="dense", dos=True, vectors=True)
    s = spectra.analyse(pk, solver="slepc", nev=40, dos=True, vectors=True)
    wd, ws = d.nontrivial()[:40], s.nontrivial()
    assert len(ws) == 40
    assert np.abs((ws - wd) / wd).max() < 1e-8
    for k in ("n_trivial", "n_dropped", "n_zero_h", "n_quartic", "nz_rule", "n_contacts",
              "n_rattlers"):
        assert d.attrs[k] == s.attrs[k], k
    assert min(d.attrs["h_gap"], s.attrs["h_gap"]) >= spectra.nullspace.GAP_MIN
    i, j = s["vector_index"], d["vector_index"][:40]
    for k in ("h_projection", "s_projection"):
        assert np.abs(s[k][i] - d[k][j]).max() < 1e-8 * wd.max(), k
    # D(omega) from inertia counts vs from the dense eigenvalues: the same modes per bin
    e = s["dos_edges"]
    om = np.sqrt(d.nontrivial()) * d.attrs["omega_unit"]
    counts = np.histogram(om, bins=e)[0]
    assert np.array_equal(np.rint(s["dos"] * np.diff(e) * len(om)).astype(int), counts)
    for k in ("omega_1", "omega_3"):
        a, b = d.attrs[k], s.attrs[k]
        assert (np.isnan(a) and np.isnan(b)) or abs(np.log(a / b)) < 2 * np.log(e[1] / e[0]), k


@pytest.mark.mpi
def test_slepc_modes_cli_two_ranks_equal_serial(packfile, tmp_path):
    import shutil
    mpirun = shutil.which("mpirun")
    if mpirun is None:
        pytest.skip("mpirun not installed")
    o1, o2 = tmp_path / "s.h5", tmp_path / "p.h5"
    args = ["modes", str(packfile), "--solver", "slepc", "--nev", "30", "--dos", "--vectors",
            "--group", "/2d_1e-4"]
    p = _cli(*args, "--out", str(o1))
    assert p.returncode == 0, p.stderr
    p = subprocess.run([mpirun, "-n", "2", sys.executable, "-m", "ellipslepc", *args, "--out",
                        str(o2), "-st_mat_mumps_icntl_13", "1"], env=mpi_env(),
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    a = spectra.read_modes(str(o1))["/2d_1e-4"]
    b = spectra.read_modes(str(o2))["/2d_1e-4"]
    assert b.attrs["n_ranks"] == 2
    assert np.allclose(a["eigenvalues"], b["eigenvalues"], rtol=1e-10, atol=0)
    n_modes = a.attrs["n_dof"] - a.attrs["n_trivial"]
    ca = np.rint(a["dos"] * np.diff(a["dos_edges"]) * n_modes)
    cb = np.rint(b["dos"] * np.diff(b["dos_edges"]) * n_modes)
    assert np.array_equal(ca, cb)      # the same inertia counts per bin
    assert a.attrs["n_quartic"] == b.attrs["n_quartic"]
    ov = np.abs(np.sum(a["eigenvectors"] * b["eigenvectors"], axis=0))
    assert ov[:5].min() > 1 - 1e-8   # the lowest, non-degenerate modes: the same vectors


def test_unstable_tiled_packing_negative_modes_counted(jammed):
    """Periodic copies of a static packing are static but need not be stable: Bloch modes the
    small box could not hold may be negative.  Both paths count them and D(omega) survives."""
    from ellipslepc.core.packing import tile_packing
    pk = tile_packing(jammed["2d_1e-4"], (2, 2))
    d = spectra.analyse(pk, solver="dense", dos=True)
    s = spectra.analyse(pk, solver="slepc", nev=20, dos=True)
    w = d.nontrivial()
    assert np.allclose(s.nontrivial(), w[:20], rtol=1e-8, atol=1e-12 * np.abs(w).max())
    neg = int(np.sum(w < -1e-12 * np.abs(w).max()))
    assert d.attrs["n_negative"] == neg and s.attrs["n_negative"] == min(neg, 20)
    for r in (d, s):
        assert np.all(np.isfinite(r["dos"])) and r["dos_edges"][0] > 0
    # the original spectrum is contained in the tiled one (the k = 0 Bloch copy)
    w0 = spectra.analyse(jammed["2d_1e-4"], solver="dense").nontrivial()
    gap = np.abs(w[None, :] - w0[:, None]).min(axis=1)
    assert gap.max() < 1e-9 * w.max()


def test_band_by_spectrum_slicing_equals_dense(jammed):
    """--band: every mode with omega in [lo, hi] (paper units), e.g. the whole quartic band."""
    pk = jammed["2d_1e-7"]
    d = spectra.analyse(pk, solver="dense")
    om = np.sqrt(d.nontrivial()) * d.attrs["omega_unit"]
    nq = d.attrs["n_quartic"]
    hi = np.sqrt(om[nq - 1] * om[nq])          # inside the gap above the quartic band
    s = spectra.analyse(pk, band=(0.0, hi))
    assert s.attrs["solver"] == "slepc"
    ws = s.nontrivial()
    assert len(ws) == nq
    assert np.abs((ws - d.nontrivial()[:nq]) / ws).max() < 1e-7


def test_dense_path_refuses_what_does_not_fit(jammed, monkeypatch):
    """A clear memory error before LAPACK starts, not an OOM kill (issue 7, load)."""
    monkeypatch.setattr(spectra.common, "available_memory", lambda: 100 * 2**10)   # 100 KiB
    with pytest.raises(MemoryError, match="--solver slepc"):
        spectra.analyse(jammed["2d_1e-4"], solver="dense")
    assert spectra.dense_memory(3000) < 0.5 * 2**30
