"""What both spectral paths share: the modes-file record, counting, D(omega), omega_1..3.

Contract: pure functions of eigenvalues, counts and packings (no solver); the dense path
(:mod:`.dense`) and the SLEPc path (:mod:`.slepc`) both build their :class:`ModesResult` from
these, so the two paths report the same quantities by the same rules (docs/modes.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict

import numpy as np

from .. import memory
from ..core.contacts import contact_stats
from ..core.geometry import dof_per_particle
from ..io.results import packing_digest
from ..mechanics.assembly import assemble
from ..mechanics.potential import system_from_packing

FORMAT = "ellipslepc-modes"

FORMAT_VERSION = 1

SOLVERS = ("auto", "dense", "slepc")

DENSE_MAX = 3000          # auto: dense LAPACK up to this many degrees of freedom (below)

DENSE_ALWAYS = 1000       # ... and always below this many

NEGATIVE_REL = 1e-12      # an eigenvalue below -1e-12 max|A| is negative (an unstable mode)

D_PLATEAU_HALF = 0.15     # omega_3: largest omega < 1 with D < 0.15 (paper Sec. III A)

@dataclass
class ModesResult:
    """One packing's modes group: `datasets` and `attrs` exactly as written (docs/format.md)."""
    datasets: Dict[str, np.ndarray] = field(default_factory=dict)
    attrs: Dict[str, object] = field(default_factory=dict)
    timings: Dict[str, float] = field(default_factory=dict)

    def __getitem__(self, key):
        return self.datasets[key] if key in self.datasets else self.attrs[key]

    def nontrivial(self):
        """Non-trivial eigenvalues (ascending)."""
        return self.datasets["eigenvalues"][~self.datasets["trivial"]]

def translation_vectors(mass, dim, keep=None):
    """Orthonormal uniform translations in mass-weighted coordinates: (n, d) (rows `keep` only).

    A translation u = e_a on every particle is v = Gm^1/2 u = sqrt(m_i) on the a-components.
    They are exact null vectors of the mass-weighted M and H (translation invariance), also
    after dropping zero DOFs (the dropped columns are zero)."""
    mass = np.asarray(mass, dtype=float)
    df = dof_per_particle(dim)
    T = np.zeros((len(mass) * df, dim))
    for a in range(dim):
        T[a::df, a] = np.sqrt(mass)
    if keep is not None:
        T = T[keep]
    nrm = np.linalg.norm(T, axis=0)
    T = T[:, nrm > 0]               # a translation with no kept DOF (no contact at all) is left out
    return T / nrm[nrm > 0]

def zero_rows(A):
    """Boolean mask of exactly zero rows of a scipy CSR matrix (contact-free DOFs)."""
    A = A.tocsr()
    nz = np.zeros(A.shape[0], dtype=bool)
    rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
    nz[rows[A.data != 0.0]] = True
    return ~nz

def zero_count(w, lower_fraction=0.75, tiny=1e-8):
    """Number of zero eigenvalues of a PSD spectrum `w`, from the largest spectral gap.

    The threshold sits in the largest ratio |w|_(k+1) / |w|_(k) among the lowest
    `lower_fraction` of the sorted magnitudes, with |w|_(k) < tiny * max|w|.
    Returns (count, gap ratio, threshold); count 0 (gap nan) if no candidate exists."""
    a = np.sort(np.abs(np.asarray(w, dtype=float)))
    if len(a) < 2 or a[-1] == 0.0:
        return (len(a) if len(a) and a[-1] == 0.0 else 0), math.nan, 0.0
    # exact zeros (contact-free rows) and round-off zeros are the same thing: clamp at
    # 1e-3 machine epsilon so the gap between them (up to 1e-3) never beats a physical gap
    a = np.maximum(a, 1e-3 * np.finfo(float).eps * a[-1])
    kmax = max(1, int(lower_fraction * len(a)))
    ratios = a[1:kmax + 1] / a[:kmax]
    ok = a[:kmax] < tiny * a[-1]
    if not ok.any():
        return 0, math.nan, 0.0
    ratios = np.where(ok, ratios, 0.0)
    k = int(np.argmax(ratios))
    return k + 1, float(ratios[k]), float(math.sqrt(a[k] * a[k + 1]))

