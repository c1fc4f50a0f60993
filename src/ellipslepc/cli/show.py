"""`ellipslepc show PACK.h5 --out pic.png`: a picture of a packing, and of one of its modes."""
from __future__ import annotations

import os

from .. import spectra
from ..io.packings import read_packings
from ..studies.pictures import largest_dphi_group, mode_vector, picture
from .args import UsageError, check_output, output_lock, positive_int

HELP = "draw a packing to scale (contacts, forces, rattlers) and, optionally, one of its modes"


def add_arguments(p):
    p.add_argument("file", help="packing file")
    p.add_argument("--group", default=None,
                   help="packing group (default: the packing with the largest dphi)")
    p.add_argument("--modes-file", default=None, help="modes file (ellipslepc modes --vectors)")
    p.add_argument("--mode", type=positive_int("--mode"), default=None,
                   help="mode K of the modes file (1 = the lowest non-trivial mode)")
    p.add_argument("--z", type=float, default=None, dest="z0",
                   help="3D: draw the section by the plane z = Z (default the box's mid-plane)")
    p.add_argument("--out", required=True, help=".png or .pdf")
    p.add_argument("--force", action="store_true")


def check_outputs_of(a):
    if not a.out.lower().endswith((".png", ".pdf")):
        raise UsageError("ellipslepc show: --out must end in .png or .pdf")
    if (a.mode is None) != (a.modes_file is None):
        raise UsageError("ellipslepc show: --mode and --modes-file go together")
    check_output(a.out, a.force, inputs=[a.file, a.modes_file])


def run(a, petsc_args):
    with output_lock(a.out, lambda: check_outputs_of(a)):
        return cmd_show(a)


def cmd_show(a):
    packs = read_packings(a.file)
    if not packs:
        raise UsageError(f"ellipslepc show: {a.file} holds no packings")
    group = a.group if a.group is not None else largest_dphi_group(packs)
    if group not in packs:
        raise UsageError(f"ellipslepc show: {a.file} has no packing group {group}")
    pk = packs[group]
    vector, title = None, f"{group}: N = {pk.N}, alpha = {pk.alpha:.4g}, dphi = {pk.dphi:.3g}"
    if a.modes_file is not None:
        if not os.path.exists(a.modes_file):
            raise UsageError(f"ellipslepc show: --modes-file {a.modes_file} does not exist")
        modes = spectra.read_modes(a.modes_file, group=group, packing=pk)
        got = mode_vector(modes[group], a.mode)
        if got is None:
            raise UsageError(f"ellipslepc show: {group} has no stored eigenvector for mode "
                             f"{a.mode} (write them with `ellipslepc modes --vectors`)")
        vector, omega = got
        title += f"; mode {a.mode}, omega = {omega:.3g}"
    d = picture(pk, a.out, vector=vector, title=title, z0=a.z0)
    print(f"wrote {a.out}: {d.particles} particles, {d.contacts} contacts, {d.rattlers} "
          f"rattlers" + (f", mode {a.mode}" if vector is not None else ""))
    return 0
