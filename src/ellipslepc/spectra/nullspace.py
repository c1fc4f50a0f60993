"""The null space of H, counted through the contact Jacobian (docs/modes.md, "Zero modes of H").

H = B^T B with B the N_c x n' mass-weighted contact Jacobian (row c = sqrt(eps) ds_c/du Gm^-1/2,
:func:`ellipslepc.mechanics.assembly.contact_jacobian`; columns: the non-trivial DOFs).  So

    n_zero(H) = n' - rank(B) = n' - N_c + n_ss,

where n_ss, the number of states of self-stress, is the dimension of the null space of the
N_c x N_c Gram matrix G = B B^T.  G is small, sparse, and its null space is tiny (n_ss = 1 at
a force-balanced onset), so its few lowest eigenvalues separate the zeros (round-off, ~eps ||G||,
or the squared relative force residual) from the smallest non-zero eigenvalue of H (B B^T and
B^T B share their non-zero eigenvalues).  Counting the ~n/10 .. n/3 zero pivots of an LDL^T of H
itself (the former SLEPc rule) is not reliable at this size.

The count: the lowest m eigenvalues of G (dense LAPACK, scipy shift-and-invert, or SLEPc
Krylov-Schur with MUMPS shift-and-invert on any number of ranks), sorted by magnitude a_1 <= ...
<= a_m; with the round-off floor f = eps_machine ||G||_inf, the candidate k (k zeros) has the
gap ratio r_k = a_{k+1} / max(a_k, f) (r_0 = a_1 / f).  n_ss is the k of the largest r_k among
those whose zeros lie below ZERO_REL ||G||_inf, and the count is accepted when r_k >= GAP_MIN and
no other candidate reaches GAP_MIN; otherwise a one-line SolveError refuses it.  m starts at
N_LOWEST and doubles while every computed eigenvalue is still a zero.  The gap r_k is the
modes file's `h_gap` (the smallest non-zero eigenvalue of the mass-weighted H over the largest
zero one, the latter floored at the round-off floor), `h_zero_threshold` = sqrt(max(a_k, f) a_{k+1}).

Trivial degrees of freedom (:func:`ellipslepc.core.contacts.trivial_dofs`: the rotations of
sphere-like particles, decided by shape, and the DOFs of contact-free particles) are columns of
B that are zero in exact arithmetic; they are left out of B and counted as zeros of H.

Contract: pure counting of a packing's contact network; every rank holds the whole
configuration and builds the Gram rows of the contacts its particles own (owner: the lower
index, :func:`ellipslepc.mechanics.assembly.contact_order`), with no communication.  G is then
the same matrix, bitwise, on any number of ranks.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..core.contacts import trivial_dofs
from ..errors import InputError, SolveError
from ..linalg import slepc as ss
from ..mechanics.assembly import contact_jacobian, contact_order
from ..parallel import block_range, init

#: how every SolveError of the count begins (a study tells such failures from others by it)
COUNT_ERROR = "zero modes of H"
#: the gap ratio below which the count is refused.  Measured on the 164 counted packings of the
#: finite-size and paper-3d studies (2D N = 120..960, 3D N = 128..512, alpha = 1.001..1.5,
#: studies/runs/gap_margin.py): accepted ratios 1.04e6 .. 2.5e12, and no other candidate above
#: 2.5e3 (the "no zero" candidate of a near-disk packing at the floor, r_0 = a_1 / eps ||G||);
#: the one refused at 1e6, 2D N = 960 alpha = 1.001 at the floor, had 8.06e5 against 3.3e3, and
#: its count is then N_iso - N_c.  1e5 lies 1.5 decades above the largest runner-up and below
#: the smallest gap (docs/modes.md, "Gap")
GAP_MIN = 1e5
#: the zero-mode attributes a modes file stores from :func:`h_zero_modes` (docs/format.md)
MODES_ATTRS = ("n_zero_h", "n_quartic", "n_self_stress", "h_gap", "h_zero_threshold", "nz_rule")
#: a zero eigenvalue of G lies below ZERO_REL ||G||_inf
ZERO_REL = 1e-8
#: lowest eigenvalues of G computed first (doubled while they are all zeros)
N_LOWEST = 4
#: up to this many contacts G is solved densely (LAPACK, every eigenvalue)
DENSE_MAX = 3000
#: on the SLEPc path, up to this many contacts every rank solves G densely itself
SLEPC_DENSE_MAX = 200
#: the options prefix of the SLEPc solve of G (-gram_eps_*, -gram_st_*, ...)
OPTIONS_PREFIX = "gram_"

METHODS = ("auto", "dense", "scipy", "slepc")


@dataclass
class NullCount:
    """The null space of B^T B for one contact set."""
    n_rows: int                   # contacts (rows of B)
    n_columns: int                # non-trivial DOFs (columns of B)
    n_self_stress: int            # dim null(B B^T)
    gap: float                    # r_k (see the module docstring); nan without contacts
    threshold: float              # eigenvalue threshold across the gap (0 without contacts)
    lowest: np.ndarray            # the computed lowest eigenvalues of G, ascending
    scale: float                  # ||G||_inf
    method: str
    timings: dict = field(default_factory=dict)

    @property
    def rank(self):
        """rank(B) = rank(H) = N_c - n_ss."""
        return self.n_rows - self.n_self_stress

    @property
    def n_zero(self):
        """Zero eigenvalues of B^T B on its columns: n' - N_c + n_ss."""
        return self.n_columns - self.rank


