"""Study configuration: the TOML schema of docs/studies.md, validated in one place.

Contract: :func:`parse_config` / :func:`load_config` turn TOML text into a :class:`StudyConfig`
(typed, frozen dataclasses: every default filled in, every value checked -- :class:`StudyError`,
one line, otherwise); :func:`expand_tasks` turns it into :class:`Task` objects;
:func:`config_digest` says which configurations give the same tasks; :func:`estimate_study` is
the study's memory model.

The dataclass fields are the TOML keys (``StudyConfig.series[0]`` is the ``[study]`` table, named
"main"; the others are the ``[[series]]``), and :meth:`StudyConfig.as_dict` is the configuration
as a plain dict of those keys, which is what :func:`config_digest` hashes.  Numbers keep the type
TOML gave them where no conversion is documented (an integer ``delta_max = 1`` stays 1), so that
the digest of a study file does not change.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass
from typing import List, Optional

import tomllib

from .. import memory
from ..core.geometry import dof_per_particle
from ..core.packing import CONTACT_MODELS, random_packing
from ..errors import InputError
from ..relax.driver import PROTOCOL_MINIMIZERS, STOP_RULES, VTOL_MINIMIZERS
from ..relax.protocol import INERTIA_ALPHA, PROTOCOLS
from ..spectra import SOLVERS, choose_solver

__all__ = ["StudyError", "StudyConfig", "SpectraConfig", "QuarticConfig", "FitsConfig", "Series",
           "Variant", "Task", "parse_config", "load_config", "expand_tasks", "check_sizes",
           "config_digest", "estimate_study", "WHOLE_BAND"]


class StudyError(InputError):
    """Bad study input (configuration or results file): one line, exit status 2."""


# ------------------------------------------------------------------------------- the objects

@dataclass(frozen=True)
class Variant:
    """A contact model / minimiser / tolerance choice of a series (``variants = [{...}]``)."""
    label: str                  # default: e.g. "PW auto V_tol=1e-16", "GB MD K_tol=1e-24"
    contact: str                # one of core.packing.CONTACT_MODELS
    minimizer: str              # one of relax.driver.PROTOCOL_MINIMIZERS
    vtol: float
    ktol: float
    stop: str = "floor"         # relax.driver.STOP_RULES: "vtol" = the paper's V_tol rule
    inertia_scale: object = 1.0  # FIRE's moments of inertia times this, or "alpha" (jam)
    protocol: str = "paper"     # the onset protocol, relax.protocol.PROTOCOLS (jam)


@dataclass(frozen=True)
class Series:
    """The ``[study]`` table (name "main") or one ``[[series]]``: sorted, de-duplicated lists."""
    name: str
    label: str
    dims: List[int]
    N: List[int]
    alpha: List[float]
    dphi: List[float]
    samples: int
    seed0: int
    variants: List[Variant]
    quartic: bool
    quartic_dphi: List[float]   # 0.0 = the onset
    #: K modes evenly spaced across the quartic band instead of [quartic] modes / above_band
    #: (analysis.quartic.band_spread; Fig. 20); None: [quartic] decides
    quartic_spread: Optional[int] = None


@dataclass(frozen=True)
class SpectraConfig:
    """``[spectra]``: spectra.analyse on every packing."""
    solver: str = "auto"        # one of spectra.SOLVERS
    bins: int = 50
    nev: Optional[int] = None


#: ``[quartic] modes = "band"``: every mode of the quartic band (the paper's <delta*>)
WHOLE_BAND = "band"


@dataclass(frozen=True)
class QuarticConfig:
    """``[quartic]``: analysis.quartic.analyse at quartic_dphi (delta in b_s sqrt(m)).

    modes: the lowest `modes` modes of the quartic band, or "band" (:data:`WHOLE_BAND`) for
    every mode of it; above_band: the first modes above the band."""
    modes: object = 3           # int >= 0 or "band"
    above_band: int = 2
    per_decade: int = 2
    delta_min: float = 1e-9
    delta_max: float = 1e-1
    free: bool = True

    def band_modes(self, n_quartic):
        """How many modes of a quartic band of n_quartic modes are analysed."""
        n_quartic = max(int(n_quartic), 0)
        return n_quartic if self.modes == WHOLE_BAND else min(int(self.modes), n_quartic)

    @property
    def wanted(self):
        """Whether any band mode is analysed (modes = 0 switches the analysis off)."""
        return self.modes == WHOLE_BAND or int(self.modes) > 0


@dataclass(frozen=True)
class FitsConfig:
    """``[fits]``: the scaling fits over alpha_min < alpha - 1 <= alpha_max (aspect ratios
    compared with a tolerance, studies.fits.ALPHA_ATOL), and the compression range
    dphi_min <= dphi <= dphi_max of the fits in dphi (omega_1, delta*); None: the paper's
    range of that dimension (studies.fits.PAPER_DPHI_RANGE: Figs. 9b, 10b)."""
    alpha_max: float = 0.5
    alpha_min: float = 0.0
    dphi_min: Optional[float] = None
    dphi_max: Optional[float] = None


@dataclass(frozen=True)
class StudyConfig:
    """A study file: ``series[0]`` is the main series ([study]), then the [[series]]."""
    name: str
    description: str
    spectra: SpectraConfig
    quartic: QuarticConfig
    fits: FitsConfig
    series: List[Series]

    def as_dict(self) -> dict:
        """The configuration as nested dicts and lists keyed by the TOML keys."""
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------------- the schema

def _defaults(cls):
    return {f.name: f.default for f in dataclasses.fields(cls)}


# TOML key: default (None: derived from the other keys)
_SERIES_KEYS = {
    "dims": [2], "N": [64], "alpha": [1.05], "dphi": [1e-6], "samples": 1, "seed0": 1,
    "variants": None, "quartic": True, "quartic_dphi": None, "label": "",
    "quartic_spread": None,
}
#: series keys added after the configuration digest was fixed: they enter it only when given
_LATER_SERIES_KEYS = ("quartic_spread",)

_VARIANT_KEYS = {"label": None, "contact": "pw", "minimizer": "auto", "vtol": 1e-16,
                 "ktol": 1e-20, "stop": "floor", "inertia_scale": 1.0, "protocol": "paper"}

#: variant keys added after study digests were first stored in OUT.parts manifests: left out
#: of config_digest while they have this default, so that a file not using them keeps its digest
_DIGEST_NEUTRAL_VARIANT_KEYS = {"stop": "floor", "inertia_scale": 1.0, "protocol": "paper"}

_SPECTRA_KEYS = _defaults(SpectraConfig)

_QUARTIC_KEYS = _defaults(QuarticConfig)

_FIT_KEYS = _defaults(FitsConfig)

_TOP_KEYS = {"name", "description", "study", "spectra", "quartic", "fits", "series"}


def _err(where, msg):
    raise StudyError(f"{where}: {msg}")


def _alternatives(names, quote=False):
    """'a, b or c' (quote: "'a' or 'b'")."""
    names = [repr(n) if quote else str(n) for n in names]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def _num(where, v, lo=None, hi=None, lo_open=False, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _err(where, f"must be a number, got {v!r}")
    if integer and not isinstance(v, int):
        _err(where, f"must be an integer, got {v!r}")
    if not math.isfinite(v):
        _err(where, f"must be finite, got {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        _err(where, f"must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
    if hi is not None and v >= hi:
        _err(where, f"must be < {hi:g}, got {v!r}")
    return v

def _list(where, v):
    if not isinstance(v, list):
        v = [v]
    if not v:
        _err(where, "must not be empty")
    return v

def _check_keys(where, table, allowed):
    if not isinstance(table, dict):
        _err(where, f"must be a table, got {type(table).__name__}")
    bad = sorted(set(table) - set(allowed))
    if bad:
        _err(where, f"unknown key{'s' if len(bad) > 1 else ''} {', '.join(bad)} "
                    f"(allowed: {', '.join(sorted(allowed))})")

def _variant(where, v):
    _check_keys(where, v, _VARIANT_KEYS)
    out = dict(_VARIANT_KEYS)
    out.update(v)
    if out["contact"] not in CONTACT_MODELS:
        _err(f"{where}.contact", f"must be {_alternatives(CONTACT_MODELS, quote=True)}, got "
                                 f"{out['contact']!r}")
    if out["minimizer"] not in PROTOCOL_MINIMIZERS:
        _err(f"{where}.minimizer", f"must be one of {', '.join(PROTOCOL_MINIMIZERS)}, got "
                                   f"{out['minimizer']!r}")
    if out["stop"] not in STOP_RULES:
        _err(f"{where}.stop", f"must be {_alternatives(STOP_RULES, quote=True)}, got "
                              f"{out['stop']!r}")
    if out["stop"] == "vtol" and out["minimizer"] not in VTOL_MINIMIZERS:
        _err(f"{where}.stop", f"'vtol' (the paper's V_tol rule on FIRE steps) needs minimizer "
                              f"{_alternatives(VTOL_MINIMIZERS)}, got {out['minimizer']!r}")
    _num(f"{where}.vtol", out["vtol"], 0, lo_open=True)
    _num(f"{where}.ktol", out["ktol"], 0, lo_open=True)
    out["vtol"], out["ktol"] = float(out["vtol"]), float(out["ktol"])
    if out["inertia_scale"] != INERTIA_ALPHA:
        if isinstance(out["inertia_scale"], str):
            _err(f"{where}.inertia_scale", f"must be a positive number or {INERTIA_ALPHA!r}, "
                                           f"got {out['inertia_scale']!r}")
        out["inertia_scale"] = float(_num(f"{where}.inertia_scale", out["inertia_scale"], 0,
                                          lo_open=True))
    if out["protocol"] not in PROTOCOLS:
        _err(f"{where}.protocol", f"must be {_alternatives(PROTOCOLS, quote=True)}, got "
                                  f"{out['protocol']!r}")
    if out["label"] is None:
        lab = out["contact"].upper()
        if out["minimizer"] == "md":
            lab += f" MD K_tol={out['ktol']:.0e}"
        else:
            lab += f" {out['minimizer']} V_tol={out['vtol']:.0e}"
        if out["inertia_scale"] != 1.0:
            lab += f" I x {out['inertia_scale']}"
        if out["protocol"] != "paper":
            lab += f" {out['protocol']}"
        out["label"] = lab
    elif not isinstance(out["label"], str):
        _err(f"{where}.label", "must be a string")
    return Variant(**out)

def _series(where, s, base):
    _check_keys(where, s, set(_SERIES_KEYS) | {"name"})
    out = dict(base)
    out.update({k: v for k, v in s.items()})
    dims = [_num(f"{where}.dims", d, integer=True) for d in _list(f"{where}.dims", out["dims"])]
    for d in dims:
        if d not in (2, 3):
            _err(f"{where}.dims", f"must be 2 or 3, got {d}")
    Ns = [_num(f"{where}.N", n, 4, integer=True) for n in _list(f"{where}.N", out["N"])]
    alphas = [float(_num(f"{where}.alpha", a, 1.0)) for a in _list(f"{where}.alpha",
                                                                     out["alpha"])]
    dphis = [float(_num(f"{where}.dphi", x, 0.0, 0.5, lo_open=True))
             for x in _list(f"{where}.dphi", out["dphi"])]
    samples = _num(f"{where}.samples", out["samples"], 1, integer=True)
    seed0 = _num(f"{where}.seed0", out["seed0"], 0, integer=True)
    variants = out["variants"] if out["variants"] is not None else [{}]
    if not isinstance(variants, list) or not variants:
        _err(f"{where}.variants", "must be a non-empty array of tables")
    variants = [_variant(f"{where}.variants[{k}]", v) for k, v in enumerate(variants)]
    if not isinstance(out["quartic"], bool):
        _err(f"{where}.quartic", "must be true or false")
    qd = out["quartic_dphi"]
    if qd is None:
        qd = [min(dphis)]
    qd = [float(_num(f"{where}.quartic_dphi", x, 0.0, 0.5)) for x in _list(
        f"{where}.quartic_dphi", qd)]
    for x in qd:
        if x != 0.0 and not any(math.isclose(x, d, rel_tol=1e-9) for d in dphis):
            _err(f"{where}.quartic_dphi", f"{x:g} is not one of the dphi (or 0 = onset)")
    if not isinstance(out.get("label", ""), str):
        _err(f"{where}.label", "must be a string")
    spread = out["quartic_spread"]
    if spread is not None:
        spread = int(_num(f"{where}.quartic_spread", spread, 1, integer=True))
    return Series(name=out["name"], label=out.get("label", ""), dims=sorted(set(dims)),
                  N=sorted(set(Ns)), alpha=sorted(set(alphas)), dphi=sorted(set(dphis)),
                  samples=int(samples), seed0=int(seed0), variants=variants,
                  quartic=out["quartic"], quartic_dphi=sorted(set(qd)), quartic_spread=spread)

def parse_config(text, where="config") -> StudyConfig:
    """The study configuration (defaults filled in) from TOML text; StudyError if bad."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        _err(where, f"invalid TOML: {e}")
    _check_keys(where, raw, _TOP_KEYS)
    name = raw.get("name", "study")
    if not isinstance(name, str) or not name or "/" in name:
        _err(f"{where}: name", "must be a non-empty string without '/'")
    tables = {}
    for sec, keys in (("spectra", _SPECTRA_KEYS), ("quartic", _QUARTIC_KEYS),
                      ("fits", _FIT_KEYS)):
        t = raw.get(sec, {})
        _check_keys(f"{where}: [{sec}]", t, keys)
        d = dict(keys)
        d.update(t)
        tables[sec] = d
    sp = SpectraConfig(**tables["spectra"])
    if sp.solver not in SOLVERS:
        _err(f"{where}: spectra.solver", f"must be {_alternatives(SOLVERS)}, got {sp.solver!r}")
    _num(f"{where}: spectra.bins", sp.bins, 5, integer=True)
    if sp.nev is not None:
        _num(f"{where}: spectra.nev", sp.nev, 1, integer=True)
    q = QuarticConfig(**tables["quartic"])
    if q.modes != WHOLE_BAND:
        if isinstance(q.modes, str):
            _err(f"{where}: quartic.modes", f"must be an integer >= 0 or {WHOLE_BAND!r} (the "
                                            f"whole quartic band), got {q.modes!r}")
        _num(f"{where}: quartic.modes", q.modes, 0, integer=True)
    _num(f"{where}: quartic.above_band", q.above_band, 0, integer=True)
    _num(f"{where}: quartic.per_decade", q.per_decade, 1, integer=True)
    _num(f"{where}: quartic.delta_min", q.delta_min, 0, lo_open=True)
    _num(f"{where}: quartic.delta_max", q.delta_max, q.delta_min, lo_open=True)
    if not isinstance(q.free, bool):
        _err(f"{where}: quartic.free", "must be true or false")
    f = FitsConfig(**tables["fits"])
    _num(f"{where}: fits.alpha_max", f.alpha_max, 0, lo_open=True)
    _num(f"{where}: fits.alpha_min", f.alpha_min, 0)
    if f.alpha_min >= f.alpha_max:
        _err(f"{where}: fits", f"alpha_min must be < alpha_max, got {f.alpha_min!r} >= "
                               f"{f.alpha_max!r}")
    for key in ("dphi_min", "dphi_max"):
        if getattr(f, key) is not None:
            _num(f"{where}: fits.{key}", getattr(f, key), 0, lo_open=True)
    if f.dphi_min is not None and f.dphi_max is not None and f.dphi_min > f.dphi_max:
        _err(f"{where}: fits", f"dphi_min must be <= dphi_max, got {f.dphi_min!r} > "
                               f"{f.dphi_max!r}")
    if "study" not in raw:
        _err(where, "a [study] table is needed (dims, N, alpha, dphi, samples, ...)")
    base = dict(_SERIES_KEYS)
    main = dict(raw["study"]) if isinstance(raw["study"], dict) else raw["study"]
    _check_keys(f"{where}: [study]", main, _SERIES_KEYS)
    series = [_series(f"{where}: [study]", dict(main, name="main"), base)]
    extra = raw.get("series", [])
    if not isinstance(extra, list):
        _err(f"{where}: series", "must be an array of tables ([[series]])")
    names = {"main"}
    for k, s in enumerate(extra):
        w = f"{where}: [[series]] #{k + 1}"
        if not isinstance(s, dict) or not isinstance(s.get("name"), str) or not s["name"] \
                or "/" in s["name"]:
            _err(w, "needs a name (a non-empty string without '/')")
        if s["name"] in names:
            _err(w, f"duplicate series name {s['name']!r}")
        names.add(s["name"])
        series.append(_series(w, s, base))
    return StudyConfig(name=name, description=str(raw.get("description", "")), spectra=sp,
                       quartic=q, fits=f, series=series)

