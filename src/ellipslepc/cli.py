"""Command line: a thin layer over the Python API.

    ellipslepc                       small default scene (also under mpirun -n 2)
    ellipslepc pack --dim 2 --n 64 --alpha 2 --dphi 1e-6 1e-4 --out P.h5   jammed packings
    ellipslepc relax IN.h5 --out OUT.h5 [--ftol F]   minimise at fixed box and sizes
    ellipslepc random  ...           random configuration in the packing format
    ellipslepc info FILE.h5          what a packing file holds: N, phi, V, contacts, residual
    ellipslepc matrix FILE.h5 --which M|H|S [--mass-weighted] --out OUT.npz|OUT.petsc

Exit status: 0 success, 2 usage or input errors (one line on stderr, nothing written),
1 runtime failures.  Arguments after `--` (or any -eps_*, -st_*, -tao_*, -mat_*, -ksp_*, -pc_*
option) go to PETSc.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import signal
import sys
import time

import numpy as np

PETSC_PREFIXES = ("-eps_", "-st_", "-tao_", "-mat_", "-ksp_", "-pc_", "-log_", "-options_",
                  "-malloc", "-info", "-help_petsc")


class UsageError(Exception):
    """Bad input: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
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


def _finite(name):
    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
        return v
    return conv


def _positive_int(name, minimum=1):
    def conv(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be >= {minimum}, got {v}")
        return v
    return conv


def _check_output(path, force):
    """An output we may write: parent exists and is writable, no clobbering without --force."""
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(parent):
        raise UsageError(f"--out: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"--out: directory {parent} is not writable")
    if os.path.exists(path) and not force:
        raise UsageError(f"--out: {path} exists (use --force to overwrite)")


def build_parser():
    p = _Parser(prog="ellipslepc", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command")

    r = sub.add_parser("random", help="random configuration in the packing format")
    r.add_argument("--dim", type=int, choices=(2, 3), default=2)
    r.add_argument("--n", type=_positive_int("--n", 2), default=64)
    r.add_argument("--alpha", type=_finite("--alpha"), default=1.5)
    r.add_argument("--phi", type=_finite("--phi"), default=0.5,
                   help="nominal packing fraction (sum of particle areas / box)")
    r.add_argument("--ratio", type=_finite("--ratio"), default=None,
                   help="size ratio large/small (default 1.4 in 2D, 1 in 3D)")
    r.add_argument("--large-fraction", type=_finite("--large-fraction"), default=1 / 3,
                   help="number fraction of large particles (default 1/3: small:large = 2:1)")
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--out", required=True)
    r.add_argument("--force", action="store_true")

    pk = sub.add_parser("pack", help="jammed packings: onset and a dphi ladder (paper Sec. II B)")
    pk.add_argument("--dim", type=int, choices=(2, 3), default=2)
    pk.add_argument("--n", type=_positive_int("--n", 2), default=64)
    pk.add_argument("--alpha", type=_finite("--alpha"), default=1.5)
    pk.add_argument("--dphi", type=_finite("--dphi"), nargs="+", default=[],
                    help="compressions above onset, each in (0, 0.5)")
    pk.add_argument("--seed", type=int, default=1)
    pk.add_argument("--seeds", default=None, help="a sweep: e.g. 1-16 or 1,3,5 (spread over MPI ranks)")
    pk.add_argument("--contact", choices=("pw", "gb"), default="pw")
    pk.add_argument("--minimizer", choices=("auto", "fire", "cg", "newton", "md"), default="auto",
                    help="final minimiser of each dphi: auto (FIRE + Newton on the exact "
                         "Hessian), fire, cg (TAO nonlinear CG), newton (TAO bnls), md (damped "
                         "MD, Eqs. 3-4, to K/N < --ktol)")
    pk.add_argument("--ktol", type=_finite("--ktol"), default=1e-20,
                    help="kinetic-energy tolerance K/N of --minimizer md")
    pk.add_argument("--vtol", type=_finite("--vtol"), default=1e-16)
    pk.add_argument("--ratio", type=_finite("--ratio"), default=None,
                    help="size ratio of the bidisperse mix (default 1.4 in 2D, 1 in 3D)")
    pk.add_argument("--large-fraction", type=_finite("--large-fraction"), default=1 / 3,
                    help="number fraction of large particles (default 1/3: small:large = 2:1)")
    pk.add_argument("--out", required=True)
    pk.add_argument("--force", action="store_true")
    pk.add_argument("--quiet", action="store_true")

    rl = sub.add_parser("relax", help="minimise packings at fixed box and sizes")
    rl.add_argument("file")
    rl.add_argument("--out", required=True)
    rl.add_argument("--minimizer", choices=("auto", "fire", "cg", "newton", "md", "lbfgs"),
                    default="auto", help="auto: FIRE then Newton (reproducible to round-off); "
                    "lbfgs: TAO L-BFGS then Newton (faster from random starts, not reproducible "
                    "across rank counts); see docs/packing.md")
    rl.add_argument("--ktol", type=_finite("--ktol"), default=1e-20)
    rl.add_argument("--ftol", type=_finite("--ftol"), default=None,
                    help="target of max_i max(|F_i|, |T_i|/B_i), absolute, in the file's units "
                         "(default: 1e-12 or 10x the round-off floor, whichever is larger)")
    rl.add_argument("--contact", choices=("pw", "gb"), default=None)
    rl.add_argument("--force", action="store_true")
    rl.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    rl.add_argument("--checkpoint-every", type=_finite("--checkpoint-every"), default=300.0,
                    metavar="S", help="write the live state to OUT.ckpt every S seconds; a "
                    "rerun of the same command resumes from it (default 300)")

    i = sub.add_parser("info", help="summary of the packings in a file")
    i.add_argument("file")
    i.add_argument("--contact", choices=("pw", "gb"), default=None,
                   help="contact model for the evaluation (default: the file's)")

    m = sub.add_parser("matrix", help="export H, S or M of a packing")
    m.add_argument("file")
    m.add_argument("--which", choices=("M", "H", "S"), default="M")
    m.add_argument("--mass-weighted", action="store_true")
    m.add_argument("--group", default=None, help="packing group (default: the only one)")
    m.add_argument("--out", required=True, help=".npz (scipy) or .petsc/.bin (PETSc binary)")
    m.add_argument("--force", action="store_true")
    m.add_argument("--contact", choices=("pw", "gb"), default=None)
    for name, mod in _extra_commands().items():
        mod.add_arguments(sub.add_parser(name, help=mod.HELP))
    return p


# Further subcommands live in their own modules (one job each): a module defines HELP,
# add_arguments(parser) and run(args, petsc_args) -> exit status, raising UsageError for bad
# input.  Register it here by name.
EXTRA_COMMANDS = {
    "modes": "cmd_modes",
    "study": "cmd_study",
    "figures": "cmd_figures",
    "export": "cmd_export",
    "quartic": "cmd_quartic",
}


def _extra_commands():
    import importlib
    return {name: importlib.import_module(f".{mod}", __package__)
            for name, mod in EXTRA_COMMANDS.items()}


# ------------------------------------------------------------------------------ commands

def cmd_random(a):
    from .io import write_packings
    from .scenes import random_packing
    _check_output(a.out, a.force)
    ratio = a.ratio if a.ratio is not None else (1.4 if a.dim == 2 else 1.0)
    pk = random_packing(a.n, a.dim, a.alpha, a.phi, seed=a.seed, ratio=ratio,
                        large_fraction=a.large_fraction)
    write_packings(a.out, {"/random": pk}, overwrite=a.force)
    print(f"wrote {a.out}: N={pk.N} dim={pk.dim} alpha={pk.alpha:g} phi={pk.phi:.6f}")
    return 0


def _mpi_comm():
    try:
        from mpi4py import MPI
    except ImportError:  # pragma: no cover
        return None
    return MPI.COMM_WORLD if MPI.COMM_WORLD.Get_size() > 1 else None


def cmd_pack(a):
    from .sweep import parse_seeds, run_sweep
    if not a.alpha >= 1.0:
        raise UsageError(f"ellipslepc pack: --alpha must be >= 1, got {a.alpha:g}")
    for d in a.dphi:
        if not 0.0 < d < 0.5:
            raise UsageError(f"ellipslepc pack: --dphi must be in (0, 0.5), got {d:g}")
    if not a.vtol > 0:
        raise UsageError("ellipslepc pack: --vtol must be positive")
    if not a.ktol > 0:
        raise UsageError("ellipslepc pack: --ktol must be positive")
    if a.seed < 0:
        raise UsageError(f"ellipslepc pack: --seed must be >= 0, got {a.seed}")
    seeds = parse_seeds(a.seeds) if a.seeds is not None else [a.seed]
    resuming = os.path.isdir(a.out + ".parts")
    comm = _mpi_comm()
    rank = 0 if comm is None else comm.Get_rank()
    if not resuming:
        _check_output(a.out, a.force)
    ratio = a.ratio if a.ratio is not None else (1.4 if a.dim == 2 else 1.0)
    params = dict(dim=a.dim, n=a.n, alpha=a.alpha, dphi=sorted(set(a.dphi)), seeds=seeds,
                  contact=a.contact, minimizer=a.minimizer, vtol=a.vtol, ratio=ratio,
                  large_fraction=a.large_fraction, ktol=a.ktol)
    manifest = os.path.join(a.out + ".parts", "params.json")
    if resuming and os.path.exists(manifest):
        import json
        with open(manifest) as fh:
            old = json.load(fh)
        if old != json.loads(json.dumps(params)):
            diff = sorted(k for k in params if old.get(k) != json.loads(json.dumps(params))[k])
            raise UsageError(f"ellipslepc pack: {a.out}.parts was started with other parameters "
                             f"({', '.join(diff)}); remove it or repeat the same command")
    from . import memory            # refuse what does not fit, before any work (issue 7)
    memory.check(f"pack (N = {a.n}, {a.dim}D{'' if comm is None else f', {comm.Get_size()} ranks'})",
                 memory.estimate_pack(a.n, a.dim, len(set(a.dphi)))
                 * (1 if comm is None else comm.Get_size()))
    # a size check before any work: the box must hold 4 A_max at the onset density (phi < 1)
    from .scenes import random_packing
    random_packing(a.n, a.dim, a.alpha, 0.9 if a.dim == 2 else 0.7, seed=seeds[0], ratio=ratio,
                   large_fraction=a.large_fraction)
    if rank == 0 and resuming:
        print(f"resuming {a.out} from {a.out}.parts", file=sys.stderr)
    if rank == 0 and not resuming:
        import json
        os.makedirs(a.out + ".parts", exist_ok=True)
        with open(manifest + ".tmp", "w") as fh:
            json.dump(params, fh)
        os.replace(manifest + ".tmp", manifest)
    try:
        n = run_sweep(a.out, seeds, a.n, a.dim, a.alpha, sorted(set(a.dphi)), comm=comm,
                      quiet=a.quiet, model=a.contact, vtol=a.vtol, ratio=ratio,
                      large_fraction=a.large_fraction, minimizer=a.minimizer, ktol=a.ktol)
    except RuntimeError as e:
        if rank == 0:
            print(f"ellipslepc pack: {e}", file=sys.stderr)
        return 1
    if rank == 0:
        print(f"wrote {a.out}: {n} packings ({len(seeds)} seed(s), onset + {len(set(a.dphi))} dphi)")
    return 0


def _relax_progress(group, N, every=10.0, checkpoint=None, checkpoint_every=300.0):
    """A relax progress line on stderr at most every `every` s (and for each Newton step);
    checkpoint(position, orientation) is called at most every `checkpoint_every` s."""
    t0 = time.perf_counter()
    last = [t0, t0]

    def cb(stage, step, vn, res, config=None):
        now = time.perf_counter()
        if stage == "newton" or now - last[0] >= every:
            last[0] = now
            print(f"{group}: {stage} step {step} V/N={vn:.6e} residual={res:.3e} "
                  f"[{now - t0:.0f} s]", file=sys.stderr, flush=True)
        if checkpoint is not None and config is not None and now - last[1] >= checkpoint_every:
            last[1] = now
            checkpoint(*config)
    return cb


def _relax_checkpoint(path, packs):
    """Read `path` (relax's OUT.ckpt): {group: (Packing, done)} for the groups whose input is
    unchanged (same digest), else {}."""
    from .io import read_packings
    from .resultsio import packing_digest
    if not os.path.exists(path):
        return {}
    try:
        saved = read_packings(path)
    except Exception:                       # atomic writes: this should not happen
        return {}
    out = {}
    for g, pk in saved.items():
        src = packs.get(g)
        if src is not None and pk.extra_attrs.get("relax_source") == packing_digest(src) \
                and pk.N == src.N:
            out[g] = (pk, bool(pk.extra_attrs.get("relax_done", 0)))
    return out


def cmd_relax(a):
    from .io import read_packings, write_packings
    from .jamming import relax, to_packing
    from .potential import system_from_packing
    _check_output(a.out, a.force)
    if a.ftol is not None and not a.ftol > 0:
        raise UsageError("ellipslepc relax: --ftol must be positive")
    if not a.ktol > 0:
        raise UsageError("ellipslepc relax: --ktol must be positive")
    from .jamming import SKIN, _floor
    if not a.checkpoint_every > 0:
        raise UsageError("ellipslepc relax: --checkpoint-every must be positive")
    packs = read_packings(a.file)
    if not packs:
        raise UsageError(f"ellipslepc relax: {a.file} holds no packings")
    from . import memory            # refuse what does not fit, before any work (issue 7)
    memory.check_relax(packs)
    import dataclasses
    from .resultsio import packing_digest
    # under mpirun all ranks work on each packing in turn (forces split over them); rank 0 writes
    comm = _mpi_comm()
    rank = 0 if comm is None else comm.Get_rank()
    # resumable: OUT.ckpt holds the finished packings and the live state of the current one
    # (FIRE restarts from it with zero velocity: a valid minimum, not bitwise the same run)
    ckpt = a.out + ".ckpt"
    saved = _relax_checkpoint(ckpt, packs)
    if comm is not None:
        comm.Barrier()                     # every rank has read it before rank 0 rewrites it
    if saved and rank == 0:
        print(f"resuming from {ckpt}: {sum(d for _, d in saved.values())} finished, "
              f"{sum(not d for _, d in saved.values())} in progress", file=sys.stderr)
    out, failed = {}, []

    def write_ckpt(g=None, pk=None, position=None, orientation=None):
        keep = {h: dataclasses.replace(q, extra_attrs=dict(q.extra_attrs, relax_done=1,
                                                           relax_source=packing_digest(packs[h])))
                for h, q in out.items()}
        if g is not None:
            keep[g] = dataclasses.replace(
                pk, position=np.mod(position, pk.box), orientation=np.array(orientation),
                extra_attrs=dict(pk.extra_attrs, relax_done=0, relax_source=packing_digest(pk)))
        write_packings(ckpt, keep, overwrite=True)

    for g, pk in packs.items():
        start = pk
        if g in saved:
            if saved[g][1]:
                q = saved[g][0]
                out[g] = dataclasses.replace(q, extra_attrs={
                    k: v for k, v in q.extra_attrs.items()
                    if k not in ("relax_done", "relax_source")})
                continue
            start = dataclasses.replace(pk, position=saved[g][0].position,
                                        orientation=saved[g][0].orientation)
        system = system_from_packing(start, model=a.contact,
                                     skin=SKIN * float(pk.semi_axes[:, 1].min()))
        # default target: 1e-12, or 10x the double-precision floor where that is larger (large
        # N: the floor scale k_max * ulp(L) is 3.7e-12 for 2D N = 1e4 in the unit box, and
        # Newton ended at 3.6e-12 there); an explicit --ftol is taken as it is
        tol = a.ftol if a.ftol is not None else max(1e-12, 10.0 * _floor(system))
        cb = None
        if rank == 0:
            cb = _relax_progress(g, pk.N, every=10.0 if not a.quiet else math.inf,
                                 checkpoint=lambda x, q, g=g, pk=pk: write_ckpt(g, pk, x, q),
                                 checkpoint_every=a.checkpoint_every)
        r = relax(system, pk.mass, pk.inertia, ftol=min(tol, 1e-12), minimizer=a.minimizer,
                  ktol=a.ktol, comm=comm, progress=cb)
        if not r.residual <= tol:
            failed.append(f"{g}: residual {r.residual:.3e} > ftol {tol:.1e} ({r.status})")
            continue
        out[g] = to_packing(system, pk.mass, pk.inertia, pk.phi_J, pk.dphi, pk.seed,
                            dict(pk.extra_attrs, relaxed_by=a.minimizer, ftol=tol))
        if rank == 0 and len(out) < len(packs):
            write_ckpt()                   # a kill from here on keeps this packing
        if rank == 0:
            print(f"{g}: V/N = {r.energy / pk.N:.4e}, residual {r.residual:.3e} "
                  f"(relative {out[g].extra_attrs['residual']:.2e}), {r.steps} steps, "
                  f"{r.wall_time:.1f} s")
    if failed:
        if rank == 0:
            print("ellipslepc relax: did not converge, nothing written: " + "; ".join(failed),
                  file=sys.stderr)
        return 1
    if rank == 0:
        write_packings(a.out, out, overwrite=a.force)
        if os.path.exists(ckpt):
            os.remove(ckpt)
        print(f"wrote {a.out}: {len(out)} packing(s)")
    if comm is not None:
        comm.Barrier()
    return 0


def cmd_info(a):
    from .io import read_packings
    from .potential import system_from_packing
    packs = read_packings(a.file)
    if not packs:
        raise UsageError(f"ellipslepc info: {a.file} holds no packings")
    print(f"{'group':<28} {'dim':>3} {'N':>7} {'alpha':>7} {'phi':>9} {'V/N':>11} {'N_c':>7} "
          f"{'max|f|':>10} {'P':>10}")
    for g, pk in packs.items():
        system = system_from_packing(pk, model=a.contact)
        fr = system.forces()
        print(f"{g:<28} {pk.dim:>3} {pk.N:>7} {pk.alpha:>7.4g} {pk.phi:>9.6f} "
              f"{fr.energy / pk.N:>11.4e} {len(fr.contacts):>7} {np.abs(fr.force).max():>10.3e} "
              f"{fr.pressure:>10.3e}")
    return 0


def cmd_matrix(a, petsc_args):
    from .assembly import assemble, assemble_petsc
    from .io import read_packing
    from .potential import system_from_packing
    out = a.out
    kind = "npz" if out.endswith(".npz") else ("petsc" if out.endswith((".petsc", ".bin", ".dat"))
                                             else None)
    if kind is None:
        raise UsageError("--out: suffix must be .npz (scipy) or .petsc/.bin/.dat (PETSc binary)")
    _check_output(out, a.force)
    pk = read_packing(a.file, a.group)
    from . import memory
    memory.check(f"matrix of {a.file} (N = {pk.N}, {pk.dim}D)", memory.estimate_matrix(pk.N, pk.dim))
    system = system_from_packing(pk, model=a.contact)
    tmp = f"{out}.tmp-{os.getpid()}"
    if kind == "npz":
        import scipy.sparse as sp
        A = assemble(system, which=(a.which,), mass=pk.mass, inertia=pk.inertia,
                     mass_weighted=a.mass_weighted)[a.which]
        import io as _io
        from .io import _temporary
        buf = _io.BytesIO()               # the zip is built in memory: a failed write (disk full)
        sp.save_npz(buf, A)               # then leaves no half-closed ZipFile behind
        with _temporary(out) as tmp:      # removed again if the write fails
            with open(tmp, "wb") as fh:
                fh.write(buf.getbuffer())
            os.replace(tmp, out)
    else:
        from .parallel import init
        PETSc = init(["ellipslepc"] + petsc_args)
        A = assemble_petsc(system, which=(a.which,), mass=pk.mass, inertia=pk.inertia,
                           mass_weighted=a.mass_weighted)[a.which]
        comm = PETSc.COMM_WORLD
        tmp = comm.tompi4py().bcast(tmp, root=0)
        viewer = PETSc.Viewer().createBinary(tmp, mode="w", comm=comm)
        A.view(viewer)
        viewer.destroy()
        comm.tompi4py().Barrier()
        if comm.getRank() == 0:
            os.replace(tmp, out)
            if os.path.exists(tmp + ".info"):
                os.replace(tmp + ".info", out + ".info")
        A = None
    rank0 = True
    try:
        from mpi4py import MPI
        rank0 = MPI.COMM_WORLD.Get_rank() == 0
    except Exception:  # pragma: no cover - mpi4py always present in our environment
        pass
    if rank0:
        print(f"wrote {out}: {a.which}{' (mass-weighted)' if a.mass_weighted else ''}, "
              f"{pk.N * system.d_f} x {pk.N * system.d_f}")
    return 0


def cmd_default(petsc_args):
    from .scenes import default_scene
    return default_scene(petsc_args)


class Terminated(KeyboardInterrupt):
    """SIGTERM (or SIGHUP) received: unwinds like Ctrl-C so temporary files are removed."""


def _one_line(msg):
    """Error text on one line (h5py and PETSc messages may hold newlines)."""
    return " ".join(str(msg).split())


def _mpi_world():
    """(rank, size) of MPI.COMM_WORLD if MPI is running (never initialises MPI itself)."""
    mod = sys.modules.get("mpi4py.MPI")
    if mod is None:
        return 0, 1
    try:
        if not mod.Is_initialized() or mod.Is_finalized():
            return 0, 1
        return mod.COMM_WORLD.Get_rank(), mod.COMM_WORLD.Get_size()
    except Exception:  # pragma: no cover
        return 0, 1


def _fail(msg, status):
    """Print one line and return ``status``; with several MPI ranks, end the whole job:
    the other ranks may be waiting for this one in a collective call and would hang."""
    rank, size = _mpi_world()
    prefix = f"[rank {rank}] " if size > 1 and rank != 0 else ""
    try:
        print(prefix + _one_line(msg), file=sys.stderr, flush=True)
    except Exception:  # pragma: no cover - stderr gone
        pass
    if size > 1:
        from mpi4py import MPI
        MPI.COMM_WORLD.Abort(status)
    return status


def _install_signals():
    """SIGXFSZ (file size limit, `ulimit -f`) ignored: writes then fail with EFBIG (OSError),
    reported as one line with the temporary file removed.  SIGTERM/SIGHUP raise Terminated so
    that the atomic writers remove their temporary files.  Returns the old handlers."""
    old = {}

    def term(signum, frame):
        raise Terminated(signal.Signals(signum).name)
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
        return _main(argv)
    finally:
        for sig, handler in old.items():
            try:
                signal.signal(sig, handler)
            except (ValueError, TypeError):  # pragma: no cover
                pass


def _main(argv):
    ours, petsc_args = split_petsc_args(argv)
    try:
        a = build_parser().parse_args(ours)
        if a.command is None:
            return cmd_default(petsc_args)
        if a.command == "random":
            return cmd_random(a)
        if a.command == "pack":
            return cmd_pack(a)
        if a.command == "relax":
            return cmd_relax(a)
        if a.command == "info":
            return cmd_info(a)
        if a.command == "matrix":
            return cmd_matrix(a, petsc_args)
        if a.command in EXTRA_COMMANDS:
            return _extra_commands()[a.command].run(a, petsc_args)
        raise UsageError(f"ellipslepc: unknown command {a.command}")
    except UsageError as e:
        return _fail(str(e), 2)
    except FileExistsError as e:
        return _fail(f"ellipslepc: {e}", 2)
    except ValueError as e:  # validation errors name their field; PackingFormatError is one
        return _fail(f"ellipslepc: {e}", 2)
    except MemoryError as e:
        text = str(e)
        if text.startswith("out of memory"):      # memory.check's message says it already
            return _fail(f"ellipslepc: {text}", 1)
        return _fail(f"ellipslepc: out of memory{': ' + text if text else ''}", 1)
    except OSError as e:  # writing: disk full, file too large (ulimit -f), read-only, I/O error
        what = os.strerror(e.errno) if e.errno else type(e).__name__
        name = getattr(e, "filename", None)
        name = f" {re.sub(r'[.]tmp-[0-9]+$', '', str(name))}" if name else ""
        text = str(e) if not name else f"{what}:{name}"
        return _fail(f"ellipslepc: cannot write or read a file: {text}", 1)
    except Terminated as e:
        return _fail(f"ellipslepc: terminated ({e}); finished results are kept, rerun to resume",
                     143)
    except KeyboardInterrupt:
        return _fail("ellipslepc: interrupted", 130)
    except RecursionError as e:
        return _fail(f"ellipslepc: internal error: {e}", 1)
    except Exception as e:  # a bug: one line for the user, the traceback with ELLIPSLEPC_DEBUG=1
        if os.environ.get("ELLIPSLEPC_DEBUG"):
            raise
        return _fail(f"ellipslepc: internal error ({type(e).__name__}: {e}); "
                     "rerun with ELLIPSLEPC_DEBUG=1 for the traceback", 1)
