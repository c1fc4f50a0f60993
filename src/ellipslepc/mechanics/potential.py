"""Harmonic repulsion V = eps/2 (1 - s)^2 for s < 1 (paper, Eq. 1): energy, forces, torques, virial.

Generalised forces are f = -dV/du per particle, in the DOF order of :mod:`ellipslepc.core.geometry`
(2D: F_x, F_y, T_theta; 3D: F_x, F_y, F_z, and the torque components along e1, e2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from .. import jitcache
from ..core import geometry as geo
from ..core.neighbours import VerletList
from ..errors import InputError
from ..parallel import block_range

_CHUNK = 256
#: below this many candidate pairs the pair loop runs on the calling thread
SERIAL_BELOW = 4096


def _make_eval_chunk(d, dr):
    """Serial loop over pairs k0..k1 with the kernel inlined for the literal dimension d."""
    n = 2 * (d + dr)

    @njit(cache=True)
    def chunk(k0, k1, pos, box, Q, dQ, d2Q, pairs, lam, model, order, cutoff, s, grad):
        W = np.empty((5, d, d))
        V = np.empty((6 + 2 * dr, d))
        wf = np.empty(n)
        h = np.empty((n, n))
        for k in range(k0, k1):
            i = pairs[k, 0]
            j = pairs[k, 1]
            geo.load_separation(pos, box, i, j, V, d)
            sk, lk, _ = geo.pair_kernel_d(i, j, Q, dQ, d2Q, lam[k], model, order, cutoff, grad, k,
                                          h, W, V, wf, d, dr)
            s[k] = sk
            lam[k] = lk

    jitcache.name_kernels(locals(), f"mechanics.potential.{d}d")
    return chunk


_eval_chunk_2d = _make_eval_chunk(2, 1)
_eval_chunk_3d = _make_eval_chunk(3, 2)


@njit(cache=True, parallel=True)
def evaluate_pairs(pos, box, Q, dQ, d2Q, pairs, lam, model, order, cutoff, s, grad):
    """s (and ds/du if order >= 1, only where s < cutoff) for every pair; lam updated in place."""
    P = pairs.shape[0]
    nchunk = (P + _CHUNK - 1) // _CHUNK
    o = min(order, 1)
    for c in prange(nchunk):
        k0 = c * _CHUNK
        k1 = min(P, k0 + _CHUNK)
        if pos.shape[1] == 2:
            _eval_chunk_2d(k0, k1, pos, box, Q, dQ, d2Q, pairs, lam, model, o, cutoff, s, grad)
        else:
            _eval_chunk_3d(k0, k1, pos, box, Q, dQ, d2Q, pairs, lam, model, o, cutoff, s, grad)


@njit(cache=True, inline="always")
def pair_force(f, i, j, s, eps, grad, row, df):
    """Add the generalised forces of one contact (s < 1) of V = eps/2 (1 - s)^2 (Eq. 1) to f:
    f_i += eps (1 - s) ds/du_i, f_j likewise (grad[row] = ds/du of the pair).  Returns
    (its energy, eps (1 - s)).  The one force formula: the pair loops here and FIRE's use it."""
    w = eps * (1.0 - s)
    for m in range(df):
        f[i, m] += w * grad[row, m]
        f[j, m] += w * grad[row, df + m]
    return 0.5 * w * (1.0 - s), w


@njit(cache=True)
def _accumulate(pos, box, pairs, s, grad, eps, N, df, d):
    """Energy, generalised forces and virial tensor from the pair results (serial scatter)."""
    f = np.zeros((N, df))
    vir = np.zeros((d, d))
    V = 0.0
    sep = np.empty((6, d))
    for k in range(pairs.shape[0]):
        sk = s[k]
        if sk < 1.0:
            i = pairs[k, 0]
            j = pairs[k, 1]
            e, w = pair_force(f, i, j, sk, eps, grad, k, df)
            V += e
            geo.load_separation(pos, box, i, j, sep, d)
            # -r_a dV/dr_b with dV/dr = dV/dx_j = -w ds/dx_j
            for a in range(d):
                for b in range(d):
                    vir[a, b] += w * sep[5, a] * grad[k, df + b]
    return V, f, vir


