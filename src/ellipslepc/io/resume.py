"""The one checkpoint/resume mechanism of every long command (pack, relax, study).

Contract: the resume state of a command writing ``OUT`` lives next to it, in documented places
that users' scripts rely on (docs/packing.md, "Progress and resume"; docs/studies.md):

* ``OUT.parts/`` (:class:`PartsDir`) -- a parameter manifest ``params.json`` and one shard per
  finished unit of work (a seed of ``pack``, a task of ``study``) plus in-progress state
  checkpoints.  A rerun of the same command with a matching manifest skips the finished shards;
  when everything is done the shards are merged into ``OUT`` and the directory is removed.
* ``OUT.ckpt`` (``relax``) and the ``PREFIX.*.ckpt`` files of the jamming protocol -- one file
  each, rewritten atomically (:func:`save_state` for arrays, the packing writer for packings).
* ``OUT.lock`` (:class:`RunLock`) -- an exclusive kernel lock (``flock``) held for the whole
  run, so that a second run on the same OUT refuses at once instead of "resuming" work in
  progress; the kernel releases it when the process dies (kill -9, a Slurm requeue), so a
  resume is never blocked by a dead run.  The slices of a study share OUT: each holds a shared
  lock on ``OUT.lock`` and an exclusive one on its own ``OUT.parts/slice<K>of<M>.lock``.

Every file here is written through :mod:`ellipslepc.io.atomic`, so a kill at any moment leaves
either the previous state or the new one.
"""
from __future__ import annotations

import dataclasses
import errno
import fcntl
import json
import os
import re
import shutil
import stat
from typing import Dict, Iterable, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..errors import EllipslepcError, InputError
from . import atomic
from .packings import read_packings, write_packings
from .results import packing_digest

__all__ = ["ResumeError", "LockedError", "RunLock", "lock_path", "PartsDir", "PackingCheckpoint",
           "save_state", "load_state"]


class ResumeError(InputError):
    """Resume state (``OUT.parts/``) that is not an interrupted run of this command with these
    parameters: the message says what to remove (exit status 2, nothing done)."""


class LockedError(EllipslepcError):
    """Another run holds the lock of this output (exit status 1, nothing done)."""

    exit_status = 1


LOCK_TAG = b"ellipslepc run lock\n"


def lock_path(out: str) -> str:
    """The lock file of a run writing ``out``: ``OUT.lock`` next to it."""
    return os.fspath(out) + ".lock"


class RunLock:
    """An exclusive (or, ``shared=True``, shared) ``flock`` on the file ``path``, held from
    :meth:`acquire` to :meth:`release` (a context manager).  A lock that is taken raises
    :class:`LockedError` at once, naming the holder's pid.  The kernel drops the lock when the
    process dies, so a run after kill -9 takes it again.

    The file is this package's own: it holds ``LOCK_TAG`` and the holder's pid; an existing
    file with other content, or one that is not a regular file, is refused (ResumeError) and
    never touched.  The last holder removes it on release (while still holding it
    exclusively; a run that opened the removed file sees that and opens the new one)."""

    def __init__(self, path: str, shared: bool = False, what: Optional[str] = None):
        self.path = os.fspath(path)
        self.shared = bool(shared)
        self.what = what or self.path
        self.fd: Optional[int] = None

    def _holder(self, fd) -> str:
        try:
            text = os.pread(fd, 256, 0).decode("utf-8", "replace")
        except OSError:
            return ""
        for line in text.splitlines():
            if line.startswith("pid "):
                return f" (pid {line[4:].split()[0]})"
        return ""

    def acquire(self) -> "RunLock":
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        for _ in range(100):
            try:
                fd = os.open(self.path, flags, 0o644)
            except OSError as e:
                if e.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO):
                    raise ResumeError(f"{self.path} is not a regular file (the lock of "
                                      f"{self.what}); remove it") from None
                raise
            try:
                st = os.fstat(fd)
                if not stat.S_ISREG(st.st_mode):
                    raise ResumeError(f"{self.path} is not a regular file (the lock of "
                                      f"{self.what}); remove it")
                try:
                    fcntl.flock(fd, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX)
                                | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise LockedError(f"{self.what} is in use by another run{self._holder(fd)}"
                                      f" (lock {self.path}); wait until it ends") from None
                try:
                    now = os.stat(self.path, follow_symlinks=False)
                except FileNotFoundError:
                    now = None
                if now is None or (now.st_dev, now.st_ino) != (st.st_dev, st.st_ino):
                    os.close(fd)        # its last holder removed it meanwhile: open the new one
                    fd = None
                    continue
                head = os.pread(fd, len(LOCK_TAG), 0)
                if head and head != LOCK_TAG:
                    raise ResumeError(f"{self.path} exists and is not a lock file of "
                                      f"ellipslepc; remove it or choose another output")
                if not self.shared:
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, LOCK_TAG + f"pid {os.getpid()}\n".encode(), 0)
                elif not head:
                    os.pwrite(fd, LOCK_TAG, 0)
            except BaseException:
                if fd is not None:
                    os.close(fd)
                raise
            self.fd = fd
            return self
        raise LockedError(f"{self.what}: could not take the lock {self.path}")

    def release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is None:
            return
        try:
            alone = True
            if self.shared:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    alone = False          # other slices still hold it: they remove it
            if alone:
                try:
                    st, now = os.fstat(fd), os.stat(self.path, follow_symlinks=False)
                    if (st.st_dev, st.st_ino) == (now.st_dev, now.st_ino):
                        os.unlink(self.path)
                except OSError:
                    pass
        finally:
            os.close(fd)

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


