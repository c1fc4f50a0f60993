"""`ellipslepc matrix`: H, S or M of a packing as scipy .npz or PETSc binary (in parallel)."""
from __future__ import annotations

import io as _stdio
import os

import scipy.sparse as sp

from .. import memory
from ..core.packing import CONTACT_MODELS
from ..errors import UsageError
from ..io import atomic
from ..io.packings import read_packing
from ..mechanics.assembly import assemble, assemble_petsc
from ..mechanics.potential import system_from_packing
from ..parallel import init, world
from .args import check_output

HELP = 'export H, S or M of a packing'


def add_arguments(p):
    p.add_argument("file")
    p.add_argument("--which", choices=("M", "H", "S"), default="M")
    p.add_argument("--mass-weighted", action="store_true")
    p.add_argument("--group", default=None, help="packing group (default: the only one)")
    p.add_argument("--out", required=True, help=".npz (scipy) or .petsc/.bin (PETSc binary)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--contact", choices=CONTACT_MODELS, default=None)


def cmd_matrix(a, petsc_args):
    out = a.out
    kind = "npz" if out.endswith(".npz") else ("petsc" if out.endswith((".petsc", ".bin", ".dat"))
                                             else None)
    if kind is None:
        raise UsageError("--out: suffix must be .npz (scipy) or .petsc/.bin/.dat (PETSc binary)")
    check_output(out, a.force)
    pk = read_packing(a.file, a.group)
    memory.check(f"matrix of {a.file} (N = {pk.N}, {pk.dim}D)", memory.estimate_matrix(pk.N, pk.dim))
    system = system_from_packing(pk, model=a.contact)
    tmp = atomic.temporary_name(out)
    if kind == "npz":
        A = assemble(system, which=(a.which,), mass=pk.mass, inertia=pk.inertia,
                     mass_weighted=a.mass_weighted)[a.which]
        buf = _stdio.BytesIO()            # the zip is built in memory: a failed write (disk full)
        sp.save_npz(buf, A)               # then leaves no half-closed ZipFile behind
        atomic.write_bytes(out, buf.getbuffer())
    else:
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
            atomic.commit(tmp, out)
            if os.path.exists(tmp + ".info"):
                atomic.commit(tmp + ".info", out + ".info")
        A = None
    if world()[0] == 0:
        print(f"wrote {out}: {a.which}{' (mass-weighted)' if a.mass_weighted else ''}, "
              f"{pk.N * system.d_f} x {pk.N * system.d_f}")
    return 0


def run(a, petsc_args):
    return cmd_matrix(a, petsc_args)
