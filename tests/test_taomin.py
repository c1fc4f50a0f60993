"""TAO energy minimisation (ellipslepc.taomin): first-order and Newton methods, 2D and 3D."""
import os
import shutil
import subprocess
import sys
import textwrap

import numba
import numpy as np
import pytest

from conftest import ROOT, mpi_env
from ellipslepc.core import geometry as geo
from ellipslepc.parallel import init
from ellipslepc.mechanics.potential import system_from_packing
from ellipslepc.core.packing import random_packing

PETSc = init([])
from ellipslepc.mechanics.assembly import assemble  # noqa: E402
from ellipslepc.relax.tao import _Problem, generalised_residual, tao_minimize  # noqa: E402

# (dim, N, alpha, phi): 2D bidisperse ellipses, 3D prolate spheroids, both above jamming
CASES = {2: (2, 30, 1.5, 0.9), 3: (3, 60, 1.3, 0.8)}
MPIRUN = shutil.which("mpirun")


@pytest.fixture(scope="module", autouse=True)
def one_numba_thread():
    # tiny systems: the numba thread pool costs more than it saves (50x on a busy 2-core box)
    n = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(n)


def packing(dim):
    d, N, alpha, phi = CASES[dim]
    return random_packing(N, d, alpha, phi, seed=1)


def copy_system(pk, system):
    s = system_from_packing(pk)
    s.set_configuration(system.position, system.orientation)
    return s


def balance(system):
    """max |F_i|, max |T_i| / B_i and |sum F| from forces() directly."""
    f = system.forces().force
    d = system.dim
    F = np.linalg.norm(f[:, :d], axis=1).max()
    T = (np.linalg.norm(f[:, d:], axis=1) / system.semi_axes[:, 1]).max()
    return F, T, np.abs(f[:, :d].sum(axis=0)).max()


def displacement(a, b):
    """Configuration difference modulo a uniform translation (a zero mode)."""
    dx = a.position - b.position
    dx -= a.box * np.rint(dx / a.box)
    dx -= dx.mean(axis=0)
    return np.abs(dx).max(), np.abs(a.orientation - b.orientation).max()


@pytest.fixture(scope="module")
def bncg_state():
    """Per dimension: packing, the system after bncg, the result, the initial energy."""
    out = {}
    for dim in (2, 3):
        pk = packing(dim)
        system = system_from_packing(pk)
        e0 = system.energy()
        r = tao_minimize(system, method="bncg", ftol=1e-9, comm=PETSc.COMM_SELF)
        out[dim] = (pk, system, r, e0)
    return out


@pytest.mark.parametrize("dim", [2, 3])
def test_bncg_lowers_energy_to_small_residual(bncg_state, dim):
    pk, system, r, e0 = bncg_state[dim]
    print(f"\n[taomin] {dim}D N={pk.N} bncg: {r.iterations} its, {r.wall_time:.2f} s, "
          f"V {e0:.4g} -> {r.energy:.6g}, residual {r.residual:.2e}, {r.reason}")
    assert r.converged and r.reason == "CONVERGED_USER", r
    assert r.residual < 1e-9
    assert r.energy < 0.1 * e0 and r.energy > 0          # jammed: finite energy left
    assert abs(system.energy() - r.energy) <= 1e-14 * r.energy   # system left at the result
    assert generalised_residual(system) == pytest.approx(r.residual, rel=1e-6)
    assert len(system.contacts()[0]) > pk.N


