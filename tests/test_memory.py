"""Memory limits (issue 7, load): memory.budget / check / estimates and every command's refusal.

With ELLIPSLEPC_MEMORY_LIMIT just below a command's estimate the command refuses before any work
(one line "out of memory: ...", status 1, nothing written); just above it, it runs.  One real
limit without the override: RLIMIT_AS under `prlimit --as`.
"""
from __future__ import annotations

import contextlib
import io
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT

from ellipslepc import memory, spectra
from ellipslepc.cli import main

PY = sys.executable


def _env(**kw):
    e = dict(os.environ)
    e.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
             NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    e["PYTHONPATH"] = os.path.join(ROOT, "src") + os.pathsep + e.get("PYTHONPATH", "")
    e.pop(memory.ENV, None)
    e.update(kw)
    return e


def run(args):
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        rc = main(list(args))
    return rc, so.getvalue(), se.getvalue()


# ------------------------------------------------------------------------------ budget

@pytest.mark.parametrize("text, value", [("2G", 2 << 30), ("500M", 500 << 20), ("1.5GiB", 3 << 29),
                                         ("4096", 4096), ("64k", 64 << 10), (" 3 MB ", 3 << 20)])
def test_parse_size(text, value):
    assert memory.parse_size(text) == value


@pytest.mark.parametrize("text", ["", "x", "2X", "-1G", "1e400G", "G"])
def test_parse_size_refuses(text):
    with pytest.raises(ValueError, match=memory.ENV):
        memory.parse_size(text)


def test_budget_is_the_smallest_source_or_the_override(monkeypatch):
    monkeypatch.delenv(memory.ENV, raising=False)
    monkeypatch.setattr(memory, "mem_available", lambda: 8 << 30)
    monkeypatch.setattr(memory, "cgroup_room", lambda: None)
    monkeypatch.setattr(memory, "rlimit_room", lambda: None)
    assert memory.budget() == 8 << 30
    monkeypatch.setattr(memory, "cgroup_room", lambda: 3 << 30)
    assert memory.budget() == 3 << 30
    monkeypatch.setattr(memory, "rlimit_room", lambda: 1 << 30)
    assert memory.budget() == 1 << 30
    monkeypatch.setenv(memory.ENV, "5G")           # the override replaces the detection
    assert memory.budget() == 5 << 30


def test_real_sources_are_sane():
    avail = memory.mem_available()
    assert avail is None or 0 < avail < 1 << 50
    room = memory.rlimit_room()
    assert room is None or room >= 0
    b = memory.budget()
    assert b is None or b <= (avail if avail is not None else b)


def test_rlimit_room_follows_rlimit_as():
    """The child sets RLIMIT_AS to its VmSize + 300 MB: the room is about 300 MB."""
    code = ("import resource; from ellipslepc import memory as m; vs = m._vm('VmSize');"
            "resource.setrlimit(resource.RLIMIT_AS, (vs + 300 * 2**20, resource.RLIM_INFINITY));"
            "print(m.rlimit_room(), m.budget())")
    p = subprocess.run([PY, "-c", code], capture_output=True, text=True, env=_env(), timeout=60)
    assert p.returncode == 0, p.stderr
    room, b = (int(x) for x in p.stdout.split())
    assert 0.6 * 300 * 2**20 < room <= memory.RLIMIT_FRACTION * 300 * 2**20 and b <= room


def test_check_message_is_one_line(monkeypatch):
    monkeypatch.setenv(memory.ENV, "1G")
    memory.check("x", 0.99 * 2**30)
    with pytest.raises(MemoryError) as e:
        memory.check("modes of /g", 3.5 * 2**30)
    msg = str(e.value)
    assert msg == ("out of memory: modes of /g needs about 3.50 GiB, 1.00 GiB available "
                   "(set ELLIPSLEPC_MEMORY_LIMIT to override)")


def test_models_grow_and_match_the_measured_points():
    """Monotone in N; the dense model within the measured 36-52 bytes per n^2 (x 1.25)."""
    for f in (memory.estimate_relax, memory.estimate_pack, memory.estimate_matrix,
              memory.estimate_quartic):
        for dim in (2, 3):
            v = [f(N, dim) for N in (100, 1000, 10**4, 10**5, 10**6)]
            assert all(b > a > 0 for a, b in zip(v, v[1:])), (f.__name__, dim, v)
    for dim in (2, 3):
        v = [memory.estimate_modes_slepc(n, dim) for n in (3e3, 3e4, 3e5, 3e6)]
        assert all(b > a for a, b in zip(v, v[1:]))
    # SLEPc 2D N = 984,064 on 2 ranks: 18.3 GB peak RSS (of which ~0.5 GB base)
    v = memory.estimate_modes_slepc(2952192, 2, 100, 2)
    assert 0.8 * 17.8e9 < v < 1.5 * 17.8e9, v / 1e9
    # SLEPc 3D N = 16,000: 2.2 GB
    v = memory.estimate_modes_slepc(80000, 3, 100, 1)
    assert 0.8 * 2.0e9 < v < 2.0 * 2.0e9, v / 1e9
    assert memory.estimate_modes_dense(3000) == spectra.dense_memory(3000) + memory.DENSE_BASE
    # the measured points (peak RSS minus the 175 MiB base of the process), all below the model
    MiB = 2**20
    for est, got in [(memory.estimate_modes_dense(900), 58), (memory.estimate_modes_dense(3000), 394),
                     (memory.estimate_relax(2500), 96), (memory.estimate_relax(5000), 155),
                     (memory.estimate_pack(1024, 2, 1), 61), (memory.estimate_matrix(3e5), 571),
                     (memory.estimate_quartic(3000, 2, 3, 3), 2720),
                     (memory.estimate_modes_slepc(9e4, 2), 666 - 175),
                     (memory.estimate_modes_slepc(12000, 3), 317 - 175)]:
        assert got * MiB < est < 2.0 * got * MiB + 100 * MiB, (est / MiB, got)


