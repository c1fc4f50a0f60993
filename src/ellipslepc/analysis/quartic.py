"""Quartic modes: energy response along eigenvectors of M (paper Sec. III B-C, Eqs. 20-23, App. A).

For a mode k with unit eigenvector e_k of the mass-weighted dynamical matrix (modes file), the
packing is displaced by (Eq. 20, mass weighting undone)

    u = delta Gm^-1/2 e_k,          Gm = diag(m, m, I) (2D), diag(m, m, m, I, I) (3D),

so the total Delta V = omega_k^2 delta^2 / 2 + O(delta^3): delta is in (length) x sqrt(mass) of
the packing file (= length with the default m = 1).  Delta V / N (Eq. 21) is measured

* ``fixed``: the original contact network, no relaxation: original contacts may open (they then
  contribute nothing), no new contact may form (paper Figs. 14, 15, 20a);
* ``free``: every pair, the network may change (Fig. 20b): the delta of the first new contact
  (refined by bisection) and the number of changed contacts are recorded (Fig. 20c);
* optionally ``relaxed``: like ``fixed`` or ``free`` but with the degrees of freedom orthogonal
  to e_k (and to the translations) minimised at fixed mode amplitude (the paper's sentence after
  Eq. 20), by a projected saddle-free Newton method.

Precision.  Delta V = sum_c [(1 - s_c')^2 - (1 - s_c)^2] eps / 2 = sum_c [-(1 - s_c) ds_c +
ds_c^2 / 2] is evaluated from the change ds_c = s_c' - s_c of every contact, and ds_c itself is
computed without subtracting two values of s: with F(lam, u) = lam (1-lam) r^T C(lam)^-1 r and
the Perram-Wertheim lambdas lam0 (reference) and lam1 (displaced),

    F(lam1, u') - F(lam0, u) = Phi(lam1) + [F(lam1, u) - F(lam0, u)],
    Phi(lam) = lam (1-lam) [dr^T G' (r + r') - (G' r)^T dC (G r)],      G' - G = -G' dC G,
    F(lam1, u) - F(lam0, u) = dlam [(1 - lam0 - lam1) r^T G1 r - lam0 (1-lam0) (G1 r)^T D (G0 r)],

where dr = u_j - u_i (not a difference of wrapped positions), dC = (1-lam) dQ_i + lam dQ_j and
dQ = (A^2-B^2)(dmu mu^T + mu dmu^T + dmu dmu^T) with dmu = mu' - mu from the exact rotation
(cos t - 1 = -2 sin^2(t/2)).  Every term is a product of small differences: the absolute error
of ds is ~ eps_mach |u| / sigma instead of eps_mach, so the relative error of Delta V falls as
1/delta instead of 1/delta^2 (docs/quartic.md, precision chart).  ``dV_error`` is the running
error bound of that evaluation; a direct difference V(u') - V(u) is available for comparison.

Fits (Eq. 22): from the even part of the fixed-network response, (Delta V(+delta) + Delta
V(-delta)) / 2N - omega^2 delta^2 / 2N = c4 delta^4 + c6 delta^6, over the trusted range in
which no original contact has opened; the odd part gives the residual-force (linear) and cubic
terms, c1 delta + c3 delta^3.  delta*_k = omega_k / sqrt(2 N c4_k).

Decomposition (Sec. III B): H_i = m_i.H.m_i, S_i = m_i.S.m_i (mass-weighted) and the null-space
defect 1 - |P0 m_i|^2 with P0 the projector on the null space of the mass-weighted H (dense
eigh, the null space cut at the largest spectral gap).
"""
from __future__ import annotations

import decimal
import math
import os
import re
from decimal import Decimal as Dd
from dataclasses import dataclass, field
from typing import Dict, Optional

import numpy as np
from numba import njit

from .. import spectra
from ..core.geometry import (GB, dof_per_particle, lambda_star, model_code, particle_frames,
                             rotate_orientation, rotation_delta, shape_matrices, solve_lambda,
                             tangent_basis)
from ..core.neighbours import VerletList
from ..errors import InputError
from ..io.results import (ResultsFormatError, check_digest, packing_digest, read_results,
                          write_results)
from ..mechanics.assembly import assemble, mass_metric
from ..mechanics.potential import (System, accumulate_forces, pair_values, serial_pair_loop,
                                   system_from_packing)
from ..relax.fire import apply_displacement
from ..relax.tao import left_jacobian

FORMAT = "ellipslepc-quartic"
FORMAT_VERSION = 1
MODES_FORMAT = "ellipslepc-modes"
EPS = np.finfo(float).eps
#: default deltas in units of b_s sqrt(m) (b_s = 2 B_min): 10^-9 ... 10^-1, 4 per decade
DEFAULT_DELTAS_BS = np.logspace(-9, -1, 33)
#: relative error of Delta V (bound) below which a point is trusted
TRUST_RTOL = 1e-6


class QuarticInputError(InputError):
    """Bad input (modes that do not belong to the packing, bad indices or deltas)."""


# ------------------------------------------------------------------------------- modes input

@dataclass
class Modes:
    """Eigen-data of one packing: eigenvalues (K,), trivial (K,), vectors (n, K_v) and the index
    of each vector into eigenvalues; n_quartic (non-trivial zero modes of H)."""
    eigenvalues: np.ndarray
    trivial: np.ndarray
    vectors: np.ndarray
    vector_index: np.ndarray
    n_quartic: int
    attrs: Dict[str, object] = field(default_factory=dict)

    @property
    def nontrivial(self):
        return np.nonzero(~self.trivial)[0]


def modes_from_group(datasets, attrs, packing, where="modes"):
    """A :class:`Modes` from a modes-file group (datasets, attrs); checks the packing digest."""
    if attrs.get("packing_digest") != packing_digest(packing):
        raise QuarticInputError(f"{where}: the modes were computed for another packing "
                                "(packing_digest differs)")
    for name in ("eigenvalues", "trivial", "eigenvectors", "vector_index"):
        if name not in datasets:
            hint = " (write it with `ellipslepc modes --vectors`)" if name != "eigenvalues" else ""
            raise QuarticInputError(f"{where}: dataset {name} missing{hint}")
    ev = np.asarray(datasets["eigenvalues"], dtype=float)
    vec = np.asarray(datasets["eigenvectors"], dtype=float)
    n = packing.N * packing.d_f
    if vec.shape[0] != n:
        raise QuarticInputError(f"{where}: eigenvectors have {vec.shape[0]} rows, the packing "
                                f"has {n} degrees of freedom")
    nq = attrs.get("n_quartic")
    nq = int(nq) if nq is not None and np.isfinite(nq) else None
    if nq is None:
        nq = count_quartic(packing)
    return Modes(ev, np.asarray(datasets["trivial"], dtype=bool), vec,
                 np.asarray(datasets["vector_index"], dtype=np.int64), nq, dict(attrs))