def load_config(path):
    """(StudyConfig, TOML text) of a study file; StudyError (one line) if missing or bad."""
    if not os.path.isfile(path):
        _err(path, "no such study file")
    try:
        with open(path, "rb") as fh:
            text = fh.read().decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        _err(path, f"cannot read: {e}")
    cfg = parse_config(text, where=path)
    check_sizes(cfg)
    return cfg, text

@dataclass
class Task:
    """One (series, dim, N, alpha, variant, seed) of a study: one jamming run and its ladder."""
    index: int
    series: str
    dim: int
    N: int
    alpha: float
    variant: Variant
    variant_index: int
    seed: int
    dphi: list
    quartic: bool
    quartic_dphi: list
    quartic_spread: Optional[int] = None

    @property
    def name(self):
        return (f"{self.series}/d{self.dim}_N{self.N}_a{self.alpha:.6g}_v{self.variant_index}"
                f"_s{self.seed}")

def expand_tasks(cfg: StudyConfig) -> List[Task]:
    """Every task of the study, seed-major: the first sample of everything comes first, so a
    study stopped early has covered all aspect ratios and series."""
    rows = []
    for si, s in enumerate(cfg.series):
        for k in range(s.samples):
            for dim in s.dims:
                for N in s.N:
                    for alpha in s.alpha:
                        for vi, v in enumerate(s.variants):
                            rows.append((k, si, dim, N, alpha, vi, s, v))
    rows.sort(key=lambda r: r[:6])
    tasks = []
    for i, (k, si, dim, N, alpha, vi, s, v) in enumerate(rows):
        tasks.append(Task(i, s.name, dim, N, alpha, v, vi, s.seed0 + k, s.dphi, s.quartic,
                          s.quartic_dphi, s.quartic_spread))
    return tasks

