"""Numba's cache per source version (ellipslepc.jitcache): a kernel whose callee changed in
another file must not be loaded from the cache."""
import os
import shutil
import subprocess
import sys

from ellipslepc import jitcache


def copy_package(tmp_path):
    dst = tmp_path / "ellipslepc"
    shutil.copytree(jitcache.PACKAGE, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def test_the_digest_follows_every_kernel_source_and_nothing_else(tmp_path):
    root = copy_package(tmp_path)
    names = {str(p.relative_to(root)) for p in jitcache.kernel_sources(root)}
    # the Hessian fill (mechanics) calls the contact derivatives of core.geometry
    assert {"core/geometry.py", "mechanics/assembly.py", "relax/fire.py"} <= names
    assert "cli/info.py" not in names
    d0 = jitcache.source_digest(root)
    assert d0 == jitcache.source_digest(jitcache.PACKAGE)      # the copy is this version
    with open(root / "cli" / "info.py", "a") as f:             # no kernel in it
        f.write("\n# an edit\n")
    assert jitcache.source_digest(root) == d0
    with open(root / "core" / "geometry.py", "a") as f:        # the callee of a kernel
        f.write("\n# an edit\n")
    d1 = jitcache.source_digest(root)
    assert d1 != d0
    (root / "core" / "geometry.py").rename(root / "core" / "geometry2.py")
    assert jitcache.source_digest(root) not in (d0, d1)        # the path counts too


def child_cache_dir(env):
    code = "import ellipslepc, numba; print(numba.config.CACHE_DIR)"
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    return p.stdout.strip()


def test_the_package_points_numba_at_its_version_directory(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "base"))
    env.pop("ELLIPSLEPC_NUMBA_CACHE", None)
    assert child_cache_dir(env) == os.path.join(str(tmp_path / "base"),
                                                jitcache.PREFIX + jitcache.source_digest())
    env.pop("NUMBA_CACHE_DIR")
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    assert child_cache_dir(env) == os.path.join(str(tmp_path / "xdg"), "ellipslepc", "numba",
                                                jitcache.PREFIX + jitcache.source_digest())
    env.update(NUMBA_CACHE_DIR=str(tmp_path / "base"), ELLIPSLEPC_NUMBA_CACHE="off")
    assert child_cache_dir(env) == str(tmp_path / "base")     # Numba's own setting


JAM = ("from ellipslepc.relax import jam\n"
       "for dim, N in ((2, 16), (3, 24)):\n"
       "    jam(N, dim, 1.2, dphis=(1e-4,), seed=1)\n")


def test_a_second_process_loads_every_kernel_from_the_cache():
    """A jam (FIRE, Newton's assembly, the neighbour lists) in a new process compiles nothing
    that an earlier process compiled.  A kernel of a factory that calls another kernel of it
    (FIRE's step calls its move) used to hash a random per-process identity into its cache key
    (jitcache.name_kernels), so every process compiled FIRE's loop again."""
    env = dict(os.environ, NUMBA_DEBUG_CACHE="1", NUMBA_NUM_THREADS="1")
    env.pop("ELLIPSLEPC_NUMBA_CACHE", None)
    runs = [subprocess.run([sys.executable, "-c", JAM], env=env, capture_output=True, text=True,
                           timeout=900) for _ in range(2)]
    for p in runs:
        assert p.returncode == 0, p.stderr[-2000:]
    saved = [line for line in runs[1].stdout.splitlines() + runs[1].stderr.splitlines()
             if "data saved" in line]
    assert saved == [], saved
