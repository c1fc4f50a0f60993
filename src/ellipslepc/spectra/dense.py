"""The dense path of :func:`ellipslepc.spectra.analyse`: LAPACK on the whole matrix.

Contract: every eigenvalue of the mass-weighted M (translations deflated exactly, the trivial
DOFs dropped: sphere rotations by shape and contact-free particles,
:func:`ellipslepc.core.contacts.trivial_dofs`), of H and S, the zero modes of H (counted through
the contact Jacobian, :mod:`.nullspace`, as on the SLEPc path), and D(omega); memory is checked
(:func:`.common.check_dense_memory`) before anything is allocated.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..core.contacts import trivial_dofs
from ..core.geometry import dof_per_particle
from ..mechanics.assembly import assemble
from ..mechanics.potential import system_from_packing
from .common import (NEGATIVE_REL, ModesResult, add_dos, common_attrs, packing_matrices,
                     check_dense_memory, counting, mode_projections, translation_vectors,
                     zero_count)
from .nullspace import MODES_ATTRS, h_zero_modes, h_zero_modes_or_none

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

def h_zero_modes_eigvalsh(packing, model=None):
    """The former dense rule, kept as an independent reference: (n_zero_h, n_quartic, gap) from
    LAPACK eigvalsh of the whole mass-weighted H and of H restricted to the non-rattlers (built
    from their contacts), each counted by :func:`.common.zero_count` (the largest ratio gap).
    O(n^3): small packings only (tests compare it with :func:`quartic_count`)."""
    system = system_from_packing(packing, model=model)
    pairs, _, lam = system.contacts()
    cnt = counting(packing, contacts=(pairs, lam))
    df = dof_per_particle(packing.dim)
    H = assemble(system, which=("H",), mass=packing.mass, inertia=packing.inertia,
                 mass_weighted=True, contacts=(pairs, lam))["H"]
    nzh = zero_count(np.linalg.eigvalsh(H.toarray()))[0]
    Hn = assemble(system, which=("H",), mass=packing.mass, inertia=packing.inertia,
                  mass_weighted=True, contacts=(cnt["pairs"][cnt["alive"]],
                                                cnt["lam"][cnt["alive"]]))["H"]
    keep = np.repeat(~cnt["rattler"], df)
    if not keep.any():
        return int(nzh), 0, math.nan
    nz, gap, _ = zero_count(np.linalg.eigvalsh(Hn[keep][:, keep].toarray()))
    return int(nzh), int(nz - packing.dim - cnt["n_trivial_rotations"]), gap


def quartic_count(packing, model=None, method="auto"):
    """(n_quartic, gap, threshold): the non-trivial zero modes of H on the non-rattlers (the
    modes file's `n_quartic`, `h_gap`, `h_zero_threshold`), on this process: through the Gram
    matrix of the contact Jacobian (:func:`.nullspace.h_zero_modes`; LAPACK up to
    nullspace.DENSE_MAX contacts, scipy shift-and-invert above)."""
    system = system_from_packing(packing, model=model)
    pairs, _, lam = system.contacts()
    cnt = counting(packing, contacts=(pairs, lam))
    z = h_zero_modes(packing, system, cnt, method=method)
    return z["n_quartic"], z["h_gap"], z["h_zero_threshold"]

def analyse_dense(packing, nev, vectors, want_dos, quantities, model, bins,
                  zero_count="require"):
    t0 = time.perf_counter()
    dim, df, n = packing.dim, packing.d_f, packing.N * packing.d_f
    check_dense_memory(n, quantities)
    which = ("M",) if quantities == "m" else ("H", "S", "M")
    system, contacts, mats = packing_matrices(packing, model, which=which)
    cnt = counting(packing, contacts=contacts)
    M = mats["M"]
    drop = trivial_dofs(contacts[0], packing.N, dim, packing.semi_axes)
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
    attrs = common_attrs(packing, cnt, "dense", nev, quantities)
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
        z = h_zero_modes_or_none(packing, system, cnt, method="auto", zero_count=zero_count)
        nq = max(z["n_quartic"], 0)
        attrs.update({k: z[k] for k in MODES_ATTRS + ("zero_count_error",) if k in z})
        if want_dos:
            add_dos(ds, attrs, w, packing, bins, nq)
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
