"""Vibrational spectra of packings: M = H - S, H and S, zero modes of H, D(omega) (paper Sec. III A-B).

Every matrix is mass-weighted, Gm^-1/2 X Gm^-1/2 with the packing's own mass and inertia, so its
eigenvalues are the omega^2 of M v = omega^2 Gm v in the packing file's units (docs/format.md,
"Modes files").

Two paths solve the same matrix:
  dense  LAPACK (numpy.linalg.eigh) on the whole matrix, for small packings: every eigenvalue;
  slepc  Krylov-Schur with shift-and-invert on MUMPS (ellipslepc.slepcsolve) for the lowest K
         modes, and exact counts from the inertia of LDL^T factorisations (Sylvester's law,
         MATH.md) for D(omega) and the zero modes of H, without eigenvectors.
Trivial modes are handled identically by both: the d uniform translations are deflated exactly
(dense: A + c T T^T moves them to c, above the spectrum, Wielandt deflation; SLEPc: a deflation
space) and degrees of freedom with exactly zero rows (no contact acts on them) are dropped; both
are reported as exact zeros and flagged `trivial`.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np

from .assembly import assemble, mass_metric
from .contacts import rattlers
from .geometry import dof_per_particle
from .potential import system_from_packing
from .resultsio import packing_digest, read_results, write_results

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


# ------------------------------------------------------------------------------- helpers

def translation_vectors(mass, dim, keep=None):
    """Orthonormal uniform translations in mass-weighted coordinates: (n, d) (rows `keep` only).

    A translation u = e_a on every particle is v = Gm^1/2 u = sqrt(m_i) on the a-components."""
    mass = np.asarray(mass, dtype=float)
    df = dof_per_particle(dim)
    T = np.zeros((len(mass) * df, dim))
    for a in range(dim):
        T[a::df, a] = np.sqrt(mass)
    if keep is not None:
        T = T[keep]
    return T / np.linalg.norm(T, axis=0)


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


# ------------------------------------------------------------------------------- analysis

def _matrices(packing, model, rows=None, contacts=None, which=("H", "S", "M")):
    system = system_from_packing(packing, model=model)
    if contacts is None:
        pairs, _, lam = system.contacts()
        contacts = (pairs, lam)
    mats = assemble(system, which=which, mass=packing.mass, inertia=packing.inertia,
                    mass_weighted=True, rows=rows, contacts=contacts)
    return system, contacts, mats


def counting(packing, model=None, contacts=None):
    """Contact numbers of the paper (Sec. II E) and the H zero-mode bookkeeping (MATH.md).

    Returns a dict: n_contacts, n_rattlers, z, z_iso, n_iso, rattler mask, alive contact mask,
    n_trivial_rotations (sphere-like non-rattlers' rotations, exact zero modes of H)."""
    if contacts is None:
        system = system_from_packing(packing, model=model)
        pairs, _, lam = system.contacts()
    else:
        pairs, lam = contacts
    dim, df = packing.dim, dof_per_particle(packing.dim)
    ratt, alive = rattlers(pairs, packing.N, dim)
    n_prime = packing.N - int(ratt.sum())
    n_c = int(alive.sum())
    sphere = np.isclose(packing.semi_axes[:, 0], packing.semi_axes[:, 1], rtol=0, atol=0)
    return dict(n_contacts=n_c, n_rattlers=int(ratt.sum()),
                z=2.0 * n_c / n_prime if n_prime else math.nan, z_iso=2 * df,
                n_iso=df * n_prime - dim + 1 if n_prime else 0, rattler=ratt, alive=alive,
                pairs=np.asarray(pairs), lam=np.asarray(lam),
                n_trivial_rotations=int(np.sum(sphere & ~ratt)) * (df - dim))


def _deflated_eigh(A, T, vectors=True):
    """Eigenpairs of dense symmetric A on the complement of the orthonormal columns T.

    A + c T T^T with c above the spectrum moves the (exact) null vectors T to c; the rest of
    the spectrum is that of A on T-perp.  Returns the n - d lowest pairs."""
    d = T.shape[1]
    c = 2.0 * max(np.abs(A).sum(axis=1).max(), 1e-300)
    B = A + c * (T @ T.T)
    if vectors:
        w, V = np.linalg.eigh(B)
        return w[: len(w) - d], V[:, : len(w) - d]
    w = np.linalg.eigvalsh(B)
    return w[: len(w) - d], None


def _h_zero_modes_dense(packing, system, cnt):
    """(n_quartic, gap, threshold) from H restricted to non-rattlers, built from their contacts."""
    df = dof_per_particle(packing.dim)
    Hn = assemble(system, which=("H",), mass=packing.mass, inertia=packing.inertia,
                  mass_weighted=True, contacts=(cnt["pairs"][cnt["alive"]],
                                                cnt["lam"][cnt["alive"]]))["H"]
    keep = np.repeat(~cnt["rattler"], df)
    if not keep.any():
        return 0, math.nan, 0.0
    w = np.linalg.eigvalsh(Hn[keep][:, keep].toarray())
    nz, gap, thr = zero_count(w)
    return nz - packing.dim - cnt["n_trivial_rotations"], gap, thr


def quartic_count(packing, model=None):
    """(n_quartic, gap, threshold): the non-trivial zero modes of H on the non-rattlers, dense
    (the modes file's `n_quartic`, `h_gap`, `h_zero_threshold`)."""
    system = system_from_packing(packing, model=model)
    pairs, _, lam = system.contacts()
    cnt = counting(packing, contacts=(pairs, lam))
    return _h_zero_modes_dense(packing, system, cnt)


def analyse(packing, solver="auto", nev=None, vectors=False, dos=True, quantities="all",
            model=None, bins=50, comm=None, options=None, progress=None, band=None):
    """Modes of one packing (docs/format.md, "Modes files") -> :class:`ModesResult`.

    solver: auto (dense up to DENSE_MAX degrees of freedom), dense, slepc.
    nev: the number of lowest non-trivial modes (None: all on the dense path, 100 on SLEPc).
    vectors: store eigenvectors (dense path with nev: the lowest nev non-trivial ones).
    quantities: "all" or "m" (eigenpairs of M only: no H, S, D(omega) or projections).
    band: (omega_lo, omega_hi) in the paper's units: every mode inside, by SLEPc spectrum
    slicing (implies solver="slepc"; nev is then ignored).
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver: must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if quantities not in ("all", "m"):
        raise ValueError(f"quantities: must be 'all' or 'm', got {quantities!r}")
    n = packing.N * packing.d_f
    if nev is not None:
        nev = int(nev)
        if nev < 1:
            raise ValueError(f"nev: must be >= 1, got {nev}")
        if nev > n - packing.dim:
            raise ValueError(f"nev: {nev} is larger than the {n - packing.dim} non-trivial "
                             f"modes of this packing (N = {packing.N})")
    if band is not None:
        if not (0 <= band[0] < band[1]):
            raise ValueError(f"band: need 0 <= omega_lo < omega_hi, got {band}")
        solver = "slepc"
    if solver == "auto":
        solver = choose_solver(n, nev)
    if solver == "dense":
        return _analyse_dense(packing, nev, vectors, dos, quantities, model, bins)
    from .slepcpath import analyse_slepc
    return analyse_slepc(packing, nev if nev is not None else min(100, n - packing.dim),
                         vectors, dos, quantities, model, bins, comm, options, band=band)


def available_memory():
    """Bytes this process may still allocate (memory.budget), or None if unknown."""
    from .memory import budget
    return budget()


def dense_memory(n, quantities="all"):
    """Peak bytes of the dense path: M, its deflated copy, the eigenvectors and LAPACK's work
    (about 4 n^2 doubles), plus the dense H and S for their spectra ("all")."""
    return (4 + (2 if quantities == "all" else 0)) * 8 * int(n) ** 2


def check_dense_memory(n, quantities="all", copies=1):
    """Refuse the dense path (MemoryError, one line) before it starts swapping: through
    memory.check, against available_memory() (memory.budget: MemAvailable, cgroup, rlimits or
    ELLIPSLEPC_MEMORY_LIMIT).  copies: packings done at the same time (MPI ranks)."""
    from .memory import check, estimate_modes_dense
    check(f"the dense path (n = {n} degrees of freedom{f', {copies} at a time' if copies > 1 else ''})",
          copies * estimate_modes_dense(n, quantities), available=available_memory(),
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


def _common_attrs(packing, cnt, solver, nev, quantities):
    return dict(packing_digest=packing_digest(packing), solver=solver, dim=packing.dim,
                N=packing.N, n_dof=packing.N * packing.d_f, n_contacts=cnt["n_contacts"],
                n_rattlers=cnt["n_rattlers"], z=cnt["z"], z_iso=cnt["z_iso"], n_iso=cnt["n_iso"],
                omega_unit=omega_unit(packing), nev=-1 if nev is None else int(nev),
                quantities=quantities, contact_model=packing.contact_model,
                alpha=packing.alpha, phi=packing.phi, dphi=packing.dphi)


def _analyse_dense(packing, nev, vectors, want_dos, quantities, model, bins):
    t0 = time.perf_counter()
    dim, df, n = packing.dim, packing.d_f, packing.N * packing.d_f
    check_dense_memory(n, quantities)
    which = ("M",) if quantities == "m" else ("H", "S", "M")
    system, contacts, mats = _matrices(packing, model, which=which)
    cnt = counting(packing, contacts=contacts)
    M = mats["M"]
    drop = zero_rows(M)
    keep = ~drop
    T = translation_vectors(packing.mass, dim, keep)
    Md = M[keep][:, keep].toarray()
    t_asm = time.perf_counter() - t0
    need_vecs = vectors or quantities == "all"
    w, V = _deflated_eigh(Md, T, vectors=need_vecs)
    t_eig = time.perf_counter() - t0 - t_asm
    n_triv = n - len(w)
    ev = np.concatenate([np.zeros(n_triv), w])
    trivial = np.zeros(n, dtype=bool)
    trivial[:n_triv] = True
    nrm = max(np.abs(Md).sum(axis=1).max(), 1e-300)
    attrs = _common_attrs(packing, cnt, "dense", nev, quantities)
    attrs.update(n_trivial=int(n_triv), n_dropped=int(drop.sum()),
                 n_negative=int(np.sum(w < -NEGATIVE_REL * nrm)),
                 translation_residual=float(np.abs(Md @ T).max() / nrm))
    ds = dict(eigenvalues=ev, trivial=trivial, dropped_dofs=np.nonzero(drop)[0].astype(np.int64))
    if V is not None:
        Vf = np.zeros((n, V.shape[1]))
        Vf[keep] = V
        attrs["max_residual"] = float(np.abs(Md @ V - V * w).max() / nrm)
    if quantities == "all":
        H, S = mats["H"], mats["S"]
        ds.update(mode_projections(H, S, Vf, dim, n_triv))
        wh = np.linalg.eigvalsh(H.toarray())
        ds["h_eigenvalues"] = wh
        ds["s_eigenvalues"] = np.linalg.eigvalsh(S.toarray())
        nzh, _, _ = zero_count(wh)
        nq, gap, thr = _h_zero_modes_dense(packing, system, cnt)
        attrs.update(n_zero_h=int(nzh), n_quartic=int(nq), h_gap=gap, h_zero_threshold=thr,
                     nz_rule=bool(nq == cnt["n_iso"] - cnt["n_contacts"]))
        if want_dos:
            _add_dos(ds, attrs, w, packing, bins, nq)
    if vectors:
        lo = n_triv
        hi = n if nev is None else min(n, n_triv + nev)
        ds["eigenvectors"] = Vf[:, lo - n_triv: hi - n_triv]
        ds["vector_index"] = np.arange(lo, hi, dtype=np.int64)
    if nev is not None:
        attrs["nev"] = int(nev)
    res = ModesResult(ds, attrs, dict(assembly=t_asm, eigen=t_eig,
                                      total=time.perf_counter() - t0))
    return res


def _add_dos(ds, attrs, w_nontrivial, packing, bins, n_quartic, counts=None, edges=None):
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


# ------------------------------------------------------------------------------- files

def write_modes(path, results: Dict[str, ModesResult], packing_file=None, overwrite=False):
    """Write {group: ModesResult} as a modes file (atomic)."""
    groups = {g: (r.datasets, {k: v for k, v in r.attrs.items() if not k.startswith("_")})
              for g, r in results.items()}
    write_results(path, FORMAT, FORMAT_VERSION, groups,
                  root_attrs=dict(packing_file=os.path.abspath(packing_file) if packing_file
                                  else None), overwrite=overwrite)


def read_modes(path, group=None, packing=None, datasets=None):
    """{group: ModesResult} of a modes file; with `packing`, check `packing_digest` against it."""
    from .resultsio import check_digest
    _, groups = read_results(path, FORMAT, group=group, datasets=datasets)
    out = {g: ModesResult(dict(d), dict(a)) for g, (d, a) in groups.items()}
    return out if packing is None else check_digest(path, out, packing, "modes")
