"""`ellipslepc pack`: jammed packings by the paper's protocol (Sec. II B), seed sweeps over MPI
ranks, resumable from OUT.parts/."""
from __future__ import annotations

import sys

from .. import memory
from ..core.packing import CONTACT_MODELS, random_packing
from ..errors import SolveError, UsageError
from ..io.resume import PartsDir
from ..parallel import mpi_comm
from ..relax.driver import PROTOCOL_MINIMIZERS
from ..relax.sweep import parse_seeds, run_sweep
from .args import check_output, finite, positive_int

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
    p.add_argument("--ratio", type=finite("--ratio"), default=None,
                   help="size ratio of the bidisperse mix (default 1.4 in 2D, 1 in 3D)")
    p.add_argument("--large-fraction", type=finite("--large-fraction"), default=1 / 3,
                   help="number fraction of large particles (default 1/3: small:large = 2:1)")
    p.add_argument("--out", required=True)
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")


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
    seeds = parse_seeds(a.seeds) if a.seeds is not None else [a.seed]
    pdir = PartsDir(a.out)
    resuming = pdir.exists()
    comm = mpi_comm()
    rank = 0 if comm is None else comm.Get_rank()
    if not resuming:
        check_output(a.out, a.force)
    ratio = a.ratio if a.ratio is not None else (1.4 if a.dim == 2 else 1.0)
    params = dict(dim=a.dim, n=a.n, alpha=a.alpha, dphi=sorted(set(a.dphi)), seeds=seeds,
                  contact=a.contact, minimizer=a.minimizer, vtol=a.vtol, ratio=ratio,
                  large_fraction=a.large_fraction, ktol=a.ktol)
    old = pdir.read_manifest() if resuming else None
    if old is not None:
        diff = pdir.differences(old, params)
        if diff:
            raise UsageError(f"ellipslepc pack: {a.out}.parts was started with other parameters "
                             f"({', '.join(diff)}); remove it or repeat the same command")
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
                      large_fraction=a.large_fraction, minimizer=a.minimizer, ktol=a.ktol)
    except SolveError as e:
        if rank == 0:
            print(f"ellipslepc pack: {e}", file=sys.stderr)
        return 1
    if rank == 0:
        print(f"wrote {a.out}: {n} packings ({len(seeds)} seed(s), onset + {len(set(a.dphi))} dphi)")
    return 0


def run(a, petsc_args):
    return cmd_pack(a)
