"""Jammed packings from the protocol of Sec. II B, through the CLI and the API."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import kill_session, mpi_env
from ellipslepc.cli import main
from ellipslepc.core.contacts import contact_stats
from ellipslepc.io import read_packings
from ellipslepc.core.packing import packing_fraction
from ellipslepc.mechanics.potential import system_from_packing

DPHI = (1e-6, 1e-3)


def pack_cli(tmp_path, name, *extra, dim=2, n=16, alpha=1.3, seed="1"):
    out = tmp_path / name
    args = ["pack", "--dim", str(dim), "--n", str(n), "--alpha", str(alpha),
            "--dphi", *[str(d) for d in DPHI], "--out", str(out), "--quiet", *extra]
    args += ["--seeds", seed] if "-" in seed or "," in seed else ["--seed", seed]
    assert main(args) == 0
    return out


def recursive_rattlers(pairs, N, dim):
    """Independent oracle of the paper's rule: drop particles with < d+1 contacts, repeat."""
    alive = set(range(N))
    cs = [tuple(p) for p in pairs]
    while True:
        deg = {i: 0 for i in alive}
        for i, j in cs:
            deg[i] += 1
            deg[j] += 1
        drop = {i for i, k in deg.items() if k < dim + 1}
        if not drop:
            return N - len(alive), len(cs)
        alive -= drop
        cs = [(i, j) for i, j in cs if i in alive and j in alive]


@pytest.fixture(scope="module")
def packs2d(tmp_path_factory):
    out = pack_cli(tmp_path_factory.mktemp("p2"), "p.h5")
    return out, read_packings(str(out))


@pytest.fixture(scope="module")
def packs3d(tmp_path_factory):
    out = pack_cli(tmp_path_factory.mktemp("p3"), "p.h5", dim=3, n=24, alpha=1.2)
    return out, read_packings(str(out))


@pytest.mark.parametrize("which", ["packs2d", "packs3d"])
def test_packings_are_balanced_at_onset_and_compressed(request, which):
    _, packs = request.getfixturevalue(which)
    assert len(packs) == 1 + len(DPHI)
    onset = [pk for pk in packs.values() if pk.dphi == 0]
    assert len(onset) == 1
    onset = onset[0]
    # the protocol's window at onset: V_tol < V/N < 2 V_tol
    assert 1e-16 < onset.energy / onset.N < 2e-16
    for g, pk in packs.items():
        # phi recomputed from the semi-axes and box equals the stored phi; dphi = phi - phi_J
        assert pk.phi == pytest.approx(packing_fraction(pk.semi_axes, pk.box, pk.dim), abs=1e-15)
        assert pk.phi - pk.phi_J == pytest.approx(pk.dphi, abs=1e-13)
        assert pk.phi_J == onset.phi_J
        # force and torque balance, recomputed from the stored configuration
        system = system_from_packing(pk)
        fr = system.forces()
        assert fr.energy == pytest.approx(pk.energy, rel=1e-6)
        f = fr.force
        d = pk.dim
        res = np.maximum(np.linalg.norm(f[:, :d], axis=1),
                         np.linalg.norm(f[:, d:], axis=1) / pk.semi_axes[:, 1]).max()
        s = fr.s[fr.s < 1]
        fmean = np.mean((1 - s) / (2 * pk.semi_axes[:, 1].mean()))
        if pk.dphi >= 1e-6:
            assert pk.extra_attrs["residual"] <= 1e-8, (g, pk.extra_attrs["residual"])
        assert res < 1e-12, (g, res)
        assert res / fmean < 1e-5
        # contacts and rattlers follow the recursive rule of Sec. II E
        nr, nc = recursive_rattlers(fr.contacts, pk.N, d)
        assert pk.extra_attrs["n_rattlers"] == nr
        assert pk.extra_attrs["n_contacts"] == nc
        st = contact_stats(fr.contacts, pk.N, d)
        assert pk.extra_attrs["z"] == pytest.approx(st.z)
        # the paper's count (Sec. III B): H has N_iso - N_c non-trivial zero modes,
        # separated from the rest of its spectrum by a wide gap
        from ellipslepc.spectra import quartic_count
        nz, gap, _ = quartic_count(pk)
        assert nz == st.n_iso - st.n_contacts, (g, nz, st.n_iso, st.n_contacts)
        assert gap > 1e6
        # stable: no non-trivial negative curvature beyond round-off
        from ellipslepc.mechanics.assembly import assemble
        M = assemble(system, which=("M",), mass=pk.mass, inertia=pk.inertia,
                     mass_weighted=True)["M"].toarray()
        w = np.linalg.eigvalsh(M)
        assert w.min() > -1e-9 * w.max()


def test_same_seed_same_packing(tmp_path, packs2d):
    out2 = pack_cli(tmp_path, "again.h5")
    a = packs2d[1]
    b = read_packings(str(out2))
    assert list(a) == list(b)
    for g in a:
        assert np.array_equal(a[g].position, b[g].position)
        assert np.array_equal(a[g].orientation, b[g].orientation)
        assert a[g].phi_J == b[g].phi_J


def test_contact_stats_rattler_chain():
    # a particle with 2 contacts in 2D is a rattler; removing it leaves its partner with 2
    pairs = np.array([[0, 1], [1, 2], [1, 3], [2, 3], [0, 4], [4, 5], [5, 6], [4, 6], [5, 7]])
    st = contact_stats(pairs, 8, 2)
    nr, nc = recursive_rattlers(pairs, 8, 2)
    assert (st.n_rattlers, st.n_contacts) == (nr, nc) == (8, 0)
    assert np.isnan(st.z)


