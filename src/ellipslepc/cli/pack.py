"""`ellipslepc pack`: jammed packings by the paper's protocol (Sec. II B), seed sweeps over MPI
ranks, resumable from OUT.parts/."""
from __future__ import annotations

import argparse
import os
import sys

from .. import memory
from ..core.packing import CONTACT_MODELS, random_packing
from ..errors import SolveError, UsageError
from ..io import atomic
from ..parallel import mpi_comm
from ..relax.driver import PROTOCOL_MINIMIZERS
from ..relax.protocol import INERTIA_ALPHA, PROTOCOLS
from ..relax.sweep import parse_seeds, parts_dir, run_sweep
from .args import check_output, count_ranges, finite, output_lock, positive_int

#: the minimisers of the dphi ladder (all but lbfgs, which is relax-only: not reproducible
#: across ranks)
PACK_MINIMIZERS = PROTOCOL_MINIMIZERS

HELP = 'jammed packings: onset and a dphi ladder (paper Sec. II B)'


def add_arguments(p):
    p.add_argument("--dim", type=int, choices=(2, 3), default=2)
    p.add_argument("--n", type=positive_int("--n", 2), default=64)
    p.add_argument("--alpha", type=finite("--alpha"), default=1.5)
    p.add_argument("--dphi", type=finite("--dphi"), nargs="+", default=[],
                   help="compressions above onset, each in (0, 0.5)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--seeds", default=None, help="a sweep: e.g. 1-16 or 1,3,5 (spread over MPI ranks)")
    p.add_argument("--contact", choices=CONTACT_MODELS, default="pw")
    p.add_argument("--minimizer", choices=PACK_MINIMIZERS, default="auto",
                   help="final minimiser of each dphi: auto (FIRE + Newton on the exact "
                        "Hessian), fire, cg (TAO nonlinear CG), newton (TAO bnls), md (damped "
                        "MD, Eqs. 3-4, to K/N < --ktol)")
    p.add_argument("--ktol", type=finite("--ktol"), default=1e-20,
                   help="kinetic-energy tolerance K/N of --minimizer md")
    p.add_argument("--vtol", type=finite("--vtol"), default=1e-16)
    p.add_argument("--protocol", choices=PROTOCOLS, default="paper",
                   help="onset protocol: paper (default: compress/decompress, the step halved "
                        "at each reversal, Sec. II B), pressure (after the first jammed step, "
                        "each step placed from the last jammed minimum's pressure: fewer steps, "
                        "not less time) or regrow (the paper's, but the step doubles again from "
                        "the third step in a row after a reversal: no creep at a tiny step; "
                        "docs/packing.md)")
    p.add_argument("--inertia-scale", type=_inertia_scale, default=1.0,
                   help="FIRE's moments of inertia times this (default 1: the particles' own), "
                        f"or {INERTIA_ALPHA} for min(1, alpha - 1): faster near spheres, a "
                        "different path and so other packings (docs/packing.md)")
    p.add_argument("--ratio", type=finite("--ratio"), default=None,
                   help="size ratio of the bidisperse mix (default 1.4 in 2D, 1 in 3D)")
    p.add_argument("--large-fraction", type=finite("--large-fraction"), default=1 / 3,
                   help="number fraction of large particles (default 1/3: small:large = 2:1)")
    p.add_argument("--out", required=True)
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")


def _inertia_scale(text):
    if text == INERTIA_ALPHA:
        return text
    v = finite("--inertia-scale")(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"--inertia-scale must be positive or "
                                         f"{INERTIA_ALPHA}, got {text!r}")
    return v


#: the largest seed: seeds are stored as 64-bit integer attributes
MAX_SEED = 2 ** 63 - 1


