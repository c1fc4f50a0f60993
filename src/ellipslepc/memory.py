"""Memory budget and per-command estimates: refuse with one line before the machine swaps.

:func:`budget` is what this process may still allocate: the smallest of MemAvailable
(/proc/meminfo), the cgroup limit minus its usage (v2 ``memory.max`` - ``memory.current``, or
v1 ``memory.limit_in_bytes`` - ``memory.usage_in_bytes``) and the room left under RLIMIT_AS /
RLIMIT_DATA (limit minus the current VmSize / VmData), or ``ELLIPSLEPC_MEMORY_LIMIT`` when set
("2G", "500M", "1.5GiB", "123456" bytes), which replaces the detection.

The ``estimate_*`` functions give the memory a command will allocate *on top of* the process
at the time of the check (imports, numba, PETSc: 0.2-0.25 GB, already paid).  They are models
fitted to peak RSS measured with ``/usr/bin/time -f %M`` (``./run bench robustness_memory``,
points in benchmarks/out/memory.json; the table in docs/robustness.md, "Limits"), each with a
safety factor SAFETY on the fitted slope.

:func:`check` raises :class:`~ellipslepc.errors.ResourceError` (a ``MemoryError``) "out of
memory: <what> needs about X GiB, Y GiB available (set ELLIPSLEPC_MEMORY_LIMIT to override)";
the command line prints it as one line, status 1.

Layer: beside :mod:`ellipslepc.core` (it knows d_f from the geometry and nothing above).  The
study estimate, which needs the spectral solver choice, is
:func:`ellipslepc.studies.config.estimate_study`.
"""
from __future__ import annotations

import math
import os
import re
import resource
from typing import Mapping, Optional

from .core.geometry import dof_per_particle
from .errors import InputError, ResourceError

__all__ = ["budget", "parse_size", "check", "check_relax", "estimate_pack", "estimate_relax",
           "estimate_modes_dense", "estimate_modes_slepc", "estimate_matrix",
           "estimate_quartic", "estimate_figures", "dense_bytes", "estimate_modes",
           "estimate_random", "estimate_sweep", "sweep_disk_bytes", "estimate_study_results",
           "estimate_bins", "estimate_deltas", "estimate_frames", "check_declared", "ENV",
           "SAFETY"]

ENV = "ELLIPSLEPC_MEMORY_LIMIT"
SAFETY = 1.25          # on every fitted slope: the measured points scatter by ~10-20 %
GiB = float(1 << 30)

# ------------------------------------------------------------------------------ the budget

_UNITS = {"": 1, "B": 1, "K": 1 << 10, "KB": 1 << 10, "KIB": 1 << 10, "M": 1 << 20,
          "MB": 1 << 20, "MIB": 1 << 20, "G": 1 << 30, "GB": 1 << 30, "GIB": 1 << 30,
          "T": 1 << 40, "TB": 1 << 40, "TIB": 1 << 40}


def parse_size(text) -> int:
    """'2G', '500M', '1.5GiB', '4096' (bytes) -> bytes (binary units).  ValueError if bad."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
    if not m or m.group(2).upper() not in _UNITS:
        raise InputError(f"{ENV}: expected a size like 2G or 500M, got {text!r}")
    v = float(m.group(1)) * _UNITS[m.group(2).upper()]
    if not math.isfinite(v) or v < 0:
        raise InputError(f"{ENV}: expected a size like 2G or 500M, got {text!r}")
    return int(v)


def _read_int(path) -> Optional[int]:
    try:
        with open(path) as fh:
            s = fh.read().strip()
    except OSError:
        return None
    if s == "max":
        return None
    try:
        return int(s)
    except ValueError:
        return None


def mem_available() -> Optional[int]:
    """MemAvailable of /proc/meminfo in bytes (None if unknown)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_dirs():
    """(v2 dirs, v1 memory dirs) of this process, innermost first, plus the mount roots."""
    v2, v1 = [], []
    try:
        with open("/proc/self/cgroup") as fh:
            lines = fh.read().splitlines()
    except OSError:
        lines = []
    for ln in lines:
        parts = ln.split(":", 2)
        if len(parts) != 3:
            continue
        hid, ctrl, path = parts
        if hid == "0" and ctrl == "":
            v2.append(os.path.join("/sys/fs/cgroup", path.lstrip("/")))
        elif "memory" in ctrl.split(","):
            v1.append(os.path.join("/sys/fs/cgroup/memory", path.lstrip("/")))
    v2.append("/sys/fs/cgroup")
    v1.append("/sys/fs/cgroup/memory")
    return v2, v1