#: names every parts directory may hold besides its manifest and shards: temporaries of the
#: atomic writer (``*.tmp-<pid>*``) and the locks of the slices of a study (``*.lock``)
_ALWAYS = (r".*[.]tmp-[0-9]+.*", r"[^/]*[.]lock")


class PartsDir:
    """``OUT.parts/``: the manifest and shards of an interrupted (or running) command.

    ``command`` names the command that owns it ("pack", "study"), ``shards`` the regular
    expressions of the file names it keeps there.  :meth:`check` decides whether a run resumes:
    only when the directory holds a manifest of the same command with the same parameters;
    anything else found there is refused (:class:`ResumeError`, saying what to remove)."""

    MANIFEST = "params.json"

    def __init__(self, out: str, command: Optional[str] = None, shards: Sequence[str] = ()):
        self.out = os.fspath(out)
        self.path = self.out + ".parts"
        self.manifest_path = os.path.join(self.path, self.MANIFEST)
        self.command = command
        self._names = re.compile("|".join(f"(?:{p})" for p in (self.MANIFEST.replace(".", "[.]"),)
                                          + tuple(shards) + _ALWAYS) + "$")

    def exists(self) -> bool:
        return os.path.isdir(self.path)

    def _who(self) -> str:
        return f"`ellipslepc {self.command}`" if self.command else "this command"

    def read_manifest(self) -> Optional[dict]:
        """The manifest, or None when there is none (ResumeError when it cannot be read)."""
        if not os.path.lexists(self.manifest_path):
            return None
        if not os.path.isfile(self.manifest_path) or os.path.islink(self.manifest_path):
            raise ResumeError(f"{self.manifest_path} is not a regular file: not a manifest of "
                              f"{self._who()}; remove {self.path}")
        try:
            with open(self.manifest_path, "rb") as fh:
                data = json.loads(fh.read(1 << 24).decode("utf-8"))
        except (OSError, ValueError) as e:
            raise ResumeError(f"{self.manifest_path} is not a readable manifest ({type(e).__name__}"
                              f"); remove {self.path} to start again") from None
        if not isinstance(data, dict):
            raise ResumeError(f"{self.manifest_path} is not a manifest of {self._who()}; "
                              f"remove {self.path} to start again")
        return data

    def strays(self) -> list:
        """Names in the directory that are no file of this command (or not regular files)."""
        out = []
        for name in sorted(os.listdir(self.path)):
            p = os.path.join(self.path, name)
            if not self._names.match(name):
                out.append(name)
            elif ".tmp-" not in name and not (stat.S_ISREG(os.lstat(p).st_mode)):
                out.append(name)
        return out

    def check(self, manifest: Mapping, keys: Optional[Iterable[str]] = None,
              label: Optional[str] = None) -> bool:
        """Whether a run with ``manifest`` resumes (True) or starts afresh (False).

        It resumes only when ``OUT.parts`` holds a manifest of this command whose values equal
        ``manifest``'s (on ``keys``, default every key); an empty directory (a run killed
        before it wrote its manifest) starts afresh.  Anything else -- not a directory, files
        but no manifest, an unreadable manifest, another command's or other parameters, files
        that are no shard of this command -- raises :class:`ResumeError` naming what to
        remove.  ``label`` says what differing values mean ("another configuration")."""
        if not os.path.lexists(self.path):
            return False
        if not os.path.isdir(self.path) or os.path.islink(self.path):
            raise ResumeError(f"{self.path} exists and is not a directory of {self._who()}; "
                              f"remove it")
        old = self.read_manifest()
        if old is None:
            left = [n for n in os.listdir(self.path)
                    if not re.match(_ALWAYS[0] + "$", n) and not n.endswith(".lock")]
            if not left:
                return False
            raise ResumeError(f"{self.path} holds files ({', '.join(sorted(left)[:3])}"
                              f"{', ...' if len(left) > 3 else ''}) but no manifest "
                              f"({self.MANIFEST}): it is no interrupted run of {self._who()} "
                              f"that can be resumed; remove {self.path}")
        if self.command is not None and old.get("command", self.command) != self.command:
            raise ResumeError(f"{self.path} belongs to `ellipslepc {old.get('command')}`, not "
                              f"{self._who()}; remove {self.path} or choose another --out")
        new = dict(manifest)
        if keys is not None:
            keys = list(keys)
            old = {k: old.get(k) for k in keys}
            new = {k: new.get(k) for k in keys}
        diff = [k for k in self.differences(old, new) if k != "command"]
        if diff:
            what = label or f"other parameters ({', '.join(diff)})"
            raise ResumeError(f"{self.path} was started with {what}; remove {self.path} or "
                              f"repeat the same command")
        strays = self.strays()
        if strays:
            raise ResumeError(f"{self.path} holds {os.path.join(self.path, strays[0])}"
                              f"{f' (and {len(strays) - 1} more)' if len(strays) > 1 else ''}, "
                              f"which is no file of an interrupted run of {self._who()}; "
                              f"remove it")
        return True

    def start(self, manifest: dict) -> None:
        """Create the directory and write the manifest (atomically), with the command."""
        atomic.remove_stale(self.path)        # a directory renamed by a killed merge
        os.makedirs(self.path, exist_ok=True)
        if self.command is not None:
            manifest = dict(manifest, command=self.command)
        atomic.write_text(self.manifest_path, json.dumps(manifest))

    @staticmethod
    def differences(old: dict, new: dict):
        """Keys whose values differ between two manifests (compared as JSON)."""
        new = json.loads(json.dumps(new))
        return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))

    def shard(self, name: str) -> str:
        """Path of the shard (or checkpoint) ``name`` inside the directory."""
        return os.path.join(self.path, name)

    def remove(self) -> None:
        """Remove the directory with everything in it (after the merge).  It is first renamed
        to ``OUT.parts.tmp-<pid>`` (one atomic step), so a kill at any moment leaves either the
        whole directory, manifest included, or none of it; a renamed directory left by a kill
        is removed by the next run (:func:`atomic.remove_stale`)."""
        if os.path.isdir(self.path):
            trash = atomic.temporary_name(self.path)
            os.replace(self.path, trash)
            shutil.rmtree(trash, ignore_errors=True)
        atomic.remove_stale(self.path)

    def clean_stale(self) -> None:
        """Remove renamed directories and temporaries of earlier runs that were killed."""
        atomic.remove_stale(self.path)


