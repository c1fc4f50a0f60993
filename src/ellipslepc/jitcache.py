"""Where Numba keeps the package's compiled kernels: one directory per version of their sources.

Contract: importing this module (the package's ``__init__`` does so before any kernel is
defined) points ``numba.config.CACHE_DIR`` at ``BASE/ellipslepc-<digest>``, where BASE is
``$NUMBA_CACHE_DIR`` if set (``./run`` sets it to the checkout's ``.numba_cache``), else
``$XDG_CACHE_HOME/ellipslepc/numba`` (``~/.cache/ellipslepc/numba``), and <digest> is
:func:`source_digest` of the package.  ``ELLIPSLEPC_NUMBA_CACHE=off`` leaves Numba's own
setting alone.  :func:`name_kernels` gives the kernels of a factory (closures) names of
their own per variant, so that a 2D and a 3D kernel never share a compiled symbol, and fixed
identities, so that Numba's cache finds them again in a new process; :func:`lock_cache_saves`
(called on import) makes Numba's saves into one index file one at a time across processes.

Why: Numba checks a cached function against its own file only.  A kernel whose callees live in
another file (assembly's Hessian fill calls core's contact derivatives) is loaded from the cache
unchanged after those callees are edited, so a pulled or edited contact function would leave
H and M computed by the old one (docs/robustness.md, "Numba's cache").  Every source of the
package that mentions numba enters the digest, so any change to a kernel or to what it calls
gives a fresh directory, compiled once; editing a module without kernels keeps the cache.
"""
from __future__ import annotations

import functools
import hashlib
import os
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parent
#: name prefix of the per-digest directories under the cache base
PREFIX = "ellipslepc-"


def _kernel_texts(root):
    """(path, bytes) of the package's .py files under `root` that mention numba (the only ones
    a kernel can call into), in a fixed order; each file is read once."""
    for p in sorted(pathlib.Path(root).rglob("*.py")):
        data = p.read_bytes()
        if b"numba" in data:
            yield p, data


def kernel_sources(root=PACKAGE):
    """The paths of the package's .py files that mention numba, in a fixed order."""
    return [p for p, _ in _kernel_texts(root)]


def source_digest(root=PACKAGE):
    """A 16-hex-digit digest of the path (relative to `root`) and contents of every kernel
    source (kernel_sources) and of numba's version."""
    import numba
    h = hashlib.sha256(numba.__version__.encode())
    for p, data in _kernel_texts(root):
        h.update(str(p.relative_to(root)).encode() + b"\0")
        h.update(data + b"\0")
    return h.hexdigest()[:16]


def cache_base(environ=os.environ):
    """$NUMBA_CACHE_DIR, else $XDG_CACHE_HOME/ellipslepc/numba (default ~/.cache)."""
    base = environ.get("NUMBA_CACHE_DIR")
    if base:
        return base
    xdg = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(xdg, "ellipslepc", "numba")


def configure(environ=os.environ):
    """Point numba.config.CACHE_DIR at this source version's directory (module contract);
    returns it, or None when ELLIPSLEPC_NUMBA_CACHE=off."""
    if environ.get("ELLIPSLEPC_NUMBA_CACHE", "").lower() == "off":
        return None
    import numba
    path = os.path.join(cache_base(environ), PREFIX + source_digest())
    numba.config.CACHE_DIR = path
    return path


def name_kernels(scope, tag):
    """Give every Numba dispatcher in `scope` (a kernel factory's ``locals()``) a name and an
    identity of its own: the qualified name ``<qualname>[<tag>]`` (tag: the factory and its
    variant, such as ``relax.fire.2d``) and the fixed identity ``ellipslepc:<tag>:<name>``.
    Call it in the factory, before any kernel of it is compiled.

    Why the name: the kernels a factory makes for 2D and for 3D are one Python function with
    one qualified name, and they take the same argument types.  Numba names a compiled
    function by its qualified name, a counter that each process starts again, and the argument
    types; two processes that compile the two variants in the same order give them the same
    symbol, and a process that loads both from the cache runs one body for both calls (the
    linker keeps the first definition of a name).  A 2D count after a 3D one in one process
    then saw a contact Jacobian with sum |B| = 1e15 instead of 766 (docs/robustness.md,
    "Numba's cache").  With the variant in the name no two different bodies share a symbol,
    and each variant has its own index file in the cache.

    Why the identity: Numba's cache key of a closure hashes the pickled contents of its cells
    (and, through them, the globals of the functions they hold), and a dispatcher pickles with a
    random identity drawn once per process.  So a factory's kernel that calls another kernel of
    the same factory missed the cache in every new process and was compiled again (a small jam
    in a new process: 8.2 s before, 2.5 s after).  A kernel that a closure calls from another
    module must be reached as a module attribute (``potential.pair_force``, as ``geo.*`` is),
    which pickles by reference.  A dispatcher that has been pickled already keeps its identity;
    a Numba without ``_set_uuid`` (a private method) leaves every identity alone, so such
    kernels are compiled again in each process, as before."""
    from numba.core.dispatcher import Dispatcher
    kernels = [(name, f) for name, f in scope.items() if isinstance(f, Dispatcher)]
    for _, f in kernels:
        f.py_func.__qualname__ = f"{f.py_func.__qualname__}[{tag}]"
        f.enable_caching()      # the cache's file names follow the qualified name
    for name, f in kernels:
        try:
            f._set_uuid(f"ellipslepc:{tag}:{name}")
        except AssertionError:      # pickled before: its identity is fixed already
            continue
        except AttributeError:      # another Numba: compiled in every process, as before
            break


def lock_cache_saves():
    """Make Numba's cache saves one at a time per index file (an exclusive ``flock`` of
    ``<index>.lock`` around ``IndexDataCacheFile.save``); returns whether saves are locked.

    Why: a save reads a function's index, adds its entry with the first free data-file number
    and writes both back, with no lock.  Two processes that compile the same function at once
    (two MPI ranks, two test workers, a job array over one cache) read the same index, so one
    entry is lost or, worse, an entry names the other's data file and a later process loads the
    wrong code.  Four processes saving 25 entries each at once into one index lost or mixed up
    18, 23 and 63 of the 100 in three runs (tests/test_jitcache.py).  Loads need no lock: the index
    and the data files are replaced whole (os.replace).  Where ``flock`` is refused (some
    network file systems), the save goes on unlocked, as Numba's own."""
    try:
        import fcntl
        from numba.core.caching import IndexDataCacheFile
    except ImportError:         # no fcntl (Windows) or another Numba: its own saves
        return False
    save = IndexDataCacheFile.save
    if getattr(save, "ellipslepc_locked", False):
        return True

    @functools.wraps(save)
    def locked_save(self, key, data):
        try:
            fd = os.open(self._index_path + ".lock", os.O_CREAT | os.O_RDWR, 0o644)
        except OSError:
            return save(self, key, data)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError:
                pass
            return save(self, key, data)
        finally:
            os.close(fd)        # and with it the lock

    locked_save.ellipslepc_locked = True
    IndexDataCacheFile.save = locked_save
    return True


CACHE_DIR = configure()
LOCKED = lock_cache_saves()
