"""Pictures of packings and of their modes (``ellipslepc show``): what a user wants to see first.

Contract: :func:`draw_packing` draws one packing, to scale, in its periodic box on a matplotlib
Axes and returns what it drew (:class:`Drawn`: the number of particles, periodic images,
contact lines and rattler marks, and the mode arrows); :func:`picture` writes such a drawing to
a PNG or PDF file through the atomic writer.

* 2D: every ellipse (its periodic images where it crosses the box), coloured by size (small /
  large of the bidisperse mixture); 3D: the section of the packing by the plane z = z0
  (default the box's mid-plane): every spheroid that the plane cuts, as its cross-section.  For a
  spheroid with shape matrix Q (docs/geometry.md, "Shape matrix") and t = z0 - z_c, the section
  is the ellipse y^T [(1 - t^2 / Q_zz)^-1 G_xy] y <= 1, G = Q^-1, centred at
  (x_c, y_c) - t G_xy^-1 G_xz (completing the square; 1 / Q_zz is the Schur complement of G_xy).
* contacts: a line between the centres of every surviving contact (rattlers removed, paper Sec.
  II E), its width proportional to the contact force, eps (1 - s) / sigma (the force along the
  centre line: ds/dr = 1/sigma along r);
* rattlers: drawn grey with a cross;
* a mode (``vector``: a mass-weighted unit eigenvector, as in the modes file): the real
  displacement u = Gm^-1/2 e (Eq. 20) as arrows at the centres (translations, red) and, for the
  rotations (blue), the displacement of the tip of the major axis (A dtheta at the tip in 2D; in
  3D the in-plane part of w x A mu, drawn from the section's centre), scaled so that the largest
  arrow is `arrow` x B_min long.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..core.contacts import contact_stats
from ..core.geometry import tangent_basis
from ..core.packing import Packing
from ..io import atomic
from ..mechanics.assembly import mass_metric
from ..mechanics.potential import system_from_packing

__all__ = ["Drawn", "draw_packing", "picture", "ellipse_outline_2x2", "mode_vector",
           "largest_dphi_group", "record_packing"]

SMALL, LARGE, RATTLER = "#6baed6", "#fd8d3c", "#bdbdbd"


@dataclass
class Drawn:
    """What a drawing holds (tests count these against the packing)."""
    particles: int = 0         # particles drawn (each once, not counting images)
    images: int = 0            # ellipse patches in all (particles + periodic images)
    contacts: int = 0          # contact lines
    rattlers: int = 0          # rattler marks
    arrows: int = 0            # mode arrows (translations + rotations)


def ellipse_outline_2x2(Q2):
    """(width, height, angle in degrees) of the ellipse {y : y^T Q2^-1 y <= 1}."""
    w, V = np.linalg.eigh(Q2)
    major = V[:, 1]
    return (2.0 * math.sqrt(max(w[1], 0.0)), 2.0 * math.sqrt(max(w[0], 0.0)),
            math.degrees(math.atan2(major[1], major[0])))


def _shapes(pk, z0=None):
    """Per particle: (width, height, angle) of its outline in the xy plane, the centre of that
    outline, and whether it is drawn (3D: cut by the plane z = z0)."""
    A, B = pk.semi_axes[:, 0], pk.semi_axes[:, 1]
    mu = pk.orientation
    centre = pk.position[:, :2].copy()
    if pk.dim == 2:
        ang = np.degrees(np.arctan2(mu[:, 1], mu[:, 0]))
        return np.column_stack([2 * A, 2 * B, ang]), centre, np.ones(pk.N, dtype=bool)
    Lz = float(pk.box[2])
    z0 = 0.5 * Lz if z0 is None else float(z0)
    out = np.zeros((pk.N, 3))
    cut = np.zeros(pk.N, dtype=bool)
    for k in range(pk.N):
        m = mu[k]
        Q = (A[k] ** 2 - B[k] ** 2) * np.outer(m, m) + B[k] ** 2 * np.eye(3)
        t = z0 - pk.position[k, 2]
        t -= Lz * np.rint(t / Lz)
        f = 1.0 - t * t / Q[2, 2]
        if f <= 0.0:
            continue
        G = np.linalg.inv(Q)
        Gxy = G[:2, :2]
        centre[k] -= t * np.linalg.solve(Gxy, G[:2, 2])
        out[k] = ellipse_outline_2x2(f * np.linalg.inv(Gxy))
        cut[k] = True
    return out, centre, cut


def _mode_displacement(pk, vector):
    """(translations (N, 2) in the xy plane, rotational tip displacements (N, 2))."""
    g = mass_metric(pk.mass, pk.inertia, pk.dim)
    u = (np.asarray(vector, dtype=float) / np.sqrt(g)).reshape(pk.N, pk.d_f)
    d = pk.dim
    A = pk.semi_axes[:, 0]
    if d == 2:
        th = u[:, 2]
        J_mu = np.column_stack([-pk.orientation[:, 1], pk.orientation[:, 0]])
        return u[:, :2], (A * th)[:, None] * J_mu
    e1, e2 = tangent_basis(pk.orientation)
    w = u[:, 3:4] * e1 + u[:, 4:5] * e2
    tip = np.cross(w, A[:, None] * pk.orientation)
    return u[:, :2], tip[:, :2]


def draw_packing(ax, pk, vector=None, z0=None, arrow=4.0, title=None) -> Drawn:
    """Draw packing `pk` on Axes `ax` (module docstring); `vector`: a mode to draw."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Ellipse, Rectangle

    drawn = Drawn()
    L = np.asarray(pk.box, dtype=float)
    system = system_from_packing(pk)
    fr = system.forces()
    pairs = fr.pairs[fr.s < 1.0]
    st = contact_stats(pairs, pk.N, pk.dim)
    ratt = st.rattler
    B = pk.semi_axes[:, 1]
    large = B > B.min() * (1 + 1e-9)
    shapes, x, keep = _shapes(pk, z0)
    reach = 0.5 * np.max(shapes[:, 0])
    for k in np.nonzero(keep)[0]:
        face = RATTLER if ratt[k] else (LARGE if large[k] else SMALL)
        w, h, ang = shapes[k]
        # the periodic images that reach into the box
        for sx in (-1, 0, 1):
            for sy in (-1, 0, 1):
                c = x[k] + np.array([sx, sy]) * L[:2]
                if not (-reach < c[0] < L[0] + reach and -reach < c[1] < L[1] + reach):
                    continue
                ax.add_patch(Ellipse(tuple(c), w, h, angle=ang, facecolor=face, edgecolor="k",
                                     linewidth=0.3, alpha=0.85, gid="particle"))
                drawn.images += 1
        drawn.particles += 1
        if ratt[k]:
            ax.plot([x[k, 0]], [x[k, 1]], marker="x", color="k", markersize=3, gid="rattler")
            drawn.rattlers += 1
    # contacts of the network that survives rattler removal
    alive = pairs[st.alive]
    s_alive = fr.s[fr.s < 1.0][st.alive]
    if len(alive):
        i, j = alive[:, 0], alive[:, 1]
        r = pk.position[j] - pk.position[i]
        r -= L * np.rint(r / L)
        sigma = np.linalg.norm(r, axis=1) / s_alive
        force = system.eps * (1.0 - s_alive) / sigma          # eps (1 - s) / sigma
        show = keep[i] & keep[j]
        rxy = x[j] - x[i]                                     # between the drawn centres
        rxy -= L[:2] * np.rint(rxy / L[:2])
        segs = np.stack([x[i], x[i] + rxy], axis=1)[show]
        widths = 0.3 + 2.7 * force[show] / max(float(force.max()), 1e-300)
        ax.add_collection(LineCollection(segs, linewidths=widths, colors="k", gid="contacts"))
        drawn.contacts = int(show.sum())
    if vector is not None:
        t, tip = _mode_displacement(pk, vector)
        scale = arrow * float(B.min()) / max(float(np.abs(np.concatenate([t, tip])).max()), 1e-300)
        idx = np.nonzero(keep)[0]
        ax.quiver(x[idx, 0], x[idx, 1], scale * t[idx, 0], scale * t[idx, 1], angles="xy",
                  scale_units="xy", scale=1, color="tab:red", width=0.003, gid="translations")
        # 2D: at the tip of the major axis; 3D: from the section's centre
        ends = x + (pk.semi_axes[:, :1] * pk.orientation)[:, :2] if pk.dim == 2 else x
        ax.quiver(ends[idx, 0], ends[idx, 1], scale * tip[idx, 0], scale * tip[idx, 1],
                  angles="xy", scale_units="xy", scale=1, color="tab:blue", width=0.002,
                  gid="rotations")
        drawn.arrows = 2 * len(idx)
    ax.add_patch(Rectangle((0, 0), L[0], L[1], fill=False, edgecolor="k", linewidth=0.8))
    ax.set_xlim(0, L[0])
    ax.set_ylim(0, L[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title)
    return drawn


def picture(pk, out, vector=None, title=None, z0=None) -> Drawn:
    """Draw `pk` (with the mode `vector`, if given) into the PNG or PDF file `out`, atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ext = out.rsplit(".", 1)[-1].lower()
    fig, ax = plt.subplots(figsize=(5.5, 5.5 * pk.box[1] / pk.box[0]))
    try:
        drawn = draw_packing(ax, pk, vector=vector, z0=z0, title=title)
        with atomic.atomic_path(out, suffix="." + ext) as tmp:
            fig.savefig(tmp, dpi=150, bbox_inches="tight")
    finally:
        plt.close(fig)
    return drawn


def mode_vector(modes_result, K):
    """(eigenvector, omega in the paper's units) of mode K (1 = the lowest non-trivial mode with
    a stored eigenvector) of a spectra.ModesResult; None when there is no such mode."""
    ds = modes_result.datasets
    if "eigenvectors" not in ds or "vector_index" not in ds:
        return None
    trivial = np.asarray(ds["trivial"], dtype=bool)
    vidx = np.asarray(ds["vector_index"], dtype=np.int64)
    cols = [c for c, k in enumerate(vidx) if not trivial[k]]
    if not 1 <= K <= len(cols):
        return None
    c = cols[K - 1]
    lam = float(np.asarray(ds["eigenvalues"])[vidx[c]])
    unit = float(modes_result.attrs.get("omega_unit", 1.0))
    return np.asarray(ds["eigenvectors"])[:, c], math.sqrt(max(lam, 0.0)) * unit


def record_packing(record) -> Packing:
    """The packing a study results record holds (its arrays and attributes)."""
    d, at = record.data, record.attrs
    return Packing.from_arrays(d["position"], d["orientation"], d["semi_axes"], d["box"],
                               mass=d["mass"], inertia=d["inertia"], phi_J=float(at["phi_J"]),
                               dphi=float(at["dphi"]), seed=int(at["seed"]),
                               contact_model=str(at["contact"]))


def largest_dphi_group(packings) -> Optional[str]:
    """The group of the packing with the largest dphi (the most compressed; NaN counts last)."""
    if not packings:
        return None
    return max(packings, key=lambda g: (np.nan_to_num(packings[g].dphi, nan=-1.0), g))