def cmd_pack(a):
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
    if a.seed > MAX_SEED:
        raise UsageError(f"ellipslepc pack: --seed must be < 2**63 (it is stored as a 64-bit "
                         f"integer), got {a.seed}")
    if a.seeds is not None:
        # sizes before anything is built: the seed list, the sweep's results in memory at the
        # merge and on disk (`--seeds 0-100000000000` built the whole range, 24 GB)
        count, top = count_ranges(a.seeds)
        if top is not None and top > MAX_SEED:
            raise UsageError(f"ellipslepc pack: --seeds must be < 2**63 (stored as 64-bit "
                             f"integers), got {top}")
        nd = len(set(a.dphi))
        memory.check(f"pack --seeds {a.seeds} ({count} seeds x {nd + 1} packings of N = "
                     f"{a.n}, merged at the end)",
                     memory.estimate_sweep(count, a.n, a.dim, nd) + 80.0 * count)
        atomic.space_check(os.path.abspath(a.out), memory.sweep_disk_bytes(count, a.n, a.dim,
                                                                          nd))
    seeds = parse_seeds(a.seeds) if a.seeds is not None else [a.seed]
    comm = mpi_comm()
    rank = 0 if comm is None else comm.Get_rank()
    ratio = a.ratio if a.ratio is not None else (1.4 if a.dim == 2 else 1.0)
    params = dict(dim=a.dim, n=a.n, alpha=a.alpha, dphi=sorted(set(a.dphi)), seeds=seeds,
                  contact=a.contact, minimizer=a.minimizer, vtol=a.vtol, ratio=ratio,
                  large_fraction=a.large_fraction, ktol=a.ktol)
    if a.protocol != "paper":      # (so that a run started before --protocol still resumes)
        params["protocol"] = a.protocol
    if a.inertia_scale != 1.0:    # (likewise)
        params["inertia_scale"] = a.inertia_scale
    pdir = parts_dir(a.out)

    def check():
        # a resume only with the manifest of an interrupted run of these parameters; anything
        # else in OUT.parts is refused (io.resume.PartsDir.check says what to remove)
        resuming = pdir.check(params)
        # OUT is replaced only with --force, or when it is this run's own: the interrupted
        # merge of a resumed sweep whose every seed is done
        done = resuming and all(os.path.isfile(pdir.shard(f"seed{s}.h5")) for s in seeds)
        check_output(a.out, a.force, owned=done)
        return resuming
    # the lock of OUT for the whole run: a second `pack --out OUT` refuses at once
    with output_lock(a.out, check) as resuming:
        return _sweep(a, comm, rank, seeds, ratio, params, pdir, resuming)


def _sweep(a, comm, rank, seeds, ratio, params, pdir, resuming):
    memory.check(f"pack (N = {a.n}, {a.dim}D{'' if comm is None else f', {comm.Get_size()} ranks'})",
                 memory.estimate_pack(a.n, a.dim, len(set(a.dphi)))
                 * (1 if comm is None else comm.Get_size()))
    # a size check before any work: the box must hold 4 A_max at the onset density (phi < 1)
    random_packing(a.n, a.dim, a.alpha, 0.9 if a.dim == 2 else 0.7, seed=seeds[0], ratio=ratio,
                   large_fraction=a.large_fraction)
    if rank == 0 and resuming:
        print(f"resuming {a.out} from {a.out}.parts", file=sys.stderr)
    if rank == 0 and not resuming:
        pdir.start(params)
    try:
        n = run_sweep(a.out, seeds, a.n, a.dim, a.alpha, sorted(set(a.dphi)), comm=comm,
                      quiet=a.quiet, model=a.contact, vtol=a.vtol, ratio=ratio,
                      large_fraction=a.large_fraction, minimizer=a.minimizer, ktol=a.ktol,
                      protocol=a.protocol, inertia_scale=a.inertia_scale)
    except SolveError as e:
        if rank == 0:
            print(f"ellipslepc pack: {e}", file=sys.stderr)
        return 1
    if rank == 0:
        print(f"wrote {a.out}: {n} packings ({len(seeds)} seed(s), onset + {len(set(a.dphi))} dphi)")
    return 0


def run(a, petsc_args):
    return cmd_pack(a)