def serial_pair_loop(dim):
    """The serial pair loop compiled for ``dim``: ``loop(k0, k1, pos, box, Q, dQ, d2Q, pairs,
    lam, model, order, cutoff, s, grad)`` fills s (and ds/du for order >= 1, where s < cutoff)
    of the pairs k0..k1 and updates their warm-start lambdas in place."""
    return _eval_chunk_2d if dim == 2 else _eval_chunk_3d


def accumulate_forces(pos, box, pairs, s, grad, eps, N, df, d):
    """(V, generalised forces (N, d_f), virial tensor) from pair results s, ds/du (Eq. 1)."""
    return _accumulate(pos, box, pairs, s, grad, eps, N, df, d)


@dataclass
class ForceResult:
    energy: float            # total V
    force: np.ndarray        # (N, d_f) generalised forces -dV/du
    pressure: float          # virial pressure, P = tr(stress)/d = sum eps (1-s) s / (d Vol)
    stress: np.ndarray       # (d, d) virial stress tensor, -(1/Vol) sum r_a dV/dr_b
    s: np.ndarray            # (P,) r/sigma for every candidate pair
    pairs: np.ndarray        # (P, 2) candidate pairs
    lam: np.ndarray          # (P,) lambda* (warm start for the next call)

    @property
    def contacts(self):
        """(N_c, 2) pairs with s < 1 (all contacts, rattlers included)."""
        return self.pairs[self.s < 1.0]


class System:
    """A configuration of ellipses/spheroids with a Verlet candidate list and warm-started lambdas.

    `position` (N,d), `orientation` (N,d) unit major axes, `semi_axes` (N,2) = (A, B), `box` (d,).
    `skin` is the Verlet skin (default 0.1 B_min); candidate pairs are those whose bounding
    spheres (radius A) overlap within the skin; the list is rebuilt when a particle has moved by
    more than skin/2 (orientations never force a rebuild).
    """

    def __init__(self, position, orientation, semi_axes, box, model="pw", eps=1.0, skin=None,
                 neighbour_method="auto"):
        self.semi_axes = np.ascontiguousarray(semi_axes, dtype=float)
        self.box = np.ascontiguousarray(box, dtype=float)
        self.dim = self.box.shape[0]
        self.d_f = geo.dof_per_particle(self.dim)
        self.model = geo.model_code(model)
        self.eps = float(eps)
        self.skin = float(0.1 * self.semi_axes[:, 1].min()) if skin is None else float(skin)
        self.neighbour_method = neighbour_method
        self.verlet = VerletList(self.semi_axes[:, 0], self.box, self.skin, method=neighbour_method)
        self.set_configuration(position, orientation)

    @property
    def N(self):
        return self.position.shape[0]

    def set_configuration(self, position, orientation=None):
        self.position = np.ascontiguousarray(position, dtype=float) % self.box
        if orientation is not None:
            mu = np.asarray(orientation, dtype=float)
            self.orientation = np.ascontiguousarray(mu / np.linalg.norm(mu, axis=1)[:, None])
            self.frames = geo.particle_frames(self.orientation, self.semi_axes)
        self._update_pairs()

    def _update_pairs(self):
        if self.verlet.update(self.position):
            self.pairs = self.verlet.pairs
            self.lam = np.full(len(self.pairs), -1.0)   # cold start after a rebuild
            return True
        return False

    @property
    def n_builds(self):
        return self.verlet.n_builds

    def _evaluate(self, order, cutoff=1.0):
        P = len(self.pairs)
        s = np.empty(P)
        grad = np.empty((P, 2 * self.d_f)) if order >= 1 else np.empty((P, 0))
        fr = self.frames
        if P < SERIAL_BELOW:   # thread start-up costs more than the work for small systems
            chunk = _eval_chunk_2d if self.dim == 2 else _eval_chunk_3d
            chunk(0, P, self.position, self.box, fr.Q, fr.dQ, fr.d2Q, self.pairs, self.lam,
                  self.model, min(order, 1), cutoff, s, grad)
        else:
            evaluate_pairs(self.position, self.box, fr.Q, fr.dQ, fr.d2Q, self.pairs, self.lam,
                           self.model, order, cutoff, s, grad)
        return s, grad

    def contact_values(self):
        """(pairs, s, lam) of all candidate pairs."""
        s, _ = self._evaluate(0)
        return self.pairs, s, self.lam.copy()

    def energy(self):
        s, _ = self._evaluate(0)
        o = np.clip(1.0 - s, 0.0, None)
        return 0.5 * self.eps * float(np.dot(o, o))

    def forces(self) -> ForceResult:
        s, grad = self._evaluate(1)
        V, f, vir = _accumulate(self.position, self.box, self.pairs, s, grad, self.eps, self.N,
                                self.d_f, self.dim)
        vol = float(np.prod(self.box))
        stress = vir / vol
        return ForceResult(V, f, float(np.trace(stress)) / self.dim, stress, s, self.pairs,
                           self.lam.copy())

    def contacts(self):
        """Contacts (s < 1): pairs (N_c, 2), s and lambda."""
        s, _ = self._evaluate(0)
        m = s < 1.0
        return self.pairs[m], s[m], self.lam[m].copy()