@pytest.mark.parametrize("dim", [2, 3])
def test_bnls_from_bncg_reaches_round_off(bncg_state, dim):
    pk, s0, r0, _ = bncg_state[dim]
    system = copy_system(pk, s0)
    r = tao_minimize(system, method="bnls", ftol=1e-12, comm=PETSc.COMM_SELF)
    F, T, Fsum = balance(system)
    print(f"\n[taomin] {dim}D bnls from bncg: {r.iterations} its, {r.hessians} Hessians, "
          f"{r.wall_time:.3f} s, residual {r.residual:.2e} (max|F| {F:.1e}, max|T|/B {T:.1e})")
    assert r.converged and r.reason == "CONVERGED_USER", r
    assert r.iterations <= 4                            # quadratic convergence from 1e-9
    assert r.energy <= r0.energy * (1 + 1e-12)
    # force AND torque balance, checked on forces() itself
    assert F < 1e-12 and T < 1e-12 and Fsum < 1e-13
    # the round-off floor: asking for 0 stops on "no progress", a few 1e-15 above zero
    fl = tao_minimize(copy_system(pk, system), method="bnls", ftol=0.0, comm=PETSc.COMM_SELF)
    print(f"[taomin] {dim}D round-off floor: residual {fl.residual:.2e} ({fl.reason}: "
          f"{fl.message}, {fl.iterations} its)")
    assert not fl.converged and fl.reason == "DIVERGED_USER"
    assert fl.residual < 1e-13 and fl.iterations <= 25


@pytest.mark.parametrize("dim", [2, 3])
def test_methods_agree_on_the_minimum(bncg_state, dim):
    pk, s0, r0, _ = bncg_state[dim]
    res = {}
    for method in ("bnls", "ntr", "nls", "bntr"):
        system = copy_system(pk, s0)
        r = tao_minimize(system, method=method, ftol=1e-13, comm=PETSc.COMM_SELF)
        assert r.converged, (method, r)
        res[method] = (system, r)
    ref, rref = res["bnls"]
    scale = float(pk.semi_axes[:, 1].min())
    for method, (system, r) in res.items():
        dx, dmu = displacement(system, ref)
        assert dx < 1e-9 * scale and dmu < 1e-9, (method, dx, dmu)
        assert r.energy == pytest.approx(rref.energy, rel=1e-12, abs=0)
    # bncg stopped at residual 1e-9: within about residual / (lowest stiffness) of the minimum
    dx, dmu = displacement(s0, ref)
    assert dx < 1e-6 * scale and dmu < 1e-6, (dx, dmu)
    assert r0.energy == pytest.approx(rref.energy, rel=1e-10)


def test_newton_from_random_start_uses_first_order_stage():
    pk = packing(2)
    system = system_from_packing(pk)
    e0 = system.energy()
    r = tao_minimize(system, method="bnls", ftol=1e-12, comm=PETSc.COMM_SELF)
    stages = [h[0] for h in r.history]
    print(f"\n[taomin] 2D bnls from random: {r.iterations} its ({stages.count('bncg')} bncg "
          f"rounds), {r.hessians} Hessians, {r.wall_time:.2f} s, residual {r.residual:.2e}")
    assert r.converged and r.energy < e0
    assert stages[0] == "bncg" and stages[-1] == "bnls"
    assert max(balance(system)[:2]) < 1e-12