def check_sizes(cfg: StudyConfig):
    """Every (dim, N, alpha) must fit its periodic box at the onset density (4 A_max <= L):
    StudyError before any work otherwise."""
    for s in cfg.series:
        for dim in s.dims:
            for N in s.N:
                for alpha in s.alpha:
                    try:
                        random_packing(N, dim, alpha, 0.9 if dim == 2 else 0.7, seed=1)
                    except ValueError as e:
                        raise StudyError(f"series {s.name}: dim={dim} N={N} alpha={alpha:g} "
                                         f"is too small for its box ({e})") from None

def config_digest(cfg: StudyConfig):
    """Digest of what determines the tasks and their results (not [fits] or description):
    sha256 of the JSON of :meth:`StudyConfig.as_dict` (sorted keys), the manifest of
    OUT.parts/ holds it, so it must not change for a given study file: keys added later enter
    it only when the file gives them (series: _LATER_SERIES_KEYS when not None; variants:
    _DIGEST_NEUTRAL_VARIANT_KEYS when not at their default)."""
    keep = {k: v for k, v in cfg.as_dict().items() if k not in ("fits", "description")}
    keep["series"] = [{k: v for k, v in s.items() if k not in _LATER_SERIES_KEYS or v is not None}
                      for s in keep["series"]]
    for s in keep["series"]:
        for v in s["variants"]:
            for k, default in _DIGEST_NEUTRAL_VARIANT_KEYS.items():
                if v.get(k) == default:
                    del v[k]
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()


def estimate_study(cfg: StudyConfig) -> float:
    """study: its largest task (one rank does one task at a time): jam + spectra (+ the
    eigenvectors and the quartic response when the task has quartic)."""
    worst = 0.0
    sp = cfg.spectra
    for s in cfg.series:
        for dim in s.dims:
            for N in s.N:
                n = N * dof_per_particle(dim)
                solver = sp.solver if sp.solver != "auto" else choose_solver(n, sp.nev)
                m = memory.estimate_modes(N, dim, solver, sp.nev, "all", vectors=s.quartic)
                need = max(memory.estimate_pack(N, dim, len(s.dphi)), m)
                if s.quartic:
                    # "band": at most every rotational mode, N (d_f - d)
                    nb = s.quartic_spread or cfg.quartic.band_modes(
                        N * (dof_per_particle(dim) - dim))
                    need = max(need, m + memory.estimate_quartic(N, dim, nb))
                worst = max(worst, need)
    return worst