def omega_unit(packing):
    """omega in the paper's units = sqrt(eigenvalue) * b_s sqrt(m / eps), b_s = 2 B_min (eps = 1)."""
    return float(2.0 * np.min(packing.semi_axes[:, 1]) * math.sqrt(np.mean(packing.mass)))

def dos_edges(omega_min, omega_max, bins):
    """Log-spaced bin edges covering [omega_min, omega_max] (a little beyond both ends)."""
    lo, hi = math.log10(omega_min) - 1e-3, math.log10(omega_max) + 1e-3
    return np.logspace(lo, hi, int(bins) + 1)

def dos_from_counts(edges, counts, n_modes):
    """D(omega) = (N(omega + d omega) - N(omega)) / (N_modes d omega) from cumulative counts."""
    return np.diff(np.asarray(counts, dtype=float)) / (n_modes * np.diff(edges))

def characteristic_frequencies(edges, dos, omega_low_band_top=None):
    """omega_1, omega_2, omega_3 of the paper (Sec. III A) from D(omega) on bins `edges`.

    omega_3: the largest bin centre below 1 with D < 0.15.  omega_1: the peak of D inside the low
    (quartic) band, the bins below `omega_low_band_top` (the top of the band, from the zero-mode
    count of H); NaN without a band.  omega_2: the peak of D strictly between the low band and
    omega_3, if it is a local maximum (else the bands have merged: NaN)."""
    centres = np.sqrt(edges[1:] * edges[:-1])
    dos = np.asarray(dos, dtype=float)
    below = np.nonzero((centres < 1.0) & (dos < D_PLATEAU_HALF))[0]
    w3 = float(centres[below[-1]]) if len(below) else math.nan
    w1 = w2 = math.nan
    lo_end = 0
    if omega_low_band_top is not None and omega_low_band_top > 0:
        band = np.nonzero(centres <= omega_low_band_top)[0]
        if len(band) and dos[band].max() > 0:
            w1 = float(centres[band[np.argmax(dos[band])]])
            lo_end = band[-1] + 1
    if math.isfinite(w3):
        mid = np.arange(lo_end, len(centres))
        mid = mid[centres[mid] < w3]
        if len(mid) >= 3:
            k = mid[np.argmax(dos[mid])]
            if 0 < k < len(dos) - 1 and dos[k] > dos[k - 1] and dos[k] >= dos[k + 1] \
                    and k != mid[0] and k != mid[-1]:
                w2 = float(centres[k])
    return w1, w2, w3

def packing_matrices(packing, model, rows=None, contacts=None, which=("H", "S", "M")):
    system = system_from_packing(packing, model=model)
    if contacts is None:
        pairs, _, lam = system.contacts()
        contacts = (pairs, lam)
    mats = assemble(system, which=which, mass=packing.mass, inertia=packing.inertia,
                    mass_weighted=True, rows=rows, contacts=contacts)
    return system, contacts, mats

def counting(packing, model=None, contacts=None):
    """Contact numbers of the paper (Sec. II E) and the H zero-mode bookkeeping
    (:func:`ellipslepc.core.contacts.contact_stats` on the packing's contacts).

    Returns a dict: n_contacts, n_rattlers, z, z_iso, n_iso, rattler mask, alive contact mask,
    pairs, lam, n_trivial_rotations (sphere-like non-rattlers' rotations, exact zero modes of H)."""
    if contacts is None:
        system = system_from_packing(packing, model=model)
        pairs, _, lam = system.contacts()
    else:
        pairs, lam = contacts
    st = contact_stats(pairs, packing.N, packing.dim, semi_axes=packing.semi_axes)
    return dict(n_contacts=st.n_contacts, n_rattlers=st.n_rattlers, z=st.z, z_iso=st.z_iso,
                n_iso=st.n_iso, rattler=st.rattler, alive=st.alive, pairs=np.asarray(pairs),
                lam=np.asarray(lam), n_trivial_rotations=st.n_trivial_rotations)