def gap_ratios(eigenvalues, scale):
    """(r, valid, zeros) of the candidates k = 0..m-1 for the lowest eigenvalues of a PSD
    matrix with ||G||_inf = scale (module docstring): r_k = a_{k+1} / max(a_k, eps ||G||),
    whether the k zeros all lie below ZERO_REL ||G||, and the largest zero max(a_k, eps ||G||)."""
    a = np.sort(np.abs(np.asarray(eigenvalues, dtype=float)))
    floor = np.finfo(float).eps * scale
    zeros = np.concatenate([[floor], np.maximum(a[:-1], floor)])     # largest zero for k = 0..m-1
    valid = np.concatenate([[True], a[:-1] <= ZERO_REL * scale])
    return a / zeros, valid, zeros


def gap_count(eigenvalues, scale, n_rows=None, what="G = B B^T"):
    """(n_ss, gap, threshold) from the lowest eigenvalues of a PSD matrix with ||G||_inf = scale.

    Returns None when every eigenvalue given is still a zero and more exist (n_rows larger than
    the number given): compute more.  Raises SolveError (one line) when the gap is not there."""
    a = np.sort(np.abs(np.asarray(eigenvalues, dtype=float)))
    m = len(a)
    n_rows = m if n_rows is None else int(n_rows)
    if m == 0:
        return 0, math.nan, 0.0
    zmax = ZERO_REL * scale
    ratios, valid, zeros = gap_ratios(a, scale)
    if a[-1] <= zmax:
        if m < n_rows:
            return None
        raise SolveError(f"{COUNT_ERROR}: no gap in the eigenvalues of {what}: all {m} lie "
                         f"below {ZERO_REL:g} ||G|| = {zmax:.3g}: the null-space count is not "
                         "reliable for this packing")
    r = np.where(valid, ratios, 0.0)
    k = int(np.argmax(r))
    strong = np.nonzero(r >= GAP_MIN)[0]
    if r[k] < GAP_MIN or len(strong) > 1:
        why = (f"largest ratio {r[k]:.3g} < {GAP_MIN:g}" if r[k] < GAP_MIN else
               f"{len(strong)} ratios above {GAP_MIN:g}, at k = {', '.join(map(str, strong))}")
        raise SolveError(f"{COUNT_ERROR}: no gap in the lowest eigenvalues of {what} ({why}; "
                         f"lowest {', '.join(f'{x:.3g}' for x in a[:6])}, ||G|| = {scale:.3g}): "
                         "the null-space count is not reliable for this packing")
    return k, float(r[k]), float(math.sqrt(zeros[k] * a[k]))


def inf_norm(G):
    """||G||_inf, the largest row sum of |G| (0 for no rows): the scale of the count's round-off
    floor and zero threshold (module docstring)."""
    return float(abs(G).sum(axis=1).max()) if G.shape[0] else 0.0


def _lowest_dense(G):
    return np.linalg.eigvalsh(G.toarray() if sp.issparse(G) else G)


def _lowest_scipy(G, m, scale):
    from scipy.sparse.linalg import eigsh
    sigma = -ss.TARGET_REL * scale
    w = eigsh(G.tocsc(), k=m, sigma=sigma, which="LM", return_eigenvectors=False, tol=1e-12)
    return np.sort(w)


def _count_serial(G, method, what):
    """n_ss of the whole (serial, scipy) Gram matrix G."""
    nc = G.shape[0]
    scale = inf_norm(G)
    if nc == 0:
        return 0, math.nan, 0.0, np.zeros(0), scale
    if method == "auto":
        method = "dense" if nc <= DENSE_MAX else "scipy"
    if method == "dense" or nc <= 2 * N_LOWEST + 1:
        w = _lowest_dense(G)
        return (*gap_count(w, scale, nc, what), w, scale)
    m = N_LOWEST
    while True:
        w = _lowest_scipy(G, min(m, nc - 1), scale)
        got = gap_count(w, scale, nc, what)
        if got is not None:
            return (*got, w, scale)
        if m >= nc - 1:
            w = _lowest_dense(G)
            return (*gap_count(w, scale, nc, what), w, scale)
        m *= 2