# ------------------------------------------------------------------------------ commands

@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from ellipslepc.io import write_packings
    from ellipslepc.core.packing import random_packing
    d = tmp_path_factory.mktemp("mem")
    pk = random_packing(32, 2, 1.5, 0.9, seed=2)
    good = str(d / "good.h5")
    write_packings(good, {"/g": pk})
    modes = str(d / "modes.h5")
    assert run(["modes", good, "--out", modes, "--quiet", "--vectors"])[0] == 0
    cfg = str(d / "s.toml")
    with open(cfg, "w") as fh:
        fh.write('name = "m"\n[study]\ndims = [2]\nN = [16]\nalpha = [1.5]\ndphi = [1e-4]\n'
                 'samples = 1\nquartic = false\n')
    return dict(d=str(d), good=good, pk=pk, modes=modes, cfg=cfg)


def _cases(f, out):
    """(name, args, estimate in bytes) of every command on the small inputs."""
    pk = f["pk"]
    n = pk.N * pk.d_f
    from ellipslepc.studies import config as study_config
    cfg, _ = study_config.load_config(f["cfg"])
    return [
        ("pack", ["pack", "--n", "16", "--dphi", "1e-4", "--out", out, "--quiet"],
         memory.estimate_pack(16, 2, 1)),
        ("matrix", ["matrix", f["good"], "--out", out[:-3] + ".npz"],
         memory.estimate_matrix(pk.N, 2)),
        ("modes dense", ["modes", f["good"], "--out", out, "--quiet", "--solver", "dense"],
         memory.estimate_modes_dense(n)),
        ("modes slepc", ["modes", f["good"], "--out", out, "--quiet", "--solver", "slepc",
                         "--nev", "5"], memory.estimate_modes_slepc(n, 2, 5)),
        ("quartic", ["quartic", f["good"], "--modes-file", f["modes"], "--out", out, "--quiet",
                     "--modes", "3", "--deltas", "1e-4", "--network", "fixed"],
         memory.estimate_quartic(pk.N, 2, 1, 1, 1)),
        ("study", ["study", f["cfg"], "--out", out, "--no-figures", "--quiet"],
         study_config.estimate_study(cfg)),
    ]


def _listing(d):
    return sorted(os.listdir(d))


@pytest.mark.parametrize("k", range(6), ids=["pack", "matrix", "modes-dense", "modes-slepc",
                                             "quartic", "study"])
def test_each_command_refuses_just_past_its_limit_and_runs_just_under(files, tmp_path,
                                                                      monkeypatch, k):
    out = str(tmp_path / "out.h5")
    name, args, need = _cases(files, out)[k]
    assert need > 0
    monkeypatch.setenv(memory.ENV, str(int(need * 0.98)))
    rc, so, se = run(args)
    lines = se.strip().splitlines()
    assert rc == 1, (name, se)
    assert len(lines) == 1 and lines[0].startswith("ellipslepc: out of memory: "), lines
    assert "needs about" in lines[0] and memory.ENV in lines[0] and "Traceback" not in se
    assert os.listdir(tmp_path) == [], os.listdir(tmp_path)          # nothing written
    monkeypatch.setenv(memory.ENV, str(int(need * 1.02)))
    rc, so, se = run(args)
    assert rc == 0, (name, se)
    assert os.listdir(tmp_path)


def test_figures_refuses_a_results_file_that_does_not_fit(files, tmp_path, monkeypatch):
    res = str(tmp_path / "r.h5")
    assert run(["study", files["cfg"], "--out", res, "--no-figures", "--quiet"])[0] == 0
    monkeypatch.setenv(memory.ENV, "10M")
    figs = str(tmp_path / "figs")
    rc, so, se = run(["figures", res, "--out", figs, "--quiet"])
    assert rc == 1 and len(se.strip().splitlines()) == 1 and "out of memory: figures" in se
    assert not os.path.exists(figs) and sorted(os.listdir(tmp_path)) == ["r.h5"]


