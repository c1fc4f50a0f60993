"""Stiffness, stress and dynamical matrices of a packing (paper, Eqs. 13-16).

    H = sum_contacts V''(s) grad(s) grad(s)^T          (Eq. 15, V'' = eps)
    S = -sum_contacts V'(s) hess(s)                     (Eq. 16, -V' = eps (1 - s))
    M = H - S                                           (Eq. 13)

built from all contacts (rattlers included).  DOFs are interleaved per particle
(2D: x, y, theta; 3D: x, y, z, w1, w2; see :mod:`ellipslepc.core.geometry`), so row block i of every
matrix belongs to particle i.  Assembly is row-based: every particle's block row is built from its
own contacts, each pair evaluated in a canonical order (lower index first) so that block (i, j)
and block (j, i) are exact transposes.  A rank of an MPI job builds only its own particles' rows
with global column indices, which needs no communication (docs/solvers.md).  Diagonal blocks are always
stored, also for contact-free particles, so the diagonal is explicit.

Mass weighting: Gm = diag(m, m, I) (2D), diag(m, m, m, I, I) (3D); the mass-weighted matrices are
Gm^-1/2 X Gm^-1/2, whose eigenvalues are the omega^2 of M v = omega^2 Gm v.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from .. import jitcache
from ..core import geometry as geo
from ..core.neighbours import adjacency
from ..errors import InputError
from ..parallel import block_range
from .potential import evaluate_pairs, system_from_packing


def mass_metric(mass, inertia, dim):
    """Diagonal of Gm, interleaved per particle: (N * d_f,)."""
    df = geo.dof_per_particle(dim)
    mass = np.asarray(mass, dtype=float)
    inertia = np.asarray(inertia, dtype=float)
    g = np.empty((len(mass), df))
    g[:, :dim] = mass[:, None]
    g[:, dim:] = inertia[:, None]
    return g.reshape(-1)


def particle_rows(N, size, rank):
    """Contiguous block of particles owned by `rank` of `size`: (lo, hi) (parallel.block_range)."""
    return block_range(N, size, rank)


@njit(cache=True)
def _pattern(lo, hi, adj_ptr, adj_nbr, df):
    """CSR indptr/indices of the block rows lo..hi (block columns: partners and the diagonal)."""
    nrow = (hi - lo) * df
    indptr = np.zeros(nrow + 1, dtype=np.int64)
    for i in range(lo, hi):
        w = (adj_ptr[i + 1] - adj_ptr[i] + 1) * df
        for a in range(df):
            indptr[(i - lo) * df + a + 1] = w
    for k in range(nrow):
        indptr[k + 1] += indptr[k]
    indices = np.empty(indptr[nrow], dtype=np.int64)
    diag_slot = np.empty(hi - lo, dtype=np.int64)
    for i in range(lo, hi):
        # block columns in ascending order with i inserted
        nb = adj_ptr[i + 1] - adj_ptr[i]
        placed = False
        # merge the (ascending) partners with the diagonal block
        t = 0
        b = 0
        while b < nb + 1:
            if (not placed) and (t == nb or adj_nbr[adj_ptr[i] + t] > i):
                col = i
                diag_slot[i - lo] = b
                placed = True
            else:
                col = adj_nbr[adj_ptr[i] + t]
                t += 1
            for a in range(df):
                start = indptr[(i - lo) * df + a]
                for cc in range(df):
                    indices[start + b * df + cc] = col * df + cc
            b += 1
    return indptr, indices, diag_slot


def _make_fill_rows(d, dr):
    """Block rows i0..i1 of H and S (serial), with the kernel inlined for the literal d."""
    df = d + dr
    n = 2 * df

    @njit(cache=True)
    def fill_rows(i0, i1, lo, pos, box, Q, dQ, d2Q, adj_ptr, adj_nbr, adj_pair, lam, model, eps,
                  indptr, diag_slot, dataH, dataS):
        W = np.empty((5, d, d))
        V = np.empty((6 + 2 * dr, d))
        wf = np.empty(n)
        g2 = np.empty((1, n))
        h = np.empty((n, n))
        for i in range(i0, i1):
            nb = adj_ptr[i + 1] - adj_ptr[i]
            row0 = (i - lo) * df
            ds = diag_slot[i - lo]
            for a in range(df):                      # the diagonal block accumulates
                st = indptr[row0 + a] + ds * df
                for cc in range(df):
                    dataH[st + cc] = 0.0
                    dataS[st + cc] = 0.0
            for t in range(nb):
                j = adj_nbr[adj_ptr[i] + t]
                k = adj_pair[adj_ptr[i] + t]
                b = t if t < ds else t + 1            # block slot of column j
                p, q = (i, j) if i < j else (j, i)    # canonical pair order: exact symmetry
                geo.load_separation(pos, box, p, q, V, d)
                s, _, _ = geo.pair_kernel_d(p, q, Q, dQ, d2Q, lam[k], model, 2, np.inf, g2, 0, h,
                                            W, V, wf, d, dr)
                oi = 0 if i == p else df              # offset of i's DOFs in the pair vector
                oj = df - oi
                w = eps * (1.0 - s)                   # -V'(s)
                for a in range(df):
                    st = indptr[row0 + a]
                    ga = eps * g2[0, oi + a]
                    for cc in range(df):
                        dataH[st + b * df + cc] = ga * g2[0, oj + cc]          # Eq. 15
                        dataS[st + b * df + cc] = w * h[oi + a, oj + cc]       # Eq. 16
                        dataH[st + ds * df + cc] += ga * g2[0, oi + cc]
                        dataS[st + ds * df + cc] += w * h[oi + a, oi + cc]

    jitcache.name_kernels(locals(), f"mechanics.assembly.{d}d")
    return fill_rows


_fill_rows_2d = _make_fill_rows(2, 1)
_fill_rows_3d = _make_fill_rows(3, 2)
_ROWCHUNK = 64


@njit(cache=True, parallel=True)
def _fill(lo, hi, pos, box, Q, dQ, d2Q, adj_ptr, adj_nbr, adj_pair, lam, model, eps,
          indptr, diag_slot, dataH, dataS):
    nchunk = (hi - lo + _ROWCHUNK - 1) // _ROWCHUNK
    for c in prange(nchunk):
        i0 = lo + c * _ROWCHUNK
        i1 = min(hi, i0 + _ROWCHUNK)
        if pos.shape[1] == 2:
            _fill_rows_2d(i0, i1, lo, pos, box, Q, dQ, d2Q, adj_ptr, adj_nbr, adj_pair, lam, model,
                          eps, indptr, diag_slot, dataH, dataS)
        else:
            _fill_rows_3d(i0, i1, lo, pos, box, Q, dQ, d2Q, adj_ptr, adj_nbr, adj_pair, lam, model,
                          eps, indptr, diag_slot, dataH, dataS)


@njit(cache=True, parallel=True)
def _scale(lo, indptr, indices, ginv_sqrt, data):
    nrow = indptr.shape[0] - 1
    for ra in prange(nrow):
        ga = ginv_sqrt[lo + ra]
        for e in range(indptr[ra], indptr[ra + 1]):
            data[e] *= ga * ginv_sqrt[indices[e]]


def contact_adjacency(contacts, N):
    """Adjacency (indptr, partners, pair index) of a contact list (N_c, 2)."""
    return adjacency(np.asarray(contacts, dtype=np.int64).reshape(-1, 2), N)


def assemble(system, which=("H", "S", "M"), mass=None, inertia=None, mass_weighted=False,
             rows=None, contacts=None):
    """Assemble H, S and/or M of a :class:`~ellipslepc.potential.System` as scipy CSR.

    rows: (lo, hi) particle range of the block rows to build (default all): the result then has
    (hi - lo) * d_f rows and N * d_f columns with global column indices.
    contacts: optional (pairs, lam) of the contacts; default: all pairs with s < 1 now.
    mass_weighted: return Gm^-1/2 X Gm^-1/2 (needs mass and inertia).
    """
    N, dim, df = system.N, system.dim, system.d_f
    if contacts is None:
        cpairs, _, clam = system.contacts()
    else:
        cpairs, clam = contacts
    cpairs = np.ascontiguousarray(cpairs, dtype=np.int64).reshape(-1, 2)
    clam = np.ascontiguousarray(clam, dtype=float)
    lo, hi = (0, N) if rows is None else (int(rows[0]), int(rows[1]))
    adj_ptr, adj_nbr, adj_pair = contact_adjacency(cpairs, N)
    indptr, indices, diag_slot = _pattern(lo, hi, adj_ptr, adj_nbr, df)
    dataH = np.empty(len(indices))
    dataS = np.empty(len(indices))
    fr = system.frames
    _fill(lo, hi, system.position, system.box, fr.Q, fr.dQ, fr.d2Q, adj_ptr, adj_nbr, adj_pair,
          clam, system.model, system.eps, indptr, diag_slot, dataH, dataS)
    if mass_weighted:
        if mass is None or inertia is None:
            raise InputError("mass_weighted: mass and inertia are required")
        gis = 1.0 / np.sqrt(mass_metric(mass, inertia, dim))
        _scale(lo * df, indptr, indices, gis, dataH)
        _scale(lo * df, indptr, indices, gis, dataS)
    shape = ((hi - lo) * df, N * df)
    out = {}
    for name in which:
        if name == "H":
            data = dataH
        elif name == "S":
            data = dataS
        elif name == "M":
            data = dataH - dataS
        else:
            raise InputError(f"which: unknown matrix {name!r} (H, S or M)")
        out[name] = sp.csr_matrix((data, indices, indptr), shape=shape)
    return out


def assemble_packing(packing, which=("H", "S", "M"), mass_weighted=False, model=None, **kw):
    """Convenience: assemble the matrices of a :class:`~ellipslepc.packing.Packing`."""
    system = system_from_packing(packing, model=model)
    return assemble(system, which=which, mass=packing.mass, inertia=packing.inertia,
                    mass_weighted=mass_weighted, **kw)


def assemble_petsc(system, which=("M",), mass=None, inertia=None, mass_weighted=False, comm=None,
                   contacts=None):
    """The same matrices as PETSc AIJ under MPI: each rank assembles its own particles' rows.

    Returns {name: PETSc.Mat} with block size d_f and the particle ownership of
    :func:`particle_rows`.  Every rank must hold the whole configuration (positions are
    replicated; the rows are distributed).
    """
    from petsc4py import PETSc
    comm = PETSc.COMM_WORLD if comm is None else comm
    size, rank = comm.getSize(), comm.getRank()
    lo, hi = particle_rows(system.N, size, rank)
    local = assemble(system, which=which, mass=mass, inertia=inertia, mass_weighted=mass_weighted,
                     rows=(lo, hi), contacts=contacts)
    n = system.N * system.d_f
    nloc = (hi - lo) * system.d_f
    mats = {}
    for name, A in local.items():
        A.sort_indices()
        mat = PETSc.Mat().createAIJ(size=((nloc, n), (nloc, n)), bsize=system.d_f,
                                    csr=(A.indptr.astype(PETSc.IntType),
                                         A.indices.astype(PETSc.IntType), A.data), comm=comm)
        mat.assemble()
        mats[name] = mat
    return mats


def contact_order(pairs):
    """The canonical order of a contact list: each pair as (p, q) with p < q, sorted by (p, q).

    Returns (canonical pairs (N_c, 2), permutation into `pairs`).  Row c of the contact
    Jacobian is the c-th contact in this order whatever the number of MPI ranks: the contacts
    owned by a block of particles (owner p, the lower index) are then a contiguous block of rows.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    canon = np.sort(pairs, axis=1)
    perm = np.lexsort((canon[:, 1], canon[:, 0]))
    return np.ascontiguousarray(canon[perm]), perm


