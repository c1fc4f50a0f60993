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


# A factory of one kernel per dimension, as potential, assembly and FIRE have, and a caller of
# both variants: written to a file so that Numba caches it.  TOY_NAMED=0 leaves out
# name_kernels (how the package's factories were before).
TOY = '''
import os
import numpy as np
from numba import njit
from ellipslepc import jitcache


def make(d):
    @njit(cache=True)
    def scale(x):
        out = np.empty_like(x)
        for k in range(x.shape[0]):
            out[k] = x[k] * d
        return out
    if os.environ.get("TOY_NAMED") == "1":
        jitcache.name_kernels(locals(), f"toy.{d}d")
    return scale


K2 = make(2)
K3 = make(3)


@njit(cache=True)
def both(x):
    return K2(x)[0], K3(x)[0]
'''


def toy_runs(tmp_path, named):
    """Three processes over one fresh cache: the 3D variant alone, the 2D variant alone (each
    the first compile of its process), then a caller of both.  Returns what the caller got."""
    (tmp_path / "toy.py").write_text(TOY)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / f"cache{named}"),
               TOY_NAMED=str(int(named)), PYTHONPATH=os.pathsep.join(
                   [str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    env.pop("ELLIPSLEPC_NUMBA_CACHE", None)
    out = []
    for code in ("toy.K3(np.ones(2))", "toy.K2(np.ones(2))", "print(*toy.both(np.ones(2)))"):
        p = subprocess.run([sys.executable, "-c", f"import numpy as np, toy; {code}"], env=env,
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        out.append(p.stdout.split())
    return [float(x) for x in out[-1]]


def test_the_2d_and_3d_kernels_of_a_factory_never_share_a_compiled_symbol(tmp_path):
    """Numba names a compiled function by its qualified name, a per-process counter and its
    argument types, so the 2D and 3D kernels of one factory, compiled first in two processes,
    get the same symbol, and a caller of both, compiled over the cache, runs one body for both
    (the finite-size study's null-space count after a 3D task saw a contact Jacobian of 1e15).
    With name_kernels (the variant in the qualified name) each keeps its own: 2 and 3.  Without
    it (TOY_NAMED=0) this Numba (0.68.1) gives 3 and 3 (checked)."""
    assert toy_runs(tmp_path, named=True) == [2.0, 3.0]


def test_every_factory_variant_has_its_own_name_and_cache_file():
    """The package's kernel factories (the pair loop, the Hessian rows, FIRE) name their 2D and
    3D kernels apart (name_kernels), so the two never share a symbol or a cache index."""
    from numba.core.dispatcher import Dispatcher
    from ellipslepc.mechanics import assembly, potential
    from ellipslepc.relax import fire
    pairs = [(potential._eval_chunk_2d, potential._eval_chunk_3d),
             (assembly._fill_rows_2d, assembly._fill_rows_3d)]
    pairs += [(fire._FIRE[2], fire._FIRE[3]), (fire._MD[2], fire._MD[3])]
    pairs += [(fire._PARTS[2][k], fire._PARTS[3][k]) for k in fire._PARTS[2]
              if isinstance(fire._PARTS[2][k], Dispatcher)]
    assert len(pairs) > 10
    for a, b in pairs:
        assert a.py_func.__qualname__ != b.py_func.__qualname__
        assert a._cache._cache_file._index_name != b._cache._cache_file._index_name
    names = [f.py_func.__qualname__ for ab in pairs for f in ab]
    assert len(set(names)) == len(names)


RACE = '''
import multiprocessing as mp
import sys


def worker(path, w, n, barrier):
    import ellipslepc.jitcache  # noqa: F401  (locks Numba's cache saves)
    from numba.core.caching import IndexDataCacheFile
    f = IndexDataCacheFile(path, "f", ("stamp", 1))
    barrier.wait()
    for k in range(n):
        f.save(("key", w, k), ("data", w, k))


if __name__ == "__main__":
    path = sys.argv[1]
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(4)
    ps = [ctx.Process(target=worker, args=(path, w, 25, barrier)) for w in range(4)]
    for p in ps:
        p.start()
    for p in ps:
        p.join()
    assert all(p.exitcode == 0 for p in ps)
    from numba.core.caching import IndexDataCacheFile
    f = IndexDataCacheFile(path, "f", ("stamp", 1))
    print(sum(f.load(("key", w, k)) != ("data", w, k) for w in range(4) for k in range(25)))
'''


def test_processes_saving_to_one_cache_index_at_once_lose_no_entry(tmp_path):
    """Four processes save 25 entries each into one Numba cache index at the same moment (as
    MPI ranks or test workers compiling one kernel): every entry is there afterwards and loads
    its own data.  Numba's own save (read the index, add, write back, no lock) lost or mixed up
    18, 23 and 63 of the 100 in three runs; jitcache.lock_cache_saves serialises them."""
    (tmp_path / "race.py").write_text(RACE)
    (tmp_path / "cache").mkdir()
    p = subprocess.run([sys.executable, str(tmp_path / "race.py"), str(tmp_path / "cache")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert jitcache.LOCKED
    assert int(p.stdout.split()[-1]) == 0
