"""`ellipslepc info`: what a packing file holds (N, phi, V/N, contacts, residual, pressure)."""
from __future__ import annotations

import numpy as np

from ..core.packing import CONTACT_MODELS
from ..errors import UsageError
from ..io.packings import read_packings
from ..mechanics.potential import system_from_packing

HELP = 'summary of the packings in a file'


def add_arguments(p):
    p.add_argument("file")
    p.add_argument("--contact", choices=CONTACT_MODELS, default=None,
                   help="contact model for the evaluation (default: the file's)")


def cmd_info(a):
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


def run(a, petsc_args):
    return cmd_info(a)