class PackingCheckpoint:
    """``OUT.ckpt`` of ``relax``: a packing file holding the packings finished so far and the
    live state of the one in progress, each tagged with the digest of its input packing
    (``relax_source``) and whether it is finished (``relax_done``)."""

    _TAGS = ("relax_done", "relax_source")

    def __init__(self, out: str):
        self.path = os.fspath(out) + ".ckpt"

    def read(self, inputs: Mapping[str, object]) -> Dict[str, Tuple[object, bool]]:
        """{group: (Packing, done)} for the groups whose input is unchanged (same digest)."""
        if not os.path.exists(self.path):
            return {}
        try:
            saved = read_packings(self.path)
        except (OSError, ValueError):      # atomic writes: only a file written by others
            return {}
        out = {}
        for g, pk in saved.items():
            src = inputs.get(g)
            if src is not None and pk.extra_attrs.get("relax_source") == packing_digest(src) \
                    and pk.N == src.N:
                out[g] = (pk, bool(pk.extra_attrs.get("relax_done", 0)))
        return out

    @classmethod
    def untagged(cls, packing):
        """The packing without the checkpoint's tags (a finished packing as it is stored)."""
        return dataclasses.replace(packing, extra_attrs={
            k: v for k, v in packing.extra_attrs.items() if k not in cls._TAGS})

    def write(self, done: Mapping[str, object], inputs: Mapping[str, object], current=None):
        """Rewrite the checkpoint: the finished packings ``done`` and, when given, ``current``
        = (group, input packing, position, orientation) of the one in progress."""
        keep = {h: dataclasses.replace(q, extra_attrs=dict(
            q.extra_attrs, relax_done=1, relax_source=packing_digest(inputs[h])))
            for h, q in done.items()}
        if current is not None:
            g, pk, position, orientation = current
            keep[g] = dataclasses.replace(
                pk, position=np.mod(position, pk.box), orientation=np.array(orientation),
                extra_attrs=dict(pk.extra_attrs, relax_done=0, relax_source=packing_digest(pk)))
        write_packings(self.path, keep, overwrite=True)

    def remove(self) -> None:
        if os.path.exists(self.path):
            os.remove(self.path)


def save_state(path: str, **arrays) -> None:
    """Write a state checkpoint (an .npz of arrays) atomically."""
    with atomic.atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def load_state(path: Optional[str]) -> Optional[dict]:
    """The arrays of the state checkpoint at ``path``, or None when there is none (or it cannot
    be read: with atomic writes that only happens to a file written by something else)."""
    if path is None or not os.path.exists(path):
        return None
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None