def mode_projections(H, S, V, dim, n_trivial):
    """H_i = e_i^T H e_i, S_i, T_i (Eq. 23: sum of e_i^2 over translational components) and
    R_i = 1 - T_i for the unit columns e_i of V (n, k), as datasets aligned with `eigenvalues`
    (the n_trivial leading entries NaN)."""
    k = V.shape[1]
    out = {name: np.full(n_trivial + k, np.nan)
           for name in ("h_projection", "s_projection", "translational")}
    out["h_projection"][n_trivial:] = np.einsum("ij,ij->j", H @ V, V)
    out["s_projection"][n_trivial:] = np.einsum("ij,ij->j", S @ V, V)
    df = dof_per_particle(dim)
    out["translational"][n_trivial:] = (V.reshape(-1, df, k)[:, :dim, :] ** 2).sum(axis=(0, 1))
    out["rotational"] = 1.0 - out["translational"]
    return out

def common_attrs(packing, cnt, solver, nev, quantities):
    return dict(packing_digest=packing_digest(packing), solver=solver, dim=packing.dim,
                N=packing.N, n_dof=packing.N * packing.d_f, n_contacts=cnt["n_contacts"],
                n_rattlers=cnt["n_rattlers"], z=cnt["z"], z_iso=cnt["z_iso"], n_iso=cnt["n_iso"],
                omega_unit=omega_unit(packing), nev=-1 if nev is None else int(nev),
                quantities=quantities, contact_model=packing.contact_model,
                alpha=packing.alpha, phi=packing.phi, dphi=packing.dphi)

def add_dos(ds, attrs, w_nontrivial, packing, bins, n_quartic, counts=None, edges=None):
    """D(omega) on log bins and omega_1..3, from eigenvalues (or given cumulative counts)."""
    unit = omega_unit(packing)
    if counts is None:
        om = np.sqrt(np.clip(w_nontrivial, 0.0, None)) * unit
        pos = om[om > 0]
        if len(pos) == 0:
            return
        edges = dos_edges(pos.min(), pos.max(), bins)
        counts = np.searchsorted(np.sort(om), edges, side="left")
        n_modes = len(om)
        top = float(np.sort(om)[n_quartic - 1]) * 1.0000001 if n_quartic > 0 else None
        # the band's top edge: halfway (geometrically) to the next mode when that mode is
        # within one bin of it, so the band's bins do not take in the next band
        if top is not None and n_quartic < len(om):
            nxt = float(np.sort(om)[n_quartic])
            if nxt <= top * (edges[1] / edges[0]):
                top = float(math.sqrt(top * nxt))
    else:
        n_modes = attrs["n_dof"] - attrs["n_trivial"]
        top = attrs.get("_low_band_top")
    D = dos_from_counts(edges, counts, n_modes)
    w1, w2, w3 = characteristic_frequencies(edges, D, top)
    ds["dos_edges"] = edges
    ds["dos"] = D
    attrs.update(omega_1=w1, omega_2=w2, omega_3=w3)

def available_memory():
    """Bytes this process may still allocate (memory.budget), or None if unknown."""
    return memory.budget()


#: peak bytes of the dense path (the model lives in :mod:`ellipslepc.memory`)
dense_memory = memory.dense_bytes


def check_dense_memory(n, quantities="all", copies=1):
    """Refuse the dense path (ResourceError, one line) before it starts swapping: through
    memory.check, against available_memory() (memory.budget: MemAvailable, cgroup, rlimits or
    ELLIPSLEPC_MEMORY_LIMIT).  copies: packings done at the same time (MPI ranks)."""
    memory.check(f"the dense path (n = {n} degrees of freedom"
                 f"{f', {copies} at a time' if copies > 1 else ''})",
                 copies * memory.estimate_modes_dense(n, quantities), available=available_memory(),
                 hint="use --solver slepc")


def choose_solver(n, nev=None):
    """auto: dense LAPACK for n <= 1000, or n <= 3000 when all modes (or >= n/10) are asked;
    SLEPc otherwise.  Measured (docs/benchmarks.md, Spectra): at n = 3000 the dense path with
    H, S and D(omega) took 53 s under load against 3.6 s for SLEPc's lowest 100 + inertia DOS."""
    if n <= DENSE_ALWAYS:
        return "dense"
    if n <= DENSE_MAX and (nev is None or nev >= n // 10):
        return "dense"
    return "slepc"
