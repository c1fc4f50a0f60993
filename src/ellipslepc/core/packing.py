"""The packing data model: frictionless ellipses (2D) or prolate ellipsoids (3D) in a periodic box.

Conventions (see docs/format.md):

* ``semi_axes[:, 0]`` is the semi-major axis A, ``semi_axes[:, 1]`` the semi-minor axis B
  (half-lengths, not the paper's full axes a = 2A, b = 2B); ``A >= B > 0``.
* ``orientation[k]`` is the unit vector along particle k's major axis (normalised on construction).
* ``box`` holds the periodic box lengths; positions are wrapped into ``[0, L)`` on construction.
* Every particle has the same mass m = 1 unless given (the paper's convention: one particle
  mass m, which is the mass unit). The default moment of inertia about a transverse axis is
  ``m (A^2 + B^2) / 4`` in 2D (uniform ellipse) and ``m (A^2 + B^2) / 5`` in 3D (uniform
  prolate spheroid).
"""
from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field
from typing import Any, Dict, Optional

import numpy as np

from ..errors import InputError
from .geometry import dof_per_particle

__all__ = ["Packing", "packing_fraction", "default_inertia", "tile_packing", "random_packing",
           "CONTACT_MODELS",
           "RESERVED_ATTRS"]

CONTACT_MODELS = ("pw", "gb")  # exact Perram-Wertheim contact distance, Gay-Berne approximation

# Attribute names written by the file format; extra_attrs may not use them.
RESERVED_ATTRS = frozenset(
    ["dim", "N", "alpha", "phi", "phi_J", "dphi", "energy", "seed", "contact_model",
     "format", "format_version"]
)

# Orientation vectors whose length is within this of 1 are left untouched (so normalising a
# stored packing again is exactly idempotent); others are divided by their length.
_UNIT_TOL = 1e-14


