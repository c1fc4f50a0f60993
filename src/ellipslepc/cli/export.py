"""`ellipslepc export FILE.h5 --out F.xyz`: packings (and modes) as extended XYZ for OVITO."""
from __future__ import annotations

import os

from .. import memory
from ..io import atomic
from ..io.results import declared_file_bytes
from ..studies.export import packings_from_file, write_xyz
from .args import UsageError, check_output, file_kind, output_lock

HELP = "extended-XYZ export of packings and normal modes (OVITO)"


def add_arguments(p):
    p.add_argument("file", help="packing file or study results file")
    p.add_argument("--out", required=True, help="output .xyz (extended XYZ)")
    p.add_argument("--group", action="append", default=None,
                   help="packing group(s) to export (default: all); substring match")
    p.add_argument("--modes", type=int, default=0,
                   help="add the lowest K non-trivial modes as per-particle columns")
    p.add_argument("--animate", type=int, default=None, metavar="MODE",
                   help="instead: frames of one packing oscillating along mode MODE (1 = lowest)")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--amplitude", type=float, default=0.2,
                   help="animation amplitude: largest displacement in units of b_s")
    p.add_argument("--force", action="store_true")


def run(a, petsc_args):
    with output_lock(a.out, lambda: check_outputs_of(a)):
        return cmd_export(a)


def check_outputs_of(a):
    """Every argument check, then --out (before the lock is taken and again under it)."""
    if not a.out.endswith(".xyz"):
        raise UsageError("ellipslepc export: --out must end in .xyz")
    if a.modes < 0:
        raise UsageError("ellipslepc export: --modes must be >= 0")
    if a.animate is not None and a.animate < 1:
        raise UsageError("ellipslepc export: --animate must be >= 1")
    if a.frames < 1 or not a.amplitude > 0:
        raise UsageError("ellipslepc export: --frames must be >= 1 and --amplitude > 0")
    if not os.path.exists(a.file):
        raise UsageError(f"ellipslepc export: {a.file}: file does not exist")
    kind = file_kind(a.file)
    if kind is not None and kind != "a symbolic link" or not os.path.isfile(a.file):
        raise UsageError(f"ellipslepc export: {a.file} is {kind or 'not a regular file'}, not "
                         "a packing or results file")
    check_output(a.out, a.force, inputs=[a.file])


def cmd_export(a):
    memory.check_declared(f"export of {a.file}", 2.0 * declared_file_bytes(a.file))
    try:
        packs = packings_from_file(a.file)
    except ValueError as e:
        raise UsageError(f"ellipslepc export: {e}") from None
    if not packs:
        raise UsageError(f"ellipslepc export: {a.file} holds no packings")
    if a.group:
        packs = {g: p for g, p in packs.items() if any(s in g for s in a.group)}
        if not packs:
            raise UsageError(f"ellipslepc export: no group matches {', '.join(a.group)}")
    n_frames = a.frames if a.animate is not None else len(packs)
    first = next(iter(packs.values()))
    need = memory.estimate_frames(n_frames, max(pk.N for pk in packs.values())
                                  if a.animate is None else first.N, 14 + 3 * a.modes)
    memory.check(f"export of {n_frames} frame(s)", need)
    if a.modes or a.animate is not None:       # the modes come from the dense path
        big = max(packs.values(), key=lambda pk: pk.N * pk.d_f)
        memory.check(f"export --modes/--animate of N = {big.N} (dense modes)",
                     memory.estimate_modes_dense(big.N * big.d_f, "m"))
    atomic.space_check(os.path.abspath(a.out), need / 2)
    if a.animate is not None:
        packs = dict([next(iter(packs.items()))])
        n_dof = next(iter(packs.values())).N * next(iter(packs.values())).d_f
        if a.animate > n_dof:
            raise UsageError(f"ellipslepc export: --animate {a.animate}: only {n_dof} modes")
    n = write_xyz(a.out, packs, modes=a.modes, animate=a.animate, frames=a.frames,
                  amplitude=a.amplitude)
    print(f"wrote {a.out}: {n} frame(s) of extended XYZ ({len(packs)} packing(s)"
          + (f", {a.modes} mode(s) per packing" if a.modes else "")
          + (f", mode {a.animate} animated" if a.animate else "") + ")")
    return 0
