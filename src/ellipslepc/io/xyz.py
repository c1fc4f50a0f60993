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

import numpy as np

from . import atomic

__all__ = ["quaternion_from_x", "frame", "comment", "write_frames"]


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

def frame(pk, pos, mu, extra_cols, comment):
    """One extended-XYZ frame (text) of packing `pk` drawn at positions `pos`, axes `mu`,
    with extra per-particle columns [(name, array (N,) or (N, k))]."""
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

def comment(pk, group):
    """The frame comment: the packing's group and scalar attributes."""
    return (f'group="{group}" dim={pk.dim} N={pk.N} alpha={pk.alpha:.10g} phi={pk.phi:.12g} '
            f'dphi={pk.dphi:.6g} phi_J={pk.phi_J:.12g} seed={pk.seed} '
            f'contact_model={pk.contact_model}')


def write_frames(path, frames) -> int:
    """Write the frames (strings from :func:`frame`) to `path`, atomically; their number."""
    atomic.write_text(path, "".join(frames))
    return len(frames)
