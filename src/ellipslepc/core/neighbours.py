"""Candidate contact pairs for ellipses (2D) and prolate ellipsoids (3D) in a periodic box.

Two particles i, j can only touch when their bounding spheres overlap,
``|r_ij| < A_i + A_j`` with ``A_k`` the major semi-axis.  That test does not
depend on the orientations, so a candidate list built from the centres stays
valid under any rotation of the particles; only translations matter.

Public API
----------
``minimum_image(dr, box)``
    ``dr - box * round(dr / box)`` (numpy, vectorised).
``candidate_pairs(position, radius, box, skin=0.0, method="auto")``
    int64 ``(P, 2)`` array of all pairs ``i < j`` with
    ``|minimum_image(x_j - x_i)| < radius_i + radius_j + skin``, sorted
    lexicographically.  Every method returns the identical array: the final
    distance test is the same compiled expression, evaluated on the caller's
    (unwrapped) coordinates; trees and cells only propose candidates.
``adjacency(pairs, N)``
    CSR-like ``(indptr, partners, pair_index)``: the partners of particle k are
    ``partners[indptr[k]:indptr[k+1]]`` in ascending order, and
    ``pairs[pair_index[m]]`` is the pair that produced entry m.
``VerletList(radius, box, skin, method="auto")``
    ``update(position) -> bool`` rebuilds the list (``pairs``, ``n_builds``) when a
    particle moved more than ``skin/2`` (minimum image) since the last build.

All kernels are serial on purpose: the production runs use one MPI rank per
core (``./run`` sets ``OMP_NUM_THREADS=1``), so hidden threads would only
oversubscribe the cores.  cKDTree.query_pairs is single-threaded as well.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from ..errors import InputError

__all__ = ["minimum_image", "candidate_pairs", "adjacency", "VerletList", "METHODS"]

METHODS = ("auto", "kdtree", "cells", "brute")

# "auto" -> "cells".  Measured with benchmarks/neighbours.py on 2 cores (serial
# kernels, NUMBA_NUM_THREADS=OMP_NUM_THREADS=1, one unrelated process busy on the
# other core); bidisperse A in {1, 1.4}, bounding-sphere packing fraction 1.5 (2D)
# and 2.8 (3D), i.e. ellipses/ellipsoids with B = A/2 at phi 0.75/0.70, skin 0.2;
# candidate_pairs wall time incl. validation, wrap and sort, best of 3-5:
#            N:    1e2      1e3      1e4      1e5
#   2D kdtree:   0.10 ms  0.70 ms  6.6 ms   75 ms
#   2D cells :   0.06 ms  0.27 ms  2.7 ms   30 ms
#   3D kdtree:   0.20 ms  2.8 ms   31 ms   400 ms
#   3D cells :   0.11 ms  1.3 ms   12.5 ms 133 ms   (3D N=1e2: 2 cells/dim -> brute)
# 200-step Verlet loop (amplitude 0.01 A, 24-27 rebuilds) at N=1e5: 2D 2.1 s vs
# 1.1 s, 3D 12.4 s vs 4.8 s (kdtree vs cells).  cells is 1.8-3x faster everywhere,
# so "auto" does not switch on N; with fewer than 3 cells per dimension "cells"
# itself uses the brute-force kernel (as fast as anything for such tiny systems).
AUTO_METHOD = "cells"

# Relative margins so that the candidate generators (which work on wrapped
# coordinates, or, for cKDTree, with their own distance arithmetic) never miss
# a pair that the exact test on the caller's coordinates accepts.
_CELL_MARGIN = 1e-9
_TREE_MARGIN = 1e-9


# --------------------------------------------------------------------------- #
# validation
# --------------------------------------------------------------------------- #
def _as_box(box, d):
    b = np.asarray(box, dtype=np.float64)
    if b.ndim == 0:
        b = np.full(d, float(b))
    elif b.shape != (d,):
        raise InputError(f"box: expected a scalar or shape ({d},), got shape {b.shape}")
    if not np.all(np.isfinite(b)) or np.any(b <= 0.0):
        raise InputError(f"box: every side must be finite and > 0, got {b.tolist()}")
    return np.ascontiguousarray(b)


def _as_position(position):
    x = np.asarray(position, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] < 1:
        raise InputError(f"position: expected shape (N, d), got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(x), axis=1))[0])
        raise InputError(f"position: non-finite coordinates (first at particle {bad})")
    return np.ascontiguousarray(x)


def _as_radius(radius, n):
    r = np.asarray(radius, dtype=np.float64)
    if r.ndim == 0:
        r = np.full(n, float(r))
    elif r.shape != (n,):
        raise InputError(f"radius: expected a scalar or shape ({n},), got shape {r.shape}")
    if not np.all(np.isfinite(r)) or np.any(r <= 0.0):
        raise InputError("radius: every bounding radius must be finite and > 0")
    return np.ascontiguousarray(r)


def _as_skin(skin):
    try:
        s = float(skin)
    except (TypeError, ValueError):
        raise InputError(f"skin: expected a real number, got {skin!r}") from None
    if not math.isfinite(s) or s < 0.0:
        raise InputError(f"skin: must be finite and >= 0, got {s}")
    return s


def _check_box_vs_radius(box, r):
    if r.size and np.any(box < 4.0 * r.max()):
        raise InputError(
            f"box: every side must be >= 4*max(radius) = {4.0 * r.max():.6g} "
            f"for the minimum image to be valid, got {box.tolist()}"
        )


def _check_method(method):
    if method not in METHODS:
        raise InputError(f"method: expected one of {METHODS}, got {method!r}")
    return AUTO_METHOD if method == "auto" else method


# --------------------------------------------------------------------------- #
# numpy helpers
# --------------------------------------------------------------------------- #
def minimum_image(dr, box):
    """Minimum-image convention: ``dr - box * round(dr / box)`` (vectorised).

    ``dr`` has shape ``(..., d)``; ``box`` is a scalar or has shape ``(d,)``.
    """
    dr = np.asarray(dr, dtype=np.float64)
    b = np.asarray(box, dtype=np.float64)
    if not np.all(np.isfinite(b)) or np.any(b <= 0.0):
        raise InputError("box: every side must be finite and > 0")
    return dr - b * np.round(dr / b)


def _wrap(x, box):
    """Positions mapped into [0, L) (strictly: np.mod may round up to L)."""
    w = np.mod(x, box)
    return np.where(w >= box, 0.0, w)


# --------------------------------------------------------------------------- #
# numba kernels
# --------------------------------------------------------------------------- #
@njit(cache=True)
def _within(x, i, j, r, box, skin):
    """The one distance test used by every method (identical arithmetic)."""
    cut = r[i] + r[j] + skin
    d2 = 0.0
    for k in range(x.shape[1]):
        dx = x[j, k] - x[i, k]
        dx -= box[k] * np.rint(dx / box[k])
        d2 += dx * dx
    return d2 < cut * cut


@njit(cache=True)
def _grow(buf):
    new = np.empty((2 * buf.shape[0], 2), np.int64)
    new[: buf.shape[0]] = buf
    return new


@njit(cache=True)
def _sort_pairs(a, b, n):
    """Pairs (min, max) of (a[p], b[p]) sorted lexicographically; O(n + P)
    counting sort on the first index, insertion sort of the (short) rows."""
    p_count = a.shape[0]
    indptr = np.zeros(n + 1, np.int64)
    for p in range(p_count):
        indptr[min(a[p], b[p]) + 1] += 1
    for k in range(n):
        indptr[k + 1] += indptr[k]
    fill = indptr[:-1].copy()
    out = np.empty((p_count, 2), np.int64)
    for p in range(p_count):
        i = min(a[p], b[p])
        j = max(a[p], b[p])
        q = fill[i]
        fill[i] += 1
        out[q, 0] = i
        out[q, 1] = j
    for k in range(n):
        for s in range(indptr[k] + 1, indptr[k + 1]):
            v = out[s, 1]
            t = s - 1
            while t >= indptr[k] and out[t, 1] > v:
                out[t + 1, 1] = out[t, 1]
                t -= 1
            out[t + 1, 1] = v
    return out


@njit(cache=True)
def _brute_kernel(x, r, box, skin):
    n = x.shape[0]
    buf = np.empty((max(16, 8 * n), 2), np.int64)
    m = 0
    for i in range(n):
        for j in range(i + 1, n):
            if _within(x, i, j, r, box, skin):
                if m == buf.shape[0]:
                    buf = _grow(buf)
                buf[m, 0] = i
                buf[m, 1] = j
                m += 1
    return buf[:m].copy()


@njit(cache=True)
def _filter_kernel(cand, x, r, box, skin):
    """Exact test on tree candidates, then the linear lexicographic sort."""
    m = 0
    a = np.empty(cand.shape[0], np.int64)
    b = np.empty(cand.shape[0], np.int64)
    for p in range(cand.shape[0]):
        i = cand[p, 0]
        j = cand[p, 1]
        if _within(x, i, j, r, box, skin):
            a[m] = i
            b[m] = j
            m += 1
    return _sort_pairs(a[:m], b[:m], x.shape[0])


@njit(cache=True)
def _cells_kernel(x, w, r, box, skin, delta, ncell, offsets):
    """Periodic cell list, half-shell sweep (each unordered cell pair once).

    ``w``: positions wrapped into [0, L), used to bin the particles and for a
    cheap screening distance (neighbour cells across the boundary get a
    shift of +-L instead of a rint per coordinate); a pair passing the screen
    with the slack ``delta`` (covering the rounding between ``w`` and ``x``)
    then goes through the exact test ``_within`` on the caller's ``x``, so the
    result is identical to the brute-force kernel.  Requires ncell[k] >= 3
    (3^d distinct neighbour cells; the half shell visits each pair once) and
    cell sides >= max cutoff + delta.
    """
    n, d = x.shape
    ntot = 1
    for k in range(d):
        ntot *= ncell[k]
    # bin (counting sort by cell)
    cell = np.empty(n, np.int64)
    for i in range(n):
        flat = 0
        for k in range(d):
            c = int(w[i, k] * ncell[k] / box[k])
            if c >= ncell[k]:
                c = ncell[k] - 1
            elif c < 0:
                c = 0
            flat = flat * ncell[k] + c
        cell[i] = flat
    start = np.zeros(ntot + 1, np.int64)
    for i in range(n):
        start[cell[i] + 1] += 1
    for c in range(ntot):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    # wrapped positions and radii in cell order (locality)
    # (xs, rx: exact copies of x, r; _within is symmetric in i, j bit for bit)
    ws = np.empty((n, d), np.float64)
    xs = np.empty((n, d), np.float64)
    rs = np.empty(n, np.float64)
    rx = np.empty(n, np.float64)
    for s in range(n):
        for k in range(d):
            ws[s, k] = w[order[s], k]
            xs[s, k] = x[order[s], k]
        rx[s] = r[order[s]]
        rs[s] = rx[s] + 0.5 * (skin + delta)

    cap = max(16, 8 * n)
    a = np.empty(cap, np.int64)
    b = np.empty(cap, np.int64)
    m = 0
    ccell = np.empty(d, np.int64)
    shift = np.empty(d, np.float64)
    xi = np.empty(d, np.float64)
    noff = offsets.shape[0]
    for c in range(ntot):
        s0 = start[c]
        s1 = start[c + 1]
        if s0 == s1:
            continue
        rem = c
        for k in range(d - 1, -1, -1):
            ccell[k] = rem % ncell[k]
            rem //= ncell[k]
        for o in range(noff):
            nb = 0
            zero = True
            for k in range(d):
                if offsets[o, k] != 0:
                    zero = False
                q = ccell[k] + offsets[o, k]
                shift[k] = 0.0
                if q < 0:
                    q += ncell[k]
                    shift[k] = -box[k]
                elif q >= ncell[k]:
                    q -= ncell[k]
                    shift[k] = box[k]
                nb = nb * ncell[k] + q
            t0 = start[nb]
            t1 = start[nb + 1]
            if t0 == t1:
                continue
            for s in range(s0, s1):
                x0 = ws[s, 0] - shift[0]
                x1 = ws[s, 1] - shift[1] if d > 1 else 0.0
                x2 = ws[s, 2] - shift[2] if d > 2 else 0.0
                ri = rs[s]
                tb = s + 1 if zero else t0
                for t in range(tb, t1):
                    cut = ri + rs[t]
                    dx = ws[t, 0] - x0
                    d2 = dx * dx
                    if d > 1:
                        dx = ws[t, 1] - x1
                        d2 += dx * dx
                    if d > 2:
                        dx = ws[t, 2] - x2
                        d2 += dx * dx
                        for k in range(3, d):
                            dx = ws[t, k] - (ws[s, k] - shift[k])
                            d2 += dx * dx
                    if d2 >= cut * cut:
                        continue
                    if not _within(xs, s, t, rx, box, skin):
                        continue
                    if m == cap:
                        cap *= 2
                        a2 = np.empty(cap, np.int64)
                        b2 = np.empty(cap, np.int64)
                        a2[:m] = a[:m]
                        b2[:m] = b[:m]
                        a = a2
                        b = b2
                    a[m] = order[s]
                    b[m] = order[t]
                    m += 1
    return _sort_pairs(a[:m], b[:m], n)


def _half_shell(d):
    """Offsets in {-1,0,1}^d whose first non-zero component is +1, plus 0."""
    grid = np.array(np.meshgrid(*([[-1, 0, 1]] * d), indexing="ij")).reshape(d, -1).T
    keep = []
    for o in grid:
        nz = o[o != 0]
        if nz.size == 0 or nz[0] > 0:
            keep.append(o)
    return np.ascontiguousarray(np.array(keep, dtype=np.int64))


_HALF_SHELL = {}


@njit(cache=True)
def _adjacency_kernel(pairs, n):
    p_count = pairs.shape[0]
    indptr = np.zeros(n + 1, np.int64)
    for p in range(p_count):
        indptr[pairs[p, 0] + 1] += 1
        indptr[pairs[p, 1] + 1] += 1
    for k in range(n):
        indptr[k + 1] += indptr[k]
    fill = indptr[:-1].copy()
    partners = np.empty(2 * p_count, np.int64)
    pidx = np.empty(2 * p_count, np.int64)
    for p in range(p_count):
        i = pairs[p, 0]
        j = pairs[p, 1]
        partners[fill[i]] = j
        pidx[fill[i]] = p
        fill[i] += 1
        partners[fill[j]] = i
        pidx[fill[j]] = p
        fill[j] += 1
    # for sorted pairs the rows are already ascending -> insertion sort is O(deg)
    for k in range(n):
        for s in range(indptr[k] + 1, indptr[k + 1]):
            v = partners[s]
            q = pidx[s]
            t = s - 1
            while t >= indptr[k] and (partners[t] > v or (partners[t] == v and pidx[t] > q)):
                partners[t + 1] = partners[t]
                pidx[t + 1] = pidx[t]
                t -= 1
            partners[t + 1] = v
            pidx[t + 1] = q
    return indptr, partners, pidx


@njit(cache=True)
def _max_displacement2(x, ref, box):
    """max_k |minimum_image(x_k - ref_k)|^2; NaN if any coordinate is non-finite."""
    m = 0.0
    for i in range(x.shape[0]):
        d2 = 0.0
        for k in range(x.shape[1]):
            dx = x[i, k] - ref[i, k]
            dx -= box[k] * np.rint(dx / box[k])
            d2 += dx * dx
        if not (d2 == d2):
            return np.nan
        if d2 > m:
            m = d2
    return m


# --------------------------------------------------------------------------- #
# drivers
# --------------------------------------------------------------------------- #
def _empty_pairs():
    return np.empty((0, 2), dtype=np.int64)


def _n_cells(box, cutoff, n):
    """Cells per dimension, side >= cutoff*(1+margin); None if < 3 somewhere.

    The total is capped near N (more, emptier cells only cost time)."""
    side = cutoff * (1.0 + _CELL_MARGIN)
    nc = np.floor(box / side).astype(np.int64)
    if np.any(nc < 3):
        return None
    cap = max(4 * n, 3 ** box.size)
    if float(np.prod(nc.astype(np.float64))) > cap:
        f = (cap / float(np.prod(nc.astype(np.float64)))) ** (1.0 / box.size)
        nc = np.maximum(3, np.floor(nc * f)).astype(np.int64)
    return np.ascontiguousarray(nc)


def _pairs_brute(x, r, box, skin):
    return _brute_kernel(x, r, box, skin)


def _pairs_cells(x, r, box, skin):
    n, d = x.shape
    # slack for the screening distance on wrapped coordinates: relative 1e-9
    # of the cutoff plus many ulps of the largest coordinate / box side
    cutoff = 2.0 * r.max() + skin
    scale = max(float(np.abs(x).max()), float(box.max()))
    delta = _CELL_MARGIN * cutoff + 64.0 * np.finfo(np.float64).eps * scale
    nc = _n_cells(box, cutoff + delta, n)
    if nc is None:
        return _brute_kernel(x, r, box, skin)
    off = _HALF_SHELL.get(d)
    if off is None:
        off = _HALF_SHELL[d] = _half_shell(d)
    return _cells_kernel(x, _wrap(x, box), r, box, skin, delta, nc, off)


def _pairs_kdtree(x, r, box, skin):
    w = _wrap(x, box)
    scale = max(float(np.abs(x).max()), float(box.max()))
    rq = (2.0 * r.max() + skin) * (1.0 + _TREE_MARGIN) + 64.0 * np.finfo(np.float64).eps * scale
    tree = cKDTree(w, boxsize=box, balanced_tree=False, compact_nodes=False)
    cand = tree.query_pairs(r=rq, output_type="ndarray")
    cand = np.ascontiguousarray(cand, dtype=np.int64)
    return _filter_kernel(cand, x, r, box, skin)


_DRIVERS = {"brute": _pairs_brute, "cells": _pairs_cells, "kdtree": _pairs_kdtree}


def candidate_pairs(position, radius, box, skin=0.0, method="auto"):
    """All pairs i<j with |minimum_image(x_j - x_i)| < radius_i + radius_j + skin.

    Parameters
    ----------
    position : (N, d) array of centres (any real values; wrapped internally).
    radius : scalar or (N,) bounding radii (the major semi-axes A_k), > 0.
    box : scalar or (d,) periodic box sides, each >= 4*max(radius).
    skin : extra distance >= 0 added to every cutoff.
    method : "auto" (= AUTO_METHOD), "cells", "kdtree" or "brute".

    Returns
    -------
    (P, 2) int64 array, rows (i, j) with i < j, sorted lexicographically;
    every method returns the identical array.
    """
    method = _check_method(method)
    x = _as_position(position)
    n, d = x.shape
    r = _as_radius(radius, n)
    b = _as_box(box, d)
    s = _as_skin(skin)
    _check_box_vs_radius(b, r)
    if n < 2:
        return _empty_pairs()
    return _DRIVERS[method](x, r, b, s)


def adjacency(pairs, N):
    """CSR-like neighbour table from a pair list.

    Returns ``(indptr, partners, pair_index)``, int64 arrays of shapes
    ``(N+1,)``, ``(2P,)``, ``(2P,)``: particle k's partners are
    ``partners[indptr[k]:indptr[k+1]]`` (both directions, ascending), and the
    m-th entry comes from ``pairs[pair_index[m]]``.  Linear for bounded degree.
    """
    n = int(N)
    if n < 0:
        raise InputError(f"N: must be >= 0, got {N}")
    p = np.asarray(pairs)
    if p.size == 0:
        p = p.reshape(0, 2)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InputError(f"pairs: expected shape (P, 2), got shape {p.shape}")
    if p.dtype.kind not in "iu":
        raise InputError(f"pairs: expected an integer array, got dtype {p.dtype}")
    p = np.ascontiguousarray(p, dtype=np.int64)
    if p.shape[0]:
        if p.min() < 0 or p.max() >= n:
            raise InputError(f"pairs: indices must lie in [0, {n})")
        if np.any(p[:, 0] == p[:, 1]):
            raise InputError("pairs: a particle cannot be paired with itself")
    return _adjacency_kernel(p, n)


class VerletList:
    """Candidate-pair (Verlet) list with skin, rebuilt on displacement > skin/2.

    With every particle displaced by at most skin/2 (minimum image) since the
    build, no pair can have come closer than ``radius_i + radius_j`` without
    being in the list built with cutoff ``radius_i + radius_j + skin``.
    Rotations never invalidate the list (bounding spheres are orientation
    independent), so only centres are passed to :meth:`update`.

    Attributes
    ----------
    pairs : (P, 2) int64, the current list (empty before the first update).
    n_builds : number of (re)builds so far.
    max_displacement : largest displacement since the build, at the last update.
    position_at_build : copy of the centres used for the current list.
    """

    def __init__(self, radius, box, skin, method="auto"):
        self.method = _check_method(method)
        self.skin = _as_skin(skin)
        r = np.asarray(radius, dtype=np.float64)
        if r.ndim > 1:
            raise InputError(f"radius: expected a scalar or shape (N,), got shape {r.shape}")
        if not np.all(np.isfinite(r)) or np.any(r <= 0.0):
            raise InputError("radius: every bounding radius must be finite and > 0")
        self._radius_in = r
        self.radius = None if r.ndim == 0 else np.ascontiguousarray(r)
        b = np.asarray(box, dtype=np.float64)
        if b.ndim > 1:
            raise InputError(f"box: expected a scalar or shape (d,), got shape {b.shape}")
        if not np.all(np.isfinite(b)) or np.any(b <= 0.0):
            raise InputError("box: every side must be finite and > 0")
        if b.size and r.size and np.any(b < 4.0 * r.max()):
            raise InputError(f"box: every side must be >= 4*max(radius) = {4.0 * r.max():.6g}")
        self._box_in = b
        self.box = None
        self.pairs = _empty_pairs()
        self.n_builds = 0
        self.max_displacement = 0.0
        self.position_at_build = None

    def _build(self, x):
        n, d = x.shape
        self.radius = _as_radius(self._radius_in, n)
        self.box = _as_box(self._box_in, d)
        _check_box_vs_radius(self.box, self.radius)
        self.pairs = _empty_pairs() if n < 2 else _DRIVERS[self.method](
            x, self.radius, self.box, self.skin)
        self.position_at_build = x.copy()
        self.n_builds += 1
        self.max_displacement = 0.0

    def update(self, position):
        """Rebuild if needed; returns True when the list was rebuilt."""
        x = np.ascontiguousarray(np.asarray(position, dtype=np.float64))
        ref = self.position_at_build
        if ref is None or x.shape != ref.shape:
            if ref is not None and self._radius_in.ndim == 1:
                raise InputError(f"position: shape {x.shape} does not match the list ({ref.shape})")
            self._build(_as_position(x))
            return True
        m2 = _max_displacement2(x, ref, self.box)
        if not math.isfinite(m2):
            _as_position(x)  # raises with the offending particle
        self.max_displacement = math.sqrt(m2)
        if self.max_displacement > 0.5 * self.skin:
            self._build(x)
            return True
        return False