@pytest.mark.parametrize("args,needle", [
    (["--n", "1"], "--n"),
    (["--alpha", "0.9"], "--alpha"),
    (["--alpha", "inf"], "--alpha"),
    (["--dphi", "0"], "--dphi"),
    (["--dphi", "0.5"], "--dphi"),
    (["--dphi", "-1e-3"], "--dphi"),
    (["--n", "3"], "box"),
])
def test_pack_bad_input(tmp_path, args, needle):
    out = tmp_path / "x.h5"
    p = subprocess.run([sys.executable, "-m", "ellipslepc", "pack", "--dim", "2", "--n", "16",
                        *args, "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and needle in p.stderr, p.stderr
    assert list(tmp_path.iterdir()) == []


def test_pack_refuses_existing_and_unwritable(tmp_path, packs2d):
    out, _ = packs2d
    p = subprocess.run([sys.executable, "-m", "ellipslepc", "pack", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "exists" in p.stderr
    # a parent that is not a directory cannot be written, whoever we are
    blocker = tmp_path / "plainfile"
    blocker.write_text("x")
    p = subprocess.run([sys.executable, "-m", "ellipslepc", "pack", "--out",
                        str(blocker / "x.h5")], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "does not exist" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_relax_cli(tmp_path):
    raw = tmp_path / "raw.h5"
    assert main(["random", "--n", "40", "--alpha", "1.5", "--phi", "0.95", "--out", str(raw)]) == 0
    out = tmp_path / "relaxed.h5"
    assert main(["relax", str(raw), "--out", str(out), "--ftol", "1e-12"]) == 0
    pk = list(read_packings(str(out)).values())[0]
    f = system_from_packing(pk).forces().force
    assert np.abs(f).max() < 1e-12
    assert pk.energy > 0


@pytest.mark.mpi
def test_sweep_on_two_ranks_equals_serial_and_resumes_after_kill(tmp_path):
    """Seeds spread over 2 ranks give the serial packings bit for bit; kill -9 loses nothing."""
    serial = pack_cli(tmp_path, "serial.h5", seed="1-3")
    out = tmp_path / "mpi.h5"
    cmd = ["mpirun", "-n", "2", sys.executable, "-m", "ellipslepc", "pack", "--dim", "2",
           "--n", "16", "--alpha", "1.3", "--dphi", *[str(d) for d in DPHI], "--seeds", "1-3",
           "--out", str(out), "--quiet"]
    p = subprocess.Popen(cmd, env=mpi_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         start_new_session=True)
    parts = str(out) + ".parts"
    t0 = time.time()
    while time.time() - t0 < 300:
        if os.path.isdir(parts) and any(f.endswith(".h5") for f in os.listdir(parts)):
            break
        if p.poll() is not None:
            break
        time.sleep(0.05)
    killed = p.poll() is None
    assert killed, "the sweep finished before a shard was seen: nothing was killed"
    if killed:
        kill_session(p)       # mpirun and its ranks (each in a process group of its own)
        done_before = sorted(f for f in os.listdir(parts) if f.endswith(".h5"))
        assert done_before and not out.exists()
    # the rerun (with progress shown) must skip every seed finished before the kill
    q = subprocess.run([c for c in cmd if c != "--quiet"], env=mpi_env(), capture_output=True,
                       text=True, timeout=600)
    assert q.returncode == 0, q.stderr
    if killed:
        for f in done_before:
            assert f"seed {f[4:-3]}: done already" in q.stderr, (f, q.stderr[-2000:])
    assert not os.path.exists(parts)
    a = read_packings(str(serial))
    b = read_packings(str(out))
    assert sorted(a) == sorted(b)
    for g in a:
        assert np.array_equal(a[g].position, b[g].position), g
        assert np.array_equal(a[g].semi_axes, b[g].semi_axes), g


def test_resume_with_other_parameters_is_refused(tmp_path):
    import json
    out = tmp_path / "s.h5"
    parts = tmp_path / "s.h5.parts"
    parts.mkdir()
    (parts / "params.json").write_text(json.dumps({"dim": 2, "n": 99}))
    p = subprocess.run([sys.executable, "-m", "ellipslepc", "pack", "--n", "16", "--alpha", "1.3",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "other parameters" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert sorted(os.listdir(parts)) == ["params.json"] and not out.exists()


def test_relax_that_cannot_converge_writes_nothing_and_exits_1(tmp_path):
    raw = tmp_path / "raw.h5"
    assert main(["random", "--n", "30", "--alpha", "1.5", "--phi", "0.95", "--out", str(raw)]) == 0
    out = tmp_path / "relaxed.h5"
    # 1e-30 is far below the double-precision floor (~1e-14): it cannot be met
    p = subprocess.run([sys.executable, "-m", "ellipslepc", "relax", str(raw), "--out", str(out),
                        "--ftol", "1e-30"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 1, p.stderr
    assert "did not converge" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()
    assert sorted(os.listdir(tmp_path)) == ["raw.h5"]


def test_ladder_where_newton_once_stalled_reaches_the_floor():
    """2D N=64 alpha=2 seed 1: at dphi = 1e-3 a contact changes and Newton stalled at 2e-4 of
    the contact force; FIRE/Newton cycles now take it to the round-off floor."""
    from ellipslepc.relax import jam
    res = jam(64, 2, 2.0, dphis=(1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3), seed=1)
    for dphi, pk in res.packings.items():
        assert pk.extra_attrs["residual_abs"] < 1e-13, (dphi, pk.extra_attrs["residual_abs"])
        if dphi > 0:
            assert pk.extra_attrs["converged"] == 1


@pytest.mark.mpi
def test_relax_on_two_ranks_equals_serial(tmp_path):
    """`mpirun -n 2 ellipslepc relax` (pair forces split over the ranks) gives the serial packing."""
    raw = tmp_path / "raw.h5"
    assert main(["random", "--n", "120", "--alpha", "1.5", "--phi", "0.92", "--seed", "3",
                 "--out", str(raw)]) == 0
    serial = tmp_path / "serial.h5"
    assert main(["relax", str(raw), "--out", str(serial)]) == 0
    out = tmp_path / "mpi.h5"
    p = subprocess.run(["mpirun", "-n", "2", sys.executable, "-m", "ellipslepc", "relax", str(raw),
                        "--out", str(out)], env=mpi_env(), capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.count("wrote") == 1, p.stdout       # rank 0 reports and writes
    a = list(read_packings(str(serial)).values())[0]
    b = list(read_packings(str(out)).values())[0]
    dx = a.position - b.position
    dx -= a.box * np.rint(dx / a.box)
    dx -= dx.mean(axis=0)        # the same packing up to a uniform translation (a zero mode)
    assert np.abs(dx).max() < 1e-10
    assert np.abs(a.orientation - b.orientation).max() < 1e-10
    assert b.energy == pytest.approx(a.energy, rel=1e-10)
    for pk in (a, b):
        assert pk.extra_attrs["residual"] <= 1e-8
        fr = system_from_packing(pk).forces()
        assert np.abs(fr.force).max() < 1e-12


@pytest.mark.mpi
def test_one_seed_on_two_ranks_makes_a_valid_packing(tmp_path):
    """A single seed under mpirun -n 2: both ranks work on it; the result obeys the protocol
    and is bitwise the one-rank one (FIRE's shared forces are the one-rank forces, and the
    protocol's Newton steps are replicated)."""
    out = tmp_path / "one.h5"
    p = subprocess.run(["mpirun", "-n", "2", sys.executable, "-m", "ellipslepc", "pack", "--dim",
                        "2", "--n", "16", "--alpha", "1.3", "--dphi", "1e-4", "--seed", "2",
                        "--out", str(out), "--quiet"], env=mpi_env(), capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    packs = read_packings(str(out))
    assert len(packs) == 2
    serial = tmp_path / "serial.h5"
    assert main(["pack", "--dim", "2", "--n", "16", "--alpha", "1.3", "--dphi", "1e-4",
                 "--seed", "2", "--out", str(serial), "--quiet"]) == 0
    ref = read_packings(str(serial))
    assert sorted(ref) == sorted(packs)
    for g, pk in packs.items():
        assert pk.phi_J == ref[g].phi_J and pk.energy == ref[g].energy, g
        assert np.array_equal(pk.position, ref[g].position), g
        if pk.dphi == 0:
            assert 1e-16 < pk.energy / pk.N < 2e-16
        else:
            assert pk.extra_attrs["residual"] <= 1e-8, (g, pk.extra_attrs["residual"])
        f = system_from_packing(pk).forces().force
        assert np.abs(f).max() < 1e-12


def test_protocol_steps_decided_by_newton(monkeypatch):
    """With FIRE cut into tiny chunks, Newton decides the protocol steps: same semantics."""
    from ellipslepc.relax import driver, protocol
    monkeypatch.setattr(driver, "PROTOCOL_FIRE_CHUNK", 30)
    monkeypatch.setattr(driver, "PROTOCOL_NEWTON_MAXIT", 1)   # decided short of the floor
    res = protocol.jam(24, 2, 1.5, dphis=(1e-4,), seed=4)
    onset = res.onset
    assert 1e-16 < onset.energy / onset.N < 2e-16
    # the step that landed in the window was decided at FIRE's 1e-4 and then polished: the
    # stored onset is balanced to the round-off floor like any other packing
    assert onset.extra_attrs["residual_abs"] < 1e-13, onset.extra_attrs["residual_abs"]
    # the protocol toggled and halved: every recorded step obeys the switching rule
    for (phi0, vn0, d0, s0), (phi1, vn1, d1, s1) in zip(res.history, res.history[1:]):
        assert phi1 == pytest.approx(phi0 + d1 * s1, abs=1e-14)
        if d1 != d0:
            assert s1 == s0 / 2
            assert (vn0 > 2e-16) if d0 > 0 else (vn0 < 1e-16)
    pk = res.packings[1e-4]
    assert pk.extra_attrs["converged"] == 1
    assert pk.extra_attrs["residual"] <= 1e-8
    assert np.abs(system_from_packing(pk).forces().force).max() < 1e-12


def test_protocol_step_without_overlap_is_exact():
    """relax with vstop returns at once, V = 0, when no two particles overlap."""
    from ellipslepc.relax import relax
    from ellipslepc.mechanics.potential import System
    g = (np.arange(5) + 0.5) / 5
    pos = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)        # a 5 x 5 square lattice
    mu = np.tile([1.0, 1.0], (25, 1)) / np.sqrt(2.0)    # diagonal: neighbours do not touch
    system = System(pos, mu, np.tile([0.105, 0.05], (25, 1)), np.ones(2))
    assert system.energy() == 0.0 and len(system.pairs) > 0
    pos = system.position.copy()
    r = relax(system, np.ones(25), np.ones(25), vstop=1e-16)
    assert r.steps == 0 and r.energy == 0.0 and r.converged
    assert np.array_equal(system.position, pos)


def test_interrupted_protocol_resumes_bitwise_from_its_checkpoint(tmp_path):
    """A kill in the onset search or in the dphi ladder loses nothing: the rerun from the
    checkpoint gives the same packings, bit for bit, as an uninterrupted run."""
    from ellipslepc.relax import jam
    kw = dict(N=16, dim=2, alpha=1.3, dphis=(1e-4, 1e-3), seed=3)
    ref = jam(**kw)

    class Stop(Exception):
        pass

    def stop_at(k_stop, ladder_stop=None):
        seen = {"ladder": 0}

        def cb(k, phi, vn, direction, step):
            if k == k_stop:
                raise Stop
            if k < 0:
                seen["ladder"] += 1
                if seen["ladder"] == ladder_stop:
                    raise Stop
        return cb

    for n, (k_stop, ladder_stop) in enumerate([(ref.steps // 2, None), (None, 2)]):
        ck = str(tmp_path / f"ck{n}")
        with pytest.raises(Stop):
            jam(**kw, progress=stop_at(k_stop, ladder_stop), checkpoint=ck, checkpoint_every=0.0)
        assert os.path.exists(ck + ".onset.ckpt")
        assert (ladder_stop is not None) == os.path.exists(ck + ".ladder.ckpt")
        steps_seen = []
        res = jam(**kw, checkpoint=ck, checkpoint_every=0.0,
                  progress=lambda k, *a: steps_seen.append(k))
        if k_stop is not None:      # resumed at the step after the last checkpoint
            assert min(k for k in steps_seen if k >= 0) == k_stop
        else:                       # onset and the first rung came from the files
            assert all(k < 0 for k in steps_seen) and len(steps_seen) == 1
        assert res.steps == ref.steps
        assert np.array_equal(np.array(res.history, float), np.array(ref.history, float))
        assert sorted(res.packings) == sorted(ref.packings)
        for d, pk in ref.packings.items():
            assert np.array_equal(res.packings[d].position, pk.position), d
            assert np.array_equal(res.packings[d].orientation, pk.orientation), d
            assert np.array_equal(res.packings[d].semi_axes, pk.semi_axes), d
            assert res.packings[d].phi_J == pk.phi_J


def test_relax_killed_with_sigkill_resumes_from_its_checkpoint(tmp_path):
    """relax writes OUT.ckpt (finished packings + the live state); after kill -9 the rerun
    keeps what was finished bit for bit and completes the rest to a balanced packing."""
    from ellipslepc.io import write_packings
    from ellipslepc.core.packing import random_packing
    raw = tmp_path / "raw.h5"
    write_packings(str(raw), {f"/s{k}": random_packing(600, 2, 1.5, 0.92, seed=k)
                              for k in (1, 2, 3)})
    ref = tmp_path / "ref.h5"
    assert main(["relax", str(raw), "--out", str(ref), "--quiet"]) == 0
    out = tmp_path / "out.h5"
    ckpt = str(out) + ".ckpt"
    cmd = [sys.executable, "-m", "ellipslepc", "relax", str(raw), "--out", str(out),
           "--checkpoint-every", "1e-9"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0, done = time.time(), []
    while time.time() - t0 < 300 and p.poll() is None:
        try:
            saved = read_packings(ckpt) if os.path.exists(ckpt) else {}
        except Exception:
            saved = {}
        done = [g for g, pk in saved.items() if pk.extra_attrs.get("relax_done")]
        if done and len(saved) > len(done):      # one finished, the next one in progress
            break
        time.sleep(0.02)
    assert p.poll() is None, "relax finished before a checkpoint was seen: nothing was killed"
    p.kill()
    p.wait()
    assert done and not out.exists() and os.path.exists(ckpt)
    q = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert q.returncode == 0, q.stderr
    assert "resuming from" in q.stderr
    assert not os.path.exists(ckpt)
    a, b = read_packings(str(ref)), read_packings(str(out))
    assert sorted(a) == sorted(b)
    for g in done:                                 # finished before the kill: kept as it was
        assert np.array_equal(a[g].position, b[g].position), g
        assert "relax_done" not in b[g].extra_attrs
    for g, pk in b.items():                        # the rest: balanced minima
        f = system_from_packing(pk).forces()
        assert np.abs(f.force).max() <= pk.extra_attrs["ftol"], g
        assert f.energy / pk.N == pytest.approx(a[g].energy / pk.N, rel=1e-2), g


def test_early_jammed_decisions_keep_the_protocol(monkeypatch):
    """Deciding jammed steps by Newton's decrement (jam early=True, the default) makes the same
    decisions as polishing every step to the floor: the same phi sequence and phi_J, an onset in
    the window at the floor, and ladder packings equal to the minimiser's tolerance."""
    from ellipslepc.relax import driver, protocol
    calls = []
    above = driver._above
    monkeypatch.setattr(driver, "_above", lambda *a: calls.append(1) or above(*a))
    out = {}
    for early in (False, True):
        calls.clear()
        out[early] = protocol.jam(32, 2, 1.5, dphis=(1e-6, 1e-4), seed=3, early=early)
        assert (len(calls) > 0) == early
    a, b = out[False], out[True]
    assert [h[::2] for h in a.history] == [h[::2] for h in b.history]   # (phi, direction)
    assert [h[3] for h in a.history] == [h[3] for h in b.history]       # step sizes
    assert a.onset.phi_J == b.onset.phi_J
    for res in (a, b):
        assert 1e-16 < res.onset.energy / res.onset.N < 2e-16
        assert res.onset.extra_attrs["residual_abs"] < 1e-13
    for dphi in (1e-6, 1e-4):
        p, q = a.packings[dphi], b.packings[dphi]
        dx = p.position - q.position
        dx -= p.box * np.rint(dx / p.box)
        dx -= dx.mean(axis=0)
        assert np.abs(dx).max() < 1e-6 * p.semi_axes[:, 1].min(), (dphi, np.abs(dx).max())
        assert q.energy == pytest.approx(p.energy, rel=1e-6)


def test_a_protocol_step_fire_balances_far_above_the_window_is_decided_there(monkeypatch):
    """A protocol step that FIRE alone takes to ftol_rel of the mean contact force at
    V/N >= ABOVE_FIRE x 2 V_tol is decided jammed at once: no Newton iteration and no polish
    to the floor, status "energy above vabove", FIRE's residual and energy; without early
    decisions (vabove < 0) the same state is polished on."""
    from ellipslepc.relax import driver, protocol
    from ellipslepc.relax.driver import _fmean
    res = protocol.jam(24, 2, 1.5, dphis=(1e-3,), seed=4)
    pk = res.packings[1e-3]
    calls = []
    real = driver.newton_polish
    monkeypatch.setattr(driver, "newton_polish", lambda *a, **k: calls.append(1) or real(*a, **k))
    out = {}
    for vabove in (2e-16, -1.0):
        calls.clear()
        system = system_from_packing(pk)
        rng = np.random.default_rng(0)
        system.set_configuration(system.position + 1e-4 * pk.semi_axes[:, 1:] * rng.normal(
            size=system.position.shape), system.orientation)
        r = driver.relax(system, pk.mass, pk.inertia, vstop=1e-16, vabove=vabove,
                         ftol=1e-15 * pk.semi_axes[:, 1].min())
        out[vabove] = (r, len(calls), system)
    r, n_newton, system = out[2e-16]
    assert r.status == "energy above vabove" and r.converged and n_newton == 0
    assert r.energy / pk.N >= driver.ABOVE_FIRE * 2e-16
    assert r.energy == pytest.approx(system.energy(), rel=1e-12)
    assert r.residual <= 1e-4 * _fmean(system, system.forces())
    r0, n0, s0 = out[-1.0]
    assert n0 > 0 and r0.residual < 1e-3 * r.residual       # polished on to the floor
    assert r0.energy == pytest.approx(r.energy, rel=1e-6)   # the same minimum


def test_onset_packing_reaches_the_floor_where_newton_stops_short():
    """2D N = 256 seed 12: Newton stopped at 170x the floor scale on the onset step (V/N at its
    own round-off); the onset's last polish (FIRE kicks + Newton) takes it to the floor."""
    from ellipslepc.relax import jam
    from ellipslepc.relax.fire import floor
    res = jam(256, 2, 1.5, dphis=(), seed=12)
    on = res.onset
    assert 1e-16 < on.energy / on.N < 2e-16
    assert on.extra_attrs["residual_abs"] <= 10 * floor(system_from_packing(on))


@pytest.mark.parametrize("dim, N, alpha", [(2, 32, 1.5), (3, 32, 1.2)])
def test_pressure_estimate_of_phi_J(dim, N, alpha):
    """estimate_phi_J (V ~ (phi - phi_J)^2, dV/dphi = P Vol / phi) from one jammed minimum at
    dphi = 1e-5 above onset finds that onset to a few percent of dphi: the harmonic law and the
    virial relation hold on real packings."""
    from ellipslepc.relax import jam
    from ellipslepc.relax.protocol import estimate_phi_J
    res = jam(N, dim, alpha, dphis=(1e-6, 1e-5), seed=2)
    for dphi in (1e-6, 1e-5):
        pk = res.packings[dphi]
        fr = system_from_packing(pk).forces()
        est = estimate_phi_J(pk.phi, fr.energy / N, N, fr.pressure, float(np.prod(pk.box)))
        assert abs(est - res.onset.phi_J) < 0.05 * dphi, (dphi, est - res.onset.phi_J)


def test_pressure_protocol_reaches_the_window_inside_its_bracket(tmp_path):
    """protocol = "pressure": the paper's compression up to the first jammed step, then every
    step strictly inside (highest unjammed, lowest jammed phi so far); the onset keeps the
    guarantees (window, force balance at the floor), the packings say which protocol made them,
    and `pack --protocol pressure` writes them."""
    from ellipslepc.relax import jam, protocol
    vtol = 1e-16
    for seed in (1, 3):
        res = jam(32, 2, 1.5, dphis=(1e-4,), seed=seed, protocol="pressure")
        h = res.history
        first = next(k for k, x in enumerate(h) if x[1] > 2 * vtol)
        assert all(x[2] == 1 and x[3] == 1e-3 for x in h[:first + 1])
        lo = max(x[0] for x in h[:first] if x[1] < vtol)
        hi = h[first][0]
        n_un = 0
        for phi, vn, _, _ in h[first + 1:]:
            assert lo < phi < hi
            if vn > 2 * vtol:
                hi, n_un = phi, 0
            elif vn < vtol:
                lo, n_un = phi, n_un + (hi < np.inf)
                if n_un == protocol.GUIDED_RELEASE:     # the top released: compress past it
                    hi, n_un = np.inf, 0
        assert vtol < res.onset.energy / 32 < 2 * vtol
        assert res.onset.extra_attrs["residual_abs"] < 1e-13
        assert res.onset.extra_attrs["protocol"] == "pressure-guided"
        assert res.packings[1e-4].phi - res.onset.phi_J == pytest.approx(1e-4, rel=1e-9)
    out = tmp_path / "p.h5"
    assert main(["pack", "--n", "16", "--alpha", "1.3", "--dphi", "1e-4", "--protocol",
                 "pressure", "--out", str(out), "--quiet"]) == 0
    pks = read_packings(str(out))
    assert {p.extra_attrs["protocol"] for p in pks.values()} == {"pressure-guided"}
    assert main(["pack", "--n", "16", "--protocol", "bisect", "--out",
                 str(tmp_path / "q.h5"), "--quiet"]) == 2
    assert not os.path.exists(tmp_path / "q.h5")


def test_pressure_protocol_resumes_bitwise_from_its_checkpoint(tmp_path):
    """The pressure protocol's bracket is part of the onset checkpoint: a run stopped after its
    first jammed step carries on to the same onset, bit for bit."""
    from ellipslepc.relax import jam
    kw = dict(N=16, dim=2, alpha=1.3, dphis=(1e-4,), seed=3, protocol="pressure")
    ref = jam(**kw)
    first = next(k for k, x in enumerate(ref.history) if x[1] > 2e-16)
    assert ref.steps > first + 1, "onset found at the first jammed step: nothing to resume"

    class Stop(Exception):
        pass

    def cb(k, *a):
        if k == first + 1:
            raise Stop
    ck = str(tmp_path / "ck")
    with pytest.raises(Stop):
        jam(**kw, progress=cb, checkpoint=ck, checkpoint_every=0.0)
    res = jam(**kw, checkpoint=ck, checkpoint_every=0.0)
    assert np.array_equal(np.array(res.history, float), np.array(ref.history, float))
    assert np.array_equal(res.onset.position, ref.onset.position)
    assert res.onset.phi_J == ref.onset.phi_J


def test_relax_stops_where_the_packing_unjams(monkeypatch):
    """relax(vgone): FIRE stops once V/N <= vgone, unpolished (the ladder's unjammed rung), and
    a minimisation that stays above it is bitwise the one without."""
    from ellipslepc.relax import driver, jam, relax
    from ellipslepc.mechanics.potential import System
    res = jam(16, 2, 1.3, dphis=(1e-4,), seed=1)
    on = res.onset
    # the onset decompressed by 2e-8: overlaps that FIRE removes (V/N 1.8e-18 -> 0)
    semi = on.semi_axes * ((on.phi_J - 2e-8) / on.phi_J) ** 0.5
    polished = []
    newton = driver.newton_polish
    monkeypatch.setattr(driver, "newton_polish", lambda *a, **k: polished.append(1)
                        or newton(*a, **k))
    s = System(on.position, on.orientation, semi, on.box)
    assert s.energy() > 0
    r = relax(s, on.mass, on.inertia, vgone=1e-20)
    assert r.status == "energy below vstop" and 0 < s.energy() / 16 <= 1e-20 and not polished
    full = System(on.position, on.orientation, semi, on.box)
    r_full = relax(full, on.mass, on.inertia)
    assert r_full.steps > r.steps and full.energy() / 16 < 1e-20
    # jammed: the same minimisation with and without vgone
    q = res.packings[1e-4]
    rng = np.random.default_rng(0)
    pos = q.position + 1e-3 * q.semi_axes[:, 1].min() * rng.standard_normal(q.position.shape)
    out = []
    for vgone in (-1.0, 1e-20):
        s = System(pos, q.orientation, q.semi_axes, q.box)
        relax(s, q.mass, q.inertia, vgone=vgone)
        out.append((s.position.copy(), s.orientation.copy()))
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])


def test_relax_polish_stops_where_the_packing_unjams(monkeypatch):
    """relax(vgone) where the first FIRE ends above vgone and Newton stalls: the polish loop's
    FIRE stops as soon as V/N <= vgone, and relax with status "energy below vstop", off the
    floor; without vgone the same start is polished to the floor, below vgone (the same
    decision: unjammed).  A real state (2D N = 32, alpha = 1.5, seed 1, the onset shrunk by
    6e-9: V/N 1.143e-16, its minimum 1.116e-16); FIRE hands over at 1e-1 of the mean contact
    force, and the first Newton polish is made to stall (no iteration)."""
    from conftest import unrelaxed_rescaled
    from ellipslepc.relax import driver, jam, protocol
    from ellipslepc.relax.newton import NewtonResult
    on = jam(32, 2, 1.5, dphis=(), seed=1).onset
    fire0, newton0 = driver.fire_minimize, driver.newton_polish
    vgone = 1.1165e-16
    out = {}
    for vg in (-1.0, vgone):
        log = []

        def fire(system, *a, **k):
            r = fire0(system, *a, **k)
            log.append(("fire", k.get("vstop"), r.status, system.energy() / system.N))
            return r

        def newton(system, **k):
            if not any(x[0] == "newton" for x in log):       # the first polish stalls
                log.append(("newton", k.get("vstop")))
                return NewtonResult(driver.measured_residual(system)[0], 0, "maxit")
            r = newton0(system, **k)
            log.append(("newton", k.get("vstop")))
            return r
        monkeypatch.setattr(driver, "fire_minimize", fire)
        monkeypatch.setattr(driver, "newton_polish", newton)
        s, _ = unrelaxed_rescaled(on, -6e-9)
        r = driver.relax(s, on.mass, on.inertia, ftol=1e-15 * s.semi_axes[:, 1].min(),
                         ftol_rel=0.1, vgone=vg)
        out[vg] = (r, s, log)
    r, s, log = out[vgone]
    assert log[0][0] == "fire" and log[0][3] > vgone          # the first FIRE: above vgone
    loop_fire = [x for x in log[1:] if x[0] == "fire"]
    assert loop_fire and all(x[1] == vgone for x in loop_fire)
    assert loop_fire[-1][2] == "energy below vstop"
    assert all(x[1] == vgone for x in log if x[0] == "newton")
    assert r.status == "energy below vstop" and r.converged
    assert s.energy() / on.N <= vgone and r.residual > protocol.settle_target(s)
    r_full, s_full, _ = out[-1.0]
    assert r_full.status == "converged" and r_full.residual <= protocol.settle_target(s_full)
    assert s_full.energy() / on.N < vgone and r_full.steps > r.steps


def test_a_creeping_onset_is_polished_to_the_floor():
    """A near-sphere onset (3D N = 240, alpha = 1.005, seed 2, kept as the protocol's polish
    left it before ONSET_ROUNDS): relative residual 2.4e-2, and its zero-mode count of H had no
    clear gap.  One default Newton polish creeps (the shifted step along the soft directions);
    the rounds reach the round-off floor, the V/N stays in the onset window, and the count
    then has its gap."""
    from ellipslepc import spectra
    from ellipslepc.relax.driver import measured_residual
    from ellipslepc.relax.fire import floor
    from ellipslepc.relax.newton import newton_polish
    from ellipslepc.relax.protocol import V_TOL, newton_rounds
    from ellipslepc.io import read_packing
    path = os.path.join(os.path.dirname(__file__), "data", "onset3d-N240-a1.005-s2.h5")
    pk = read_packing(path)
    s = system_from_packing(pk)
    ftol, target = 1e-15 * s.semi_axes[:, 1].min(), 10 * floor(s)
    res0, rel0 = measured_residual(s)
    assert rel0 > 1e-2 and res0 > 1e4 * target
    creep = newton_polish(system_from_packing(pk), ftol=ftol).residual      # 60 iterations
    assert creep > 0.2 * res0
    res = newton_rounds(s, res0, ftol, target)
    assert res <= target and measured_residual(s)[0] <= target
    assert V_TOL < s.energy() / pk.N < 2 * V_TOL
    pk.position[:], pk.orientation[:] = s.position, s.orientation
    m = spectra.analyse(pk, solver="dense", vectors=False, dos=False, zero_count="require")
    assert m.attrs["n_quartic"] == m.attrs["n_iso"] - m.attrs["n_contacts"]


@pytest.mark.parametrize("gains, rounds", [([1.3, 2.0, 4.0, 4.0, 40.0, 40.0], 6),
                                           ([1.3, 1.1], 2)])
def test_polish_onset_runs_the_rounds_only_while_they_gain(monkeypatch, gains, rounds):
    """polish_onset: relax, then the FIRE kicks, then Newton rounds of ONSET_ROUND_ITS
    iterations while each divides the residual by at least ONSET_ROUND_GAIN, until the target
    (10x the floor scale); the energy returned is the polished state's.  Stubs stand in for the
    minimisers: relax and every kick stop at 1e4 x the target."""
    from types import SimpleNamespace
    from ellipslepc.relax import protocol
    from ellipslepc.relax.newton import NewtonResult
    target = 1.0
    calls = dict(fire=0, newton=[])
    state = dict(res=1e4, energy=5.0)

    class Sys:
        semi_axes = np.ones((4, 2))

        def energy(self):
            return state["energy"]

    def relax(*a, **k):
        return SimpleNamespace(residual=state["res"], energy=7.0)

    def fire(*a, **k):
        calls["fire"] += 1

    def newton(system, ftol=0.0, maxit=60, **k):
        calls["newton"].append(maxit)
        if maxit == protocol.ONSET_ROUND_ITS:      # a round: the next gain
            g = gains[len(calls["newton"]) - 1 - protocol.ONSET_KICKS]
            state["res"] /= g
            state["energy"] -= 0.1
        return NewtonResult(state["res"], maxit, "maxit")
    monkeypatch.setattr(protocol, "relax", relax)
    monkeypatch.setattr(protocol, "fire_minimize", fire)
    monkeypatch.setattr(protocol, "newton_polish", newton)
    monkeypatch.setattr(protocol, "floor", lambda s: target / 10)
    r = protocol.polish_onset(Sys(), None, None)
    assert calls["fire"] == protocol.ONSET_KICKS
    got = calls["newton"][protocol.ONSET_KICKS:]
    assert got == [protocol.ONSET_ROUND_ITS] * rounds
    assert r.residual == pytest.approx(1e4 / np.prod(gains[:rounds]))
    assert r.energy == state["energy"] == pytest.approx(5.0 - 0.1 * rounds)
    if rounds == 6:
        assert r.residual <= target


@pytest.mark.parametrize("dphi, vtol, inside", [(5e-9, 1e-16, True), (6e-9, 1.13e-16, False)])
def test_a_window_step_above_the_floor_is_minimised_on_until_it_settles_or_leaves(dphi, vtol,
                                                                                 inside):
    """settle_onset on a real state off its minimum: an onset (2D N = 32, alpha = 1.5, seed 1,
    V/N 1.98e-16) shrunk by dphi and not relaxed.  Where the minimum lies in the window it
    ends there at the floor; where the minimum lies below vtol (a window drawn just above it)
    FIRE stops as soon as V/N falls under vtol, off the floor: the step is unjammed."""
    from conftest import unrelaxed_rescaled
    from ellipslepc.relax import jam, protocol
    from ellipslepc.relax.driver import measured_residual
    on = jam(32, 2, 1.5, dphis=(), seed=1).onset
    s, r0 = unrelaxed_rescaled(on, -dphi)
    e0, res0 = r0.energy, r0.residual
    target = protocol.settle_target(s)
    assert vtol < e0 / on.N < 2 * vtol and res0 > 1e3 * target
    r, steps = protocol.settle_onset(s, on.mass, on.inertia, r0, vtol)
    assert 0 < steps < protocol.SETTLE_STEPS
    # (V at onset carries round-off of about 1e-9 of it: overlaps of 1e-8 from F ~ 1)
    assert r.energy == pytest.approx(s.energy(), rel=1e-7) and r.energy < e0
    assert r.residual == pytest.approx(measured_residual(s)[0], rel=1e-3)
    if inside:
        assert vtol < r.energy / on.N < 2 * vtol and r.residual <= target
    else:
        assert r.energy / on.N <= vtol and r.residual > target


def test_find_onset_decides_a_step_above_the_floor_on_its_settled_state(monkeypatch):
    """find_onset's wiring of settle_onset (2D N = 32, alpha = 1.5, seed 1): a window step whose
    polish stays above the floor goes to settle_onset, with FIRE's rotational inertia scaled by
    min(1, alpha - 1) = 0.5, and the step is decided on the V/N settle_onset leaves: below V_tol
    the protocol goes on (and compresses again), inside the window the step is the onset.
    relax is made to report every window step above the floor, polish_onset to leave it there,
    and settle_onset is a stub that says "unjammed" the first time."""
    from ellipslepc.relax import jam, protocol
    vtol = protocol.V_TOL
    relax0 = protocol.relax
    calls = []

    def relax(system, *a, **k):
        r = relax0(system, *a, **k)
        if vtol < r.energy / system.N < 2 * vtol:
            r.residual = 1.0
        return r

    def settle(system, mass, inertia, r, vt, comm=None):
        calls.append((inertia.copy(), r.energy / system.N))
        if len(calls) == 1:
            r.energy = 0.5 * vt * system.N
        return r, 0
    monkeypatch.setattr(protocol, "relax", relax)
    monkeypatch.setattr(protocol, "polish_onset",
                        lambda system, mass, inertia, vtol, comm=None:
                        relax0(system, mass, inertia, ftol=1e-15 * system.semi_axes[:, 1].min()))
    monkeypatch.setattr(protocol, "settle_onset", settle)
    res = jam(32, 2, 1.5, dphis=(), seed=1)
    assert len(calls) >= 2
    assert all(np.allclose(c[0], 0.5 * res.onset.inertia) for c in calls)
    h = res.history
    first = next(k for k, x in enumerate(h) if x[1] == 0.5 * vtol)
    assert vtol < calls[0][1] < 2 * vtol          # the step was in the window before settling
    assert h[first + 1][0] > h[first][0]          # decided unjammed: the next step compresses
    assert vtol < h[-1][1] < 2 * vtol and h[-1][1] == calls[-1][1]


@pytest.mark.parametrize("drops, chunks", [([1e-3] * 5 + [1e-6], 6), ([1e-3] * 400, 100),
                                           ([1e-3, 0.5], 2)])
def test_settle_onset_runs_while_the_state_slides_in_the_window(monkeypatch, drops, chunks):
    """settle_onset's chunks (stubs for FIRE and Newton; the residual stays above the target):
    it goes on while each chunk lowers V by at least SETTLE_DROP of it and V/N stays in the
    window; a chunk that gains less (a minimum above the target) is the last, as is one that
    takes V/N under vtol, and SETTLE_CHUNKS bounds a slide that never ends."""
    from types import SimpleNamespace
    from ellipslepc.relax import protocol
    from ellipslepc.relax.fire import MinResult
    from ellipslepc.relax.newton import NewtonResult
    N, vtol = 4, 1.0
    state = dict(energy=1.5 * N, k=0)

    class Sys:
        semi_axes = np.ones((N, 2))

        def __init__(self):
            self.N = N

        def energy(self):
            return state["energy"]

    def fire(*a, **k):
        state["energy"] *= 1 - drops[state["k"]]
        state["k"] += 1
        return MinResult("maxsteps", False, protocol.SETTLE_STEPS, state["energy"], 1.0, 0, 0,
                         0.0)
    monkeypatch.setattr(protocol, "fire_minimize", fire)
    monkeypatch.setattr(protocol, "newton_polish",
                        lambda *a, **k: NewtonResult(1.0, k["maxit"], "maxit"))
    monkeypatch.setattr(protocol, "floor", lambda s: 1e-3)
    monkeypatch.setattr(protocol, "SETTLE_CHUNKS", 100)
    r, steps = protocol.settle_onset(Sys(), None, None, SimpleNamespace(energy=1.5 * N,
                                                                        residual=1.0), vtol)
    assert state["k"] == chunks and steps == chunks * protocol.SETTLE_STEPS
    assert r.energy == state["energy"] and r.residual == 1.0


def test_settle_minimises_a_jammed_state_above_the_window_to_the_floor():
    """settle with no upper bound (the ladder's use) on a real state off its minimum: an onset
    (2D N = 32, alpha = 1.5, seed 1) grown by dphi = 1e-6 and not relaxed, V/N far above the
    onset window.  settle_onset leaves it alone (it is not a window step); settle with
    (V_tol, inf) takes it to the floor target with V/N still above V_tol (it stays jammed)."""
    import math
    from conftest import unrelaxed_rescaled
    from ellipslepc.relax import jam, protocol
    from ellipslepc.relax.driver import measured_residual
    vtol = protocol.V_TOL
    on = jam(32, 2, 1.5, dphis=(), seed=1).onset
    s, r0 = unrelaxed_rescaled(on, 1e-6)
    e0, res0 = r0.energy, r0.residual
    target = protocol.settle_target(s)
    assert e0 / on.N > 100 * vtol and res0 > 1e3 * target
    r, steps = protocol.settle_onset(s, on.mass, on.inertia, r0, vtol)
    assert steps == 0 and r.residual == res0
    r, steps = protocol.settle(s, on.mass, on.inertia, r0, vtol, math.inf)
    assert steps > 0 and r.residual <= target and r.energy / on.N > vtol
    assert r.residual == pytest.approx(measured_residual(s)[0], rel=1e-3)


@pytest.mark.parametrize("kept", ["cg", "md"])
def test_a_ladder_packing_relax_leaves_above_the_floor_is_settled(monkeypatch, kept):
    """jam's ladder (2D N = 32, alpha = 1.5, seed 1, dphi = 1e-6, 1e-4): a packing relax counts
    converged above 10x the floor scale goes to settle, with FIRE's rotational inertia scaled
    by min(1, alpha - 1) = 0.5, V/N bounded below by V_tol only, and the packing stored is the
    state settle leaves.  relax is made to report every ladder packing converged and above
    the floor; settle is a stub that moves one particle by 1e-12 and says it reached the
    floor.  The ladder of TAO's CG and of damped MD (`kept`), from the same onset (find_onset
    made to return it: a CG onset search costs minutes), never goes to settle."""
    import math
    from ellipslepc.relax import jam, protocol
    relax0 = protocol.relax
    calls = []

    def relax(system, *a, **k):
        r = relax0(system, *a, **k)
        if k.get("vstop", -1.0) < 0 and "vgone" in k:         # a rung of the ladder
            r.residual, r.converged = 1.0, True
        return r

    def settle(system, mass, inertia, r, vlow, vhigh, comm=None):
        pos = system.position.copy()
        pos[0, 0] += 1e-12
        system.set_configuration(pos, system.orientation.copy())
        calls.append((inertia.copy(), vlow, vhigh, pos))
        r.residual = 0.0
        return r, 1
    monkeypatch.setattr(protocol, "relax", relax)
    monkeypatch.setattr(protocol, "settle", settle)
    res = jam(32, 2, 1.5, dphis=(1e-6, 1e-4), seed=1)
    assert len(calls) == 2
    for (inertia, vlow, vhigh, pos), dphi in zip(calls, (1e-6, 1e-4)):
        assert np.allclose(inertia, 0.5 * res.onset.inertia)
        assert vlow == protocol.V_TOL and vhigh == math.inf
        assert np.array_equal(res.packings[dphi].position, pos)
    calls.clear()
    monkeypatch.setattr(protocol, "find_onset", lambda pk, **k: (
        system_from_packing(res.onset), res.onset.phi, []))
    other = jam(32, 2, 1.5, dphis=(1e-6,), seed=1, minimizer=kept)
    assert np.array_equal(other.onset.position, res.onset.position)
    assert not calls


def test_fire_inertia_changes_the_path_not_the_minimum():
    """FIRE's moments of inertia are masses of the path only: from one perturbed jammed packing
    inside its basin, relax with the particles' own moments of inertia and with them scaled by
    1e-2 reaches the same minimum, and FIRE's step counts differ (the scaling is used)."""
    from ellipslepc.relax import jam
    from ellipslepc.relax.driver import relax
    from ellipslepc.relax.fire import fire_minimize
    pk = jam(16, 3, 1.1, dphis=(1e-3,), seed=2).packings[1e-3]
    rng = np.random.default_rng(5)
    pos0 = pk.position + 1e-5 * pk.semi_axes[:, 1].min() * rng.standard_normal(pk.position.shape)
    ends, steps = [], []
    for c in (1.0, 1e-2):
        s = system_from_packing(pk)
        s.set_configuration(pos0, pk.orientation)
        r = relax(s, pk.mass, c * pk.inertia, ftol=1e-15 * pk.semi_axes[:, 1].min())
        assert r.converged, r
        ends.append((s.position.copy(), s.orientation.copy(), s.energy()))
        s.set_configuration(pos0, pk.orientation)
        steps.append(fire_minimize(s, pk.mass, c * pk.inertia, ftol_rel=1e-6).steps)
    (p1, o1, v1), (p2, o2, v2) = ends
    d = p1 - p2
    d -= np.round(d)                                  # the periodic unit box
    assert np.abs(d - d.mean(0)).max() < 1e-9         # up to a rigid translation (zero mode)
    assert np.abs(np.abs(np.einsum("ij,ij->i", o1, o2)) - 1).max() < 1e-12
    assert v1 == pytest.approx(v2, rel=1e-9)
    assert steps[0] != steps[1]


def test_jam_with_scaled_fire_inertia_keeps_the_guarantees_and_the_particles_own(tmp_path):
    """inertia_scale = "alpha" (c = min(1, alpha - 1)): the onset in the window at force balance,
    dphi = phi - phi_J, the stored packings with the particles' own moments of inertia and the
    attribute inertia_scale; a checkpoint of another scale is not resumed; `pack
    --inertia-scale` writes it, and refuses a non-positive one with exit 2."""
    from ellipslepc.relax import jam
    from ellipslepc.relax.protocol import resolve_inertia_scale
    from ellipslepc.errors import InputError
    assert resolve_inertia_scale("alpha", 1.02) == pytest.approx(0.02)
    assert resolve_inertia_scale("alpha", 1.0) == 1.0 and resolve_inertia_scale("alpha", 3) == 1
    for bad in (0.0, -1.0, float("nan"), "beta"):
        with pytest.raises(InputError):
            resolve_inertia_scale(bad, 1.5)
    ck = str(tmp_path / "ck")
    res = jam(24, 3, 1.05, dphis=(1e-4,), seed=1, inertia_scale="alpha", checkpoint=ck)
    ref = jam(24, 3, 1.05, dphis=(1e-4,), seed=1)
    assert 1e-16 < res.onset.energy / 24 < 2e-16
    for pk in res.packings.values():
        assert pk.extra_attrs["inertia_scale"] == pytest.approx(0.05)
        assert np.array_equal(pk.inertia, ref.onset.inertia)
        assert pk.extra_attrs["residual_abs"] < 1e-13
    assert "inertia_scale" not in ref.onset.extra_attrs
    assert res.packings[1e-4].phi - res.onset.phi_J == pytest.approx(1e-4, rel=1e-9)
    # another path: the same seed reaches another onset (else the scaling did nothing)
    assert res.onset.phi_J != ref.onset.phi_J
    # the onset checkpoint of c = 0.05 is found, and not taken for a run of c = 1
    again = jam(24, 3, 1.05, seed=1, checkpoint=ck)
    assert again.onset.phi_J == ref.onset.phi_J
    out = tmp_path / "p.h5"
    assert main(["pack", "--dim", "3", "--n", "16", "--alpha", "1.05", "--dphi", "1e-4",
                 "--inertia-scale", "alpha", "--out", str(out), "--quiet"]) == 0
    assert [p.extra_attrs["inertia_scale"] for p in read_packings(str(out)).values()] \
        == [pytest.approx(0.05)] * 2
    for bad in ("0", "-1", "nan", "beta"):
        assert main(["pack", "--n", "16", "--inertia-scale", bad, "--out",
                     str(tmp_path / "q.h5"), "--quiet"]) == 2
    assert not os.path.exists(tmp_path / "q.h5")


def test_paper_step_halves_at_reversals_and_regrow_doubles_after_three_in_a_row():
    """relax.protocol.paper_step: the paper's rule (Sec. II B; reverse and halve whenever a step
    is decided against its direction, else keep the step) and, with regrow, the step doubled
    from the REGROW_AFTER-th step in a row, never above step0."""
    from ellipslepc.relax.protocol import REGROW_AFTER, paper_step
    assert paper_step(+1, 1e-3, 5, True) == (-1, 5e-4, 0)
    assert paper_step(-1, 1e-3, 5, False) == (+1, 5e-4, 0)
    for regrow in (False, True):
        d, s, run = +1, 1e-6, 0
        for k in range(1, 8):
            d, s, run = paper_step(d, s, run, False, regrow=regrow, step0=1e-5)
            grown = regrow and k >= REGROW_AFTER
            assert (d, run) == (+1, k)
            assert s == (min(1e-6 * 2.0 ** (k - REGROW_AFTER + 1), 1e-5) if grown else 1e-6)
        d, s, run = paper_step(-1, 1e-6, 0, True, regrow=regrow)     # decompressing, jammed
        assert (d, s, run) == (-1, 1e-6, 1)


def test_regrow_protocol_follows_the_paper_until_its_onset_moves(monkeypatch, tmp_path):
    """protocol = "regrow" on a synthetic energy V/N = A (phi - phi_J)^2 whose phi_J jumps up by
    2e-5 once the step is below 1e-8 (a rearrangement, as in the 3D creeps): the same steps as
    the paper's protocol up to the third step in a row, then the step doubles instead of
    creeping; both end in the window, regrow in far fewer steps, and a regrow search stopped
    while its step grows resumes from its checkpoint to the same steps.  On real packings
    without such a run the two protocols give the same onset bit for bit, and `pack --protocol
    regrow` labels the packings."""
    from types import SimpleNamespace
    from ellipslepc.core.packing import random_packing
    from ellipslepc.relax import jam, protocol
    A, jump = 1e3, 2e-5

    class Stop(Exception):
        pass

    def run(proto, moved=False, stop_at=None, checkpoint=None):
        state = dict(phi_J=0.8 + jump * moved, moved=moved)

        def fake_relax(system, *a, **k):
            phi = packing_fraction(system.semi_axes, system.box, 2)
            vn = A * max(phi - state["phi_J"], 0.0) ** 2
            return SimpleNamespace(energy=vn * system.N, residual=0.0)
        monkeypatch.setattr(protocol, "relax", fake_relax)

        def prog(k, phi, vn, d, s):
            if s < 1e-8 and not state["moved"]:
                state["moved"] = True               # the onset moves up, far beyond the step
                state["phi_J"] += jump
            if k == stop_at:
                raise Stop
        system, phi, history = protocol.find_onset(
            random_packing(8, 2, 1.3, 0.79, seed=1), progress=prog, protocol=proto,
            checkpoint=checkpoint, checkpoint_every=0.0)
        assert 1e-16 < A * (phi - state["phi_J"]) ** 2 < 2e-16
        return history

    paper, regrow = run("paper"), run("regrow")
    k = next(i for i in range(len(paper)) if paper[i] != regrow[i])
    assert paper[:k] == regrow[:k] and k > 3
    assert regrow[k][3] == 2 * regrow[k - 1][3] and regrow[k][2] == regrow[k - 1][2]
    assert all(h[2] == regrow[k][2] for h in regrow[k - protocol.REGROW_AFTER:k + 1])
    assert max(h[3] for h in regrow) <= 1e-3
    assert len(regrow) < len(paper) / 5, (len(regrow), len(paper))
    ck = str(tmp_path / "onset.ckpt")
    with pytest.raises(Stop):
        run("regrow", stop_at=k + 2, checkpoint=ck)
    assert run("regrow", moved=True, checkpoint=ck) == regrow
    monkeypatch.undo()
    for seed in (1, 2):
        a = jam(16, 2, 1.3, dphis=(1e-4,), seed=seed)
        b = jam(16, 2, 1.3, dphis=(1e-4,), seed=seed, protocol="regrow")
        assert b.history == a.history and b.onset.phi_J == a.onset.phi_J
        assert np.array_equal(b.packings[1e-4].position, a.packings[1e-4].position)
        assert b.onset.extra_attrs["protocol"] == "compress-decompress-regrow"
    out = tmp_path / "r.h5"
    assert main(["pack", "--n", "16", "--alpha", "1.3", "--dphi", "1e-4", "--protocol",
                 "regrow", "--out", str(out), "--quiet"]) == 0
    assert {p.extra_attrs["protocol"] for p in read_packings(str(out)).values()} \
        == {"compress-decompress-regrow"}
