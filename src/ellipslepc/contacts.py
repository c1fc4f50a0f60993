"""Contact network statistics: recursive rattler removal and contact numbers (paper, Sec. II E).

A rattler has fewer than d + 1 contacts; rattlers are removed with their contacts, recursively.
N' = N - N_r, z = 2 N_c / N', z_iso = 2 d_f, N_iso = d_f N' - d + 1 (MATH.md, Counting).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import dof_per_particle


@dataclass
class ContactStats:
    n_contacts: int      # N_c after rattler removal
    n_rattlers: int      # N_r
    z: float             # 2 N_c / (N - N_r)  (nan if every particle is a rattler)
    z_iso: int           # 2 d_f
    n_iso: int           # d_f N' - d + 1  (0 when N' = 0)
    rattler: np.ndarray  # (N,) bool
    n_contacts_all: int  # every contact, rattlers included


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


def contact_stats(pairs, N, dim) -> ContactStats:
    ratt, alive = rattlers(pairs, N, dim)
    d_f = dof_per_particle(dim)
    n_c = int(alive.sum())
    n_prime = N - int(ratt.sum())
    z = 2.0 * n_c / n_prime if n_prime > 0 else float("nan")
    n_iso = d_f * n_prime - dim + 1 if n_prime > 0 else 0
    return ContactStats(n_c, int(ratt.sum()), z, 2 * d_f, n_iso, ratt, len(pairs))