def read_modes_for(path, group, packing):
    """Modes of `group` in the modes file `path`, checked against `packing`."""
    try:
        _, groups = read_results(path, MODES_FORMAT, group=group)
    except ResultsFormatError as e:
        raise QuarticInputError(str(e)) from None
    (ds, at), = groups.values()
    return modes_from_group(ds, at, packing, where=f"{path}, group {group}")


def modes_of(packing, model=None):
    """Dense modes of a packing (spectra.analyse with vectors), as :class:`Modes`."""
    r = spectra.analyse(packing, solver="dense", vectors=True, dos=False, model=model)
    return modes_from_group(r.datasets, r.attrs, packing)


def count_quartic(packing, model=None):
    """n_quartic as the modes file defines it (spectra: H on the non-rattlers)."""
    nq, _, _ = spectra.quartic_count(packing, model=model)
    return int(max(nq, 0))


def band_spread(nontrivial, n_quartic, k):
    """`k` modes evenly spaced across the quartic band (the lowest n_quartic of the non-trivial
    modes `nontrivial`), its lowest and highest included: the band modes at band positions
    round(j (n_quartic - 1) / (k - 1)), j = 0 .. k - 1 (every band mode when k >= n_quartic).
    Fig. 20 (App. A) takes modes across the band (17, 23, 38, 78 of N = 240): at alpha = 1.002
    the lowest band modes form their first new contact only above delta*, many higher ones far
    below it (docs/quartic.md, "Fig. 20")."""
    nt = np.asarray(nontrivial, dtype=np.int64)[: max(int(n_quartic), 0)]
    k = int(k)
    if k < 1:
        raise QuarticInputError(f"spread:K: need K >= 1 modes, got {k}")
    if len(nt) <= k:
        return nt.copy()
    if k == 1:
        return nt[:1].copy()
    pos = np.unique(np.rint(np.linspace(0, len(nt) - 1, k)).astype(np.int64))
    return nt[pos]


def select_modes(modes: Modes, spec="low"):
    """Indices into eigenvalues: 'low' (the quartic band: lowest n_quartic non-trivial modes,
    or the lowest non-trivial mode if there is no band), 'all' (every non-trivial mode with a
    stored vector), 'spread:K' (K band modes evenly spaced across the band, :func:`band_spread`)
    or a list / string '3,5,10-12'."""
    have = set(int(k) for k in modes.vector_index)
    nt = modes.nontrivial
    K = len(modes.eigenvalues)
    spread = re.fullmatch(r"spread:(\d+)", spec.strip()) if isinstance(spec, str) else None
    if isinstance(spec, str) and spec == "low":
        idx = nt[: max(modes.n_quartic, 1)]
    elif isinstance(spec, str) and spec == "all":
        idx = np.array([k for k in nt if k in have], dtype=np.int64)
    elif spread:
        if modes.n_quartic < 1:
            raise QuarticInputError("--modes spread:K: the packing has no quartic band")
        idx = band_spread(nt, modes.n_quartic, int(spread.group(1)))
    else:
        idx = parse_index_list(spec) if isinstance(spec, str) else np.asarray(spec, dtype=np.int64)
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    for k in idx:
        if not 0 <= k < K:
            raise QuarticInputError(f"mode index {k} out of range (0..{K - 1})")
        if modes.trivial[k]:
            raise QuarticInputError(f"mode {k} is trivial (a translation or contact-free mode)")
        if int(k) not in have:
            raise QuarticInputError(f"mode {k} has no stored eigenvector in the modes file")
    if len(idx) == 0:
        raise QuarticInputError("no modes selected")
    return idx