def cgroup_room() -> Optional[int]:
    """Limit minus usage of this process's memory cgroup (v2 or v1), None without a limit."""
    v2, v1 = _cgroup_dirs()
    rooms = []
    for d in v2:
        lim = _read_int(os.path.join(d, "memory.max"))
        cur = _read_int(os.path.join(d, "memory.current"))
        if lim is not None and cur is not None:
            rooms.append(lim - cur)
    for d in v1:
        lim = _read_int(os.path.join(d, "memory.limit_in_bytes"))
        cur = _read_int(os.path.join(d, "memory.usage_in_bytes"))
        if lim is not None and cur is not None and lim < (1 << 60):   # v1 "no limit": ~2^63
            rooms.append(lim - cur)
    return max(0, min(rooms)) if rooms else None


def _vm(field) -> Optional[int]:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


#: address space grows faster than RSS (glibc arenas, OpenBLAS buffers, thread stacks):
#: 2D N = 1500 dense modes raised VmRSS by ~1.0 GB and VmSize by ~1.4 GB; under
#: `prlimit --as=1.6G` with the full room counted the check passed and numpy's MemoryError
#: ended the run after 48 s.  So only this fraction of the room under RLIMIT_AS/DATA counts.
RLIMIT_FRACTION = 0.7


def rlimit_room() -> Optional[int]:
    """RLIMIT_FRACTION x the room under RLIMIT_AS (minus VmSize) and RLIMIT_DATA (minus
    VmData), None if unlimited."""
    rooms = []
    for lim, field in ((resource.RLIMIT_AS, "VmSize"), (getattr(resource, "RLIMIT_DATA", None),
                                                        "VmData")):
        if lim is None:
            continue
        soft = resource.getrlimit(lim)[0]
        if soft == resource.RLIM_INFINITY:
            continue
        used = _vm(field) or 0
        rooms.append(int(RLIMIT_FRACTION * max(0, soft - used)))
    return min(rooms) if rooms else None


def budget() -> Optional[int]:
    """Bytes this process may still allocate (see the module doc); None if nothing is known."""
    env = os.environ.get(ENV, "").strip()
    if env:
        return parse_size(env)
    known = [v for v in (mem_available(), cgroup_room(), rlimit_room()) if v is not None]
    return min(known) if known else None


def gib(b) -> str:
    g = b / GiB
    return f"{g:.2f}" if g < 10 else f"{g:.1f}"


def check(what: str, need_bytes: float, available: Optional[float] = None,
          hint: Optional[str] = None) -> None:
    """ResourceError (a MemoryError, one line) if ``need_bytes`` exceeds the budget (``available``: a budget
    given by the caller instead of :func:`budget`)."""
    avail = budget() if available is None else available
    if avail is None or need_bytes <= avail:
        return
    extra = f"{hint}, or set {ENV} to override" if hint else f"set {ENV} to override"
    raise ResourceError(f"out of memory: {what} needs about {gib(need_bytes)} GiB, "
                      f"{gib(max(avail, 0))} GiB available ({extra})")


