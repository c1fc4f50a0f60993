"""`ellipslepc random`: a random configuration in the packing format."""
from __future__ import annotations

from .. import memory
from ..core.packing import random_packing
from ..io.packings import write_packings
from .args import check_output, finite, output_lock, positive_int

HELP = 'random configuration in the packing format'


def add_arguments(p):
    p.add_argument("--dim", type=int, choices=(2, 3), default=2)
    p.add_argument("--n", type=positive_int("--n", 2), default=64)
    p.add_argument("--alpha", type=finite("--alpha"), default=1.5)
    p.add_argument("--phi", type=finite("--phi"), default=0.5,
                   help="nominal packing fraction (sum of particle areas / box)")
    p.add_argument("--ratio", type=finite("--ratio"), default=None,
                   help="size ratio large/small (default 1.4 in 2D, 1 in 3D)")
    p.add_argument("--large-fraction", type=finite("--large-fraction"), default=1 / 3,
                   help="number fraction of large particles (default 1/3: small:large = 2:1)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", required=True)
    p.add_argument("--force", action="store_true")


def cmd_random(a):
    ratio = a.ratio if a.ratio is not None else (1.4 if a.dim == 2 else 1.0)
    memory.check(f"random (N = {a.n}, {a.dim}D)", memory.estimate_random(a.n, a.dim))
    pk = random_packing(a.n, a.dim, a.alpha, a.phi, seed=a.seed, ratio=ratio,
                        large_fraction=a.large_fraction)
    write_packings(a.out, {"/random": pk}, overwrite=a.force)
    print(f"wrote {a.out}: N={pk.N} dim={pk.dim} alpha={pk.alpha:g} phi={pk.phi:.6f}")
    return 0


def run(a, petsc_args):
    with output_lock(a.out, lambda: check_output(a.out, a.force)):
        return cmd_random(a)
