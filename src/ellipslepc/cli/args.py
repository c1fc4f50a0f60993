"""What every command shares: the argument parser that fails in one line, the argument checks,
the output checks (issue 16: no file replaced without --force, --force only on regular files,
an output never an input, side outputs checked too), the run lock, the start of PETSc with its
options checked, and the split of PETSc options from ours.

Contract: bad input raises :class:`~ellipslepc.errors.UsageError` (exit status 2, one line).
"""
from __future__ import annotations

import argparse
import math
import os
import stat
import sys
import tempfile
from contextlib import contextmanager

from ..errors import EllipslepcError, UsageError
from ..io.resume import RunLock, lock_path
from ..parallel import init, mpi_comm

__all__ = ["PETSC_PREFIXES", "UsageError", "Parser", "split_petsc_args", "finite", "positive_int",
           "count_ranges", "file_kind", "same_file", "check_output", "check_outputs",
           "check_output_dir", "check_parent", "launched_ranks", "output_lock", "petsc_message",
           "start_petsc", "check_mpi_tmpdir"]

PETSC_PREFIXES = ("-eps_", "-st_", "-tao_", "-mat_", "-ksp_", "-pc_", "-log_", "-options_",
                  "-malloc", "-info", "-help_petsc")


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        raise UsageError(f"{self.prog}: {message}")

def split_petsc_args(argv):
    """Separate PETSc options (-eps_*, -st_*, ... and everything after `--`) from ours."""
    ours, petsc = [], []
    k = 0
    while k < len(argv):
        a = argv[k]
        if a == "--":
            petsc.extend(argv[k + 1:])
            break
        if a.startswith(PETSC_PREFIXES):
            petsc.append(a)
            if k + 1 < len(argv) and not argv[k + 1].startswith("-"):
                petsc.append(argv[k + 1])
                k += 1
        else:
            ours.append(a)
        k += 1
    return ours, petsc

def petsc_message(e):
    """What a PETSc error says went wrong, on one line: its message lines without the call
    stack ("[0] KSPSolve() at ...") and the error code."""
    lines = [ln.split("]", 1)[-1].strip() if ln.lstrip().startswith("[") else ln.strip()
             for ln in str(e).splitlines()]
    keep = [ln for ln in lines if ln and "() at " not in ln and not ln.startswith("error code")
            and not ln.startswith("#") and not ln.startswith("See https")]
    return "; ".join(keep) or " ".join(str(e).split())


def count_ranges(text):
    """(count, largest) of a list like '1-16' or '1,4,9-11' (--seeds, quartic --modes),
    counted without building it (an upper bound: overlaps count twice); parts that do not
    parse count nothing (the list's own parser then says what is wrong with them)."""
    count, top = 0, None
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    continue
            else:
                lo = hi = int(part)
        except ValueError:
            continue
        count += hi - lo + 1
        top = hi if top is None else max(top, hi)
    return count, top


def finite(name):
    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
        return v
    return conv

def positive_int(name, minimum=1):
    def conv(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be >= {minimum}, got {v}")
        return v
    return conv

_KINDS = ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISFIFO, "a FIFO"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def file_kind(path):
    """What ``path`` is when it is not a regular file ("a FIFO", "a directory", ...), None for
    a regular file or a missing path.  Symbolic links are not followed."""
    try:
        mode = os.lstat(path).st_mode
    except (OSError, ValueError):
        return None
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "a directory"
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def same_file(a, b):
    """Whether two paths name one file: the same (st_dev, st_ino) when both exist (hard links,
    symbolic links, ``./x`` and ``x``), else the same real path."""
    try:
        sa, sb = os.stat(a), os.stat(b)
    except (OSError, ValueError):
        return os.path.realpath(a) == os.path.realpath(b)
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


def check_output(path, force, inputs=(), option="--out", owned=False):
    """An output a command is about to write, checked before any work (UsageError, one line):

    * the path is not empty and its parent is an existing, writable directory;
    * it is none of ``inputs`` (same file: :func:`same_file`), even with ``--force``;
    * if it exists, it is a regular file (never a directory, FIFO, device, socket or symbolic
      link, even with ``--force``: ``--force`` replaces only regular files), and it is replaced
      only with ``force`` or when ``owned`` (the command's own earlier output, e.g. a partial
      study merge).
    """
    path = os.fspath(path)
    if not path:
        raise UsageError(f"{option}: empty path")
    check_parent(path, option)
    for src in inputs:
        if src is not None and same_file(path, src):
            raise UsageError(f"{option}: {path} is also an input ({src}); choose another output")
    if not os.path.lexists(path):
        return
    kind = file_kind(path)
    if kind is not None:
        raise UsageError(f"{option}: {path} is {kind}, not a regular file (--force replaces "
                         "only regular files; remove it or choose another path)")
    if not force and not owned:
        raise UsageError(f"{option}: {path} exists (use --force to overwrite)")


def check_parent(path, option="--out"):
    """UsageError unless the directory ``path`` would be written in exists and is writable."""
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(parent):
        what = "does not exist (a file of that name is there)" if os.path.exists(parent) \
            else "does not exist"
        raise UsageError(f"{option}: directory {parent} {what}")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"{option}: directory {parent} is not writable")