def contact_jacobian(system, contacts=None, mass=None, inertia=None, mass_weighted=False):
    """The contact Jacobian B (scipy CSR, N_c x N d_f): row c = sqrt(eps) ds_c/du, so that
    H = B^T B exactly in exact arithmetic (Eq. 15 with V'' = eps).

    contacts: (pairs, lam) as in :func:`assemble`, rows in that order (default: all pairs with
    s < 1 now).  Each pair is evaluated in the canonical order (lower index first), as in
    :func:`assemble`, so its gradient is the one H is built from.  mass_weighted: B Gm^-1/2
    (then B^T B is the mass-weighted H).  Every row has 2 d_f entries (sorted columns), also
    where a derivative happens to be zero.  Rows are independent of each other: a rank may
    build any subset of contacts (e.g. those of its own particles) by passing that subset.
    """
    N, dim, df = system.N, system.dim, system.d_f
    if contacts is None:
        cpairs, _, clam = system.contacts()
    else:
        cpairs, clam = contacts
    cpairs = np.asarray(cpairs, dtype=np.int64).reshape(-1, 2)
    p = np.minimum(cpairs[:, 0], cpairs[:, 1])
    q = np.maximum(cpairs[:, 0], cpairs[:, 1])
    canon = np.ascontiguousarray(np.stack([p, q], axis=1))
    lam = np.array(clam, dtype=float)          # a copy: evaluate_pairs updates it
    nc = len(canon)
    s = np.empty(nc)
    grad = np.empty((nc, 2 * df))
    if nc:
        fr = system.frames
        evaluate_pairs(system.position, system.box, fr.Q, fr.dQ, fr.d2Q, canon, lam,
                       system.model, 1, np.inf, s, grad)
    cols = np.concatenate([p[:, None] * df + np.arange(df), q[:, None] * df + np.arange(df)],
                          axis=1)
    data = grad * np.sqrt(system.eps)
    if mass_weighted:
        if mass is None or inertia is None:
            raise InputError("mass_weighted: mass and inertia are required")
        gis = 1.0 / np.sqrt(mass_metric(mass, inertia, dim))
        data = data * gis[cols]
    indptr = np.arange(nc + 1, dtype=np.int64) * (2 * df)
    B = sp.csr_matrix((data.reshape(-1), cols.reshape(-1), indptr), shape=(nc, N * df))
    B.has_sorted_indices = True                # p < q: the columns of a row are ascending
    return B