# ------------------------------------------------------------------------------ the models
#
# Measured peak RSS (benchmarks/out/memory.json, `./run bench robustness_memory`; 2D unless
# said; MiB; the process before any work: 175 (info: numba, h5py), 228 with PETSc):
#   random          N = 1e5 / 1e6 / 3e6:                     72 / 279 / 620  (no numba)
#   pack --dphi 1e-4  N = 256 / 1024:                        221 / 236
#   relax (auto)    N = 2500 / 5000 (Newton by SuperLU):     271 / 330
#                   N = 1e4 (Newton by MUMPS, n >= 20000):   4600 (a leak, see below)
#   modes dense     n = 900 / 1800 / 3000 (all, --dos):      233 / 360 / 569
#   modes slepc 2D  n = 3e4 / 9e4 (nev 100):                 373 / 666
#   modes slepc 3D  n = 6000 / 12000 (nev 100):              271 / 317
#   matrix          N = 1e5 / 3e5:                           367 / 746
#   quartic         N = 1000 / 3000 (3 modes, 5 deltas):     519 / 2895  (~ n^2: dense eigh)
#   study           N = 256, quartic (1 task):               255
# Every model below lies above these points (minus the 175 MiB base) by 0-60 %.
#
# relax at 2D N = 1e4: minimize.newton_solve leaks its MUMPS factor (~46 MB per Newton step at
# n = 3e4: the PC and the Vecs are not destroyed), so relax / pack above 20000 DOFs grow with
# the number of Newton steps; the models below assume that is fixed.

#: pack / relax: bytes per degree of freedom (neighbour lists, FIRE state, the sparse Hessian
#: and SuperLU's fill for Newton): 2D N = 2500 -> 5000: +59 MiB per 2500 particles = 8.3 kB
#: per DOF.  Newton uses MUMPS from relax.newton.NEWTON_MUMPS_MIN_N = 500 DOFs on (since
#: 2026-12-16; SuperLU below); this fit, made when SuperLU ran up to 20000 DOFs, bounds MUMPS's
#: smaller factor there, and above 20000 DOFs the MUMPS factor is added (2D: ~130-180
#: factor entries per DOF; 3D: entries ~ n^1.54, the SLEPc model below).
RELAX_PER_DOF = 8.3e3
#: the intercept of that fit (TAO / PETSc set-up, the first neighbour list): 37 MiB
RELAX_BASE = 64 * 2**20
#: the packing arrays themselves (position, orientation, semi_axes, mass, inertia, copies)
PACKING_PER_PARTICLE = 8 * 20


def _dof(N, dim):
    return int(N) * dof_per_particle(int(dim))


def estimate_random(N, dim=2):
    """random: the arrays and the in-memory HDF5 image (random 1e6 -> 3e6: 171 B/particle)."""
    return SAFETY * 180.0 * int(N) * (1 if int(dim) == 2 else 1.6)


def _mumps_factor_bytes(n, dim):
    """MUMPS factor + workspace of an n-DOF packing matrix (docs/benchmarks.md, Spectra):
    factor entries 2D: 63 + 40 log10(n / 3e3) per DOF (63, 91, 133 at n = 3e3, 3e4, 3e5; 165
    at n = 3e6, where 4.9e8 were measured); 3D: 4.96e7 (n / 40960)^1.54 (1.39e8 at n = 8e4).
    8 bytes each plus 40 % MUMPS workspace (INFOG(22) = 462 MB at 4.08e7 entries)."""
    n = max(int(n), 1)
    if int(dim) == 2:
        per = max(30.0, 63.0 + 40.0 * math.log10(n / 3e3))
        entries = per * n
    else:
        entries = 4.96e7 * (n / 40960.0) ** 1.54
    return 1.4 * 8.0 * entries


def estimate_relax(N, dim=2):
    """relax / one jam of pack: per DOF, plus the MUMPS factor of Newton above 20000 DOFs (below,
    the per-DOF fit covers it)."""
    n = _dof(N, dim)
    need = RELAX_BASE + SAFETY * (RELAX_PER_DOF * n + PACKING_PER_PARTICLE * int(N))
    if n >= 20000:
        need += SAFETY * _mumps_factor_bytes(n, dim)
    return need


def estimate_pack(N, dim=2, n_dphi=1):
    """pack: one relax-sized working set (seeds run one after the other) plus the finished
    packings of the ladder kept until they are written."""
    return estimate_relax(N, dim) + (n_dphi + 1) * PACKING_PER_PARTICLE * int(N)