def jacobian(packing, system, pairs, lam, keep):
    """Mass-weighted contact Jacobian of the contacts (pairs, lam), trivial columns zeroed
    (keep: the non-trivial DOFs), explicit zeros removed (scipy CSR, N_c x N d_f)."""
    B = contact_jacobian(system, (pairs, lam), packing.mass, packing.inertia, mass_weighted=True)
    B.data *= keep[B.indices]
    B.eliminate_zeros()
    return B


def gram_rows(packing, system, pairs, lam, keep, c_lo, c_hi):
    """Rows c_lo..c_hi of G = B B^T (scipy CSR, global column indices) for the canonically
    ordered contacts (pairs, lam) (:func:`contact_order`), built from these contacts and the
    ones that share a particle with them (no communication: the configuration is replicated).
    The entries are bitwise the same whatever the block of rows (the same products summed in
    the same order), so G is exactly symmetric and independent of the number of ranks."""
    nc = len(pairs)
    own = np.arange(c_lo, c_hi)
    if len(own) == 0:
        return sp.csr_matrix((0, nc))
    touched = np.zeros(packing.N, dtype=bool)
    touched[pairs[own].reshape(-1)] = True
    halo = np.nonzero(touched[pairs[:, 0]] | touched[pairs[:, 1]])[0]     # ascending, own in it
    Bh = jacobian(packing, system, pairs[halo], lam[halo], keep)
    first = int(np.searchsorted(halo, c_lo))
    Bo = Bh[first:first + len(own)]
    Gl = (Bo @ Bh.T.tocsr()).tocsr()
    Gl = sp.csr_matrix((Gl.data, halo[Gl.indices], Gl.indptr), shape=(len(own), nc))
    Gl.sort_indices()
    return Gl


def gram_petsc(packing, system, pairs, lam, keep, comm):
    """G = B B^T as a PETSc AIJ on `comm`: rank r owns the contacts whose lower particle index
    lies in its block of particles (parallel.block_range).  pairs: canonical order
    (:func:`contact_order`).  Returns (G, ||G||_inf).  Collective."""
    size, rank = comm.getSize(), comm.getRank()
    lo, hi = block_range(packing.N, size, rank)
    c_lo, c_hi = (int(x) for x in np.searchsorted(pairs[:, 0], [lo, hi]))
    Gl = gram_rows(packing, system, pairs, lam, keep, c_lo, c_hi)
    loc = inf_norm(Gl)
    scale = float(comm.tompi4py().allreduce(loc, op=_mpi_max()))
    G, _ = ss.drop_zero_dofs(Gl, c_lo, len(pairs), comm=comm, keep=np.ones(len(pairs), bool))
    return G, scale


def _mpi_max():
    from mpi4py import MPI
    return MPI.MAX