def packing_fraction(semi_axes, box, dim: int) -> float:
    """Packing fraction of particles with ``semi_axes`` (N, 2) = (A, B) in a box of lengths ``box``.

    2D: ``sum(pi A B) / (Lx Ly)``; 3D (prolate spheroids): ``sum(4/3 pi A B^2) / (Lx Ly Lz)``.
    """
    semi_axes = np.asarray(semi_axes, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    A, B = semi_axes[:, 0], semi_axes[:, 1]
    if dim == 2:
        volume = np.pi * np.sum(A * B)
    elif dim == 3:
        volume = 4.0 / 3.0 * np.pi * np.sum(A * B * B)
    else:
        raise InputError(f"dim: must be 2 or 3, got {dim}")
    return float(volume / np.prod(box))


def default_inertia(mass, semi_axes, dim: int) -> np.ndarray:
    """Moment of inertia about a transverse axis: ``m (A^2+B^2)/4`` (2D), ``m (A^2+B^2)/5`` (3D)."""
    semi_axes = np.asarray(semi_axes, dtype=np.float64)
    A, B = semi_axes[:, 0], semi_axes[:, 1]
    return np.asarray(mass, dtype=np.float64) * (A * A + B * B) / (4.0 if dim == 2 else 5.0)


def _float_array(name: str, value) -> np.ndarray:
    try:
        return np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: cannot convert to a float64 array ({exc})") from None


def _check_finite(name: str, arr: np.ndarray) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = np.argwhere(bad)[0]
        where = f" at particle {idx[0]}" if arr.ndim >= 1 and name != "box" else ""
        raise InputError(f"{name}: non-finite value{where}")


def _check_scalar_float(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: must be a float (NaN if unknown), got {value!r}") from None
    if math.isinf(x):
        raise InputError(f"{name}: must be finite or NaN, got {x}")
    return x


@dataclass(eq=False)
class Packing:
    """A periodic packing of N ellipses (d = 2) or prolate ellipsoids (d = 3).

    Arrays (all float64): ``position`` (N, d), ``orientation`` (N, d) unit major axes,
    ``semi_axes`` (N, 2) columns (A, B), ``box`` (d,), ``mass`` (N,), ``inertia`` (N,).
    ``mass`` defaults to 1 per particle; ``inertia`` to the uniform-body formula (module doc).
    Metadata: ``phi_J``, ``dphi``, ``energy`` (NaN if unknown), ``seed`` (-1 if unknown),
    ``contact_model`` ("pw" or "gb"), and ``extra_attrs`` (any other file attributes).
    The packing fraction ``phi`` is computed from ``semi_axes`` and ``box``.

    Construction validates everything (:meth:`validate`), copies the arrays, normalises the
    orientations and wraps positions into ``[0, L)``.
    """

    position: np.ndarray
    orientation: np.ndarray
    semi_axes: np.ndarray
    box: np.ndarray
    mass: Optional[np.ndarray] = None
    inertia: Optional[np.ndarray] = None
    phi_J: float = math.nan
    dphi: float = math.nan
    energy: float = math.nan
    seed: int = -1
    contact_model: str = "pw"
    extra_attrs: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    @classmethod
    def from_arrays(cls, position, orientation, semi_axes, box, mass=None, inertia=None,
                    **attrs) -> "Packing":
        """Build a packing from arrays; ``attrs`` may hold ``phi_J``, ``dphi``, ``energy``,
        ``seed``, ``contact_model``, ``extra_attrs`` (a dict); any other keyword goes into
        ``extra_attrs``. Derived names (``phi``, ``alpha``, ``dim``, ``N``, ``format*``) are refused."""
        known = {"phi_J", "dphi", "energy", "seed", "contact_model"}
        kwargs = {k: attrs.pop(k) for k in list(attrs) if k in known}
        extra = dict(attrs.pop("extra_attrs", None) or {})
        derived = sorted(set(attrs) & RESERVED_ATTRS)
        if derived:
            raise InputError(f"{derived[0]}: is derived from the arrays and cannot be set")
        extra.update(attrs)
        return cls(position, orientation, semi_axes, box, mass=mass, inertia=inertia,
                   extra_attrs=extra, **kwargs)

    def validate(self) -> None:
        """Check and normalise all fields; raise ``ValueError`` naming the offending field."""
        pos = _float_array("position", self.position)
        if pos.ndim != 2 or pos.shape[1] not in (2, 3):
            raise InputError(f"position: must have shape (N, d) with d in {{2, 3}}, got {pos.shape}")
        n, dim = pos.shape
        if n < 1:
            raise InputError("position: a packing needs N >= 1 particles, got 0")
        ori = _float_array("orientation", self.orientation)
        sa = _float_array("semi_axes", self.semi_axes)
        box = _float_array("box", self.box)
        for name, arr, shape in (("orientation", ori, (n, dim)), ("semi_axes", sa, (n, 2)),
                                 ("box", box, (dim,))):
            if arr.shape != shape:
                raise InputError(f"{name}: expected shape {shape}, got {arr.shape}")
        for name, arr in (("position", pos), ("orientation", ori), ("semi_axes", sa), ("box", box)):
            _check_finite(name, arr)

        A, B = sa[:, 0], sa[:, 1]
        if (B <= 0).any():
            raise InputError(f"semi_axes: minor axis must be positive (particle {np.argmax(B <= 0)})")
        if (A < B).any():
            k = int(np.argmax(A < B))
            raise InputError(f"semi_axes: major axis smaller than minor axis (alpha < 1) at particle {k}")

        # Normalise orientations, scaling first so huge or tiny components neither over- nor underflow.
        scale = np.max(np.abs(ori), axis=1)
        if (scale == 0).any():
            raise InputError(f"orientation: zero-length vector at particle {int(np.argmax(scale == 0))}")
        scaled = ori / scale[:, None]
        length = scale * np.sqrt(np.sum(scaled * scaled, axis=1))
        fix = np.abs(length - 1.0) > _UNIT_TOL
        ori[fix] = scaled[fix] / np.sqrt(np.sum(scaled[fix] ** 2, axis=1))[:, None]

        if (box <= 0).any():
            raise InputError(f"box: lengths must be positive, got {box.tolist()}")
        a_max = float(A.max())
        short = box < 4.0 * a_max
        if short.any():
            L = float(box[short][0])
            raise InputError(f"box: {L:g} is shorter than 4*A_max = {4.0 * a_max:g} "
                             "(minimum-image contacts need L >= 4 A_max)")

        mass = np.ones(n) if self.mass is None else _float_array("mass", self.mass)
        if mass.shape != (n,):
            raise InputError(f"mass: expected shape {(n,)}, got {mass.shape}")
        _check_finite("mass", mass)
        if (mass <= 0).any():
            raise InputError(f"mass: must be positive (particle {int(np.argmax(mass <= 0))})")
        if self.inertia is None:
            inertia = default_inertia(mass, sa, dim)
        else:
            inertia = _float_array("inertia", self.inertia)
        if inertia.shape != (n,):
            raise InputError(f"inertia: expected shape {(n,)}, got {inertia.shape}")
        _check_finite("inertia", inertia)
        if (inertia <= 0).any():
            raise InputError(f"inertia: must be positive (particle {int(np.argmax(inertia <= 0))})")

        # Wrap into [0, L); np.mod can round a tiny negative value up to exactly L.
        pos = np.mod(pos, box)
        pos[pos >= box] = 0.0

        phi_J = _check_scalar_float("phi_J", self.phi_J)
        dphi = _check_scalar_float("dphi", self.dphi)
        energy = _check_scalar_float("energy", self.energy)
        try:
            seed = int(operator.index(self.seed))
        except TypeError:
            raise InputError(f"seed: must be an integer (-1 if unknown), got {self.seed!r}") from None
        if self.contact_model not in CONTACT_MODELS:
            raise InputError(f"contact_model: must be one of {CONTACT_MODELS}, got {self.contact_model!r}")
        extra = dict(self.extra_attrs or {})
        for key in extra:
            if not isinstance(key, str) or key in RESERVED_ATTRS:
                raise InputError(f"extra_attrs: key {key!r} must be a string and not a reserved name")
            if isinstance(extra[key], str) and "\x00" in extra[key]:
                raise InputError(f"extra_attrs: value of {key!r} contains a NUL character (HDF5 cannot store it)")

        self.position, self.orientation, self.semi_axes, self.box = pos, ori, sa, box
        self.mass, self.inertia = mass, inertia
        self.phi_J, self.dphi, self.energy, self.seed = phi_J, dphi, energy, seed
        self.contact_model = str(self.contact_model)
        self.extra_attrs = extra

    @property
    def dim(self) -> int:
        """Spatial dimension d (2 or 3)."""
        return int(self.position.shape[1])

    @property
    def N(self) -> int:
        """Number of particles."""
        return int(self.position.shape[0])

    @property
    def d_f(self) -> int:
        """Degrees of freedom per particle: 3 in 2D, 5 in 3D (prolate: no spin about the axis)."""
        return dof_per_particle(self.dim)

    @property
    def alpha(self) -> float:
        """Aspect ratio A/B: the common value if all particles share it (to 1e-12 relative), else the mean."""
        ratio = self.semi_axes[:, 0] / self.semi_axes[:, 1]
        if np.all(np.abs(ratio - ratio[0]) <= 1e-12 * ratio[0]):
            return float(ratio[0])
        return float(np.mean(ratio))

    @property
    def phi(self) -> float:
        """Packing fraction (see :func:`packing_fraction`)."""
        return packing_fraction(self.semi_axes, self.box, self.dim)


# Extensive attributes written by the jamming protocol: multiplied by the number of copies.
_EXTENSIVE_ATTRS = ("n_contacts", "n_rattlers", "n_contacts_all")


def tile_packing(packing: "Packing", reps) -> "Packing":
    """Periodic copies of a static packing: reps = (k1, k2) in 2D, (k1, k2, k3) in 3D.

    The new box is ``box * reps``; copy c = (c_1, .., c_d) (raster order, last axis fastest)
    holds particles ``c_index * N .. (c_index + 1) * N`` at ``position + c * box``, with the
    same orientations, semi-axes, masses and inertias.  Every contact of the original (through
    the periodic boundary or not) becomes k1...kd contacts between the same copies or
    neighbouring ones, with the same geometry, so a force-balanced (static) packing stays
    static; phi, phi_J, dphi, pressure, z and the relative residual are unchanged, energy and
    the extensive counts (n_contacts, n_rattlers) are multiplied by K = k1...kd, n_iso is
    recomputed (d_f N' K - d + 1); other attributes are carried over unchanged, and
    ``tiled_from_N`` / ``tile_reps`` record the tiling.

    What it does to the spectrum (any matrix X = H, S, M, mass-weighted or not): X of the tiled
    packing is block-circulant over the copies, so it is block-diagonalised by Bloch waves:
    its eigenvalues are the union over the K wavevectors q = 2 pi (j_1 / (k_1 L_1), ..,
    j_d / (k_d L_d)), j_a = 0..k_a - 1, of the eigenvalues of the d_f N x d_f N Bloch matrices
    X(q) (contacts across the cell boundary pick up the phase exp(i q . L)).  q = 0 gives the
    original matrix: the tiled spectrum contains the original spectrum exactly (its
    eigenvectors repeated in every copy, divided by sqrt(K)).  X(-q) is the complex conjugate
    of X(q), so the q != -q eigenvalues are (at least) 2-fold degenerate; a dispersionless
    (flat) band -- modes living inside one cell, e.g. contact-free DOFs, rattler modes, many
    zero modes of H -- is K-fold degenerate.  Tiled spectra are therefore strongly clustered:
    an eigensolver must be given room (ncv) for multiplicities.  The lowest non-trivial modes
    of a large tiled packing are the acoustic Bloch waves of the smallest q (omega^2 ~ c^2 q^2),
    not a new physical low-frequency band.  Zero modes of H: q = 0 has
    d translations + (N_iso - N_c) quartic ones (the contact forces are the state of
    self-stress); a generic q != 0 has d_f N' - N_c (no self-stress, no translation), so the
    tiled packing has K (N_iso - N_c) + (K - 1)(d - 1) quartic modes, which again equals its
    own N_iso - N_c: the count scales with K up to the (K-1)(d-1) term.
    """
    dim, N = packing.dim, packing.N
    reps = tuple(int(r) for r in np.atleast_1d(reps))
    if len(reps) == 1:
        reps = reps * dim
    if len(reps) != dim or min(reps) < 1:
        raise InputError(f"reps: need {dim} positive integers, got {reps}")
    grids = np.meshgrid(*[np.arange(r) for r in reps], indexing="ij")
    shifts = np.stack([g.reshape(-1) for g in grids], axis=1).astype(np.float64)   # (K, d)
    K = len(shifts)
    pos = (packing.position[None, :, :] + shifts[:, None, :] * packing.box).reshape(K * N, dim)
    rep = lambda a: np.tile(a, (K,) + (1,) * (a.ndim - 1))  # noqa: E731
    extra = dict(packing.extra_attrs)
    for key in _EXTENSIVE_ATTRS:
        if key in extra:
            extra[key] = type(extra[key])(extra[key] * K)
    if "n_iso" in extra and "n_rattlers" in extra:
        n_prime = K * N - int(extra["n_rattlers"])
        extra["n_iso"] = packing.d_f * n_prime - dim + 1 if n_prime > 0 else 0
    extra["tiled_from_N"] = int(extra.get("tiled_from_N", N))
    prev = str(extra.get("tile_reps", ""))
    extra["tile_reps"] = ("x".join(str(r) for r in reps) if not prev else
                          prev + "*" + "x".join(str(r) for r in reps))
    energy = packing.energy * K if math.isfinite(packing.energy) else packing.energy
    return Packing(pos, rep(packing.orientation), rep(packing.semi_axes), packing.box * np.array(reps),
                   mass=rep(packing.mass), inertia=rep(packing.inertia), phi_J=packing.phi_J,
                   dphi=packing.dphi, energy=energy, seed=packing.seed,
                   contact_model=packing.contact_model, extra_attrs=extra)


def random_packing(N, dim, alpha, phi, seed=1, ratio=None, large_fraction=1 / 3, box=1.0):
    """Random positions and orientations in a periodic box of side `box` at packing fraction phi.

    2D: bidisperse, size ratio `ratio` (default 1.4, the paper's a_l/a_s = b_l/b_s) with a number
    fraction `large_fraction` of large particles (default 1/3: small:large = 2:1).  3D: ratio
    defaults to 1 (monodisperse prolate spheroids).  Semi-axes B_s (small minor) and A = alpha B.
    """
    if dim not in (2, 3):
        raise InputError(f"dim: must be 2 or 3, got {dim}")
    if not (np.isfinite(alpha) and alpha >= 1.0):
        raise InputError(f"alpha: must be finite and >= 1, got {alpha}")
    if not (np.isfinite(phi) and 0.0 < phi < 2.0):
        raise InputError(f"phi: must be in (0, 2), got {phi}")
    if ratio is None:
        ratio = 1.4 if dim == 2 else 1.0
    if not (np.isfinite(ratio) and ratio >= 1.0):
        raise InputError(f"ratio: must be finite and >= 1, got {ratio}")
    if not (0.0 <= large_fraction <= 1.0):
        raise InputError(f"large_fraction: must be in [0, 1], got {large_fraction}")
    if int(N) < 1:
        raise InputError(f"N: must be >= 1, got {N}")
    N = int(N)
    rng = np.random.default_rng(seed)
    n_large = int(round(N * large_fraction)) if ratio != 1.0 else 0
    size = np.ones(N)
    size[rng.permutation(N)[:n_large]] = ratio
    L = np.full(dim, float(box))
    if dim == 2:
        Bs = np.sqrt(phi * np.prod(L) / (np.pi * alpha * np.sum(size**2)))
    else:
        Bs = np.cbrt(phi * np.prod(L) / (4.0 / 3.0 * np.pi * alpha * np.sum(size**3)))
    B = Bs * size
    semi = np.stack([alpha * B, B], axis=1)
    pos = rng.random((N, dim)) * L
    mu = rng.normal(size=(N, dim))
    return Packing.from_arrays(pos, mu, semi, L, seed=int(seed), contact_model="pw")