def estimate_modes_dense(n, quantities="all"):
    """The dense path: M, its deflated copy, eigenvectors and LAPACK work (4 n^2 doubles),
    plus dense H and S ("all"): spectra.dense_memory, 48 (32) bytes per n^2, plus DENSE_BASE.
    Measured 2D (all, with D(omega)): 38-52 bytes per n^2 at n = 900 .. 3000, and 58 MiB above
    the 175 MiB base at n = 900 (model 37 + 64)."""
    return float(dense_bytes(n, quantities)) + DENSE_BASE


def dense_bytes(n, quantities="all"):
    """Peak bytes of the dense path: M, its deflated copy, the eigenvectors and LAPACK's work
    (about 4 n^2 doubles), plus the dense H and S for their spectra ("all")."""
    return (4 + (2 if quantities == "all" else 0)) * 8 * int(n) ** 2


#: the intercept of the dense path (scipy / LAPACK set-up, the sparse matrices)
DENSE_BASE = 64 * 2**20


def estimate_modes_slepc(n, dim=2, nev=100, ranks=1, vectors=False):
    """SLEPc + MUMPS, all ranks together: the MUMPS factor, the Krylov basis (ncv = max(2 nev,
    nev + 32) vectors of n, counted twice: the BV and its orthogonalisation / restart copies),
    the assembled matrix (~ 8 d_f entries of 12 bytes per DOF, twice: scipy and PETSc) and the
    gathered eigenvectors.  Measured: 2D N = 984,064 on 2 ranks 9.2 + 9.0 GB peak (model
    20.8 GB), 2D N = 1e4 0.15 GB above the base (model 0.18), 3D N = 16,000 on 1 rank 2.2 GB
    (model 2.6)."""
    n = int(n)
    nev = int(nev or 100)
    ncv = max(2 * nev, nev + 32)
    df = dof_per_particle(int(dim))
    basis = 2 * 8.0 * ncv * n
    mat = 2 * 12.0 * 8 * df * n
    vec = 8.0 * nev * n if vectors else 0.0
    return SAFETY * (_mumps_factor_bytes(n, dim) + basis + mat + vec)


def estimate_modes(N, dim, solver, nev=None, quantities="all", vectors=False, ranks=1):
    n = _dof(N, dim)
    if solver == "dense":
        return estimate_modes_dense(n, quantities)
    return estimate_modes_slepc(n, dim, nev or 100, ranks, vectors)


#: matrix: bytes per DOF (scipy COO -> CSR copies and the npz image); fitted: 2D N = 1e5 ->
#: 3e5 (n = 3e5 -> 9e5): 367 -> 746 MiB, 662 bytes per DOF.  3D rows hold ~3x the entries
#: (d_f = 5, z ~ 10): x 3, not measured.
MATRIX_PER_DOF = 700.0


def estimate_matrix(N, dim=2):
    """matrix: the sparse matrix and its npz image, linear in n (MATRIX_PER_DOF)."""
    n = _dof(N, dim)
    return SAFETY * MATRIX_PER_DOF * n * (1 if int(dim) == 2 else 3.0)


#: quartic: bytes per n^2.  The null-space defect needs the dense eigh of the mass-weighted H
#: (quartic.py): H, its eigenvectors and LAPACK's work.  Fitted: 2D N = 1000 -> 3000 (n = 3000
#: -> 9000): 519 -> 2895 MiB, i.e. 2376 MiB per 7.2e7 = 34.6 bytes per n^2 (exponent 2.02).
QUARTIC_PER_N2 = 36.0


def estimate_quartic(N, dim=2, n_modes=1, n_vectors=0, n_deltas=33):
    """quartic: the dense eigh of H (QUARTIC_PER_N2 n^2) plus the eigenvectors read from the
    modes file (n_vectors x n doubles)."""
    n = _dof(N, dim)
    return SAFETY * (QUARTIC_PER_N2 * n * n + 8.0 * n * max(int(n_vectors), 1))