def check_outputs(outputs, force, inputs=(), owned=False):
    """:func:`check_output` for every ``(option, path)`` of ``outputs`` (a command's main output
    and its side outputs: report, figures, .info), which must also be distinct."""
    seen = []
    for option, path in outputs:
        check_output(path, force, inputs=inputs, option=option, owned=owned)
        for other_option, other in seen:
            if os.path.realpath(path) == os.path.realpath(other):
                raise UsageError(f"{option}: {path} is also the output of {other_option}")
        seen.append((option, path))


def check_output_dir(path, option="--out"):
    """A directory a command writes files into: an existing directory (or one it may create:
    its parent exists and is writable), never a file, FIFO or device."""
    path = os.fspath(path)
    if not path:
        raise UsageError(f"{option}: empty path")
    if os.path.lexists(path) and not os.path.isdir(path):
        raise UsageError(f"{option}: {path} is {file_kind(path) or 'a file'}, not a directory")
    if os.path.isdir(path):
        if not os.access(path, os.W_OK):
            raise UsageError(f"{option}: directory {path} is not writable")
        return
    check_parent(path, option)


def launched_ranks():
    """The number of ranks this process was started with (mpirun, srun with PMI or PMIx), read
    from the launcher's environment without starting MPI.  PMIx exports no size: under
    ``srun --mpi=pmix`` the step's task count stands for it.  Counting too many is harmless (MPI
    starts as a singleton); counting too few is not (every rank would act as rank 0)."""
    for key in ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE", "MPI_LOCALNRANKS",
                "SLURM_STEP_NUM_TASKS"):
        try:
            n = int(os.environ.get(key, ""))
        except ValueError:
            continue
        if n > 0:
            return n
    return 1


@contextmanager
def output_lock(out, check=None, shared=False, path=None, what=None):
    """Hold the run lock of the output ``out`` (``OUT.lock``, :class:`io.resume.RunLock`) for
    the block: a second run on the same output refuses at once, in one line (status 1).

    ``check()``, the command's output checks, runs before the lock is taken (so that a bad
    output is refused before anything is made) and again once it is held (the output may have
    changed in between); the block gets its last result.  ``shared``: a shared lock (the
    slices of one study).  Under MPI only rank 0 takes the lock and the others follow it."""
    result = check() if check is not None else None
    comm = mpi_comm() if launched_ranks() > 1 else None
    rank = 0 if comm is None else comm.Get_rank()
    lock, err = None, None
    if rank == 0:
        try:
            lock = RunLock(path or lock_path(out), shared=shared, what=what or out).acquire()
            if check is not None:
                result = check()
        except (EllipslepcError, OSError) as e:
            if lock is not None:
                lock.release()
                lock = None
            err = e
    if comm is not None and comm.bcast(err is not None, root=0):
        if rank == 0:
            raise err
        comm.Barrier()            # rank 0 reports it and ends the job (cli.main._fail)
    if err is not None:
        raise err
    try:
        yield result
    finally:
        if lock is not None:
            lock.release()