def _count_slepc(packing, system, pairs, lam, keep, comm, what, stats):
    nc = len(pairs)
    if nc <= SLEPC_DENSE_MAX:      # every rank alike, no communication
        return _count_serial(gram_rows(packing, system, pairs, lam, keep, 0, nc), "dense", what)
    t0 = time.perf_counter()
    G, scale = gram_petsc(packing, system, pairs, lam, keep, comm)
    stats["t_gram"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        m = N_LOWEST
        while True:
            mm = min(m, nc - 1)
            with warnings.catch_warnings():
                # the round-off zeros of G are the point, not a failure
                warnings.filterwarnings("ignore", message="lowest_modes: .* round-off level",
                                        category=RuntimeWarning)
                res = ss.lowest_modes(G, mm, vectors=False, comm=comm,
                                      options_prefix=OPTIONS_PREFIX)
            w = np.asarray(res.eigenvalues)
            got = gap_count(w, scale, nc, what)
            if got is not None:
                st = res.stats
                stats.update(n_lowest=mm,
                             **{k: st[k] for k in ("t_factor", "n_solves", "t_solve",
                                                   "infog29_factor_entries",
                                                   "infog21_mem_mb_max", "infog22_mem_mb_total")
                                if k in st})
                stats["t_total_solve"] = time.perf_counter() - t0
                return (*got, w, scale)
            if mm >= nc - 1:
                raise SolveError(f"{COUNT_ERROR}: the lowest {mm} eigenvalues of {what} are "
                                 "all zeros: the null-space count is not reliable")
            m *= 2
    finally:
        G.destroy()


def null_count(packing, system, pairs, lam, keep, method="auto", comm=None, what="G = B B^T"):
    """:class:`NullCount` of B^T B for the contacts (pairs, lam) on the DOFs `keep`.

    method: dense (LAPACK on G), scipy (shift-and-invert on one process), slepc (Krylov-Schur +
    MUMPS on `comm`, collective), auto (dense up to DENSE_MAX contacts, else scipy)."""
    if method not in METHODS:
        raise InputError(f"method: one of {', '.join(METHODS)}, got {method!r}")
    t0 = time.perf_counter()
    cpairs, perm = contact_order(pairs)
    clam = np.asarray(lam, dtype=float)[perm]
    keep = np.asarray(keep, dtype=bool)
    stats = {}
    if method == "slepc":
        comm = init().COMM_WORLD if comm is None else comm
        nss, gap, thr, w, scale = _count_slepc(packing, system, cpairs, clam, keep, comm, what,
                                               stats)
        used = "slepc" if len(cpairs) > SLEPC_DENSE_MAX else "dense"
    else:
        t1 = time.perf_counter()
        G = gram_rows(packing, system, cpairs, clam, keep, 0, len(cpairs))
        stats["t_gram"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        nss, gap, thr, w, scale = _count_serial(G, method, what)
        stats["t_total_solve"] = time.perf_counter() - t1
        used = method if method != "auto" else ("dense" if len(cpairs) <= DENSE_MAX else "scipy")
    return NullCount(len(cpairs), int(keep.sum()), int(nss), gap, thr, np.sort(w), scale, used,
                     dict(stats, total=time.perf_counter() - t0))


#: what a modes file stores when the count was asked as "try" and had no gap
NO_COUNT = dict(n_zero_h=-1, n_quartic=-1, h_gap=math.nan, h_zero_threshold=math.nan,
                n_self_stress=-1, nz_rule=False)


def h_zero_modes_or_none(packing, system, cnt, method="auto", comm=None, zero_count="require"):
    """:func:`h_zero_modes`, or with ``zero_count="try"`` the attributes of NO_COUNT plus
    ``zero_count_error`` (the one-line reason) when the count has no gap, as on a packing that
    was not minimised to the round-off floor (a study variant with stop = "vtol").  "require"
    lets the SolveError through."""
    if zero_count not in ("require", "try"):
        raise InputError(f"zero_count: must be 'require' or 'try', got {zero_count!r}")
    try:
        return h_zero_modes(packing, system, cnt, method=method, comm=comm)
    except SolveError as e:
        if zero_count == "require":
            raise
        return dict(NO_COUNT, zero_count_error=str(e))


def quartic_contacts(packing, cnt):
    """(pairs, lam, keep) of the rattler-free count (n_quartic): the contacts that survive
    rattler removal and the non-trivial DOFs of the non-rattlers."""
    pairs, lam, alive, ratt = cnt["pairs"], cnt["lam"], cnt["alive"], cnt["rattler"]
    keep = (~trivial_dofs(pairs[alive], packing.N, packing.dim, packing.semi_axes)
            & np.repeat(~ratt, packing.d_f))
    return pairs[alive], lam[alive], keep


def h_zero_modes(packing, system, cnt, method="auto", comm=None):
    """The zero modes of the mass-weighted H of a packing, as the modes file reports them.

    cnt: :func:`ellipslepc.spectra.common.counting` of the packing (its contacts, rattlers and
    surviving contacts).  Returns a dict: n_zero_h (all zeros of H from every contact, on all n
    DOFs), n_quartic (zeros of H from the rattler-free contacts on the non-rattler DOFs, minus
    the d translations and the trivial rotations), h_gap, h_zero_threshold (of the rattler-free
    count), nz_rule, n_self_stress, and the two NullCounts (`quartic`, `all`)."""
    dim, df, N = packing.dim, packing.d_f, packing.N
    pairs, lam, alive, ratt = cnt["pairs"], cnt["lam"], cnt["alive"], cnt["rattler"]
    triv_all = trivial_dofs(pairs, N, dim, packing.semi_axes)
    n = N * df
    if (~ratt).any():
        q = null_count(packing, system, *quartic_contacts(packing, cnt), method, comm,
                       what="G of the rattler-free contacts")
        n_quartic = q.n_zero - dim
    else:
        q = NullCount(0, 0, 0, math.nan, 0.0, np.zeros(0), 0.0, "none")
        n_quartic = 0
    if alive.all():
        # no contact touches a rattler: the same B (rattlers are contact-free columns)
        a = q
    else:
        a = null_count(packing, system, pairs, lam, ~triv_all, method, comm,
                       what="G of all contacts")
    n_zero_h = n - a.rank
    return dict(n_zero_h=int(n_zero_h), n_quartic=int(n_quartic), h_gap=float(q.gap),
                h_zero_threshold=float(q.threshold), n_self_stress=int(q.n_self_stress),
                nz_rule=bool(n_quartic == cnt["n_iso"] - cnt["n_contacts"]), quartic=q, all=a)
