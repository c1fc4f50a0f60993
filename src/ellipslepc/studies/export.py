"""Packings and their modes as extended XYZ (the frames are written by :mod:`ellipslepc.io.xyz`).

Contract: :func:`write_xyz` takes {group: Packing}, computes the lowest modes where asked (dense
spectra) and writes one frame per packing, or the frames of one animated mode;
:func:`packings_from_file` reads the packings of a packing file or of a study results file.
"""
from __future__ import annotations

import math

import h5py
import numpy as np

from .. import spectra
from ..core.geometry import rotate_orientation, tangent_basis
from ..errors import InputError
from ..io.packings import read_packings
from ..io.xyz import comment as _comment
from ..io.xyz import frame as _frame
from ..io.xyz import write_frames
from ..mechanics.assembly import mass_metric
from .pictures import record_packing
from .runner import read_study


def mode_displacements(pk, vectors):
    """Real displacements of mass-weighted unit modes (n, K): list of (translation (N, 3),
    rotation (N,) in 2D / (N, 3) rotation vectors in 3D)."""
    g = mass_metric(pk.mass, pk.inertia, pk.dim)
    d, df = pk.dim, pk.d_f
    out = []
    for k in range(vectors.shape[1]):
        u = (vectors[:, k] / np.sqrt(g)).reshape(pk.N, df)
        t = u[:, :d]
        if d == 2:
            t = np.column_stack([t, np.zeros(pk.N)])
            rot = u[:, 2]
        else:
            e1, e2 = tangent_basis(pk.orientation)
            rot = u[:, 3:4] * e1 + u[:, 4:5] * e2
        out.append((t, rot))
    return out


def lowest_modes(pk, k):
    """(eigenvalues, vectors) of the lowest k non-trivial modes (dense)."""
    r = spectra.analyse(pk, solver="dense", nev=k, vectors=True, dos=False, quantities="m")
    idx = np.asarray(r.datasets["vector_index"])
    return np.asarray(r.datasets["eigenvalues"])[idx], np.asarray(r.datasets["eigenvectors"]), \
        idx, float(r.attrs["omega_unit"])


def write_xyz(path, packings, modes=0, animate=None, frames=24, amplitude=0.2):
    """Write {group: Packing} to `path` (extended XYZ, atomic).  modes: add the lowest `modes`
    non-trivial modes as columns; animate: a mode number (1 = lowest non-trivial) of the first
    packing, drawn over `frames` phases with displacement amplitude `amplitude` x b_s (the largest
    particle displacement).  Returns the number of frames."""
    out = []
    for group, pk in packings.items():
        extra = []
        comment = _comment(pk, group)
        if modes or animate:
            k = max(modes, animate or 0)
            ev, V, idx, unit = lowest_modes(pk, min(k, pk.N * pk.d_f - pk.dim))
            disp = mode_displacements(pk, V)
            for j in range(min(modes, len(disp))):
                t, rot = disp[j]
                extra += [(f"mode_{j + 1}", t), (f"mode_{j + 1}_rot", rot)]
            comment += " modes_omega=\"" + " ".join(
                f"{math.sqrt(max(e, 0)) * unit:.6g}" for e in ev[:modes]) + "\""
        if animate:
            t, rot = disp[animate - 1]
            g = mass_metric(pk.mass, pk.inertia, pk.dim)
            urot = (V[:, animate - 1] / np.sqrt(g)).reshape(pk.N, pk.d_f)[:, pk.dim:]
            bs = 2.0 * float(np.min(pk.semi_axes[:, 1]))
            scale = amplitude * bs / max(np.abs(t).max(), 1e-300)
            omega = math.sqrt(max(ev[animate - 1], 0)) * unit
            for f in range(frames):
                s = scale * math.sin(2 * math.pi * f / frames)
                pos = pk.position + s * t[:, :pk.dim]
                mu = rotate_orientation(pk.orientation, s * urot)
                out.append(_frame(pk, pos, mu, [], comment + f' mode={animate} '
                                  f'omega={omega:.6g} frame={f}'))
            break
        out.append(_frame(pk, pk.position, pk.orientation, extra, comment))
    return write_frames(path, out)


def packings_from_file(path):
    """{group: Packing} of a packing file or of a study results file."""
    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format")
            fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    except Exception:
        raise InputError(f"{path}: not an HDF5 file") from None
    if fmt == "ellipslepc-study":
        res = read_study(path)
        out = {}
        for r in res.records:
            out[r.group] = record_packing(r)
        return out
    return read_packings(path)
