"""The one atomic, fsync'd writer every command uses (packings, results, modes, quartic,
figures, report, matrices, XYZ, checkpoints).

Contract: a file is written under a temporary name ``<path>.tmp-<pid>`` in the same directory,
flushed to disk (fsync) and renamed over ``path`` (``os.replace``), then the directory entry is
fsynced.  A crash or a kill leaves the old file or the new one, never a half-written file; a
failed write removes its temporary and raises the OSError (full disk, size limit, read-only
directory).  Temporaries of writers that were killed (SIGKILL, power loss) are removed the next
time the same path is written, when their process no longer exists.

* :func:`atomic_path` -- a context manager yielding the temporary name to write; committed on a
  normal exit, removed on an exception.  ``suffix`` keeps an extension (matplotlib picks the
  format from it).
* :func:`write_bytes`, :func:`write_text` -- a whole file in one call.
* :func:`h5_file` -- an HDF5 file to fill, committed on exit; up to ``IN_MEMORY_MAX`` bytes it
  is built in memory and written with Python's file I/O, so write errors are ordinary OSErrors.
* :func:`temporary_name`, :func:`commit` -- the two primitives, for writers that cannot use a
  context manager (PETSc's collective binary viewer writes on every rank).
* :class:`Staging` / :func:`staged` -- several files written together or not at all (a
  report and its figures): each is written to a temporary (a file next to its target, or a
  staging directory ``<dir>/.tmp-<pid>``), and only when all are written are they renamed into
  place; on any failure every temporary is removed and nothing is replaced.
* :func:`nbytes` -- the size estimate of an HDF5 file holding some arrays.

Once the process has been asked to end (SIGTERM, :mod:`ellipslepc.interrupt`), nothing more is
committed, even where a library swallowed the signal's exception.

No writer here replaces anything that is not a regular file: a directory, FIFO, device, socket
or symbolic link found at the target when a file is committed is left alone (an OSError).
"""
from __future__ import annotations

import errno
import glob
import io as _stdio
import os
import resource
import shutil
import stat
from contextlib import contextmanager
from typing import Iterator, Optional

import h5py
import numpy as np

from .. import interrupt

__all__ = ["IN_MEMORY_MAX", "temporary_name", "commit", "atomic_path", "write_bytes",
           "write_text", "h5_file", "nbytes", "space_check", "remove_stale", "replaceable",
           "fsync_dir", "Staging", "staged"]

# Files up to this size are built in memory and written with plain file I/O: a full disk or
# a file-size limit (ulimit -f) is then a clean OSError.  libhdf5 meeting a write error itself
# fails at close time, and h5py can crash (segfault) while unwinding it.
IN_MEMORY_MAX = 1 << 30


def temporary_name(path: str, pid: Optional[int] = None, suffix: str = "") -> str:
    """``<path>.tmp-<pid><suffix>``: the temporary name of a write of ``path``."""
    return f"{path}.tmp-{os.getpid() if pid is None else int(pid)}{suffix}"


def _fsync(path: str) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def replaceable(path: str) -> None:
    """OSError unless ``path`` is missing or a regular file: a commit never replaces a
    directory, FIFO, device, socket or symbolic link (one made since the command's checks)."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    if not stat.S_ISREG(mode):
        raise OSError(errno.EEXIST, "exists and is not a regular file (not replaced)", path)


def commit(tmp: str, path: str) -> None:
    """Flush ``tmp`` to disk and rename it over ``path`` (then fsync the directory); nothing is
    committed once the process has been asked to end (:func:`ellipslepc.interrupt.check`)."""
    interrupt.check()
    _fsync(tmp)
    replaceable(path)
    os.replace(tmp, path)
    fsync_dir(os.path.dirname(os.path.abspath(path)))


def fsync_dir(directory: str) -> None:
    """Make the renames in ``directory`` durable (POSIX); harmless where unsupported."""
    try:
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def remove_stale(path: str) -> None:
    """Remove ``<path>.tmp-<pid>*`` left by a writer that was killed (SIGKILL, power loss):
    only those whose process no longer exists on this machine."""
    for old in glob.glob(glob.escape(path) + ".tmp-*"):
        pid = old.rsplit(".tmp-", 1)[1].split(".", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            try:
                if os.path.isdir(old) and not os.path.islink(old):
                    shutil.rmtree(old)          # a staging directory (:class:`Staging`)
                else:
                    os.remove(old)
            except OSError:
                pass
        except (PermissionError, OverflowError, OSError):
            pass


@contextmanager
def atomic_path(path: str, suffix: str = "") -> Iterator[str]:
    """Yield a temporary name next to ``path``; commit it over ``path`` when the block ends
    normally, remove it when the block raises (KeyboardInterrupt and SIGTERM included)."""
    path = os.fspath(path)
    remove_stale(path)
    tmp = temporary_name(path, suffix=suffix)
    try:
        yield tmp
        commit(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def space_check(path: str, nbytes: int) -> None:
    """OSError before writing ``nbytes`` to ``path`` if the size limit or the free space is short."""
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if soft != resource.RLIM_INFINITY and nbytes > soft:
        raise OSError(errno.EFBIG, f"{os.strerror(errno.EFBIG)} (needs about {nbytes} bytes, "
                      f"the file size limit is {soft})", path)
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(path)))
    except OSError:
        return
    free = st.f_bavail * st.f_frsize
    if nbytes > free:
        raise OSError(errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} (needs about {nbytes} bytes, "
                      f"{free} free)", path)


def write_bytes(path: str, data) -> None:
    """Write the bytes-like ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        space_check(tmp, len(memoryview(data).cast("B")))
        with open(tmp, "wb") as fh:
            fh.write(data)