def test_chart_gradient_and_hessian_3d(bncg_state):
    """3D away from the anchor (w != 0): the gradient is exact; the Hessian T^T M T is exact at
    a force-balanced point."""
    pk, s0, _, _ = bncg_state[3]
    system = copy_system(pk, s0)
    tao_minimize(system, method="bnls", ftol=1e-13, comm=PETSc.COMM_SELF)
    N, df = system.N, system.d_f
    mu_min, pos_min = system.orientation.copy(), system.position.copy()
    prob = _Problem(system, PETSc.COMM_SELF)
    rng = np.random.default_rng(3)
    # gradient at a random displacement with rotations of ~0.3 rad: central differences of V
    v = np.zeros((N, df))
    v[:, :3] = rng.normal(scale=0.01, size=(N, 3))
    v[:, 3:] = rng.normal(scale=0.3, size=(N, 2)) * prob.scale.reshape(N, df)[:, 3:]
    v = v.reshape(-1)
    _, g = prob.evaluate(v)
    g = g.copy()
    h = 1e-6
    idx = rng.choice(N * df, 40, replace=False)
    idx = np.union1d(idx, np.arange(3, N * df, df)[:10])      # make sure rotations are in
    for k in idx:
        e = np.zeros_like(v)
        e[k] = h
        fd = (prob.evaluate(v + e)[0] - prob.evaluate(v - e)[0]) / (2 * h)
        assert abs(fd - g[k]) < 1e-6 * np.abs(g).max(), (k, fd, g[k])
    # Hessian at the minimum reached from a rotated anchor (u_rot = w != 0 there)
    mu0 = geo.rotate_orientation(mu_min, rng.normal(scale=0.4, size=(N, 2)))
    axis = np.cross(mu0, mu_min)
    ang = np.arctan2(np.linalg.norm(axis, axis=1), np.sum(mu0 * mu_min, axis=1))
    w = axis / np.linalg.norm(axis, axis=1)[:, None] * ang[:, None]
    e1, e2 = geo.tangent_basis(mu0)
    system.set_configuration(pos_min, mu0)
    prob.reanchor()
    vmin = np.zeros((N, df))
    vmin[:, 3] = np.sum(w * e1, axis=1)
    vmin[:, 4] = np.sum(w * e2, axis=1)
    vmin = (vmin * prob.scale.reshape(N, df)).reshape(-1)
    _, g = prob.evaluate(vmin)
    assert np.abs(system.orientation - mu_min).max() < 1e-12
    assert generalised_residual(system) < 1e-13 and np.abs(g).max() < 1e-13
    Hv = prob.hessian_rows(vmin).toarray()
    Hfd = np.zeros_like(Hv)
    for k in range(N * df):
        e = np.zeros_like(vmin)
        e[k] = h
        Hfd[:, k] = (prob.evaluate(vmin + e)[1] - prob.evaluate(vmin - e)[1]) / (2 * h)
    assert np.abs(Hfd - Hv).max() < 1e-6 * np.abs(Hv).max()
    # while the untransformed M (in the kernel's chart) is not the chart Hessian here
    M = assemble(system, which=("M",))["M"].toarray() / np.outer(prob.scale, prob.scale)
    assert np.abs(M - Hv).max() > 1e-3 * np.abs(Hv).max()


def test_tao_options_are_honoured():
    pk = packing(2)
    opts = PETSc.Options()
    assert not opts.hasName("tao_max_it")
    opts.setValue("tao_max_it", 7)
    try:
        r = tao_minimize(system_from_packing(pk), method="bncg", comm=PETSc.COMM_SELF)
    finally:
        opts.delValue("tao_max_it")
    assert r.iterations == 7 and r.reason == "DIVERGED_MAXITS" and not r.converged
    # the options argument: set for the call, restored afterwards; -tao_type wins over method
    r = tao_minimize(system_from_packing(pk), method="bncg", comm=PETSc.COMM_SELF,
                     options={"tao_max_it": 5, "tao_type": "lmvm"})
    assert r.iterations == 5 and r.history[0][0] == "lmvm"
    assert not opts.hasName("tao_max_it") and not opts.hasName("tao_type")
    assert not opts.hasName("tao_bnk_ksp_rtol")      # Newton defaults are removed afterwards
    # the defaults give way to the user's value
    r = tao_minimize(copy_system(pk, system_from_packing(pk)), method="bnls", maxit=3,
                     comm=PETSc.COMM_SELF, options={"tao_bnk_pc_type": "none"})
    assert r.iterations == 3


