"""`ellipslepc matrix`: H, S or M of a packing as scipy .npz or PETSc binary (in parallel)."""
from __future__ import annotations

import errno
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
from ..parallel import world
from .args import check_outputs, output_lock, petsc_message, start_petsc

HELP = 'export H, S or M of a packing'


def add_arguments(p):
    p.add_argument("file")
    p.add_argument("--which", choices=("M", "H", "S"), default="M")
    p.add_argument("--mass-weighted", action="store_true")
    p.add_argument("--group", default=None, help="packing group (default: the only one)")
    p.add_argument("--out", required=True, help=".npz (scipy) or .petsc/.bin (PETSc binary)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--contact", choices=CONTACT_MODELS, default=None)


def _kind(out):
    kind = "npz" if out.endswith(".npz") else ("petsc" if out.endswith((".petsc", ".bin", ".dat"))
                                             else None)
    if kind is None:
        raise UsageError("--out: suffix must be .npz (scipy) or .petsc/.bin/.dat (PETSc binary)")
    return kind


def check_outputs_of(a):
    """--out and, for PETSc binary, the .info file PETSc writes next to it."""
    kind = _kind(a.out)
    outputs = [("--out", a.out)] + ([("--out (PETSc's .info)", a.out + ".info")]
                                   if kind == "petsc" else [])
    check_outputs(outputs, a.force, inputs=[a.file])


def cmd_matrix(a, petsc_args):
    out = a.out
    kind = _kind(out)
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
        PETSc = start_petsc(petsc_args)
        A = assemble_petsc(system, which=(a.which,), mass=pk.mass, inertia=pk.inertia,
                           mass_weighted=a.mass_weighted)[a.which]
        write_petsc(PETSc, A, out, tmp)
        A = None
    if world()[0] == 0:
        print(f"wrote {out}: {a.which}{' (mass-weighted)' if a.mass_weighted else ''}, "
              f"{pk.N * system.d_f} x {pk.N * system.d_f}")
    return 0


def write_petsc(PETSc, A, out, tmp):
    """Write the PETSc matrix ``A`` to ``out`` (and its ``.info``) with the collective binary
    viewer: every rank writes the temporary ``tmp``, rank 0 commits it.  A failed write (full
    disk, size limit, I/O error) removes the temporaries on rank 0 and raises one OSError
    naming ``out`` on every rank."""
    from mpi4py import MPI
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    tmp = mpi.bcast(tmp, root=0)
    rank = comm.getRank()
    n = A.getSize()[0]
    nnz = int(A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"])
    size = 16 + 4 * n + 12 * nnz          # header, row lengths, column indices, values
    err = None
    if rank == 0:
        atomic.remove_stale(out)
        try:
            atomic.space_check(tmp, size)
        except OSError as e:
            err = e
    err = mpi.bcast(err, root=0)
    if err is None:
        try:
            viewer = PETSc.Viewer().createBinary(tmp, mode="w", comm=comm)
            try:
                A.view(viewer)
            finally:
                viewer.destroy()
        except PETSc.Error as e:
            err = OSError(errno.EIO, f"cannot write the PETSc binary file ({petsc_message(e)})",
                          out)
        except OSError as e:
            err = e
    failed = mpi.allreduce(err is not None, op=MPI.LOR)
    if rank == 0:
        try:
            if failed:
                raise err if err is not None else OSError(errno.EIO, "another rank could not "
                                                          "write its part", out)
            atomic.commit(tmp, out)
            if os.path.exists(tmp + ".info"):
                atomic.commit(tmp + ".info", out + ".info")
        except BaseException:
            for t in (tmp, tmp + ".info"):
                if os.path.exists(t):
                    os.remove(t)
            if isinstance(err, OSError) and err.errno == errno.EIO:
                atomic.space_check(out, size)     # say "No space left" when that is why
            raise
    mpi.Barrier()
    if failed:
        raise err if err is not None else OSError(errno.EIO, "rank 0 could not write", out)


def run(a, petsc_args):
    with output_lock(a.out, lambda: check_outputs_of(a)):
        return cmd_matrix(a, petsc_args)