def parse_index_list(text):
    """'3,5,10-12' -> array([3, 5, 10, 11, 12])."""
    out = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        m = re.fullmatch(r"(-?\d+)\s*-\s*(-?\d+)", part)
        try:
            if m:
                out.extend(range(int(m.group(1)), int(m.group(2)) + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise QuarticInputError(f"--modes: cannot read {part!r} (low, all or a list like "
                                    "3,5,10-12)") from None
    return np.asarray(out, dtype=np.int64)


# ------------------------------------------------------------------------------- geometry


def _mv(G, v):
    return np.einsum("pab,pb->pa", G, v)


def _dot(a, b):
    return np.einsum("pa,pa->p", a, b)


@njit(cache=True)
def _inv_into(C, G, d):
    """G = C^-1 of one symmetric positive-definite 2x2 or 3x3 matrix (the adjugate)."""
    if d == 2:
        det = C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
        G[0, 0], G[0, 1] = C[1, 1] / det, -C[0, 1] / det
        G[1, 0], G[1, 1] = -C[1, 0] / det, C[0, 0] / det
        return
    G[0, 0] = C[1, 1] * C[2, 2] - C[1, 2] * C[2, 1]
    G[0, 1] = C[0, 2] * C[2, 1] - C[0, 1] * C[2, 2]
    G[0, 2] = C[0, 1] * C[1, 2] - C[0, 2] * C[1, 1]
    G[1, 0] = C[1, 2] * C[2, 0] - C[1, 0] * C[2, 2]
    G[1, 1] = C[0, 0] * C[2, 2] - C[0, 2] * C[2, 0]
    G[1, 2] = C[0, 2] * C[1, 0] - C[0, 0] * C[1, 2]
    G[2, 0] = C[1, 0] * C[2, 1] - C[1, 1] * C[2, 0]
    G[2, 1] = C[0, 1] * C[2, 0] - C[0, 0] * C[2, 1]
    G[2, 2] = C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
    det = C[0, 0] * G[0, 0] + C[0, 1] * G[1, 0] + C[0, 2] * G[2, 0]
    for a in range(3):
        for b in range(3):
            G[a, b] /= det


@njit(cache=True)
def _shape_change_into(mu, dmu, g, dQ):
    """dQ_k = g_k (dmu_k mu_k^T + mu_k dmu_k^T + dmu_k dmu_k^T): the change of the shape matrix
    Q = B^2 I + (A^2 - B^2) mu mu^T when mu turns by dmu (g = A^2 - B^2; the sums in this
    order, the order numpy's broadcast expression used)."""
    for k in range(mu.shape[0]):
        for p in range(mu.shape[1]):
            for q in range(mu.shape[1]):
                dQ[k, p, q] = g[k] * (dmu[k, p] * mu[k, q] + mu[k, p] * dmu[k, q]
                                      + dmu[k, p] * dmu[k, q])


@njit(cache=True)
def _delta_s_kernel(idx, pairs, r_all, u, Q, dQ, lam0_all, a0_all, F0_all, s0_all, model, eps,
                    ds, s1, err):
    """Reference.delta_s for the pairs idx, one pair at a time (the formulas of the module
    docstring; see Reference.delta_s).  Writes ds, s1, err (len(idx))."""
    d = r_all.shape[1]
    W = np.empty((5, d, d))
    V = np.empty((6 + 2 * (d - 1), d))
    Qp = np.empty((2, d, d))
    C1 = np.empty((d, d))
    C1p = np.empty((d, d))
    dC = np.empty((d, d))
    G1 = np.empty((d, d))
    G1p = np.empty((d, d))
    r = np.empty(d)
    dr = np.empty(d)
    r1 = np.empty(d)
    a1 = np.empty(d)
    a1p = np.empty(d)
    for m in range(idx.shape[0]):
        k = idx[m]
        i, j = pairs[k, 0], pairs[k, 1]
        for p in range(d):
            r[p] = r_all[k, p]
            dr[p] = u[j, p] - u[i, p]
            r1[p] = r[p] + dr[p]
            V[5, p] = r1[p]
            for q in range(d):
                Qp[0, p, q] = Q[i, p, q] + dQ[i, p, q]
                Qp[1, p, q] = Q[j, p, q] + dQ[j, p, q]
        l0 = lam0_all[k]
        if model == GB:
            l1 = l0
        else:
            l1, _, _, _ = lambda_star(0, 1, Qp, W, V, l0, model, d)
        for p in range(d):
            for q in range(d):
                C1[p, q] = (1 - l1) * Q[i, p, q] + l1 * Q[j, p, q]
                C1p[p, q] = (1 - l1) * Qp[0, p, q] + l1 * Qp[1, p, q]
                dC[p, q] = (1 - l1) * dQ[i, p, q] + l1 * dQ[j, p, q]
        _inv_into(C1, G1, d)
        _inv_into(C1p, G1p, d)
        for p in range(d):
            x = 0.0
            y = 0.0
            for q in range(d):
                x += G1[p, q] * r[q]
                y += G1p[p, q] * r[q]
            a1[p] = x
            a1p[p] = y
        c1 = l1 * (1 - l1)
        t1 = 0.0
        t2 = 0.0
        q1 = 0.0
        t4 = 0.0
        for p in range(d):
            g = 0.0
            h = 0.0
            w = 0.0
            for q in range(d):
                g += G1p[p, q] * (r[q] + r1[q])
                h += dC[p, q] * a1[q]
                w += (Q[j, p, q] - Q[i, p, q]) * a0_all[k, q]
            t1 += dr[p] * g
            t2 += a1p[p] * h
            q1 += r[p] * a1[p]
            t4 += a1[p] * w
        phi = c1 * (t1 - t2)
        dlam = l1 - l0
        c0 = l0 * (1 - l0)
        t3 = (1 - l0 - l1) * q1
        t4 = c0 * t4
        dF = phi + dlam * (t3 - t4)
        s0 = s0_all[k]
        sv = np.sqrt(max(F0_all[k] + dF, 0.0))
        dsv = dF / (s0 + sv)
        errF = 2.0 * eps * (c1 * (abs(t1) + abs(t2)) + abs(dlam) * (abs(t3) + abs(t4))
                            + abs(dF))
        ds[m] = dsv
        s1[m] = sv
        err[m] = errF / (s0 + sv) + 2.0 * eps * abs(dsv)


class Reference:
    """The reference packing and its pairs, for accurate overlap changes under displacements.

    pairs: the candidate pairs, every pair that can touch under a displacement moving no
    particle centre further than `reach` (default 0.3 b_s): bounding spheres (radius A, which a
    rotation does not change) within 2 reach of each other, from the neighbour list of
    core.neighbours; contact: the mask of the pairs in contact (s < 1) at the reference.  The
    free network (contacts may form, paper App. A) needs every such pair, so the methods that
    evaluate it first :meth:`cover` the displacement, extending the list when it moves a
    particle further than `reach`.
    """

    def __init__(self, packing, reach=None, model=None):
        self.packing = packing
        self.dim = packing.dim
        self.d_f = dof_per_particle(packing.dim)
        self.N = packing.N
        self.model = model_code(packing.contact_model if model is None else model)
        self.pos = np.asarray(packing.position, dtype=float)
        mu = np.asarray(packing.orientation, dtype=float)
        self.mu = mu / np.linalg.norm(mu, axis=1)[:, None]
        self.semi = np.asarray(packing.semi_axes, dtype=float)
        self.box = np.asarray(packing.box, dtype=float)
        self.gm = mass_metric(packing.mass, packing.inertia, packing.dim)
        self.b_s = 2.0 * float(self.semi[:, 1].min())
        self.delta_unit = self.b_s * math.sqrt(float(np.mean(packing.mass)))
        self.Q = shape_matrices(self.mu, self.semi[:, 0], self.semi[:, 1])
        self._candidates(0.3 * self.b_s if reach is None else float(reach))

    def _candidates(self, reach):
        """The candidate pairs for displacements up to `reach` and their reference values."""
        self.reach = reach
        vl = VerletList(self.semi[:, 0], self.box, 2.0 * self.reach + 1e-12 * self.b_s)
        vl.update(self.pos)
        self.pairs = np.asarray(vl.pairs, dtype=np.int64).reshape(-1, 2)
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        r = self.pos[j] - self.pos[i]
        self.r = r - self.box * np.rint(r / self.box)
        self.sigma_scale = self.semi[i, 0] + self.semi[j, 0]
        if self.model == GB:
            self.lam0 = np.full(len(i), 0.5)
        else:
            self.lam0 = solve_lambda(self.r, self.Q[i], self.Q[j])
        C0 = (1 - self.lam0)[:, None, None] * self.Q[i] + self.lam0[:, None, None] * self.Q[j]
        self.G0 = np.linalg.inv(C0)
        self.a0 = _mv(self.G0, self.r)
        self.F0 = self.lam0 * (1 - self.lam0) * _dot(self.r, self.a0)
        self.s0 = np.sqrt(self.F0)
        self.contact = self.s0 < 1.0
        self.overlap0 = 1.0 - self.s0
        # a pair at s0 > 1 is at least (s0 - 1)(B_i + B_j) apart (s0 E_i contains E_i grown by
        # (s0 - 1) B_i, E_i being convex around a ball of radius B_i), so a displacement that
        # moves no point of i and j further than that in all cannot close it (see _closable)
        self.gap_bound = np.where(self.contact, -np.inf,
                                  (self.s0 - 1.0) * (self.semi[i, 1] + self.semi[j, 1]))

    def cover(self, u):
        """Make `pairs` hold every pair that can touch under the displacement u (N, d_f): when u
        moves a particle centre further than `reach`, the candidate list is rebuilt with a
        reach 1.25 times that.  The contacts are the same pairs before and after (index arrays
        of `pairs` from before a rebuild are stale).  Returns whether it was rebuilt."""
        d = self.dim
        u = np.asarray(u, dtype=float).reshape(self.N, self.d_f)
        need = float(np.sqrt(np.max(np.sum(u[:, :d] ** 2, axis=1)))) if self.N else 0.0
        if need <= self.reach:
            return False
        self._candidates(1.25 * need)
        return True

    # -- displacement of a mode
    def mode_displacement(self, e):
        """u (N, d_f) = Gm^-1/2 e for a unit mass-weighted vector e (n,)."""
        return (np.asarray(e, dtype=float) / np.sqrt(self.gm)).reshape(self.N, self.d_f)

    def delta_s(self, u, sel=None):
        """(ds, s1, err) for the pairs `sel` (mask or index; default all) under displacement u.

        ds = s(u') - s(u) computed from differences only (module docstring); err is a bound of
        its absolute round-off error."""
        d = self.dim
        u = np.ascontiguousarray(np.asarray(u, dtype=float).reshape(self.N, self.d_f))
        idx = np.arange(len(self.pairs)) if sel is None else np.arange(len(self.pairs))[sel]
        dmu = rotation_delta(self.mu, u[:, d:])
        dQ = np.empty((self.N, d, d))
        _shape_change_into(self.mu, dmu, self.semi[:, 0] ** 2 - self.semi[:, 1] ** 2, dQ)
        # the per-pair formulas (and their round-off bound: a few ulps of every product, the
        # brackets losing relative accuracy only through their own terms) in one compiled loop
        ds, s1, err = np.empty(len(idx)), np.empty(len(idx)), np.empty(len(idx))
        _delta_s_kernel(idx.astype(np.int64), self.pairs, self.r, u, self.Q,
                        dQ, self.lam0, self.a0, self.F0, self.s0,
                        int(self.model), EPS, ds, s1, err)
        return ds, s1, err, idx

    def _closable(self, u):
        """Index of the pairs that can be in contact under u: the contacts and the non-contacts
        that u can close.  A rigid motion (t, w) moves no point of particle k further than
        |t| + |w| A_k; a pair whose gap bound (see _candidates) exceeds 1.001 times the sum of
        its two particles' moves (plus 1e-12 of B_i + B_j for round-off) stays at s > 1.  Only
        for the exact contact function (the Gay-Berne s is not the contact scale): otherwise
        every pair."""
        if self.model == GB:
            return np.arange(len(self.pairs))
        d = self.dim
        u = np.asarray(u, dtype=float).reshape(self.N, self.d_f)
        move = np.sqrt(np.sum(u[:, :d] ** 2, axis=1)) \
            + np.sqrt(np.sum(u[:, d:] ** 2, axis=1)) * self.semi[:, 0]
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        slack = 1e-12 * (self.semi[i, 1] + self.semi[j, 1])
        return np.nonzero(self.gap_bound <= 1.001 * (move[i] + move[j]) + slack)[0]

    def energy_change(self, u, network="fixed", eps=1.0):
        """Delta V for displacement u: (dV, err, n_new, n_broken).  The free network sums over
        the pairs u can close (:meth:`_closable`); the others add exactly zero."""
        if network == "fixed":
            return self._energy_of(*self.delta_s(u, self.contact), eps=eps)
        if network == "free":
            self.cover(u)
            return self._energy_of(*self.delta_s(u, self._closable(u)), eps=eps,
                                   n_terms=len(self.pairs))
        raise InputError(f"network: 'fixed' or 'free', got {network!r}")

    def _energy_of(self, ds, s1, err, idx, eps=1.0, n_terms=None):
        """(dV, err, n_new, n_broken) of the pairs idx from their delta_s values (n_terms: the
        number of terms the round-off bound counts, default len(idx))."""
        was = self.contact[idx]
        now = s1 < 1.0
        o0 = self.overlap0[idx]
        e = np.zeros(len(idx))
        stay = was & now
        e[stay] = -ds[stay] * o0[stay] + 0.5 * ds[stay] ** 2
        opened = was & ~now
        e[opened] = -0.5 * o0[opened] ** 2
        formed = ~was & now
        o1 = o0 - ds
        e[formed] = 0.5 * o1[formed] ** 2
        dV = eps * _sum_accurate(e)
        errs = np.where(stay, (np.abs(o0) + np.abs(ds)) * err + EPS * np.abs(ds) * 2.0, 0.0)
        errs = np.where(formed, np.abs(o1) * (err + EPS), errs)
        n_terms = len(e) if n_terms is None else n_terms
        errV = eps * (float(np.sum(errs)) + EPS * float(np.sum(np.abs(e))) * math.log2(n_terms + 2))
        return dV, errV, int(formed.sum()), int(opened.sum())

    def scan(self, u, eps=1.0):
        """What :func:`analyse` needs of one amplitude, from two kernel passes (the pairs u can
        close at +u, :meth:`_closable`; the contacts at -u) instead of one per quantity; the
        same numbers, bitwise, as energy_change(u, 'fixed'), energy_change(-u, 'fixed'),
        energy_change(u, 'free') and max(min_s_open(u), min_s_open(-u)) (every pair's value
        comes from the same per-pair kernel, and a subset keeps the pairs' order), and
        min_gap_new(u) where that is below 1 (else a value >= 1: inf when u can close no pair).
        Returns (fixed_plus, fixed_minus, free_plus, min_gap_new, max_s_open)."""
        self.cover(u)
        ds, s1, err, idx = self.delta_s(u, self._closable(u))
        c = self.contact[idx]
        fixed_p = self._energy_of(ds[c], s1[c], err[c], idx[c], eps)
        free_p = self._energy_of(ds, s1, err, idx, eps, n_terms=len(self.pairs))
        rest = s1[~c]
        gap = float(rest.min()) if len(rest) else math.inf
        dm = self.delta_s(-np.asarray(u, dtype=float), self.contact)
        fixed_m = self._energy_of(*dm, eps=eps)
        opened = np.concatenate([s1[c], dm[1]])
        s_open = float(opened.max()) if len(opened) else -math.inf
        return fixed_p, fixed_m, free_p, gap, s_open

    def min_gap_new(self, u):
        """min over non-contact pairs of s' (first new contact when < 1)."""
        self.cover(u)
        ds, s1, _, _ = self.delta_s(u, ~self.contact)
        return float(s1.min()) if len(s1) else math.inf

    def min_s_open(self, u):
        """max over contacts of s' (first opening when >= 1)."""
        ds, s1, _, _ = self.delta_s(u, self.contact)
        return float(s1.max()) if len(s1) else -math.inf


def _sum_accurate(x):
    return float(math.fsum(np.asarray(x, dtype=float).tolist()))


def direct_energy_change(packing, u, network="free", model=None, contacts=None):
    """V(u') - V(u) as the difference of two totals from the Numba kernel (the naive method)."""
    sys0 = system_from_packing(packing, model=model)
    if network == "fixed":
        pairs, _, lam = sys0.contacts()
        V0 = _pair_energy(sys0, pairs, lam)
        apply_displacement(sys0, u)
        return _pair_energy(sys0, pairs, lam) - V0
    V0 = sys0.energy()
    apply_displacement(sys0, u)
    return sys0.energy() - V0


def _pair_energy(system, pairs, lam):
    s = pair_values(system, pairs, lam)
    o = np.clip(1.0 - s, 0.0, None)
    return 0.5 * system.eps * float(np.dot(o, o))


def reference_energy_change(ref, u, network="fixed", prec=50):
    """Delta V in `prec`-digit decimal arithmetic (slow; a reference for tests and the precision
    chart).  The double-precision reference configuration and u are taken as exact; the
    displaced axes use the same exp map as :meth:`Reference.delta_s`."""
    ctx = decimal.Context(prec=prec)
    decimal.setcontext(ctx)
    d, df = ref.dim, ref.d_f
    u = np.asarray(u, dtype=float).reshape(ref.N, df)

    def sin_cos(x):
        x = Dd(x)
        s, c, term, k = Dd(0), Dd(0), Dd(1), 0
        # sum x^k / k! with signs
        while True:
            if k % 4 == 0:
                c += term
            elif k % 4 == 1:
                s += term
            elif k % 4 == 2:
                c -= term
            else:
                s -= term
            k += 1
            term = term * x / k
            if abs(term) < Dd(10) ** (-prec - 5):
                break
        return s, c

    def axis(k):
        mu = [Dd(float(x)) for x in ref.mu[k]]
        if d == 2:
            sn, cs = sin_cos(float(u[k, 2]))
            return [cs * mu[0] - sn * mu[1], sn * mu[0] + cs * mu[1]]
        e1, e2 = tangent_basis(ref.mu[k:k + 1])
        w = [Dd(float(u[k, 3])) * Dd(float(e1[0, p])) + Dd(float(u[k, 4])) * Dd(float(e2[0, p]))
             for p in range(3)]
        th = (w[0] ** 2 + w[1] ** 2 + w[2] ** 2).sqrt()
        if th == 0:
            return mu
        sn, cs = sin_cos(th)
        wx = [w[1] * mu[2] - w[2] * mu[1], w[2] * mu[0] - w[0] * mu[2], w[0] * mu[1] - w[1] * mu[0]]
        return [cs * mu[p] + sn / th * wx[p] for p in range(3)]

    def shape(mu, A, B):
        A2, B2 = Dd(float(A)) ** 2, Dd(float(B)) ** 2
        return [[(A2 - B2) * mu[p] * mu[q] + (B2 if p == q else Dd(0)) for q in range(d)]
                for p in range(d)]

    def inv(C):
        if d == 2:
            det = C[0][0] * C[1][1] - C[0][1] * C[1][0]
            return [[C[1][1] / det, -C[0][1] / det], [-C[1][0] / det, C[0][0] / det]]
        a = C
        cof = [[a[(p + 1) % 3][(q + 1) % 3] * a[(p + 2) % 3][(q + 2) % 3]
                - a[(p + 1) % 3][(q + 2) % 3] * a[(p + 2) % 3][(q + 1) % 3] for q in range(3)]
               for p in range(3)]
        det = sum(a[0][q] * cof[0][q] for q in range(3))
        return [[cof[q][p] / det for q in range(3)] for p in range(3)]

    def s_of(r, Qi, Qj, lam):
        lam = Dd(float(lam))
        D = [[Qj[p][q] - Qi[p][q] for q in range(d)] for p in range(d)]
        for _ in range(60):
            C = [[(1 - lam) * Qi[p][q] + lam * Qj[p][q] for q in range(d)] for p in range(d)]
            G = inv(C)
            a = [sum(G[p][q] * r[q] for q in range(d)) for p in range(d)]
            Da = [sum(D[p][q] * a[q] for q in range(d)) for p in range(d)]
            GDa = [sum(G[p][q] * Da[q] for q in range(d)) for p in range(d)]
            ra = sum(r[p] * a[p] for p in range(d))
            aDa = sum(a[p] * Da[p] for p in range(d))
            aDGDa = sum(Da[p] * GDa[p] for p in range(d))
            c = lam * (1 - lam)
            Fl = (1 - 2 * lam) * ra - c * aDa
            Fll = -2 * ra - 2 * (1 - 2 * lam) * aDa + 2 * c * aDGDa
            step = -Fl / Fll
            lam += step
            if abs(step) < Dd(10) ** (-prec + 5):
                break
        C = [[(1 - lam) * Qi[p][q] + lam * Qj[p][q] for q in range(d)] for p in range(d)]
        G = inv(C)
        return (lam * (1 - lam) * sum(r[p] * G[p][q] * r[q] for p in range(d)
                                      for q in range(d))).sqrt()

    sel = np.nonzero(ref.contact)[0] if network == "fixed" else np.arange(len(ref.pairs))
    total = Dd(0)
    cache = {}
    for k in sel:
        i, j = ref.pairs[k]
        for p_ in (i, j):
            if p_ not in cache:
                mu0 = [Dd(float(x)) for x in ref.mu[p_]]
                cache[p_] = (shape(mu0, *ref.semi[p_]), shape(axis(p_), *ref.semi[p_]))
        r0 = [Dd(float(x)) for x in ref.r[k]]
        r1 = [r0[p] + (Dd(float(u[j, p])) - Dd(float(u[i, p]))) for p in range(d)]
        lam = ref.lam0[k] if ref.model == 0 else 0.5
        s0 = s_of(r0, cache[i][0], cache[j][0], lam)
        s1 = s_of(r1, cache[i][1], cache[j][1], lam)
        o0 = max(Dd(1) - s0, Dd(0))
        o1 = max(Dd(1) - s1, Dd(0))
        total += (o1 * o1 - o0 * o0) / 2
    return float(total)


# ------------------------------------------------------------------------------- relaxation

def _pair_forces(ref, u, network):
    """Energy-free generalised forces (N, d_f) in the chart at the reference: -dV/du."""
    d = ref.dim
    u = u.reshape(ref.N, ref.d_f)
    if network != "fixed":
        ref.cover(u)
    pos = (ref.pos + u[:, :d]) % ref.box
    mu = rotate_orientation(ref.mu, u[:, d:])
    system = System.__new__(System)
    fr = particle_frames(mu, ref.semi)
    pairs = ref.pairs[ref.contact] if network == "fixed" else ref.pairs
    pairs = np.ascontiguousarray(pairs)
    lam = np.full(len(pairs), -1.0)
    s = np.empty(len(pairs))
    grad = np.empty((len(pairs), 2 * ref.d_f))
    serial_pair_loop(d)(0, len(pairs), pos, ref.box, fr.Q, fr.dQ, fr.d2Q, pairs, lam, ref.model, 1, 1.0, s,
          grad)
    _, f, _ = accumulate_forces(pos, ref.box, pairs, s, grad, 1.0, ref.N, ref.d_f, d)
    if d == 3:   # torque components on the displaced tangent basis -> the reference chart
        e1, e2 = tangent_basis(mu)
        tau = f[:, 3:4] * e1 + f[:, 4:5] * e2
        r1, r2 = tangent_basis(ref.mu)
        w = u[:, 3:4] * r1 + u[:, 4:5] * r2
        Jt_tau = np.einsum("nba,nb->na", left_jacobian(w), tau)     # J_l(w)^T tau
        f = f.copy()
        f[:, 3] = np.sum(Jt_tau * r1, axis=1)
        f[:, 4] = np.sum(Jt_tau * r2, axis=1)
    # the Hessian at the displaced configuration (contacts of the network), for the Newton step
    system.semi_axes = ref.semi
    system.box = ref.box
    system.dim = d
    system.d_f = ref.d_f
    system.model = ref.model
    system.eps = 1.0
    system.position = np.ascontiguousarray(pos)
    system.orientation = mu
    system.frames = fr
    m = s < 1.0
    H = assemble(system, which=("M",), mass=ref.packing.mass, inertia=ref.packing.inertia,
                 mass_weighted=True, contacts=(pairs[m], lam[m]))["M"]
    return f.reshape(-1), H


def relax_orthogonal(ref, e, delta, network="fixed", v0=None, maxit=40, gtol=None):
    """Minimise V over the mass-weighted degrees of freedom orthogonal to e and the translations
    at fixed amplitude delta along e.  Returns (v_perp (n,), dV, err, iterations).

    Projected saddle-free Newton (|eigenvalues| of the projected mass-weighted Hessian) with a
    backtracking line search on the accurate Delta V."""
    n = ref.N * ref.d_f
    sq = np.sqrt(ref.gm)
    T = spectra.translation_vectors(ref.packing.mass, ref.dim)
    B = np.column_stack([e, T])
    Qb, _ = np.linalg.qr(B)
    v = np.zeros(n) if v0 is None else np.array(v0, dtype=float)
    v -= Qb @ (Qb.T @ v)

    def disp(vp):
        return ((delta * e + vp) / sq).reshape(ref.N, ref.d_f)

    def energy(vp):
        dV, err, _, _ = ref.energy_change(disp(vp), network)
        return dV, err

    E, Err = energy(v)
    it = 0
    for it in range(1, maxit + 1):
        f, Hm = _pair_forces(ref, disp(v), network)
        g = -(f / sq)                      # mass-weighted gradient
        g -= Qb @ (Qb.T @ g)
        gn = float(np.linalg.norm(g))
        if gn == 0.0 or (gtol is not None and gn < gtol):
            break
        A = Hm.toarray()
        P = np.eye(n) - Qb @ Qb.T
        A = P @ A @ P
        w, V = np.linalg.eigh(A)
        floor = 1e-12 * max(float(np.abs(w).max()), 1e-300)
        keep = np.abs(w) > floor
        # directions of the constraint space have w ~ 0 after projection: drop them
        coef = (V[:, keep].T @ g) / np.abs(w[keep])
        step = -(V[:, keep] @ coef)
        step -= Qb @ (Qb.T @ step)
        t = 1.0
        accepted = False
        for _ in range(30):
            vn = v + t * step
            En, Errn = energy(vn)
            if En < E - 0.0 * Errn:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        rel = (E - En) / max(abs(E), 1e-300)
        v, E, Err = vn, En, Errn
        if rel < 1e-14:
            break
    return v, E, Err, it


# ------------------------------------------------------------------------------- analysis

@dataclass
class QuarticResult:
    """One packing's quartic group: `datasets` and `attrs` as written (docs/format.md)."""
    datasets: Dict[str, np.ndarray]
    attrs: Dict[str, object]

    def __getitem__(self, key):
        return self.datasets[key] if key in self.datasets else self.attrs[key]


def default_deltas(ref):
    return DEFAULT_DELTAS_BS * ref.delta_unit


def check_deltas(deltas, packing=None):
    """Sorted unique deltas (file units); all finite and > 0, and with `packing` at most a
    quarter of the smallest box length times sqrt(min mass): a unit eigenvector moves no
    particle further than delta / sqrt(m), and the minimum image needs less than L / 2."""
    d = np.asarray(deltas, dtype=float).reshape(-1)
    if len(d) == 0:
        raise QuarticInputError("deltas: at least one delta is needed")
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        bad = d[~(np.isfinite(d) & (d > 0))][0]
        raise QuarticInputError(f"deltas: every delta must be finite and > 0, got {bad:g}")
    if packing is not None:
        limit = 0.25 * float(np.min(packing.box)) * math.sqrt(float(np.min(packing.mass)))
        if d.max() > limit:
            raise QuarticInputError(f"deltas: {d.max():g} is too large: at most {limit:g} in the "
                                    "file's units (a quarter of the box times sqrt(m))")
    return np.unique(d)


def _first_crossing(fun, deltas, vals, target=1.0, below=True, iters=60):
    """Refine the first delta at which fun(delta) crosses target (vals on the grid).

    Returns hi with fun(hi) past the target and fun(lo) not, hi - lo <= 1e-6 hi (or the last
    bracket after `iters` evaluations).  The bracket is narrowed by false position in log delta
    with the Illinois correction (the gaps s are smooth in delta between contact events, so this
    needs 4-8 evaluations where bisection needed about 20); halving while lo = 0."""
    hit = (vals < target) if below else (vals >= target)
    if not hit.any():
        return math.nan
    k = int(np.argmax(hit))
    past = (lambda v: v < target) if below else (lambda v: v >= target)
    hi, ghi = float(deltas[k]), float(vals[k]) - target
    lo, glo = (0.0, math.nan) if k == 0 else (float(deltas[k - 1]), float(vals[k - 1]) - target)
    side = 0
    for _ in range(iters):
        if lo == 0.0 or not ghi != glo:
            mid = 0.5 * (lo + hi)
        else:
            xl, xh = math.log(lo), math.log(hi)
            mid = math.exp((xl * ghi - xh * glo) / (ghi - glo))
        if not lo < mid < hi:
            mid = 0.5 * (lo + hi) if lo == 0.0 else math.sqrt(lo * hi)
            if not lo < mid < hi:
                break
        v = fun(mid)
        if past(v):
            hi, ghi = mid, v - target
            if side > 0:
                glo *= 0.5
            side = 1
        else:
            lo, glo = mid, v - target
            if side < 0:
                ghi *= 0.5
            side = -1
        if hi - lo <= 1e-6 * hi:
            break
    return hi


def _first_event(ref, ue, deltas, grid, pairs, signs, below):
    """The first delta at which a pair of `pairs` (indices into ref.pairs) crosses s = 1 under
    delta * sign * ue for a sign of `signs` (below: a gap closes, min s < 1; else a contact
    opens, max s >= 1), refined to 1e-6 by :func:`_first_crossing`.

    grid: that extreme over every pair on the delta grid (Reference.scan).  The refinement
    follows only the pairs past s = 1 at the first grid point past it: the extreme over every
    pair is flat where a pair that never crosses holds it and kinks where the crossing pair
    takes over, which took false position 6-20 evaluations of every pair (3D N = 512 band
    modes); the extreme of the crossing pairs alone is smooth, and its evaluations are of a few
    pairs.  nan: no crossing."""
    grid = np.asarray(grid, dtype=float)
    hit = (grid < 1.0) if below else (grid >= 1.0)
    if not hit.any():
        return math.nan
    k = int(np.argmax(hit))
    cands = []
    for sg in signs:
        s1 = ref.delta_s(sg * float(deltas[k]) * ue, pairs)[1]
        past = (s1 < 1.0) if below else (s1 >= 1.0)
        if past.any():
            cands.append((sg, pairs[past]))

    def extreme(x):
        vals = [ref.delta_s(sg * x * ue, sel)[1] for sg, sel in cands]
        return min(float(v.min()) for v in vals) if below else max(float(v.max()) for v in vals)

    if k == 0:
        return _first_crossing(extreme, deltas[:1], grid[:1], below=below)
    lo, hi = float(deltas[k - 1]), float(deltas[k])
    return _first_crossing(extreme, np.array([lo, hi]), np.array([extreme(lo), grid[k]]),
                           below=below)


def fit_eq22(delta, even, omega2, N, trusted):
    """c4 (and c6) of (even - omega^2 delta^2 / 2) / N = c4 delta^4 + c6 delta^6, relative
    weights, over the `trusted` points.  even = (dV(+d) + dV(-d)) / 2 (totals).
    Returns (c4, c6, n_points, resolved): resolved when the quartic term reaches 1e-3 of the
    response at some fitted point."""
    y = even / N
    q = 0.5 * omega2 * delta ** 2 / N
    m = trusted & (y > 0)
    if m.sum() < 2:
        return math.nan, math.nan, int(m.sum()), False
    x = delta[m]
    w = 1.0 / y[m]
    A = np.column_stack([x ** 4 * w, x ** 6 * w])
    b = (y[m] - q[m]) * w
    res = _lstsq_scaled(A if m.sum() >= 3 else A[:, :1], b)
    if len(res) == 1:
        res = np.array([res[0], 0.0])
    c4, c6 = float(res[0]), float(res[1])
    resolved = bool(np.any(np.abs(c4) * x ** 4 > 1e-3 * y[m]))
    # c6 only if it improves: refit c4 alone when c6 is not needed
    return c4, c6, int(m.sum()), resolved


def fit_odd(delta, odd, N, trusted):
    """c1, c3 of odd / N = c1 delta + c3 delta^3 (+ c5 delta^5), odd = (dV(+) - dV(-)) / 2."""
    y = odd / N
    m = trusted
    if m.sum() < 3:
        return math.nan, math.nan
    x = delta[m]
    scale = np.maximum(np.abs(y[m]), 1e-300)
    A = np.column_stack([x, x ** 3, x ** 5]) / scale[:, None]
    res = _lstsq_scaled(A, y[m] / scale)
    return float(res[0]), float(res[1])


def _lstsq_scaled(A, b):
    """Least squares with unit-norm columns (the powers of delta span many decades)."""
    cn = np.linalg.norm(A, axis=0)
    cn = np.where(cn > 0, cn, 1.0)
    return np.linalg.lstsq(A / cn, b, rcond=None)[0] / cn


def decomposition(packing, vectors, model=None):
    """(H_i, S_i, null defect 1 - |P0 m_i|^2, n_null) for mass-weighted unit vectors (n, K)."""
    mats = assemble_packing_weighted(packing, model)
    H, S = mats["H"], mats["S"]
    hp = np.einsum("ij,ij->j", H @ vectors, vectors)
    sp_ = np.einsum("ij,ij->j", S @ vectors, vectors)
    w, V = np.linalg.eigh(H.toarray())
    nz, gap, thr = spectra.zero_count(w)
    V0 = V[:, :nz]
    proj = V0.T @ vectors
    defect = 1.0 - np.sum(proj ** 2, axis=0)
    # 1 - |P0 m|^2 loses accuracy when tiny: |(1 - P0) m|^2 directly
    rest = vectors - V0 @ proj
    defect = np.sum(rest ** 2, axis=0)
    return hp, sp_, defect, int(nz), float(gap)


def assemble_packing_weighted(packing, model=None):
    system = system_from_packing(packing, model=model)
    return assemble(system, which=("H", "S", "M"), mass=packing.mass, inertia=packing.inertia,
                    mass_weighted=True)


def analyse(packing, modes: Optional[Modes] = None, select="low", deltas=None,
            networks=("fixed", "free"), relax=False, direct=False, model=None,
            trust_rtol=TRUST_RTOL, progress=None) -> QuarticResult:
    """Quartic analysis of one packing (module docstring, docs/quartic.md).

    modes: a :class:`Modes` (default: computed densely); select: 'low', 'all' or indices;
    deltas: amplitudes in the packing file's length x sqrt(mass) (default DEFAULT_DELTAS_BS x
    b_s sqrt(m)); relax: also the relaxed response (orthogonal complement minimised);
    direct: also the naive difference of totals (for comparison)."""
    if modes is None:
        modes = modes_of(packing, model=model)
    idx = select_modes(modes, select)
    ref0 = Reference(packing, reach=1e-300, model=model)   # only for the units
    deltas = default_deltas(ref0) if deltas is None else check_deltas(deltas, packing)
    # the largest particle displacement over the grid (every component of u <= delta / sqrt(g))
    gm = mass_metric(packing.mass, packing.inertia, packing.dim).reshape(packing.N, -1)
    d = packing.dim
    col = {int(k): c for c, k in enumerate(modes.vector_index)}
    E = np.stack([modes.vectors[:, col[int(k)]] for k in idx], axis=1)
    E = E / np.linalg.norm(E, axis=0)
    umax = 0.0
    for c in range(E.shape[1]):
        u = (E[:, c].reshape(packing.N, -1) / np.sqrt(gm))
        tr = np.linalg.norm(u[:, :d], axis=1).max()
        rot = np.linalg.norm(u[:, d:], axis=1).max() * packing.semi_axes[:, 0].max()
        umax = max(umax, tr + rot)
    reach = float(deltas.max()) * umax * 1.05 + 1e-9 * ref0.b_s
    ref = Reference(packing, reach=reach, model=model)
    N = packing.N
    K, Dn = len(idx), len(deltas)
    out = {name: np.full((K, Dn), np.nan) for name in
           ("dV_fixed", "dV_fixed_neg", "dV_free", "dV_error")}
    n_new = np.zeros((K, Dn), dtype=np.int64)
    n_broken = np.zeros((K, Dn), dtype=np.int64)
    n_broken_fixed = np.zeros((K, Dn), dtype=np.int64)
    first_new = np.full(K, np.nan)
    first_open = np.full(K, np.nan)
    if relax:
        out["dV_relaxed"] = np.full((K, Dn), np.nan)
    if direct:
        out["dV_direct"] = np.full((K, Dn), np.nan)
    omega2 = modes.eigenvalues[idx]
    # residual force along each mode (linear term of Delta V) and its crossover
    f0 = system_from_packing(packing, model=model).forces().force.reshape(-1)
    lin = -(f0 / np.sqrt(ref.gm)) @ E
    for c in range(K):
        e = E[:, c]
        ue = ref.mode_displacement(e)
        vp = None
        gaps = np.empty(Dn)
        opens = np.empty(Dn)
        for t, dl in enumerate(deltas):
            (dVp, errp, _, nbf), (dVm, errm, _, nbm), (dVf, _, nn, nb), gaps[t], opens[t] = \
                ref.scan(dl * ue)
            out["dV_fixed"][c, t] = dVp / N
            out["dV_fixed_neg"][c, t] = dVm / N
            out["dV_error"][c, t] = max(errp, errm) / N
            n_broken_fixed[c, t] = max(nbf, nbm)
            if "free" in networks:
                out["dV_free"][c, t] = dVf / N
                n_new[c, t] = nn
                n_broken[c, t] = nb
            if direct:
                out["dV_direct"][c, t] = direct_energy_change(packing, dl * ue, "fixed",
                                                              model=model) / N
            if relax:
                vp, dVr, _, _ = relax_orthogonal(ref, e, dl, network="fixed", v0=vp)
                out["dV_relaxed"][c, t] = dVr / N
        # first new contact (free network, +delta) and first opening (fixed, either sign)
        contacts = np.nonzero(ref.contact)[0]        # after the scans (cover may rebuild)
        noncontacts = np.nonzero(~ref.contact)[0]
        first_new[c] = _first_event(ref, ue, deltas, gaps, noncontacts, (1.0,), below=True)
        first_open[c] = _first_event(ref, ue, deltas, opens, contacts, (1.0, -1.0), below=False)
        if progress is not None:
            progress(c, K)
    even = 0.5 * (out["dV_fixed"] + out["dV_fixed_neg"]) * N
    odd = 0.5 * (out["dV_fixed"] - out["dV_fixed_neg"]) * N
    err = out["dV_error"] * N
    c4 = np.full(K, np.nan)
    c6 = np.full(K, np.nan)
    c1 = np.full(K, np.nan)
    c3 = np.full(K, np.nan)
    npts = np.zeros(K, dtype=np.int64)
    resolved = np.zeros(K, dtype=bool)
    trusted_min = np.full(K, np.nan)
    for c in range(K):
        rel = err[c] / np.maximum(np.abs(even[c]), 1e-300)
        ok = rel < trust_rtol
        # trusted from the smallest delta above which every point is within the bound
        bad = np.nonzero(~ok)[0]
        start = bad[-1] + 1 if len(bad) else 0
        if start < Dn:
            trusted_min[c] = deltas[start]
        tr = np.arange(Dn) >= start
        closed = deltas < (first_open[c] if np.isfinite(first_open[c]) else np.inf)
        c4[c], c6[c], npts[c], resolved[c] = fit_eq22(deltas, even[c], omega2[c], N, tr & closed)
        c1[c], c3[c] = fit_odd(deltas, odd[c], N, tr & closed)
    with np.errstate(invalid="ignore", divide="ignore"):
        delta_star = np.where(c4 > 0, np.sqrt(np.clip(omega2, 0, None) / (2.0 * N * c4)), np.nan)
        delta_linear = np.where(omega2 > 0, 2.0 * np.abs(lin) / omega2, np.nan)
    band = np.isin(idx, modes.nontrivial[: modes.n_quartic])
    hp, sp_, defect, nnull, hgap = decomposition(packing, E, model=model)
    band_star = delta_star[band & np.isfinite(delta_star)]
    datasets = dict(mode_index=np.asarray(idx, dtype=np.int64), eigenvalue=omega2, c4=c4,
                    c6=c6, c3=c3, c1=c1, delta_star=delta_star, delta=deltas,
                    **out, n_new=n_new, n_broken=n_broken, n_broken_fixed=n_broken_fixed,
                    first_new_contact_delta=first_new, first_open_delta=first_open,
                    delta_trusted_min=trusted_min, delta_linear=delta_linear,
                    residual_force=lin, fit_points=npts, c4_resolved=resolved,
                    quartic_band=band, h_projection=hp, s_projection=sp_,
                    null_defect=defect)
    attrs = dict(packing_digest=packing_digest(packing), dim=packing.dim, N=N,
                 alpha=packing.alpha, phi=packing.phi, dphi=packing.dphi,
                 n_quartic=int(modes.n_quartic), n_contacts=int(ref.contact.sum()),
                 delta_unit_bs=ref.delta_unit, b_s=ref.b_s,
                 delta_star_low=float(np.mean(band_star)) if len(band_star) else math.nan,
                 delta_star_low_median=float(np.median(band_star)) if len(band_star) else math.nan,
                 n_null_h=nnull, h_gap=hgap, trust_rtol=float(trust_rtol),
                 relaxed=bool(relax), contact_model=packing.contact_model)
    return QuarticResult(datasets, attrs)


# ------------------------------------------------------------------------------- files

def write_quartic(path, results: Dict[str, QuarticResult], packing_file=None, modes_file=None,
                  overwrite=False):
    groups = {g: (r.datasets, r.attrs) for g, r in results.items()}
    write_results(path, FORMAT, FORMAT_VERSION, groups,
                  root_attrs=dict(packing_file=os.path.abspath(packing_file) if packing_file
                                  else None,
                                  modes_file=os.path.abspath(modes_file) if modes_file else None),
                  overwrite=overwrite)


def read_quartic(path, group=None, packing=None):
    """{group: QuarticResult}; with `packing`, check the digest."""
    _, groups = read_results(path, FORMAT, group=group)
    out = {g: QuarticResult(dict(d), dict(a)) for g, (d, a) in groups.items()}
    return out if packing is None else check_digest(path, out, packing)
