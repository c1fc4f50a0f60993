"""`ellipslepc relax`: minimise packings at fixed box and sizes, resumable from OUT.ckpt."""
from __future__ import annotations

import dataclasses
import math
import sys
import time


from .. import memory
from ..core.packing import CONTACT_MODELS
from ..errors import UsageError
from ..io.packings import read_packings, write_packings
from ..io.resume import PackingCheckpoint
from ..mechanics.potential import system_from_packing
from ..parallel import mpi_comm
from ..relax import MINIMIZERS
from ..relax.driver import SKIN, floor, relax, to_packing
from .args import check_output, finite, output_lock

HELP = 'minimise packings at fixed box and sizes'


def add_arguments(p):
    p.add_argument("file")
    p.add_argument("--out", required=True)
    p.add_argument("--minimizer", choices=MINIMIZERS,
                   default="auto", help="auto: FIRE then Newton (reproducible to round-off); "
                   "lbfgs: TAO L-BFGS then Newton (faster from random starts, not reproducible "
                   "across rank counts); see docs/packing.md")
    p.add_argument("--ktol", type=finite("--ktol"), default=1e-20)
    p.add_argument("--ftol", type=finite("--ftol"), default=None,
                   help="target of max_i max(|F_i|, |T_i|/B_i), absolute, in the file's units "
                        "(default: 1e-12 or 10x the round-off floor, whichever is larger)")
    p.add_argument("--contact", choices=CONTACT_MODELS, default=None)
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--checkpoint-every", type=finite("--checkpoint-every"), default=300.0,
                   metavar="S", help="write the live state to OUT.ckpt every S seconds; a "
                   "rerun of the same command resumes from it (default 300)")


def _relax_progress(group, N, every=10.0, checkpoint=None, checkpoint_every=300.0):
    """A relax progress line on stderr at most every `every` s (and for each Newton step);
    checkpoint(position, orientation) is called at most every `checkpoint_every` s."""
    t0 = time.perf_counter()
    last = [t0, t0]

    def cb(stage, step, vn, res, config=None):
        now = time.perf_counter()
        if stage == "escape":          # relax.stability: res is M's lowest eigenvalue
            print(f"{group}: escape {step} from a saddle (lowest omega^2 {res:.3e}), "
                  f"V/N={vn:.6e} [{now - t0:.0f} s]", file=sys.stderr, flush=True)
        elif stage == "newton" or now - last[0] >= every:
            last[0] = now
            print(f"{group}: {stage} step {step} V/N={vn:.6e} residual={res:.3e} "
                  f"[{now - t0:.0f} s]", file=sys.stderr, flush=True)
        if checkpoint is not None and config is not None and now - last[1] >= checkpoint_every:
            last[1] = now
            checkpoint(*config)
    return cb


def check_outputs_of(a):
    check_output(a.out, a.force, inputs=[a.file])
    # OUT.ckpt is relax's own resume state (replaced and removed by it), never an input
    check_output(PackingCheckpoint(a.out).path, True, inputs=[a.file],
                 option="--out (its checkpoint OUT.ckpt)", owned=True)


def cmd_relax(a):
    if a.ftol is not None and not a.ftol > 0:
        raise UsageError("ellipslepc relax: --ftol must be positive")
    if not a.ktol > 0:
        raise UsageError("ellipslepc relax: --ktol must be positive")
    if not a.checkpoint_every > 0:
        raise UsageError("ellipslepc relax: --checkpoint-every must be positive")
    packs = read_packings(a.file)
    if not packs:
        raise UsageError(f"ellipslepc relax: {a.file} holds no packings")
    memory.check_relax(packs)
    # under mpirun all ranks work on each packing in turn (forces split over them); rank 0 writes
    comm = mpi_comm()
    rank = 0 if comm is None else comm.Get_rank()
    # resumable: OUT.ckpt holds the finished packings and the live state of the current one
    # (FIRE restarts from it with zero velocity: a valid minimum, not bitwise the same run)
    cp = PackingCheckpoint(a.out)
    ckpt = cp.path
    saved = cp.read(packs)
    if comm is not None:
        comm.Barrier()                     # every rank has read it before rank 0 rewrites it
    if saved and rank == 0:
        print(f"resuming from {ckpt}: {sum(d for _, d in saved.values())} finished, "
              f"{sum(not d for _, d in saved.values())} in progress", file=sys.stderr)
    out, failed = {}, []

    def write_ckpt(g=None, pk=None, position=None, orientation=None):
        cp.write(out, packs, None if g is None else (g, pk, position, orientation))

    for g, pk in packs.items():
        start = pk
        if g in saved:
            if saved[g][1]:
                out[g] = cp.untagged(saved[g][0])
                continue
            start = dataclasses.replace(pk, position=saved[g][0].position,
                                        orientation=saved[g][0].orientation)
        system = system_from_packing(start, model=a.contact,
                                     skin=SKIN * float(pk.semi_axes[:, 1].min()))
        # default target: 1e-12, or 10x the double-precision floor where that is larger (large
        # N: the floor scale k_max * ulp(L) is 3.7e-12 for 2D N = 1e4 in the unit box, and
        # Newton ended at 3.6e-12 there); an explicit --ftol is taken as it is
        tol = a.ftol if a.ftol is not None else max(1e-12, 10.0 * floor(system))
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
        cp.remove()
        print(f"wrote {a.out}: {len(out)} packing(s)")
    if comm is not None:
        comm.Barrier()
    return 0


def run(a, petsc_args):
    with output_lock(a.out, lambda: check_outputs_of(a)):
        return cmd_relax(a)