def write_text(path: str, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes(path, text.encode("utf-8"))


@contextmanager
def h5_file(path: str, estimate: int, source: Optional[str] = None, **kw) -> Iterator[h5py.File]:
    """An HDF5 file to fill; when the block ends normally it is committed over ``path``.

    ``estimate``: its size in bytes (:func:`nbytes`), checked against the free space first.
    ``source``: start from a copy of this file (append).  ``kw`` go to ``h5py.File``."""
    path = os.fspath(path)
    with atomic_path(path) as tmp:
        if source is not None:
            estimate += os.path.getsize(source)
        space_check(tmp, estimate)
        if estimate <= IN_MEMORY_MAX:
            if source is not None:
                with open(source, "rb") as fh:
                    buf = _stdio.BytesIO(fh.read())
                f = h5py.File(buf, "a", **kw)
            else:
                buf = _stdio.BytesIO()
                f = h5py.File(buf, "w", **kw)
            with f:
                yield f
            with open(tmp, "wb") as fh:
                fh.write(buf.getbuffer())
        else:
            if source is not None:
                shutil.copyfile(source, tmp)
            with h5py.File(tmp, "a" if source is not None else "w", **kw) as f:
                yield f


class Staging:
    """Files written together or not at all: :meth:`file` and :meth:`directory` hand out
    temporaries to write; :meth:`commit` renames every one into place (after all were written),
    :meth:`abort` removes them all.  Use through :func:`staged`."""

    def __init__(self):
        self.files = []    # (tmp, path)
        self.dirs = []     # (stage, directory, created)

    def file(self, path: str, suffix: str = "") -> str:
        """The temporary name to write ``path`` to (``<path>.tmp-<pid><suffix>``)."""
        path = os.fspath(path)
        remove_stale(path)
        tmp = temporary_name(path, suffix=suffix)
        self.files.append((tmp, path))
        return tmp

    def directory(self, directory: str) -> str:
        """A fresh staging directory ``<directory>/.tmp-<pid>`` (``directory`` is made if
        missing); every file written into it is moved into ``directory`` on commit."""
        directory = os.fspath(directory)
        created = not os.path.isdir(directory)
        os.makedirs(directory, exist_ok=True)
        base = os.path.join(directory, "")
        remove_stale(base)
        stage = temporary_name(base)
        if os.path.isdir(stage):
            shutil.rmtree(stage)
        self.dirs.append((stage, directory, created))
        os.mkdir(stage)
        return stage

    def target(self, staged_path: str) -> str:
        """Where a file written into a staging directory goes on commit."""
        for stage, directory, _ in self.dirs:
            if os.path.dirname(os.path.abspath(staged_path)) == os.path.abspath(stage):
                return os.path.join(directory, os.path.basename(staged_path))
        return staged_path

    def _moves(self):
        moves = []
        for stage, directory, _ in self.dirs:
            for name in sorted(os.listdir(stage)):
                if ".tmp-" not in name:
                    moves.append((os.path.join(stage, name), os.path.join(directory, name)))
        return moves + [(t, p) for t, p in self.files if os.path.exists(t)]

    def commit(self) -> None:
        interrupt.check()
        moves = self._moves()
        for tmp, path in moves:           # everything is on disk before anything is replaced
            _fsync(tmp)
            replaceable(path)
        for tmp, path in moves:
            os.replace(tmp, path)
        for stage, directory, _ in self.dirs:
            shutil.rmtree(stage, ignore_errors=True)
        for d in {os.path.dirname(os.path.abspath(p)) for _, p in moves}:
            fsync_dir(d)

    def abort(self) -> None:
        for tmp, _ in self.files:
            try:
                os.remove(tmp)
            except OSError:
                pass
        for stage, directory, created in self.dirs:
            shutil.rmtree(stage, ignore_errors=True)
            if created:
                try:
                    os.rmdir(directory)        # only if this command made it and it is empty
                except OSError:
                    pass


@contextmanager
def staged() -> Iterator[Staging]:
    """A :class:`Staging`: committed when the block ends normally, aborted (every temporary
    removed, nothing replaced) when it raises, KeyboardInterrupt and SIGTERM included."""
    s = Staging()
    try:
        yield s
        s.commit()
    except BaseException:
        s.abort()
        raise


def nbytes(arrays) -> int:
    """Rough size of an HDF5 file holding ``arrays``: data plus per-dataset overhead."""
    return sum(int(np.asarray(a).nbytes) + 4096 for a in arrays) + 65536
