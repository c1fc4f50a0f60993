"""Command line: a thin layer over the Python API, one module per command.

    ellipslepc                       small default scene (also under mpirun -n 2)
    ellipslepc pack --dim 2 --n 64 --alpha 2 --dphi 1e-6 1e-4 --out P.h5   jammed packings
    ellipslepc relax IN.h5 --out OUT.h5 [--ftol F]   minimise at fixed box and sizes
    ellipslepc random  ...           random configuration in the packing format
    ellipslepc info FILE.h5          what a packing file holds: N, phi, V, contacts, residual
    ellipslepc matrix FILE.h5 --which M|H|S [--mass-weighted] --out OUT.npz|OUT.petsc
    ellipslepc modes | quartic | study | figures | export ...

Exit status: 0 success, 2 usage or input errors (one line on stderr, nothing written),
1 runtime failures (one line).  The package's own errors (:mod:`ellipslepc.errors`) become these
lines; anything else is a bug, reported as one "internal error" line (the traceback with
``--debug`` or ELLIPSLEPC_DEBUG=1).  Arguments after `--` (or any -eps_*, -st_*, -tao_*, -mat_*,
-ksp_*, -pc_* option) go to PETSc.
"""
from __future__ import annotations

import os
import re
import signal
import sys

import numba

from .. import interrupt
from ..interrupt import Terminated
from ..version import __version__
from ..errors import EllipslepcError, ResourceError
from ..parallel import world
from ..studies.scene import default_scene
from . import export, figures, info, matrix, modes, pack, quartic, random, relax, show, study
from .args import (Parser, UsageError, check_mpi_tmpdir, launched_ranks, output_lock,
                   petsc_message, split_petsc_args, start_petsc)

#: every subcommand: a module with HELP, add_arguments(parser) and run(args, petsc_args)
COMMANDS = {"random": random, "pack": pack, "relax": relax, "info": info, "matrix": matrix,
            "modes": modes, "quartic": quartic, "study": study, "figures": figures,
            "export": export, "show": show}


def build_parser():
    p = Parser(prog="ellipslepc", description=__doc__.split("\n\n")[0])
    p.add_argument("--version", action="version", version=f"ellipslepc {__version__}")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an internal error (also ELLIPSLEPC_DEBUG=1)")
    sub = p.add_subparsers(dest="command")
    for name, mod in COMMANDS.items():
        mod.add_arguments(sub.add_parser(name, help=mod.HELP))
    return p


#: the commands that may start MPI (and PETSc): MPI_Init needs a session directory
MPI_COMMANDS = {None, "pack", "relax", "modes", "matrix", "quartic", "study"}


def cmd_default(petsc_args):
    start_petsc(petsc_args)
    out_dir = os.path.join(os.getcwd(), "out", "default")
    os.makedirs(os.path.dirname(out_dir), exist_ok=True)
    with output_lock(out_dir):        # out/default.lock: one default run per directory
        return default_scene(petsc_args, out_dir=out_dir)


def _one_line(msg):
    """Error text on one line (h5py and PETSc messages may hold newlines)."""
    return " ".join(str(msg).split())


def _fail(msg, status):
    """Print one line and return ``status``; with several MPI ranks, end the whole job:
    the other ranks may be waiting for this one in a collective call and would hang."""
    rank, size = world()
    prefix = f"[rank {rank}] " if size > 1 and rank != 0 else ""
    try:
        print(prefix + _one_line(msg), file=sys.stderr, flush=True)
    except Exception:  # pragma: no cover - stderr gone
        pass
    if size > 1:
        from mpi4py import MPI
        MPI.COMM_WORLD.Abort(status)
    return status


def _unraisable(info, _default=sys.unraisablehook):
    """A signal that lands while C code runs a Python callback (Numba writing its cache through
    llvmlite, for one) raises Terminated inside the callback, where Python can only print it as
    an "Exception ignored" traceback and carry on.  End the process instead, with the one line
    the command line gives for SIGTERM: temporaries are left to the next writer's clean-up
    (io.atomic removes those of dead processes)."""
    if isinstance(info.exc_value, (Terminated, KeyboardInterrupt)):
        status = 143 if isinstance(info.exc_value, Terminated) else 130
        _fail(f"ellipslepc: terminated ({info.exc_value}); finished results are kept, rerun to "
              "resume" if status == 143 else "ellipslepc: interrupted", status)
        os._exit(status)
    _default(info)