def test_check_relax_for_cmd_relax(files, monkeypatch):
    from ellipslepc.io import read_packings
    packs = read_packings(files["good"])
    need = memory.estimate_relax(32, 2)
    monkeypatch.setenv(memory.ENV, str(int(need * 1.01)))
    memory.check_relax(packs)
    monkeypatch.setenv(memory.ENV, str(int(need * 0.99)))
    with pytest.raises(MemoryError, match=r"relax of /g \(N = 32, 2D\) needs about"):
        memory.check_relax(packs)
    memory.check_relax({})


def test_dense_path_routes_through_memory_budget(files, monkeypatch):
    n = files["pk"].N * 3
    monkeypatch.setenv(memory.ENV, str(spectra.dense_memory(n) - 1))
    with pytest.raises(MemoryError, match="--solver slepc"):
        spectra.analyse(files["pk"], solver="dense")


def test_mumps_analysis_estimate_refuses_before_the_factorisation(files, monkeypatch):
    """The MUMPS analysis (INFOG(17)) without the numerical factorisation: INFOG(29) = 0."""
    from ellipslepc.linalg import slepc as slepcsolve
    from ellipslepc.spectra import slepc as sps
    from ellipslepc.core.packing import random_packing
    op = sps.operator_from_packing(random_packing(3000, 2, 1.5, 0.9, seed=3), "M")
    mx, total = slepcsolve.mumps_memory_estimate(op.A)
    assert 0 < mx <= total
    monkeypatch.setenv(memory.ENV, "100G")
    assert slepcsolve.check_factor_memory(op.A) is None            # far below: not even run
    assert slepcsolve.check_factor_memory(op.A, force=True) == pytest.approx(1.1 * total * 2**20)
    monkeypatch.setenv(memory.ENV, str(int(total * 2**20)))         # 1.1 x INFOG(17) > budget
    with pytest.raises(MemoryError, match=r"MUMPS analysis estimate INFOG\(17\)"):
        slepcsolve.check_factor_memory(op.A, force=True)


@pytest.fixture(scope="module")
def op3000():
    from ellipslepc.spectra import slepc as sps
    from ellipslepc.core.packing import random_packing
    return sps.operator_from_packing(random_packing(3000, 2, 1.5, 0.9, seed=3), "M")


def test_mumps_analysis_predicts_the_factor_it_then_makes(op3000):
    """INFOG(20) from the analysis alone equals INFOG(29) of the real factorisation to 2% (only
    delayed pivots could add entries); the out-of-core estimate is below the in-core one."""
    from ellipslepc.linalg import slepc as slepcsolve
    a = slepcsolve.mumps_analysis(op3000.A)
    assert a["ordering"] in (0, 2, 3, 4, 5, 6) and a["flops"] > 0
    assert 0 < a["ooc_mb_total"] < a["mb_total"] and 0 < a["mb_max"] <= a["mb_total"]
    res = slepcsolve.lowest_modes(op3000.A, 4, deflation=op3000.deflation, vectors=False)
    assert res.stats["infog29_factor_entries"] == pytest.approx(a["factor_entries"], rel=0.02)


# ------------------------------------------------------------------------------ a real limit

@pytest.mark.skipif(shutil.which("prlimit") is None, reason="no prlimit")
def test_real_rlimit_as_without_override(tmp_path):
    """prlimit --as (no ELLIPSLEPC_MEMORY_LIMIT): the dense path of 2D N = 1500 (n = 4500,
    model 0.97 GB; measured VmPeak 1.5 GB) under a 1.4 GiB address space is refused by the
    check (room counted at RLIMIT_FRACTION) with one line, status 1, at once; and `random --n 2e8` (no model, ~30 GB
    of arrays) meets numpy's MemoryError: one line, status 1 as well, nothing written."""
    from ellipslepc.io import write_packings
    from ellipslepc.core.packing import random_packing
    src = str(tmp_path / "p.h5")
    write_packings(src, {"/g": random_packing(1500, 2, 1.5, 0.9, seed=1)})
    out = str(tmp_path / "m.h5")
    p = subprocess.run(["prlimit", f"--as={int(1.4 * 2**30)}", PY, "-m", "ellipslepc", "modes", src,
                        "--out", out, "--solver", "dense", "--quiet"], capture_output=True,
                       text=True, env=_env(), timeout=120)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 1 and len(lines) == 1, p.stderr[-500:]
    assert "out of memory: the dense path" in lines[0] and "needs about" in lines[0]
    assert not os.path.exists(out)
    p = subprocess.run(["prlimit", f"--as={int(1.0 * 2**30)}", PY, "-m", "ellipslepc", "random",
                        "--n", "200000000", "--out", out], capture_output=True, text=True,
                       env=_env(), timeout=120)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 1 and len(lines) == 1 and "out of memory" in lines[0], p.stderr[-500:]
    assert sorted(os.listdir(tmp_path)) == ["p.h5"]
