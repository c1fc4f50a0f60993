"""Extended-XYZ export of packings and their normal modes (read by OVITO, ASE).

One frame per packing: ``Lattice`` (the periodic box; 2D boxes get a z extent of 4 B_max and
pbc "T T F"), and per particle the columns

    species:S:1  pos:R:3  aspherical_shape:R:3  orientation:R:4  radius:R:1  [mode_<k>:R:3
    mode_<k>_rot:R:1 (2D) | :R:3 (3D) ...]

OVITO maps ``aspherical_shape`` (semi-axes A, B, B: the long axis along local x) and
``orientation`` (quaternion x, y, z, w rotating local x onto the particle axis mu) to its
Aspherical Shape and Orientation properties: choose the ellipsoid particle shape in the
Particles visual element.  ``species`` is S (small) or L (large).  Mode columns hold the real
displacement u = Gm^-1/2 e_k of the unit mass-weighted eigenvector e_k (translation; rotation
angle in 2D, rotation vector in 3D); ``animate`` writes one frame per phase of a single mode,
positions and orientations displaced by amplitude x sin(phase) x u.
"""
from __future__ import annotations

import math
import os

import numpy as np


def quaternion_from_x(mu):
    """Unit quaternions (x, y, z, w) rotating e_x onto the unit vectors mu (N, 3)."""
    mu = np.asarray(mu, dtype=float)
    ex = np.array([1.0, 0.0, 0.0])
    c = np.cross(np.broadcast_to(ex, mu.shape), mu)
    w = 1.0 + mu[:, 0]
    q = np.column_stack([c, w])
    bad = w < 1e-12                       # mu = -e_x: half turn about z
    q[bad] = [0.0, 0.0, 1.0, 0.0]
    return q / np.linalg.norm(q, axis=1)[:, None]


def _as3(pk, pos, mu):
    if pk.dim == 2:
        pos = np.column_stack([pos, np.zeros(len(pos))])
        mu = np.column_stack([mu, np.zeros(len(mu))])
    return pos, mu


def mode_displacements(pk, vectors):
    """Real displacements of mass-weighted unit modes (n, K): list of (translation (N, 3),
    rotation (N,) in 2D / (N, 3) rotation vectors in 3D)."""
    from .assembly import mass_metric
    from .geometry import tangent_basis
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


def _frame(pk, pos, mu, extra_cols, comment):
    pos3, mu3 = _as3(pk, pos, mu)
    q = quaternion_from_x(mu3)
    A, B = pk.semi_axes[:, 0], pk.semi_axes[:, 1]
    L = np.asarray(pk.box, dtype=float)
    if pk.dim == 2:
        Lz = 4.0 * B.max()
        lattice = f"{L[0]:.17g} 0 0 0 {L[1]:.17g} 0 0 0 {Lz:.17g}"
        pbc = "T T F"
    else:
        lattice = f"{L[0]:.17g} 0 0 0 {L[1]:.17g} 0 0 0 {L[2]:.17g}"
        pbc = "T T T"
    props = "species:S:1:pos:R:3:aspherical_shape:R:3:orientation:R:4:radius:R:1"
    for name, arr in extra_cols:
        props += f":{name}:R:{1 if arr.ndim == 1 else arr.shape[1]}"
    small = B.min()
    species = np.where(B > small * (1 + 1e-9), "L", "S")
    lines = [str(pk.N), f'Lattice="{lattice}" Properties={props} pbc="{pbc}" {comment}']
    wrapped = np.mod(pos3, np.append(L, 1e300)[:3]) if pk.dim == 3 else \
        np.column_stack([np.mod(pos3[:, :2], L), pos3[:, 2]])
    for i in range(pk.N):
        cols = [species[i]] + [f"{x:.12g}" for x in wrapped[i]] + \
            [f"{A[i]:.12g}", f"{B[i]:.12g}", f"{B[i]:.12g}"] + [f"{x:.12g}" for x in q[i]] + \
            [f"{B[i]:.12g}"]
        for _, arr in extra_cols:
            v = arr[i]
            cols += [f"{x:.8g}" for x in np.atleast_1d(v)]
        lines.append(" ".join(cols))
    return "\n".join(lines) + "\n"


def _comment(pk, group):
    return (f'group="{group}" dim={pk.dim} N={pk.N} alpha={pk.alpha:.10g} phi={pk.phi:.12g} '
            f'dphi={pk.dphi:.6g} phi_J={pk.phi_J:.12g} seed={pk.seed} '
            f'contact_model={pk.contact_model}')


def lowest_modes(pk, k):
    """(eigenvalues, vectors) of the lowest k non-trivial modes (dense)."""
    from . import spectra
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
            bs = 2.0 * float(np.min(pk.semi_axes[:, 1]))
            scale = amplitude * bs / max(np.abs(t).max(), 1e-300)
            omega = math.sqrt(max(ev[animate - 1], 0)) * unit
            for f in range(frames):
                s = scale * math.sin(2 * math.pi * f / frames)
                pos = pk.position + s * t[:, :pk.dim]
                if pk.dim == 2:
                    th = np.arctan2(pk.orientation[:, 1], pk.orientation[:, 0]) + s * rot
                    mu = np.column_stack([np.cos(th), np.sin(th)])
                else:
                    mu = _rotate(pk.orientation, s * rot)
                out.append(_frame(pk, pos, mu, [], comment + f' mode={animate} '
                                  f'omega={omega:.6g} frame={f}'))
            break
        out.append(_frame(pk, pk.position, pk.orientation, extra, comment))
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write("".join(out))
    os.replace(tmp, path)
    return len(out)


def _rotate(mu, w):
    """Rotate unit vectors mu (N, 3) by rotation vectors w (N, 3) (Rodrigues)."""
    th = np.linalg.norm(w, axis=1)
    k = np.where(th[:, None] > 0, w / np.maximum(th, 1e-300)[:, None], 0.0)
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    return mu * c + np.cross(k, mu) * s + k * np.sum(k * mu, axis=1)[:, None] * (1 - c)


def packings_from_file(path):
    """{group: Packing} of a packing file or of a study results file."""
    import h5py
    from .packing import Packing
    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format")
            fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    except Exception:
        raise ValueError(f"{path}: not an HDF5 file") from None
    if fmt == "ellipslepc-study":
        from .study import read_study
        res = read_study(path)
        out = {}
        for r in res.records:
            d = r.data
            out[r.group] = Packing.from_arrays(
                d["position"], d["orientation"], d["semi_axes"], d["box"], mass=d["mass"],
                inertia=d["inertia"], phi_J=float(r.attrs["phi_J"]), dphi=float(r.attrs["dphi"]),
                seed=int(r.attrs["seed"]), contact_model=str(r.attrs["contact"]))
        return out
    from .io import read_packings
    return read_packings(path)