def check_mpi_tmpdir():
    """UsageError (one line) unless MPI can make its session directory: Open MPI puts it in
    $TMPDIR (or OMPI_MCA_orte_tmpdir_base / OMPI_MCA_prte_tmpdir_base), and when it cannot
    create it there MPI_Init aborts the process with 51 lines of its own.  Checked before
    MPI is started."""
    for key in ("OMPI_MCA_prte_tmpdir_base", "OMPI_MCA_orte_tmpdir_base", "TMPDIR"):
        d = os.environ.get(key)
        if d:
            break
    else:
        key, d = "TMPDIR", "/tmp"
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".ellipslepc-check-", dir=d))
    except OSError as e:
        raise UsageError(f"ellipslepc: {key}={d} is not a directory where MPI can make its "
                         f"session directory ({e.strerror or e}); set {key} to a writable "
                         "directory") from None


def _stderr_capture():
    """A file to catch what C libraries print on fd 2 (memfd when the system has it)."""
    if hasattr(os, "memfd_create"):
        return os.fdopen(os.memfd_create("ellipslepc-stderr"), "w+b")
    return tempfile.TemporaryFile()


def _petsc_start_message(text):
    """The lines that say what went wrong in PETSc's start-up error block, on one line."""
    out = []
    for ln in text.splitlines():
        if "PETSC ERROR:" not in ln:
            continue
        ln = ln.split("PETSC ERROR:", 1)[1].strip()
        if (not ln or ln.startswith(("---", "See ", "Petsc ", "Configure options", "#"))
                or " on a " in ln and " named " in ln):
            continue
        out.append(ln)
    return "; ".join(out)


def start_petsc(petsc_args):
    """Start PETSc/SLEPc (parallel.init) with the command's PETSc options, and check the options
    before any work, every problem as one UsageError line:

    * MPI first, outside the capture (a failing MPI_Init aborts the process; see
      :func:`check_mpi_tmpdir`);
    * PETSc's start-up (an ``-options_file`` it cannot open printed 13 lines): what it prints
      on fd 2 is caught and its message kept;
    * the option values, parsed by PETSc itself into an EPS (with its ST, KSP and PC), a KSP
      and a TAO: a bad value (``-eps_nev abc``, ``-st_type bogus``) is refused here.
    Returns PETSc."""
    from mpi4py import MPI  # noqa: F401 - MPI_Init outside the capture
    sys.stderr.flush()
    saved = os.dup(2)
    err, text = None, ""
    with _stderr_capture() as cap:
        os.dup2(cap.fileno(), 2)
        try:
            PETSc = init(["ellipslepc"] + list(petsc_args))
        except Exception as e:  # noqa: BLE001 - petsc4py.PETSc.Error (its classes not loaded)
            err = e
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        cap.seek(0)
        text = cap.read().decode("utf-8", "replace")
    if err is not None:
        msg = _petsc_start_message(text) or petsc_message(err)
        raise UsageError(f"ellipslepc: PETSc options: {msg}")
    if text.strip():
        sys.stderr.write(text)
        sys.stderr.flush()
    from slepc4py import SLEPc
    objs = []
    try:
        A = PETSc.Mat().createAIJ([2, 2], nnz=1, comm=PETSc.COMM_SELF)
        objs.append(A)
        A.setValue(0, 0, 1.0)
        A.setValue(1, 1, 2.0)
        A.assemble()
        eps = SLEPc.EPS().create(PETSc.COMM_SELF)
        objs.append(eps)
        eps.setOperators(A)
        eps.setFromOptions()
        ksp = PETSc.KSP().create(PETSc.COMM_SELF)
        objs.append(ksp)
        ksp.setOperators(A)
        ksp.setFromOptions()
        tao = PETSc.TAO().create(PETSc.COMM_SELF)
        objs.append(tao)
        tao.setFromOptions()
    except PETSc.Error as e:
        raise UsageError(f"ellipslepc: PETSc options: {petsc_message(e)}") from None
    finally:
        for o in reversed(objs):
            o.destroy()
    return PETSc