def estimate_figures(path) -> float:
    """figures: the results file read whole (read_study) plus matplotlib's figures."""
    try:
        size = os.path.getsize(path)
    except OSError:
        size = 0
    return 3.0 * size + 150 * 2**20


# ------------------------------------------------------------------------------ sizes a user sets
#
# Every size a user controls is bounded before anything is allocated (issue 16): the number of
# seeds of a sweep, the tasks of a study, D(omega) bins, delta grids, export frames and the
# declared sizes of the datasets of an input file.  These models count what such a size
# allocates (or writes) as a whole; a command checks them with :func:`check` (memory) and
# io.atomic.space_check (disk) before any work.

#: bytes a stored packing takes per particle (position, orientation, semi_axes, mass, inertia:
#: up to 3 + 3 + 3 + 1 + 1 doubles in 3D) and per group (HDF5 headers, attributes)
PACKING_BYTES_PER_PARTICLE = 8 * 11
GROUP_BYTES = 8192
#: a study record per packing: the spectral arrays kept per DOF (eigenvalues, trivial,
#: H/S projections, translational, H and S eigenvalues) and the packing itself
RECORD_DOUBLES_PER_DOF = 8


def estimate_sweep(n_seeds, N, dim=2, n_dphi=1):
    """The results of ``pack --seeds``: every packing of every seed, held at once when the
    shards are merged into OUT (the dict of packings and the in-memory HDF5 image: x 2)."""
    per = PACKING_BYTES_PER_PARTICLE * int(N) + GROUP_BYTES
    return 2.0 * int(n_seeds) * (int(n_dphi) + 1) * per


def sweep_disk_bytes(n_seeds, N, dim=2, n_dphi=1):
    """Disk a sweep needs at its end: the shards and the merged file (x 2)."""
    return estimate_sweep(n_seeds, N, dim, n_dphi)


def estimate_study_results(n_packings, n_dof, n_quartic_values=0):
    """A study's results held at once (read_study for figures and the report, the merge's
    in-memory image): per packing record RECORD_DOUBLES_PER_DOF doubles per DOF, the quartic
    curves and a group's overhead; x 2."""
    per = 8.0 * (RECORD_DOUBLES_PER_DOF * int(n_dof) + int(n_quartic_values)) + GROUP_BYTES
    return 2.0 * int(n_packings) * per


def estimate_bins(bins, n_packings=1):
    """D(omega) on ``bins`` log bins: edges, counts, density and the histogram's work (4
    arrays of doubles) per packing kept."""
    return 4 * 8.0 * int(bins) * max(int(n_packings), 1)


def estimate_deltas(n_deltas, n_modes=1, networks=2):
    """A delta grid of ``n_deltas`` points: the grid and the Delta V / contact-change curves
    of every mode and network (about 6 doubles per point and mode)."""
    return 8.0 * int(n_deltas) * (1 + 6 * max(int(n_modes), 1) * max(int(networks), 1))


def estimate_frames(n_frames, N, columns=14):
    """Extended XYZ: ``n_frames`` frames of ``N`` lines of about ``columns`` numbers (18
    characters each), built as strings and joined (x 2)."""
    return 2.0 * int(n_frames) * int(N) * (18.0 * int(columns) + 8)


def check_declared(what: str, nbytes: float) -> None:
    """:func:`check` of the declared size of the data an input file says it holds (read
    whole): a small file can declare datasets of terabytes (chunked, never written)."""
    check(f"{what} (declared dataset sizes)", float(nbytes))


# ------------------------------------------------------------------------------ checks

def check_relax(packs: Mapping[str, object], what="relax") -> None:
    """For cmd_relax: MemoryError (one line) before any work if the largest packing of
    ``packs`` ({group: Packing}, as io.read_packings returns) does not fit."""
    if not packs:
        return
    g, pk = max(packs.items(), key=lambda kv: kv[1].N * kv[1].d_f)
    check(f"{what} of {g} (N = {pk.N}, {pk.dim}D)", estimate_relax(pk.N, pk.dim))
