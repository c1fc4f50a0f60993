"""Contact network statistics: recursive rattler removal and the paper's counting (Sec. II E).

Contract: pure functions of a contact list (pairs of particle indices), N, d and, for the
trivial rotations, the semi-axes; no contact geometry is evaluated here.

A rattler has fewer than d + 1 contacts; rattlers are removed with their contacts, recursively.
N' = N - N_r, z = 2 N_c / N', z_iso = 2 d_f, N_iso = d_f N' - d + 1 (docs/geometry.md,
"Counting").  The rotations of a sphere-like particle (A = B) are exact zero modes of H whatever
its contacts: d_f - d of them per non-rattler sphere.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import dof_per_particle

__all__ = ["ContactStats", "rattlers", "contact_stats", "sphere_like", "trivial_dofs"]


@dataclass
class ContactStats:
    n_contacts: int      # N_c after rattler removal
    n_rattlers: int      # N_r
    z: float             # 2 N_c / (N - N_r)  (nan if every particle is a rattler)
    z_iso: int           # 2 d_f
    n_iso: int           # d_f N' - d + 1  (0 when N' = 0)
    rattler: np.ndarray  # (N,) bool
    n_contacts_all: int  # every contact, rattlers included
    alive: np.ndarray = None          # (N_c_all,) bool: the contacts that survive removal
    n_trivial_rotations: int = 0      # rotations of non-rattler spheres (needs semi_axes)


def rattlers(pairs, N, dim):
    """Boolean mask of rattlers after recursive removal; also the surviving contact mask."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    alive_c = np.ones(len(pairs), dtype=bool)
    ratt = np.zeros(N, dtype=bool)
    while True:
        deg = np.bincount(pairs[alive_c].reshape(-1), minlength=N)
        new = (deg < dim + 1) & ~ratt
        if not new.any():
            break
        ratt |= new
        alive_c &= ~(ratt[pairs[:, 0]] | ratt[pairs[:, 1]])
    return ratt, alive_c


def contact_stats(pairs, N, dim, semi_axes=None) -> ContactStats:
    """The paper's counting for the contact list `pairs` (N_c_all, 2) of N particles.

    semi_axes (N, 2): when given, ``n_trivial_rotations`` counts the rotational DOFs of the
    non-rattler particles with A == B exactly (spheres and disks)."""
    ratt, alive = rattlers(pairs, N, dim)
    d_f = dof_per_particle(dim)
    n_c = int(alive.sum())
    n_prime = N - int(ratt.sum())
    z = 2.0 * n_c / n_prime if n_prime > 0 else float("nan")
    n_iso = d_f * n_prime - dim + 1 if n_prime > 0 else 0
    n_rot = 0
    if semi_axes is not None:
        sa = np.asarray(semi_axes, dtype=float)
        sphere = sa[:, 0] == sa[:, 1]
        n_rot = int(np.sum(sphere & ~ratt)) * (d_f - dim)
    return ContactStats(n_c, int(ratt.sum()), z, 2 * d_f, n_iso, ratt, len(pairs), alive, n_rot)


def sphere_like(semi_axes):
    """(N,) bool: particles with A == B exactly (disks, spheres), decided by shape alone."""
    sa = np.asarray(semi_axes, dtype=float)
    return sa[:, 0] == sa[:, 1]


def trivial_dofs(pairs, N, dim, semi_axes):
    """(N d_f,) bool mask of the trivial degrees of freedom, decided by structure, not by values.

    * the rotational DOFs of sphere-like particles (A == B exactly): their shape matrix is
      B^2 1 in every orientation, so no contact can turn them (in exact arithmetic their rows of
      H, S and M are zero; in floating point the 3D rows carry round-off, which must not be
      taken for modes);
    * every DOF of a particle without any contact in `pairs` (its rows are exactly zero).
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    d_f = dof_per_particle(dim)
    triv = np.zeros((N, d_f), dtype=bool)
    triv[sphere_like(semi_axes), dim:] = True
    free = np.bincount(pairs.reshape(-1), minlength=N) == 0
    triv[free, :] = True
    return triv.reshape(-1)