def _install_signals():
    """SIGXFSZ (file size limit, `ulimit -f`) ignored: writes then fail with EFBIG (OSError),
    reported as one line with the temporary file removed.  SIGTERM/SIGHUP raise Terminated so
    that the atomic writers remove their temporary files.  Returns the old handlers."""
    old = {}

    def term(signum, frame):
        name = signal.Signals(signum).name
        interrupt.request(name)     # stands even if a library swallows the exception below
        raise Terminated(name)
    sys.unraisablehook = _unraisable
    try:
        for sig, handler in ((getattr(signal, "SIGXFSZ", None), signal.SIG_IGN),
                             (signal.SIGTERM, term), (getattr(signal, "SIGHUP", None), term)):
            if sig is not None:
                old[sig] = signal.signal(sig, handler)
    except ValueError:  # not the main thread: leave the handlers alone
        pass
    return old


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    old = _install_signals()
    try:
        status = _main(argv)
        if interrupt.requested() is not None and status == 0:
            # the signal's exception was swallowed on the way (ellipslepc.interrupt)
            status = _fail(f"ellipslepc: terminated ({interrupt.requested()}); finished "
                           "results are kept, rerun to resume", 143)
        return status
    finally:
        interrupt.clear()
        for sig, handler in old.items():
            try:
                signal.signal(sig, handler)
            except (ValueError, TypeError):  # pragma: no cover
                pass


def _one_thread_by_default():
    """Numba's pair loops on one thread unless NUMBA_NUM_THREADS says otherwise: with Numba's
    default (a thread per core) a one-rank relax of 25,600 particles took 99 s against 63 s on
    one thread (the threads' start-up on every short parallel loop); under mpirun every rank has
    a core of its own anyway."""
    if "NUMBA_NUM_THREADS" not in os.environ:
        numba.set_num_threads(1)


def user_path(name):
    """A file name as the user knows it: without the atomic writer's ``.tmp-<pid>[.ext]``
    suffix, and a file of a staging directory ``DIR/.tmp-<pid>/`` named in ``DIR``."""
    name = str(name)
    name = re.sub(r"/[.]tmp-[0-9]+/", "/", name)
    for _ in range(2):
        name = re.sub(r"[.]tmp-[0-9]+([.][A-Za-z0-9]+)?$", "", name)
    return name


def os_error_text(e):
    """'<what>: <path>' of an OSError, with the detail a check put in (needs about ... bytes)."""
    what = e.strerror or (os.strerror(e.errno) if e.errno else type(e).__name__)
    name = getattr(e, "filename", None)
    if not name:
        return str(e)
    other = getattr(e, "filename2", None)
    return f"{what}: {user_path(name)}" + (f" -> {user_path(other)}" if other else "")


def _main(argv):
    ours, petsc_args = split_petsc_args(argv)
    debug = bool(os.environ.get("ELLIPSLEPC_DEBUG")) or "--debug" in ours
    _one_thread_by_default()
    try:
        a = build_parser().parse_args(ours)
        if a.command in MPI_COMMANDS or launched_ranks() > 1:
            check_mpi_tmpdir()
        if a.command is None:
            return cmd_default(petsc_args)
        return COMMANDS[a.command].run(a, petsc_args)
    except UsageError as e:
        return _fail(str(e), 2)
    except ResourceError as e:
        text = str(e)
        if text.startswith("out of memory"):      # memory.check's message says it already
            return _fail(f"ellipslepc: {text}", 1)
        return _fail(f"ellipslepc: out of memory{': ' + text if text else ''}", 1)
    except EllipslepcError as e:   # input (2), format (2), solve (1): the message names the field
        return _fail(f"ellipslepc: {e}", e.exit_status)
    except OSError as e:  # writing: disk full, file too large (ulimit -f), read-only, I/O error
        return _fail(f"ellipslepc: cannot write or read a file: {os_error_text(e)}", 1)
    except MemoryError:   # a real allocation failure (not a refused estimate)
        return _fail("ellipslepc: out of memory", 1)
    except Terminated as e:
        return _fail(f"ellipslepc: terminated ({e}); finished results are kept, rerun to resume",
                     143)
    except KeyboardInterrupt:
        return _fail("ellipslepc: interrupted", 130)
    except Exception as e:  # a bug: one line for the user, the traceback with --debug
        if type(e).__module__.startswith("petsc4py") and not debug:
            # PETSc's own error (a solver, a viewer, an option PETSc refused late): its message
            return _fail(f"ellipslepc: PETSc: {petsc_message(e)}", 1)
        if debug:
            raise
        return _fail(f"ellipslepc: internal error ({type(e).__name__}: {_one_line(e)}); "
                     "rerun with --debug (or ELLIPSLEPC_DEBUG=1) for the traceback", 1)
