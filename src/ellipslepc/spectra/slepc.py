"""The SLEPc path of :func:`ellipslepc.spectra.analyse`: large packings, any number of ranks.

Lowest non-trivial modes of the mass-weighted M by Krylov-Schur + shift-and-invert (MUMPS), with
the translations deflated and the trivial DOFs dropped (sphere rotations by shape, contact-free
particles: :func:`ellipslepc.core.contacts.trivial_dofs`; :mod:`ellipslepc.linalg.slepc`);
D(omega) from inertia counts (Sylvester's law: #{lambda < t} = negative pivots of
LDL^T(A - t I)), with no eigenvectors; the zero modes of H from the null space of the Gram
matrix B B^T of the contact Jacobian (:mod:`.nullspace`, the same rule as the dense path).
Collective: call on every rank.  The result is complete on rank 0 (eigenvectors, projections);
other ranks get the scalars.

What differs from the dense path (docs/format.md): `eigenvalues` holds the trivial zeros and the
computed modes only; `h_eigenvalues` / `s_eigenvalues` are not computed (the null space of H is
~10% of n, so its lowest eigenpairs are all zeros).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from ..core.contacts import trivial_dofs
from ..linalg import slepc as ss
from ..mechanics.assembly import assemble
from ..mechanics.potential import system_from_packing
from ..parallel import block_range, init
from .common import (NEGATIVE_REL, ModesResult, add_dos, common_attrs, counting, dos_edges,
                     mode_projections, omega_unit, translation_vectors)
from .nullspace import MODES_ATTRS, h_zero_modes_or_none


def translation_vecs(mass, dim, keep, A):
    """The d translations in mass-weighted coordinates, restricted to the kept DOFs.

    A uniform displacement along axis a is u = e_a on every particle; in mass-weighted
    coordinates v = Gm^1/2 u, i.e. sqrt(m_i) on the a-DOF of particle i, normalised.  They are
    exact null vectors of the mass-weighted M and H (translation invariance), also after
    dropping zero DOFs (the dropped columns are zero).  Returns a list of d PETSc Vecs with the
    row layout of A (a translation with no kept DOF, i.e. no contact at all, is left out).
    """
    T = translation_vectors(mass, dim, keep)
    lo, hi = A.getOwnershipRange()
    vecs = []
    for a in range(T.shape[1]):
        v = A.createVecRight()
        v.setArray(T[lo:hi, a])
        vecs.append(v)
    return vecs

@dataclass
class Operator:
    """A reduced mass-weighted matrix and what belongs with it."""
    A: object                     # PETSc Mat (reduced)
    keep: np.ndarray              # (n_full,) bool, kept DOFs
    deflation: list               # translation Vecs (layout of A)
    n_full: int
    dim: int

    @property
    def n(self):
        return int(self.keep.sum())

def operator_from_packing(packing, which="M", comm=None, contacts=None, drop_zero=True,
                          system=None):
    """Assemble the mass-weighted ``which`` ("M" or "H") of `packing` on `comm`, drop the
    trivial DOFs.

    Each rank assembles its own particles' rows (parallel.block_range) and builds the reduced
    AIJ from them (:func:`drop_zero_dofs`).  contacts: optional (pairs, lam) as in
    ``assembly.assemble`` (e.g. the rattler-free contacts for H).  drop_zero: drop the trivial
    DOFs, decided by structure (:func:`ellipslepc.core.contacts.trivial_dofs`: the rotations of
    sphere-like particles, A == B, and the DOFs of particles without a contact), not by the
    values of the rows (a 3D sphere's rotation rows carry round-off).  Returns an
    :class:`Operator`.
    """
    comm = init().COMM_WORLD if comm is None else comm
    system = system_from_packing(packing) if system is None else system
    N, df = packing.N, packing.d_f
    if contacts is None:
        pairs, _, lam = system.contacts()
        contacts = (pairs, lam)
    lo, hi = block_range(N, comm.getSize(), comm.getRank())
    loc = assemble(system, which=(which,), mass=packing.mass, inertia=packing.inertia,
                   mass_weighted=True, rows=(lo, hi), contacts=contacts)[which]
    n = N * df
    if drop_zero:
        keep = ~trivial_dofs(contacts[0], N, packing.dim, packing.semi_axes)
        A, keep = ss.drop_zero_dofs(loc, lo * df, n, comm=comm, keep=keep)
    else:
        A, keep = ss.drop_zero_dofs(loc, lo * df, n, comm=comm, keep=np.ones(n, dtype=bool))
    defl = translation_vecs(packing.mass, packing.dim, keep, A)
    return Operator(A, keep, defl, n, packing.dim)


def _largest_eigenvalue(A, comm):
    from slepc4py import SLEPc
    eps = SLEPc.EPS().create(comm)
    eps.setOperators(A)
    eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
    eps.setWhichEigenpairs(SLEPc.EPS.Which.LARGEST_REAL)
    eps.setDimensions(1)
    eps.setTolerances(1e-6, 2000)
    eps.setOptionsPrefix("lmax_")
    eps.setFromOptions()
    eps.solve()
    PETSc = init()
    lam = eps.getEigenvalue(0).real if eps.getConverged() > 0 else float(
        A.norm(PETSc.NormType.INFINITY))   # fallback: a bound
    eps.destroy()
    return float(lam)


def analyse_slepc(packing, nev, vectors, want_dos, quantities, model, bins, comm, options,
                  band=None, zero_count="require"):
    PETSc = init()
    comm = PETSc.COMM_WORLD if comm is None else comm
    mpi = comm.tompi4py()
    rank = mpi.Get_rank()
    t0 = time.perf_counter()
    dim, df, n = packing.dim, packing.d_f, packing.N * packing.d_f
    pk = packing if model is None else _with_model(packing, model)
    system = system_from_packing(pk)
    pairs, _, lam = system.contacts()
    cnt = counting(pk, contacts=(pairs, lam))
    op = operator_from_packing(pk, "M", comm=comm, contacts=(pairs, lam), system=system)
    t_asm = time.perf_counter() - t0
    need_vecs = vectors or quantities == "all"
    if band is None:
        res = ss.lowest_modes(op.A, nev, deflation=op.deflation, vectors=need_vecs, comm=comm)
    else:
        # spectrum slicing: every mode with omega (paper units) in [band[0], band[1]]; the
        # lower end stays above the translations' round-off zeros
        unit = omega_unit(pk)
        lo = max((band[0] / unit) ** 2, 1e-10 * ss.diag_scale(op.A))
        lam_b, X = ss.modes_in_interval(op.A, lo, (band[1] / unit) ** 2, comm=comm,
                                        vectors=need_vecs)
        res = ss.ModesResult(np.asarray(lam_b), X, {})
    t_eig = time.perf_counter() - t0 - t_asm
    n_drop = int((~op.keep).sum())
    n_triv = n_drop + len(op.deflation)
    w = np.asarray(res.eigenvalues)
    K = n_triv + len(w)
    ev = np.concatenate([np.zeros(n_triv), w])
    trivial = np.zeros(K, dtype=bool)
    trivial[:n_triv] = True
    attrs = common_attrs(pk, cnt, "slepc", nev, quantities)
    st = res.stats
    attrs.update(n_trivial=int(n_triv), n_dropped=n_drop,
                 max_residual=float(st.get("max_residual", math.nan)),
                 n_ranks=int(mpi.Get_size()),
                 # among the computed modes (an unstable packing's negative ones come first)
                 n_negative=int(np.sum(w < -NEGATIVE_REL * ss.diag_scale(op.A))))
    ds = dict(eigenvalues=ev, trivial=trivial,
              dropped_dofs=np.nonzero(~op.keep)[0].astype(np.int64))
    timings = dict(assembly=t_asm, eigen=t_eig, factor=float(st.get("t_factor", math.nan)),
                   solve=float(st.get("t_solve", math.nan)),
                   n_solves=float(st.get("n_solves", math.nan)))
    Vf = None
    if rank == 0 and res.vectors is not None:
        Vf = ss.expand(res.vectors, op.keep).T          # (n, k)
    if quantities == "all":
        if rank == 0:
            mats = assemble(system, which=("H", "S"), mass=pk.mass, inertia=pk.inertia,
                            mass_weighted=True, contacts=(pairs, lam))
            ds.update(mode_projections(mats["H"], mats["S"], Vf, dim, n_triv))
        # zero modes of H: all of them (full H), and on the non-rattlers (their contacts),
        # from the null space of the Gram matrix of the contact Jacobian
        t1 = time.perf_counter()
        z = h_zero_modes_or_none(pk, system, cnt, method="slepc", comm=comm,
                                 zero_count=zero_count)
        nq = max(z["n_quartic"], 0)
        attrs.update({k: z[k] for k in MODES_ATTRS + ("zero_count_error",) if k in z})
        timings["h_zero_modes"] = time.perf_counter() - t1
        if want_dos:
            t1 = time.perf_counter()
            unit = omega_unit(pk)
            lmax = _largest_eigenvalue(op.A, comm)
            wpos = w[w > 0]
            om_lo = math.sqrt(wpos[0] if len(wpos) else lmax * 1e-12) * unit
            edges = dos_edges(om_lo, math.sqrt(lmax) * unit * 1.001, bins)
            counts = ss.inertia_counts(op.A, (edges / unit) ** 2, comm=comm) - len(op.deflation)
            attrs["_low_band_top"] = None
            if nq > 0:
                k = np.nonzero(counts >= nq)[0]
                if len(k):
                    attrs["_low_band_top"] = float(edges[k[0]])
            add_dos(ds, attrs, None, pk, bins, nq, counts=counts, edges=edges)
            attrs.pop("_low_band_top", None)
            timings["dos"] = time.perf_counter() - t1
    if vectors and Vf is not None:
        ds["eigenvectors"] = Vf
        ds["vector_index"] = np.arange(n_triv, K, dtype=np.int64)
    op.A.destroy()
    timings["total"] = time.perf_counter() - t0
    return ModesResult(ds, attrs, timings)


def _with_model(packing, model):
    return dataclasses.replace(packing, contact_model=model)
