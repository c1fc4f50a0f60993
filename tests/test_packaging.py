"""The package installs like one (issue 17, item 4): `python -m build` gives an sdist and a wheel;
the wheel installs into a fresh venv that sees the system petsc4py/slepc4py, and there the
console script and `python -m ellipslepc` print the version the wheel was built with and run a
small pack + modes alike."""
from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile

import pytest

from ellipslepc.version import __version__

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SYSPY = os.environ.get("ELLIPSLEPC_PYTHON", "/usr/bin/python3")


def _run(cmd, **kw):
    return subprocess.run(cmd, capture_output=True, text=True, timeout=kw.pop("timeout", 900),
                          **kw)


@pytest.fixture(scope="module")
def dist(tmp_path_factory):
    pytest.importorskip("build")
    out = tmp_path_factory.mktemp("dist")
    src = tmp_path_factory.mktemp("src") / "ellipslepc"
    # build from a copy of the working tree as git sees it (no .venv, caches or outputs)
    files = _run(["git", "-C", ROOT, "ls-files", "--cached", "--others", "--exclude-standard"]
                 ).stdout.split()
    if not files:
        pytest.skip("not a git checkout")
    for f in files:
        p = src / f
        p.parent.mkdir(parents=True, exist_ok=True)
        if os.path.isfile(os.path.join(ROOT, f)):
            shutil.copy2(os.path.join(ROOT, f), p)
    r = _run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(src)])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out


def test_build_gives_an_sdist_and_a_wheel_with_the_package(dist):
    (sdist,) = glob.glob(str(dist / "*.tar.gz"))
    (wheel,) = glob.glob(str(dist / "*.whl"))
    assert os.path.basename(wheel).startswith(f"ellipslepc-{__version__}-")
    assert os.path.basename(sdist) == f"ellipslepc-{__version__}.tar.gz"
    names = zipfile.ZipFile(wheel).namelist()
    for mod in ("ellipslepc/core/geometry.py", "ellipslepc/cli/main.py",
                "ellipslepc/spectra/slepc.py", "ellipslepc/studies/figures.py"):
        assert mod in names
    entry = [n for n in names if n.endswith("entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(entry[0]).decode()
    assert "ellipslepc = ellipslepc.cli:main" in text


@pytest.fixture(scope="module")
def installed(dist, tmp_path_factory):
    """A fresh venv (system site packages, as a cluster user would make one) with the wheel."""
    if not os.path.exists(SYSPY):
        pytest.skip("no system python3")
    (wheel,) = glob.glob(str(dist / "*.whl"))
    tmp = tmp_path_factory.mktemp("fresh")
    venv = tmp / "venv"
    r = _run([SYSPY, "-m", "venv", "--system-site-packages", str(venv)])
    assert r.returncode == 0, r.stderr
    py = str(venv / "bin" / "python")
    # the Debian petsc4py/slepc4py live outside sys.path: the same .pth file ./run writes
    pth = os.path.join(sysconfig.get_paths()["purelib"], "ellipslepc-debian-petsc.pth")
    there = _run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout
    if os.path.exists(pth):
        shutil.copy(pth, os.path.join(there.strip(), os.path.basename(pth)))
    r = _run([py, "-m", "pip", "install", "-q", "--disable-pip-version-check", wheel, "numpy<2"])
    assert r.returncode == 0, r.stderr[-3000:]
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1",
               NUMBA_CACHE_DIR=str(tmp / "numba"), PYTHONPATH="")
    return dict(venv=venv, py=py, script=str(venv / "bin" / "ellipslepc"), env=env, tmp=tmp)


def test_wheel_installs_into_a_fresh_venv(installed):
    py, script, env, tmp = (installed[k] for k in ("py", "script", "env", "tmp"))
    a = _run([script, "--version"], env=env, cwd=str(tmp))
    b = _run([py, "-m", "ellipslepc", "--version"], env=env, cwd=str(tmp))
    assert a.returncode == b.returncode == 0
    assert a.stdout.strip() == b.stdout.strip() == f"ellipslepc {__version__}"
    # the installed package, not the checkout, and it sees petsc4py / slepc4py
    r = _run([py, "-c", "import ellipslepc, petsc4py, slepc4py; print(ellipslepc.__file__)"],
             env=env, cwd=str(tmp))
    assert r.returncode == 0, r.stderr[-2000:]
    assert str(installed["venv"]) in r.stdout
    # the same one-line refusal from both entry points
    a = _run([script, "info", str(tmp / "missing.h5")], env=env, cwd=str(tmp))
    b = _run([py, "-m", "ellipslepc", "info", str(tmp / "missing.h5")], env=env, cwd=str(tmp))
    assert a.returncode == b.returncode == 2 and a.stderr == b.stderr
    assert len(a.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_installed_wheel_runs_pack_and_modes(installed):
    """A small pack + modes from the installed wheel (slow: Numba compiles its kernels anew)."""
    py, script, env, tmp = (installed[k] for k in ("py", "script", "env", "tmp"))
    p = tmp / "p.h5"
    r = _run([script, "pack", "--n", "16", "--alpha", "1.5", "--dphi", "1e-4", "--seed", "2",
              "--out", str(p), "--quiet"], env=env, cwd=str(tmp))
    assert r.returncode == 0, r.stderr[-2000:]
    r = _run([py, "-m", "ellipslepc", "modes", str(p), "--out", str(tmp / "m.h5"), "--quiet"],
             env=env, cwd=str(tmp))
    assert r.returncode == 0, r.stderr[-2000:]