def split_forces(system, mpicomm):
    """system.forces() with the pair kernel split over the ranks of `mpicomm` (mpi4py).

    Rank r evaluates the r-th contiguous block of the candidate-pair list, accumulates the
    energy, forces and virial of its pairs, and the parts are summed with Allreduce (the s of
    all pairs too), so every rank returns the same complete ForceResult.  Every rank must hold
    the same configuration.  Each rank's warm-start lambdas (system.lam) are updated for its own
    pairs only; the ForceResult's lam holds every pair's, each from the rank that evaluated it.
    """
    from mpi4py import MPI
    size, rank = mpicomm.Get_size(), mpicomm.Get_rank()
    P, N, df, d = len(system.pairs), system.N, system.d_f, system.dim
    k0, k1 = block_range(P, size, rank)
    s = np.zeros(P)
    grad = np.empty((P, 2 * df))
    fr = system.frames
    chunk = _eval_chunk_2d if d == 2 else _eval_chunk_3d
    chunk(k0, k1, system.position, system.box, fr.Q, fr.dQ, fr.d2Q, system.pairs, system.lam,
          system.model, 1, 1.0, s, grad)
    V, f, vir = _accumulate(system.position, system.box, system.pairs[k0:k1], s[k0:k1],
                                grad[k0:k1], system.eps, N, df, d)
    lam = np.zeros(P)
    lam[k0:k1] = system.lam[k0:k1]
    buf = np.concatenate([f.reshape(-1), vir.reshape(-1), [V], s, lam])
    mpicomm.Allreduce(MPI.IN_PLACE, buf, op=MPI.SUM)
    nf = N * df
    f = buf[:nf].reshape(N, df)
    vir = buf[nf:nf + d * d].reshape(d, d)
    V = float(buf[nf + d * d])
    s = buf[nf + d * d + 1:nf + d * d + 1 + P]
    lam = buf[nf + d * d + 1 + P:]
    stress = vir / float(np.prod(system.box))
    return ForceResult(V, f, float(np.trace(stress)) / d, stress, s, system.pairs, lam)


def pair_values(system, pairs, lam):
    """s = r/sigma of the given pairs (P, 2) of `system`, warm-started from lam (not updated)."""
    pairs = np.ascontiguousarray(pairs, dtype=np.int64)
    lam = np.array(lam, dtype=float)
    s = np.empty(len(pairs))
    grad = np.empty((len(pairs), 0))
    fr = system.frames
    chunk = _eval_chunk_2d if system.dim == 2 else _eval_chunk_3d
    chunk(0, len(pairs), system.position, system.box, fr.Q, fr.dQ, fr.d2Q, pairs, lam,
          system.model, 0, 1.0, s, grad)
    return s


def system_from_packing(packing, model=None, **kw) -> System:
    """A :class:`System` for a :class:`ellipslepc.core.packing.Packing`.

    Two particles on one centre have no contact normal (the contact function is undefined):
    refused with an InputError naming them."""
    model = packing.contact_model if model is None else model
    pos = np.asarray(packing.position, dtype=float)
    if len(pos) > 1:
        order = np.lexsort(pos.T[::-1])
        same = np.all(pos[order[1:]] == pos[order[:-1]], axis=1)
        if same.any():
            k = int(np.argmax(same))
            i, j = sorted((int(order[k]), int(order[k + 1])))
            raise InputError(f"position: particles {i} and {j} have the same centre "
                             "(the contact function is undefined there)")
    return System(packing.position, packing.orientation, packing.semi_axes, packing.box,
                  model=model, **kw)