def test_tao_max_it_on_the_command_line():
    """-tao_max_it passed through parallel.init(argv) limits the total over all rounds."""
    code = textwrap.dedent("""
        import sys
        from ellipslepc.parallel import init
        PETSc = init(sys.argv)
        from ellipslepc.core.packing import random_packing
        from ellipslepc.mechanics.potential import system_from_packing
        from ellipslepc.relax.tao import tao_minimize
        s = system_from_packing(random_packing(30, 2, 1.5, 0.9, seed=1))
        r = tao_minimize(s, method=sys.argv[1], maxit=10000)
        print("RESULT", r.iterations, r.reason)
    """)
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    for method, n in (("bncg", 11), ("bnls", 4)):
        p = subprocess.run([sys.executable, "-c", code, method, "-tao_max_it", str(n)], env=env,
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert p.returncode == 0, p.stdout + p.stderr
        assert f"RESULT {n} DIVERGED_MAXITS" in p.stdout, p.stdout + p.stderr


MPI_SCRIPT = """
import sys
import numpy as np
from ellipslepc.parallel import init
PETSc = init(sys.argv)
from ellipslepc.core.packing import random_packing
from ellipslepc.mechanics.potential import system_from_packing
from ellipslepc.relax.tao import tao_minimize, generalised_residual
comm = PETSc.COMM_WORLD
rank = comm.getRank()
for dim, N, alpha, phi in ((2, 30, 1.5, 0.9), (3, 60, 1.3, 0.8)):
    pk = random_packing(N, dim, alpha, phi, seed=1)
    # the pair kernel split over the ranks, summed with Allreduce, equals the serial forces
    from ellipslepc.mechanics.potential import split_forces
    s = system_from_packing(pk)
    fa, fb = s.forces(), split_forces(s, comm.tompi4py())
    assert abs(fa.energy - fb.energy) <= 1e-13 * fa.energy
    assert np.abs(fa.force - fb.force).max() <= 1e-13 * np.abs(fa.force).max()
    assert np.abs(fa.s - fb.s).max() <= 1e-14     # lambda warm starts differ: round-off
    assert abs(fa.pressure - fb.pressure) <= 1e-12 * abs(fa.pressure)
    # a distributed first-order run (its trajectory differs from the serial one by round-off)
    s = system_from_packing(pk)
    e0 = s.energy()
    r = tao_minimize(s, method="bncg", ftol=1e-9, comm=comm)
    assert r.converged and r.energy < e0, r
    # Newton from the same start on both ranks (the serial bncg result): MPI equals serial
    start = system_from_packing(pk)
    tao_minimize(start, method="bncg", ftol=1e-9, comm=PETSc.COMM_SELF)
    out = []
    for c in (comm, PETSc.COMM_SELF):
        s = system_from_packing(pk)
        s.set_configuration(start.position, start.orientation)
        r = tao_minimize(s, method="bnls", ftol=1e-12, comm=c)
        assert r.converged and r.iterations <= 4, r
        assert generalised_residual(s) < 1e-12
        out.append((s, r))
    (a, ra), (b, rb) = out
    dx = a.position - b.position
    dx -= pk.box * np.rint(dx / pk.box)
    err = max(np.abs(dx).max(), np.abs(a.orientation - b.orientation).max())
    assert err < 1e-10, err
    assert abs(ra.energy - rb.energy) < 1e-12 * rb.energy
    # every rank holds the same final configuration
    allpos = comm.tompi4py().allgather(a.position)
    assert all(np.array_equal(allpos[0], p) for p in allpos)
    if rank == 0:
        print(f"MPI-TAOMIN dim={dim} ranks={comm.getSize()} bnls its={ra.iterations} "
              f"residual={ra.residual:.2e} |mpi-serial|={err:.1e}", flush=True)
"""


@pytest.mark.mpi
@pytest.mark.skipif(MPIRUN is None, reason="mpirun not installed")
def test_tao_minimize_on_two_ranks(tmp_path):
    script = tmp_path / "mpi_taomin.py"
    script.write_text(MPI_SCRIPT)
    p = subprocess.run([MPIRUN, "-n", "2", sys.executable, str(script)], env=mpi_env(),
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "MPI-TAOMIN dim=2 ranks=2" in p.stdout and "MPI-TAOMIN dim=3 ranks=2" in p.stdout, \
        p.stdout + p.stderr
