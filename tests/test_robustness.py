"""Robustness (issue 7): bad input x every subcommand, faults, determinism, edge cases, limits.

The bad-input matrix is table driven: :func:`bad_input_cases` lists (subcommand, problem,
arguments, expected exit status) for every subcommand; each case must end with exit status 2
(usage / input) or 1 (runtime), exactly one line on stderr naming the problem, no traceback and
no output file (nor a temporary one) left behind.  Inputs a careful user may legitimately give
(integer arrays, non-unit orientations, A = B) are in the table with status 0.
`benchmarks/robustness.py` runs the same tables and writes the counts to docs/robustness.md.
"""
from __future__ import annotations

import contextlib
import io
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import List, Optional

import h5py
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = sys.executable


def env():
    e = dict(os.environ)
    e.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
             NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
             OMPI_MCA_rmaps_base_oversubscribe="1")
    e["PYTHONPATH"] = os.path.join(ROOT, "src") + os.pathsep + e.get("PYTHONPATH", "")
    return e


# ------------------------------------------------------------------------------ fixtures

N_GOOD = 24


def _good_arrays(dim=2, seed=3):
    from ellipslepc.core.packing import random_packing
    pk = random_packing(N_GOOD, dim, 1.5, 0.8 if dim == 2 else 0.5, seed=seed, ratio=1.4 if dim == 2 else 1.0,
                        large_fraction=1 / 3)
    return pk


def write_raw(path, arrays, attrs=None, group="g"):
    """A hand-made packing file: datasets as given (None: left out), attrs on the group."""
    with h5py.File(path, "w") as f:
        g = f.create_group(group) if group else f
        for k, v in arrays.items():
            if v is None:
                continue
            if isinstance(v, str) and v == "GROUP":
                g.create_group(k)
            else:
                g[k] = v
        g.attrs["format"] = "ellipslepc-packing"
        for k, v in (attrs or {}).items():
            g.attrs[k] = v


@dataclass
class Fixtures:
    d: str
    good: str          # one packing group /g, 2D, N = 16
    good3: str         # 3D
    two: str           # two packings
    modes: str         # modes of `good` with --vectors
    modes_novec: str   # modes of `good` without vectors
    modes_other: str   # modes of another packing (digest mismatch)
    arrays: dict = field(default_factory=dict)


def build_fixtures(d) -> Fixtures:
    from ellipslepc.cli import main
    from ellipslepc.io import write_packings
    os.makedirs(d, exist_ok=True)
    pk = _good_arrays(2)
    good = os.path.join(d, "good.h5")
    write_packings(good, {"/g": pk}, overwrite=True)
    good3 = os.path.join(d, "good3.h5")
    write_packings(good3, {"/g": _good_arrays(3)}, overwrite=True)
    two = os.path.join(d, "two.h5")
    write_packings(two, {"/a": pk, "/b": _good_arrays(2, seed=4)}, overwrite=True)
    other = os.path.join(d, "other.h5")
    write_packings(other, {"/g": _good_arrays(2, seed=5)}, overwrite=True)
    fx = Fixtures(d, good, good3, two, os.path.join(d, "modes.h5"),
                  os.path.join(d, "modes_novec.h5"), os.path.join(d, "modes_other.h5"))
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        for src, out, extra in ((good, fx.modes, ["--vectors"]), (good, fx.modes_novec, []),
                                (other, fx.modes_other, ["--vectors"])):
            if not os.path.exists(out):
                assert main(["modes", src, "--out", out, "--quiet", *extra]) == 0
    fx.arrays = {k: np.asarray(getattr(pk, k)) for k in
                 ("position", "orientation", "semi_axes", "box", "mass", "inertia")}
    return fx


# ------------------------------------------------------------------------------ bad packings

def _mod(name, **changes):
    return name, changes


def packing_corruptions(fx):
    """(problem, maker(path) -> None, expected status, needle).  Makers write a file at path."""
    a = fx.arrays
    n = a["position"].shape[0]

    def arrays(**ch):
        out = {k: v.copy() for k, v in a.items()}
        for k, v in ch.items():
            out[k] = v
        return out

    def raw(ch=None, attrs=None):
        return lambda p: write_raw(p, arrays(**(ch or {})), attrs)

    def bytes_(b):
        def make(p):
            with open(p, "wb") as fh:
                fh.write(b)
        return make

    def truncated(frac=None, nbytes=None):
        def make(p):
            data = open(fx.good, "rb").read()
            k = nbytes if nbytes is not None else int(len(data) * frac)
            with open(p, "wb") as fh:
                fh.write(data[:k])
        return make

    def with_nan(name, idx, value=np.nan):
        v = a[name].copy()
        v[idx] = value
        return v

    def empty_hdf5(p):
        with h5py.File(p, "w"):
            pass

    sa = a["semi_axes"]
    cases = [
        ("missing file", None, 2, "does not exist"),
        ("directory, not a file", lambda p: os.makedirs(p), 2, None),
        ("empty file (0 bytes)", bytes_(b""), 2, "HDF5"),
        ("not HDF5 (text)", bytes_(b"position,orientation\n1,2\n" * 50), 2, "HDF5"),
        ("not HDF5 (HDF5 signature only)", bytes_(b"\x89HDF\r\n\x1a\n" + b"\0" * 600), 2, None),
        ("truncated to 100 bytes", truncated(nbytes=100), 2, None),
        ("truncated to 2 kB", truncated(nbytes=2048), 2, None),
        ("truncated to 50 %", truncated(0.5), 2, None),
        ("truncated to 90 %", truncated(0.9), 2, None),
        ("HDF5 without packings", empty_hdf5, 2, "packing"),
    ]
    for name in ("position", "orientation", "semi_axes", "box"):
        cases.append((f"{name} missing", raw({name: None}), 2, name))
    cases += [
        ("no datasets at all, format attr only", lambda p: write_raw(p, {}), 2, None),
        ("position is a group", raw({"position": "GROUP"}), 2, "position"),
        ("position shape (N, 4)", raw({"position": np.zeros((n, 4))}), 2, "position"),
        ("position 1-D", raw({"position": np.zeros(n)}), 2, "position"),
        ("position scalar", raw({"position": 1.0}), 2, "position"),
        ("N = 0", raw({"position": np.zeros((0, 2)), "orientation": np.zeros((0, 2)),
                       "semi_axes": np.zeros((0, 2)), "mass": np.zeros(0),
                       "inertia": np.zeros(0)}), 2, "position"),
        ("orientation shape (N, 3) in 2D", raw({"orientation": np.ones((n, 3))}), 2, "orientation"),
        ("orientation one row short", raw({"orientation": a["orientation"][:-1]}), 2, "orientation"),
        ("semi_axes shape (N, 3)", raw({"semi_axes": np.ones((n, 3))}), 2, "semi_axes"),
        ("semi_axes shape (N, 1)", raw({"semi_axes": sa[:, :1]}), 2, "semi_axes"),
        ("semi_axes transposed", raw({"semi_axes": sa.T.copy()}), 2, "semi_axes"),
        ("box shape (3,) in 2D", raw({"box": np.ones(3) * 10}), 2, "box"),
        ("box scalar", raw({"box": 10.0}), 2, "box"),
        ("mass shape (N+1,)", raw({"mass": np.ones(n + 1)}), 2, "mass"),
        ("inertia shape (N, 2)", raw({"inertia": np.ones((n, 2))}), 2, "inertia"),
        ("position dtype string", raw({"position": np.array([[b"a", b"b"]] * n)}), 2, "dtype"),
        ("box dtype bool", raw({"box": np.array([True, True])}), 2, "box"),
        ("semi_axes dtype complex", raw({"semi_axes": sa.astype(complex)}), 2, "semi_axes"),
        ("position compound dtype", raw({"position": np.zeros(n, dtype=[("x", "f8"), ("y", "f8")])}),
         2, "position"),
        ("position NaN", raw({"position": with_nan("position", (3, 1))}), 2, "position"),
        ("position +inf", raw({"position": with_nan("position", (0, 0), np.inf)}), 2, "position"),
        ("orientation NaN", raw({"orientation": with_nan("orientation", (2, 0))}), 2, "orientation"),
        ("orientation -inf", raw({"orientation": with_nan("orientation", (2, 1), -np.inf)}),
         2, "orientation"),
        ("semi_axes NaN", raw({"semi_axes": with_nan("semi_axes", (1, 0))}), 2, "semi_axes"),
        ("semi_axes inf", raw({"semi_axes": with_nan("semi_axes", (1, 0), np.inf)}), 2, "semi_axes"),
        ("box NaN", raw({"box": with_nan("box", 0)}), 2, "box"),
        ("box inf", raw({"box": with_nan("box", 1, np.inf)}), 2, "box"),
        ("mass NaN", raw({"mass": with_nan("mass", 4)}), 2, "mass"),
        ("inertia inf", raw({"inertia": with_nan("inertia", 4, np.inf)}), 2, "inertia"),
        ("zero orientation", raw({"orientation": with_nan("orientation", 5, 0.0)}), 2,
         "orientation"),
        ("orientation 1e-320 (subnormal)", raw({"orientation": with_nan("orientation", 5, 1e-320)}),
         0, None),
        ("non-unit orientations (x7)", raw({"orientation": a["orientation"] * 7}), 0, None),
        ("semi-axes in the wrong order (A < B)", raw({"semi_axes": sa[:, ::-1].copy()}), 2,
         "semi_axes"),
        ("one particle A < B", raw({"semi_axes": np.r_[sa[:1, ::-1], sa[1:]]}), 2, "semi_axes"),
        ("B = 0", raw({"semi_axes": with_nan("semi_axes", (2, 1), 0.0)}), 2, "semi_axes"),
        ("B < 0", raw({"semi_axes": with_nan("semi_axes", (2, 1), -0.1)}), 2, "semi_axes"),
        ("A = B (disks) accepted", raw({"semi_axes": np.c_[sa[:, 1], sa[:, 1]]}), 0, None),
        ("box too small (< 4 A_max)", raw({"box": np.full(2, 3.9 * sa[:, 0].max())}), 2, "box"),
        ("box zero", raw({"box": np.zeros(2)}), 2, "box"),
        ("box negative", raw({"box": -a["box"]}), 2, "box"),
        ("mass zero", raw({"mass": with_nan("mass", 0, 0.0)}), 2, "mass"),
        ("mass negative", raw({"mass": -a["mass"]}), 2, "mass"),
        ("inertia zero", raw({"inertia": np.zeros(n)}), 2, "inertia"),
        ("integer arrays accepted", raw({"position": np.round(a["position"] * 1e4).astype(np.int64),
                                         "semi_axes": np.round(sa * 1e4).astype(np.int32),
                                         "box": np.round(a["box"] * 1e4).astype(np.int64),
                                         "mass": None, "inertia": None}), 0, None),
        ("two particles at the same centre", raw({"position": np.r_[a["position"][:1],
                                                                   a["position"][:-1]]}),
         2, "same centre"),
        ("two centres 1e-13 apart accepted", raw({"position": np.r_[a["position"][:1] + 1e-13,
                                                                   a["position"][1:]]}), 0, None),
        ("float32 arrays accepted", raw({k: v.astype(np.float32) for k, v in a.items()}), 0, None),
        ("positions outside the box accepted (wrapped)", raw({"position": a["position"] - 3 * a["box"]}),
         0, None),
        ("attribute dim disagrees", raw(attrs={"dim": 3}), 2, "dim"),
        ("attribute N disagrees", raw(attrs={"N": n + 1}), 2, "N"),
        ("format attribute wrong", raw(attrs={"format": "something-else"}), 2, "format"),
        ("format_version 99", raw(attrs={"format_version": 99}), 2, "format_version"),
        ("contact_model unknown", raw(attrs={"contact_model": "xx"}), 2, "contact_model"),
        ("seed not an integer", raw(attrs={"seed": 1.5}), 2, "seed"),
        ("phi_J infinite", raw(attrs={"phi_J": np.inf}), 2, "phi_J"),
    ]
    return cases


# ------------------------------------------------------------------------------ the matrix

@dataclass
class Case:
    cmd: str
    name: str
    args: List[str]
    rc: int                       # expected exit status
    needle: Optional[str] = None  # expected in the one stderr line
    outputs: List[str] = field(default_factory=list)   # must not exist afterwards unless rc == 0
    setup: Optional[object] = None    # callable(path) making the input file
    input: Optional[str] = None
    xfail: Optional[str] = None       # reason: a known problem in a module we do not own
    timeout: float = 60.0             # a bad input must be refused quickly


FILE_COMMANDS = ("info", "relax", "matrix", "modes", "quartic", "export")


def _file_args(cmd, path, out, fx):
    if cmd == "info":
        return ["info", path], []
    if cmd == "relax":
        return ["relax", path, "--out", out, "--ftol", "1e-9"], [out]
    if cmd == "matrix":
        return ["matrix", path, "--out", out + ".npz"], [out + ".npz"]
    if cmd == "modes":
        return ["modes", path, "--out", out, "--quiet", "--quantities", "m"], [out]
    if cmd == "quartic":
        return ["quartic", path, "--modes-file", fx.modes, "--out", out, "--quiet",
                "--modes", "3", "--deltas", "1e-4", "--network", "fixed"], [out]
    if cmd == "export":
        return ["export", path, "--out", out + ".xyz"], [out + ".xyz"]
    raise KeyError(cmd)


# Known problems in modules this suite does not own (listed in docs/robustness.md): the case
# is still run and counted; it is reported as "pinned" instead of failing the suite.
KNOWN = {}


def known(cmd, name):
    return KNOWN.get((cmd, name))


def bad_input_cases(fx) -> List[Case]:
    d = fx.d
    cases: List[Case] = []
    # 1. every corrupt packing file x every command that reads packing files
    for k, (problem, maker, rc, needle) in enumerate(packing_corruptions(fx)):
        for cmd in FILE_COMMANDS:
            if rc == 0 and cmd not in ("info", "matrix"):
                continue   # accepted inputs: a cheap command is enough
            if cmd == "export" and problem == "two particles at the same centre":
                continue   # export draws particles, it evaluates no contact: valid input there
            path = os.path.join(d, f"in{k:03d}_{cmd}.h5")
            out = os.path.join(d, f"out{k:03d}_{cmd}.h5")
            args, outs = _file_args(cmd, path, out, fx)
            cases.append(Case(cmd, problem, args, rc, needle, outs, setup=maker, input=path,
                              xfail=known(cmd, problem)))
    o = lambda name: os.path.join(d, name)  # noqa: E731
    nodir = os.path.join(d, "no", "such", "dir")
    ro = "/proc/sys" if not os.access("/proc/sys", os.W_OK) else None

    def add(cmd, name, args, rc=2, needle=None, outs=(), **kw):
        cases.append(Case(cmd, name, list(args), rc, needle, list(outs),
                          xfail=known(cmd, name), **kw))

    # 2. arguments, per subcommand
    P = o("pk.h5")
    pack = lambda *a: ["pack", "--n", "16", "--out", P, "--quiet", *a]  # noqa: E731
    for name, extra, needle in [
        ("--n 0", ["--n", "0"], "--n"), ("--n 1", ["--n", "1"], "--n"),
        ("--n not a number", ["--n", "x"], "--n"), ("--n 3 (box too small)", ["--n", "3"], "box"),
        ("--alpha 0.5", ["--alpha", "0.5"], "alpha"), ("--alpha nan", ["--alpha", "nan"], "alpha"),
        ("--alpha inf", ["--alpha", "inf"], "alpha"), ("--alpha -2", ["--alpha", "-2"], "alpha"),
        ("--dphi 0", ["--dphi", "0"], "dphi"), ("--dphi 0.5", ["--dphi", "0.5"], "dphi"),
        ("--dphi -1e-6", ["--dphi=-1e-6"], "dphi"), ("--dphi nan", ["--dphi", "nan"], "dphi"),
        ("--dim 4", ["--dim", "4"], "dim"), ("--dim 1", ["--dim", "1"], "dim"),
        ("--seeds 5-1", ["--seeds", "5-1"], "seeds"), ("--seeds abc", ["--seeds", "abc"], "seeds"),
        ("--seeds ,", ["--seeds", ","], "seeds"), ("--seed 1.5", ["--seed", "1.5"], "seed"),
        ("--seed -1", ["--seed=-1"], "seed"),
        ("--contact xx", ["--contact", "xx"], "contact"),
        ("--minimizer xx", ["--minimizer", "xx"], "minimizer"),
        ("--vtol 0", ["--vtol", "0"], "vtol"), ("--vtol -1", ["--vtol=-1"], "vtol"),
        ("--ktol 0", ["--ktol", "0"], "ktol"), ("--ktol -1", ["--ktol=-1"], "ktol"),
        ("--ratio 0", ["--ratio", "0"], "ratio"), ("--ratio -1.4", ["--ratio=-1.4"], "ratio"),
        ("--ratio 0.5 (< 1)", ["--ratio", "0.5"], "ratio"),
        ("--large-fraction 2", ["--large-fraction", "2"], "large"),
        ("--large-fraction -0.1", ["--large-fraction=-0.1"], "large"),
        ("unknown option", ["--bogus"], "bogus"),
    ]:
        add("pack", name, pack(*extra), 2, needle, [P, P + ".parts"])
    add("pack", "--n 10**10 (too large for memory)", pack("--n", "10000000000"), (1, 2), "memory",
        [P, P + ".parts"])
    add("pack", "--out missing", ["pack", "--n", "16"], 2, "--out")
    add("pack", "--out directory missing", ["pack", "--n", "16", "--out", os.path.join(nodir, "p.h5")],
        2, "does not exist")
    add("pack", "--out exists", ["pack", "--n", "16", "--out", fx.good], 2, "exists")

    R = o("rl.h5")
    for name, extra, needle in [
        ("--ftol 0", ["--ftol", "0"], "ftol"), ("--ftol -1", ["--ftol=-1"], "ftol"),
        ("--ftol nan", ["--ftol", "nan"], "ftol"), ("--minimizer xx", ["--minimizer", "xx"], "minimizer"),
        ("--contact xx", ["--contact", "xx"], "contact"), ("--ktol -1", ["--ktol=-1"], "ktol"),
    ]:
        add("relax", name, ["relax", fx.good, "--out", R, *extra], 2, needle, [R])
    add("relax", "--out missing", ["relax", fx.good], 2, "--out")
    add("relax", "no input file", ["relax", "--out", R], 2, "file", [R])

    add("info", "--contact xx", ["info", fx.good, "--contact", "xx"], 2, "contact")
    add("info", "no input file", ["info"], 2, "file")
    add("info", "two input files", ["info", fx.good, fx.good], 2, "unrecognized")

    Mx = o("mx.npz")
    for name, extra, needle in [
        ("--which X", ["--which", "X"], "which"), ("--group missing", ["--group", "/nope"], "nope"),
        ("--contact xx", ["--contact", "xx"], "contact"),
    ]:
        add("matrix", name, ["matrix", fx.good, "--out", Mx, *extra], 2, needle, [Mx])
    add("matrix", "--out suffix .txt", ["matrix", fx.good, "--out", o("m.txt")], 2, "suffix",
        [o("m.txt")])
    add("matrix", "two packings, no --group", ["matrix", fx.two, "--out", Mx], 2, "group", [Mx])

    Mo = o("mo.h5")
    for name, extra, needle in [
        ("--nev 0", ["--nev", "0"], "nev"), ("--nev -3", ["--nev=-3"], "nev"),
        ("--nev larger than n", ["--nev", "100000"], "nev"), ("--nev x", ["--nev", "x"], "nev"),
        ("--bins 2", ["--bins", "2"], "bins"), ("--bins x", ["--bins", "x"], "bins"),
        ("--solver xx", ["--solver", "xx"], "solver"),
        ("--quantities xx", ["--quantities", "xx"], "quantities"),
        ("--group missing", ["--group", "/nope"], "nope"), ("--contact xx", ["--contact", "xx"], "contact"),
    ]:
        add("modes", name, ["modes", fx.good, "--out", Mo, "--quiet", *extra], 2, needle, [Mo])
    add("modes", "--out suffix .txt", ["modes", fx.good, "--out", o("mo.txt")], 2, "h5", [o("mo.txt")])

    Q = o("q.h5")
    qa = lambda *a, modes=fx.modes: ["quartic", fx.good, "--modes-file", modes, "--out", Q,  # noqa: E731
                                     "--quiet", "--network", "fixed", *a]
    notpk = o("text.h5")
    with open(notpk, "w") as fh:
        fh.write("not hdf5\n" * 40)
    trunc = o("modes_trunc.h5")
    with open(fx.modes, "rb") as fh:
        data = fh.read()
    with open(trunc, "wb") as fh:
        fh.write(data[: len(data) // 2])
    for name, extra, needle, modes in [
        ("--modes-file missing", [], "does not exist", o("nope.h5")),
        ("--modes-file not HDF5", [], "HDF5", notpk),
        ("--modes-file truncated", [], None, trunc),
        ("--modes-file is a packing file", [], "format", fx.good),
        ("--modes-file without eigenvectors", [], "vectors", fx.modes_novec),
        ("--modes-file of another packing", [], None, fx.modes_other),
        ("--modes garbage", ["--modes", "x"], "modes", fx.modes),
        ("--modes 5-1", ["--modes", "5-1"], "modes", fx.modes),
        ("--modes index out of range", ["--modes", "99999"], "99999", fx.modes),
        ("--modes -1", ["--modes=-1"], "-1", fx.modes),
        ("--deltas 0", ["--deltas", "0"], "deltas", fx.modes),
        ("--deltas -1", ["--deltas=-1"], "deltas", fx.modes),
        ("--deltas nan", ["--deltas", "nan"], "deltas", fx.modes),
        ("--deltas inf", ["--deltas", "inf"], "deltas", fx.modes),
        ("--deltas 1:2", ["--deltas", "1:2"], "deltas", fx.modes),
        ("--deltas 1e-3:1e-2:0", ["--deltas", "1e-3:1e-2:0"], "deltas", fx.modes),
        ("--deltas a:b:c", ["--deltas", "a:b:c"], "deltas", fx.modes),
        ("--deltas 1e-3:1e-2:3:4", ["--deltas", "1e-3:1e-2:3:4"], "deltas", fx.modes),
        ("--deltas huge (1e300)", ["--deltas", "1e300"], "delta", fx.modes),
        ("--delta-unit xx", ["--delta-unit", "xx"], "delta-unit", fx.modes),
        ("--network xx", ["--network", "xx"], "network", fx.modes),
        ("--group missing", ["--group", "/nope"], "nope", fx.modes),
    ]:
        add("quartic", name, qa(*extra, modes=modes), 2, needle, [Q])
    add("quartic", "--modes-file not given", ["quartic", fx.good, "--out", Q], 2, "modes-file", [Q])
    add("quartic", "--out suffix .txt", qa()[:5] + [o("q.txt")], 2, "h5", [o("q.txt")])

    # study: configuration files
    S = o("st.h5")

    def toml(name, text):
        path = o(f"study_{len(cases):03d}.toml")
        with open(path, "w") as fh:
            fh.write(text)
        return path

    base = ('name = "t"\n[study]\ndims = [2]\nN = [12]\nalpha = [1.5]\ndphi = [1e-4]\n'
            'samples = 1\nquartic_dphi = [1e-4]\n')
    for name, text, needle in [
        ("empty file", "", None),
        ("not TOML", "this is = = not toml [[[\n", None),
        ("binary garbage", "\x00\x01\x02\xff", None),
        ("name with '/'", base.replace('"t"', '"a/b"'), "name"),
        ("unknown key", base + "bogus = 1\n", "bogus"),
        ("unknown table", base + "[bogus]\nx = 1\n", "bogus"),
        ("dims = [4]", base.replace("dims = [2]", "dims = [4]"), "dims"),
        ("N = [1]", base.replace("N = [12]", "N = [1]"), "N"),
        ("N = [3] (box too small)", base.replace("N = [12]", "N = [3]"), None),
        ("N = ['x']", base.replace("N = [12]", 'N = ["x"]'), "N"),
        ("N = [12.5]", base.replace("N = [12]", "N = [12.5]"), "N"),
        ("alpha = [0.5]", base.replace("alpha = [1.5]", "alpha = [0.5]"), "alpha"),
        ("alpha = [nan]", base.replace("alpha = [1.5]", "alpha = [nan]"), "alpha"),
        ("alpha = [inf]", base.replace("alpha = [1.5]", "alpha = [inf]"), "alpha"),
        ("dphi = [0]", base.replace("dphi = [1e-4]", "dphi = [0.0]"), "dphi"),
        ("dphi = [-1e-6]", base.replace("dphi = [1e-4]", "dphi = [-1e-6]"), "dphi"),
        ("dphi = [0.7]", base.replace("dphi = [1e-4]", "dphi = [0.7]"), "dphi"),
        ("dphi = []", base.replace("dphi = [1e-4]", "dphi = []"), "dphi"),
        ("samples = 0", base.replace("samples = 1", "samples = 0"), "samples"),
        ("samples = -1", base.replace("samples = 1", "samples = -1"), "samples"),
        ("quartic_dphi not in dphi", base.replace("quartic_dphi = [1e-4]", "quartic_dphi = [1e-2]"),
         None),
        ("[spectra] solver = 'xx'", base + '[spectra]\nsolver = "xx"\n', "solver"),
        ("[spectra] bins = 0", base + "[spectra]\nbins = 0\n", "bins"),
        ("series without name", base + "[[series]]\nN = [12]\n", "name"),
        ("duplicate series", base + '[[series]]\nname = "s"\n[[series]]\nname = "s"\n', "s"),
        ("variant contact 'xx'", base + '[[series]]\nname = "s"\nvariants = [{contact = "xx"}]\n',
         "contact"),
        ("variant vtol = 0", base + '[[series]]\nname = "s"\nvariants = [{vtol = 0.0}]\n', "vtol"),
        ("variant stop 'xx'", base + '[[series]]\nname = "s"\nvariants = [{stop = "xx"}]\n',
         "stop"),
        ("variant stop 'vtol' with md", base + '[[series]]\nname = "s"\nvariants = [{stop = '
         '"vtol", minimizer = "md"}]\n', "needs minimizer"),
    ]:
        path = toml(name, text)
        add("study", f"config: {name}", ["study", path, "--out", S, "--quiet", "--no-figures"], 2,
            needle, [S, S + ".parts"])
    okcfg = toml("ok", base)
    add("study", "config missing", ["study", o("nope.toml"), "--out", S], 2, "nope", [S, S + ".parts"])
    add("study", "config is a directory", ["study", d, "--out", S], 2, None, [S, S + ".parts"])
    add("study", "--max-tasks -1", ["study", okcfg, "--out", S, "--max-tasks=-1"], 2, "max-tasks",
        [S, S + ".parts"])
    add("study", "--max-tasks x", ["study", okcfg, "--out", S, "--max-tasks", "x"], 2, "max-tasks",
        [S, S + ".parts"])
    add("study", "--out directory missing", ["study", okcfg, "--out", os.path.join(nodir, "s.h5")],
        2, "does not exist")

    # figures: results files
    empty = o("empty.h5")
    with h5py.File(empty, "w"):
        pass
    F = o("figs")
    for name, path, needle in [
        ("results missing", o("nope.h5"), "nope"), ("results not HDF5", notpk, "HDF5"),
        ("results empty HDF5", empty, "results"), ("results is a packing file", fx.good, "results"),
        ("results is a modes file", fx.modes, "results"), ("results is a directory", d, None),
        ("results truncated", trunc, None),
    ]:
        add("figures", name, ["figures", path, "--out", F, "--quiet"], 2, needle, [F])

    # 3. outputs: missing directories, unwritable directories, existing files, directories
    outs = {
        "relax": lambda out: ["relax", fx.good, "--out", out],
        "matrix": lambda out: ["matrix", fx.good, "--out", out[:-3] + ".npz"],
        "modes": lambda out: ["modes", fx.good, "--out", out, "--quiet"],
        "quartic": lambda out: qa()[:5] + [out, "--quiet", "--network", "fixed", "--modes", "3",
                                          "--deltas", "1e-4"],
        "random": lambda out: ["random", "--n", "16", "--out", out],
        "pack": lambda out: ["pack", "--n", "16", "--out", out, "--quiet"],
    }
    for cmd, mk in outs.items():
        bad_outs = [("--out directory missing", os.path.join(nodir, "x.h5"), 2, "does not exist"),
                    ("--out parent is a file", os.path.join(fx.good, "x.h5"), 2, None),
                    ("--out exists, no --force", {"matrix": o("exists.h5"),
                                                  "quartic": fx.modes_other}.get(cmd, fx.modes),
                     2, "exists"),
                    ("--out is a directory", o("adir.h5"), 2, None)]
        if ro:
            bad_outs.append(("--out directory not writable", os.path.join(ro, "x.h5"), 2,
                             "writable"))
        if os.path.isdir("/sys/kernel"):
            # root passes access(W_OK) there, but writing fails: a runtime error (1)
            bad_outs.append(("--out on a read-only file system (sysfs)", "/sys/kernel/x.h5", None,
                             None))
        for name, out, rc, needle in bad_outs:
            expect = outs[cmd](out)
            if rc is None:
                rc = (1, 2)
            add(cmd, name, expect, rc, needle, [] if "exists" in name else [out])
    os.makedirs(o("adir.h5"), exist_ok=True)
    os.makedirs(o("adir.npz"), exist_ok=True)
    with open(o("exists.npz"), "wb") as fh:
        fh.write(b"keep")
    return cases


# ------------------------------------------------------------------------------ running

@dataclass
class Result:
    rc: Optional[int]
    out: str
    err: str
    exc: Optional[str] = None   # an exception escaped main(): a traceback for the user
    seconds: float = 0.0
    created: List[str] = field(default_factory=list)


class _Timeout(BaseException):  # not an Exception: main()'s catch-all must not swallow it
    pass


def _listing(d):
    out = set()
    for root, dirs, files in os.walk(d):
        for f in files + dirs:
            out.add(os.path.join(root, f))
    return out


def run_inprocess(case: Case, fx, timeout=None) -> Result:
    """Run ``main(case.args)`` here, with a timeout: a bad input must be refused promptly."""
    from ellipslepc.cli import main
    if case.setup is not None and case.input and not os.path.exists(case.input):
        case.setup(case.input)
    before = _listing(fx.d)
    so, se = io.StringIO(), io.StringIO()
    timeout = timeout or case.timeout

    def alarm(*_):
        raise _Timeout()
    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    t0 = time.perf_counter()
    rc, exc = None, None
    try:
        with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
            rc = main(list(case.args))
    except _Timeout:
        exc = f"still running after {timeout:.0f} s (the bad input was accepted)"
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 1
    except BaseException as e:  # noqa: BLE001 - what a user would see as a traceback
        import traceback
        exc = "".join(traceback.format_exception_only(type(e), e)).strip()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    after = _listing(fx.d)
    created = sorted(p for p in after - before if p != case.input)
    return Result(rc, so.getvalue(), se.getvalue(), exc, time.perf_counter() - t0, created)


def run_subprocess(args, timeout=120, prefix=None, cwd=None) -> Result:
    cmd = (prefix or []) + [PY, "-m", "ellipslepc", *args]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env(), cwd=cwd)
        return Result(p.returncode, p.stdout, p.stderr, None, time.perf_counter() - t0)
    except subprocess.TimeoutExpired as e:
        return Result(None, str(e.stdout or ""), str(e.stderr or ""), "timeout",
                      time.perf_counter() - t0)


def judge(case: Case, r: Result):
    """(ok, why): the contract of a refused input, or success for an accepted one."""
    if r.exc:
        return False, f"exception escaped: {r.exc}"
    want = case.rc if isinstance(case.rc, tuple) else (case.rc,)
    if r.rc not in want:
        return False, f"exit status {r.rc}, expected {case.rc}"
    if case.rc == 0:
        return True, ""
    lines = [ln for ln in r.err.strip().splitlines() if ln.strip()]
    if len(lines) != 1:
        return False, f"{len(lines)} lines on stderr"
    if "Traceback" in r.err:
        return False, "traceback"
    if "internal error" in lines[0]:
        return False, "internal error (an exception main() did not expect: a bug)"
    needles = [case.needle] if case.needle else []
    if needles and case.cmd == "quartic" and case.input is not None:
        # a changed packing no longer matches the modes file made for the original: the digest
        # check may name that first, which is as precise
        needles.append("another packing")
    if needles and not any(n.lower() in lines[0].lower() for n in needles):
        return False, f"message does not name {case.needle!r}"
    left = [p for p in case.outputs if os.path.exists(p) and not os.path.isdir(p)
            or p.endswith(".parts") and os.path.exists(p)]
    left += [p for p in r.created if ".tmp" in os.path.basename(p)]
    left += [p for p in r.created if p.endswith((".h5", ".npz", ".petsc", ".parts", ".png", ".pdf"))]
    if left:
        return False, f"left output behind: {sorted(set(left))}"
    return True, ""


def run_matrix(fx, cases=None, progress=None):
    """Every bad-input case; returns [(case, result, ok, why)]."""
    rows = []
    for c in cases if cases is not None else bad_input_cases(fx):
        r = run_inprocess(c, fx)
        ok, why = judge(c, r)
        rows.append((c, r, ok, why))
        if progress:
            progress(c, r, ok, why)
        for p in r.created:   # keep the directory clean for the next case's listing
            if os.path.isdir(p):
                shutil.rmtree(p, ignore_errors=True)
            elif os.path.exists(p):
                os.remove(p)
    return rows


# ------------------------------------------------------------------------------ tests

@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    return build_fixtures(str(tmp_path_factory.mktemp("robust")))


def test_bad_input_matrix(fx):
    rows = run_matrix(fx)
    bad = [(c, r, why) for c, r, ok, why in rows if not ok and not c.xfail]
    fixed = [(c, why) for c, r, ok, why in rows if ok and c.xfail]
    msg = "\n".join(f"{c.cmd} / {c.name}: {why} :: {r.err.strip()[-300:]!r}" for c, r, why in bad)
    assert not bad, f"{len(bad)} of {len(rows)} bad inputs mishandled:\n{msg}"
    assert len(rows) >= 300
    assert not fixed or print("now fixed:", fixed) is None


def test_pinned_problems_still_present(fx):
    """Each KNOWN problem is pinned: this fails (XPASS-like) once it is fixed, so the entry is removed."""
    cases = [c for c in bad_input_cases(fx) if c.xfail]
    if not cases:
        pytest.skip("nothing pinned: KNOWN is empty")
    rows = run_matrix(fx, cases)
    still = [c.name for c, r, ok, why in rows if not ok]
    if len(still) < len(rows):
        fixed = sorted({f"{c.cmd}: {c.name}" for c, r, ok, why in rows if ok})
        pytest.xfail(f"fixed now, remove from KNOWN: {fixed}")
    assert still


# ------------------------------------------------------------------------------ faults

def _clean(d):
    return [f for f in os.listdir(d) if ".tmp-" in f]


def _ulimit(blocks, args, timeout=120):
    """The command under `ulimit -f blocks` (1 kB blocks): a full disk for this process."""
    shell = f"ulimit -f {blocks}; exec \"$@\""
    return run_subprocess(args, timeout=timeout, prefix=["bash", "-c", shell, "bash"])


def _big_dilute(fx, n=160000, name="big_dilute.h5", phi=0.2):
    """A dilute random packing (160000: about 10 MB; relax has nothing to do on it)."""
    path = os.path.join(fx.d, name)
    if not os.path.exists(path):
        from ellipslepc.io import write_packings
        from ellipslepc.core.packing import random_packing
        write_packings(path, {"/g": random_packing(n, 2, 1.5, phi, seed=1)})
    return path


# (command, args, file-size limit in kB).  Commands that start MPI (relax, pack) need about
# 4 MB of file size for MPI_Init's shared-memory segments: they get 8 MB and a larger output.
FULL_DISK = [
    ("random", lambda fx, out: ["random", "--n", "4000", "--out", out], 4),
    ("relax", lambda fx, out: ["relax", _big_dilute(fx), "--out", out, "--minimizer", "fire"], 8192),
    ("matrix", lambda fx, out: ["matrix", fx.good, "--out", out[:-3] + ".npz"], 4),
    ("modes", lambda fx, out: ["modes", _big_dilute(fx, 400, "modes_big.h5", 0.9), "--out", out,
                               "--vectors", "--quiet"], 8192),
    ("quartic", lambda fx, out: ["quartic", fx.good, "--modes-file", fx.modes, "--out", out,
                                 "--quiet", "--modes", "all", "--deltas", "1e-4",
                                 "--network", "fixed"], 4),
]


def run_full_disk(fx):
    """[(cmd, result, ok, why)] of every writing command under a file-size limit."""
    rows = []
    for cmd, mk, blocks in FULL_DISK:
        d = os.path.join(fx.d, f"full_{cmd}")
        os.makedirs(d, exist_ok=True)
        out = os.path.join(d, "out.h5")
        r = _ulimit(blocks, mk(fx, out))
        lines = r.err.strip().splitlines()
        why = ""
        if r.rc != 1:
            why = f"exit status {r.rc} (SIGXFSZ = -25)"
        elif len(lines) != 1 or "Traceback" in r.err:
            why = f"{len(lines)} lines on stderr"
        elif "too large" not in lines[0].lower():
            why = "message does not say 'File too large'"
        elif os.listdir(d):
            why = f"left {os.listdir(d)}"
        rows.append((cmd, r, not why, why))
        shutil.rmtree(d, ignore_errors=True)
    return rows


FULL_DISK_KNOWN = {}


def test_full_disk_is_one_line_exit_1_nothing_left(fx):
    rows = run_full_disk(fx)
    bad = [(c, why, r.err[-300:]) for c, r, ok, why in rows if not ok and c not in FULL_DISK_KNOWN]
    assert not bad, bad


def _wait_for(pred, timeout, poll=0.02):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return True
        time.sleep(poll)
    return False


def sigterm_during_write(d, n=400000, delays=(0.0, 0.3, 0.6, 1.0, 1.5, 2.5), sig=signal.SIGTERM):
    """`random --force` over an existing file, signalled at several moments (before, during
    and after the write).  Returns [(delay, status, state)] with state 'old', 'new' or a problem."""
    from ellipslepc.io import read_packing
    out = os.path.join(d, f"sig{int(sig)}.h5")
    rows = []
    base = ["random", "--n", str(n), "--phi", "0.5", "--out", out, "--force"]
    first = run_subprocess(base + ["--seed", "1"], timeout=300)
    assert first.rc == 0, first.err
    old = read_packing(out).position.copy()
    for k, delay in enumerate(delays):
        p = subprocess.Popen([PY, "-m", "ellipslepc", *base, "--seed", str(k + 2)], env=env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # wait until the temporary file exists (the write has started), then the delay
        _wait_for(lambda: any(f.startswith(os.path.basename(out) + ".tmp-") for f in os.listdir(d))
                  or p.poll() is not None, 120)
        time.sleep(delay)
        p.send_signal(sig)
        so, se = p.communicate(timeout=120)
        if sig == signal.SIGKILL:
            # a killed writer cannot clean up: its temporary file stays until the next write
            stale = [f for f in os.listdir(d) if ".tmp-" in f]
        else:
            stale = _clean(d)
        try:
            pos = read_packing(out).position
            state = "old" if np.array_equal(pos, old) else "new"
            old = pos.copy()
        except Exception as e:  # noqa: BLE001
            state = f"CORRUPT: {e}"
        if sig != signal.SIGKILL and stale:
            state += f" (left {stale})"
        # -15: the signal came after main() had returned (file written, handlers restored)
        if sig != signal.SIGKILL and p.returncode not in (0, 143, -15):
            state += f" (status {p.returncode}: {se.strip()[-200:]})"
        if sig != signal.SIGKILL and p.returncode == 143 and len(se.strip().splitlines()) != 1:
            state += f" ({len(se.strip().splitlines())} lines)"
        rows.append((delay, p.returncode, state, stale))
    # the next write removes stale temporary files of dead writers
    r = run_subprocess(base + ["--seed", "99"], timeout=300)
    assert r.rc == 0, r.err
    rows.append(("rerun", r.rc, "new" if not _clean(d) else f"left {_clean(d)}", []))
    return rows


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_signal_during_write_keeps_old_or_new_file(tmp_path, sig):
    rows = sigterm_during_write(str(tmp_path), n=200000, delays=(0.0, 0.2, 0.5), sig=sig)
    bad = [r for r in rows if r[2] not in ("old", "new")]
    assert not bad, rows


def test_sigterm_during_modes_leaves_no_partial_file(fx, tmp_path):
    """modes computes, then writes at the end: SIGTERM at any point leaves nothing or the file."""
    out = str(tmp_path / "m.h5")
    p = subprocess.Popen([PY, "-m", "ellipslepc", "modes", fx.two, "--out", out, "--vectors"],
                         env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: p.poll() is not None, 1.0)
    p.send_signal(signal.SIGTERM)
    so, se = p.communicate(timeout=120)
    # 143: our handler ran; -15: the signal came before main() installed it (start-up) or after
    # main() returned and restored the default (shutdown): then the file is absent or complete
    assert p.returncode in (0, 143, -signal.SIGTERM), se
    assert not _clean(str(tmp_path))
    if p.returncode == -signal.SIGTERM and os.path.exists(out):
        from ellipslepc import spectra
        assert list(spectra.read_modes(out)) == ["/a", "/b"]
    if p.returncode == 143:
        assert not os.path.exists(out)
        # one line of report; the per-packing progress lines before it depend on when the
        # signal landed (after both packings were computed, they are both there)
        report = [ln for ln in se.strip().splitlines() if not ln.startswith("[modes r")]
        assert len(report) == 1 and "terminated" in se and "Traceback" not in se, se
    r = run_subprocess(["modes", fx.two, "--out", out, "--vectors", "--quiet", "--force"])
    assert r.rc == 0, r.err
    from ellipslepc import spectra
    assert list(spectra.read_modes(out)) == ["/a", "/b"]


# ------------------------------------------------------------------------------ faults: kill and resume
#
# `study`, `pack --seeds`, `modes` and `quartic` run as subprocesses and are sent SIGTERM or
# SIGKILL at several moments (before the first finished task, after some, near the end); then
# every output is absent or complete and readable, nothing `*.tmp-*` is left after SIGTERM,
# every shard finished before the kill is still there (unchanged), and a rerun of the same
# command finishes without redoing finished tasks and gives what an uninterrupted run gives.
# Each function returns (rows, problems): one row per injected fault, and what went wrong (a
# lost result, a corrupt file, a left-over temporary, a difference): the bench counts both.

FAULT_STUDY = """name = "faults"
[study]
dims = [2]
N = [16]
alpha = [1.05, 1.5, 2.0]
dphi = [1e-5]
samples = 2
quartic = false
"""


def _start(args, cwd=None):
    return subprocess.Popen([PY, "-m", "ellipslepc", *args], env=env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd)


def _tmp_files(*dirs):
    return sorted(f for d in dirs if os.path.isdir(d) for f in os.listdir(d) if ".tmp-" in f)


def _lost_or_rewritten(before, after):
    """Shards finished before a kill that are gone or changed after it ({name: digest} maps)."""
    return sorted(set(before) - set(after)) + sorted(
        f for f in after if f in before and after[f] != before[f])


def _done_shards(parts, prefix):
    """{name: (mtime_ns, size)} of the finished shards (complete files, not temporaries)."""
    if not os.path.isdir(parts):
        return {}
    out = {}
    for f in os.listdir(parts):
        if f.startswith(prefix) and f.endswith(".h5"):
            st = os.stat(os.path.join(parts, f))
            out[f] = (st.st_mtime_ns, st.st_size)
    return out


def _kill_when(p, pred, sig, timeout=180.0, after=0.0):
    """Send sig once pred() holds (then `after` seconds more); (status, stderr, sent)."""
    _wait_for(lambda: p.poll() is not None or pred(), timeout)
    if after:
        time.sleep(after)
    sent = p.poll() is None
    if sent:
        p.send_signal(sig)
    so, se = p.communicate(timeout=180)
    return p.returncode, se, sent


def _status_ok(sig, rc, se):
    """A SIGTERM ends with our handler's line (143) or, outside main(), -15; SIGKILL -9."""
    if sig == signal.SIGKILL:
        return rc in (-9, 0)
    if rc == 143:
        lines = se.strip().splitlines()
        return "terminated" in lines[-1] and "Traceback" not in se
    return rc in (0, -15)


def _same_study(a, b):
    """Differences between two study results files (datasets, and a few attributes)."""
    from ellipslepc.studies import runner as study
    ra, rb = study.read_study(a), study.read_study(b)
    ga = {r.group: r for r in ra.records}
    gb = {r.group: r for r in rb.records}
    if sorted(ga) != sorted(gb):
        return [f"groups differ: {sorted(set(ga) ^ set(gb))}"]
    bad = []
    for g in ga:
        x, y = ga[g], gb[g]
        if sorted(x.data) != sorted(y.data):
            bad.append(f"{g}: datasets {sorted(set(x.data) ^ set(y.data))}")
            continue
        for k in x.data:
            if not np.array_equal(x.data[k], y.data[k], equal_nan=x.data[k].dtype.kind == "f"):
                bad.append(f"{g}/{k} differs")
        for k in ("phi", "phi_J", "z", "n_contacts", "omega_1"):
            if not (x.attrs.get(k) == y.attrs.get(k) or (x.attrs.get(k) != x.attrs.get(k)
                                                          and y.attrs.get(k) != y.attrs.get(k))):
                bad.append(f"{g}.{k}: {x.attrs.get(k)} != {y.attrs.get(k)}")
    return bad


STARTED = r"\] task (\d+)/\d+ \S+: (?:PW|GB) "


#: the fault study: FAULT_STUDY with four samples, 12 tasks.  With 6 (two samples) a loaded
#: CI machine once let the resumed run finish its last two N = 16 tasks and merge between the
#: 4th shard and the SIGTERM sent on seeing it; with 8 tasks left that cannot happen.
FAULT_TASKS = 12
FAULT_STUDY_LONG = FAULT_STUDY.replace("samples = 2", "samples = 4")


def study_faults(d, plan=((signal.SIGTERM, 0), (signal.SIGKILL, 2), (signal.SIGTERM, 4),
                          (signal.SIGKILL, 5)), reference=None):
    """Run a FAULT_TASKS-task study, killing it per `plan` [(signal, finished shards before the
    kill)], each kill in a rerun of the same command (a resume), then a last rerun to the end;
    compare with an uninterrupted run.  Returns (rows, problems)."""
    import re
    from ellipslepc.studies import runner as study
    os.makedirs(d, exist_ok=True)
    cfg = os.path.join(d, "faults.toml")
    with open(cfg, "w") as fh:
        fh.write(FAULT_STUDY_LONG)
    out = os.path.join(d, "r.h5")
    parts = out + ".parts"
    if reference is None:
        reference = os.path.join(d, "ref.h5")
        r = run_subprocess(["study", cfg, "--out", reference, "--no-figures", "--quiet"], 300)
        assert r.rc == 0, r.err
    args = ["study", cfg, "--out", out, "--no-figures"]
    rows, problems = [], []
    for sig, k in plan:
        before = _done_shards(parts, "task")
        p = _start(args)
        if k == 0:   # during the first task: the manifest is written, no shard yet
            rc, se, sent = _kill_when(p, lambda: os.path.exists(os.path.join(parts, "params.json")),
                                      sig, after=0.3)
        else:
            rc, se, sent = _kill_when(p, lambda: len(_done_shards(parts, "task")) >= k, sig)
        after = _done_shards(parts, "task")
        started = {int(m) - 1 for m in re.findall(STARTED, se)}
        redone = sorted(started & {int(f[4:9]) for f in before})
        what = f"study {sig.name} after {len(after)} finished task(s)"
        prob = []
        if not _status_ok(sig, rc, se):
            prob.append(f"status {rc}: {se.strip()[-200:]}")
        lost = _lost_or_rewritten(before, after)
        if lost:
            prob.append(f"finished shards lost or rewritten: {lost} (status {rc}, "
                        f"signal sent: {sent}, {len(before)} shards before)")
        if redone:
            prob.append(f"finished tasks redone: {redone}")
        for f in after:
            if not study._shard_ok(os.path.join(parts, f)):
                prob.append(f"shard {f} unreadable or incomplete")
        if os.path.exists(out):
            try:
                res = study.read_study(out)
                if int(res.root["partial"]) != 0 or int(res.root["n_done"]) != FAULT_TASKS:
                    prob.append("results file not complete")
            except Exception as e:  # noqa: BLE001
                prob.append(f"results file corrupt: {e}")
        if sig != signal.SIGKILL and _tmp_files(d, parts):
            prob.append(f"left {_tmp_files(d, parts)}")
        rows.append((what, rc, sent, len(before), len(after)))
        problems += [f"{what}: {x}" for x in prob]
    before = _done_shards(parts, "task")
    r = subprocess.run([PY, "-m", "ellipslepc", *args], env=env(), capture_output=True,
                       text=True, timeout=300)
    started = {int(m) - 1 for m in re.findall(STARTED, r.stderr)}
    if r.returncode != 0:
        problems.append(f"study rerun: status {r.returncode}: {r.stderr[-300:]}")
    else:
        redone = sorted(started & {int(f[4:9]) for f in before})
        if redone:
            problems.append(f"study rerun: finished tasks redone: {redone}")
        if len(started) != FAULT_TASKS - len(before):
            problems.append(f"study rerun: ran {len(started)} tasks, "
                            f"{FAULT_TASKS - len(before)} were left")
        if os.path.exists(parts) or _tmp_files(d):
            problems.append(f"study rerun: left {os.listdir(parts) if os.path.exists(parts) else ''}"
                            f" {_tmp_files(d)}")
        problems += [f"study rerun vs uninterrupted: {x}" for x in _same_study(out, reference)]
    return rows, problems


def sweep_faults(d, plan=((signal.SIGTERM, 1), (signal.SIGKILL, 2)), seeds="1-4"):
    """`pack --seeds 1-4`, killed after k finished seeds per `plan`, resumed, compared with an
    uninterrupted sweep.  Returns (rows, problems)."""
    import re
    from ellipslepc.io import read_packings
    os.makedirs(d, exist_ok=True)
    base = ["pack", "--n", "16", "--dphi", "1e-4", "--seeds", seeds]
    ref = os.path.join(d, "ref.h5")
    r = run_subprocess(base + ["--out", ref, "--quiet"], 300)
    assert r.rc == 0, r.err
    out = os.path.join(d, "p.h5")
    parts = out + ".parts"
    rows, problems = [], []
    for sig, k in plan:
        before = _done_shards(parts, "seed")
        p = _start(base + ["--out", out])
        rc, se, sent = _kill_when(p, lambda: len(_done_shards(parts, "seed")) >= k, sig)
        after = _done_shards(parts, "seed")
        what = f"pack --seeds {sig.name} after {len(after)} finished seed(s)"
        prob = []
        if not _status_ok(sig, rc, se):
            prob.append(f"status {rc}: {se.strip()[-200:]}")
        lost = _lost_or_rewritten(before, after)
        if lost:
            prob.append(f"finished seeds lost or rewritten: {lost}")
        for f in after:
            try:
                read_packings(os.path.join(parts, f))
            except Exception as e:  # noqa: BLE001
                prob.append(f"shard {f} unreadable: {e}")
        if os.path.exists(out):
            prob.append("the merged file exists although seeds are missing")
        if sig != signal.SIGKILL and _tmp_files(d, parts):
            prob.append(f"left {_tmp_files(d, parts)}")
        rows.append((what, rc, sent, len(before), len(after)))
        problems += [f"{what}: {x}" for x in prob]
    before = _done_shards(parts, "seed")
    r = subprocess.run([PY, "-m", "ellipslepc", *base, "--out", out], env=env(),
                       capture_output=True, text=True, timeout=300)
    skipped = {int(x) for x in re.findall(r"seed (\d+): done already", r.stderr)}
    if r.returncode != 0:
        problems.append(f"pack rerun: status {r.returncode}: {r.stderr[-300:]}")
    else:
        want = {int(f[4:-3]) for f in before}
        if skipped != want:
            problems.append(f"pack rerun: skipped seeds {sorted(skipped)}, finished were "
                            f"{sorted(want)}")
        a, b = read_packings(out), read_packings(ref)
        if list(a) != list(b):
            problems.append(f"pack rerun: groups {list(a)} != {list(b)}")
        else:
            for g in a:
                for k in ("position", "orientation", "semi_axes", "box"):
                    if not np.array_equal(getattr(a[g], k), getattr(b[g], k)):
                        problems.append(f"pack rerun: {g}/{k} differs from the uninterrupted run")
        if os.path.exists(parts) or _tmp_files(d):
            problems.append("pack rerun: parts or temporaries left")
    return rows, problems


def _same_results(a, b, fmt):
    from ellipslepc.io.results import read_results
    (_, ga), (_, gb) = read_results(a, fmt), read_results(b, fmt)
    if list(ga) != list(gb):
        return [f"groups {list(ga)} != {list(gb)}"]
    bad = []
    for g in ga:
        for k in ga[g][0]:
            x, y = ga[g][0][k], gb[g][0].get(k)
            if y is None or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
                bad.append(f"{g}/{k} differs")
    return bad


def single_write_faults(fx, d, cmd, moments=("start", "mid"), sigs=(signal.SIGTERM, signal.SIGKILL)):
    """`modes` / `quartic` of the two-packing file (they compute, then write once at the end),
    signalled at each of `moments`: "start" (at once: imports, reading), "mid" (once the first
    of the two groups is done: its progress line is on stderr), or a delay in seconds.  The
    output is absent or complete and equal to an uninterrupted run; a rerun gives that run.
    Returns (rows, problems)."""
    from ellipslepc import quartic, spectra
    from ellipslepc.cli import main
    os.makedirs(d, exist_ok=True)
    fmt = spectra.FORMAT
    if cmd == "modes":
        # two packings of N = 300 (dense, about 1 s each): "mid" falls between them
        two = os.path.join(d, "two300.h5")
        if not os.path.exists(two):
            from ellipslepc.io import write_packings
            from ellipslepc.core.packing import random_packing
            write_packings(two, {"/a": random_packing(300, 2, 1.5, 0.9, seed=1),
                                 "/b": random_packing(300, 2, 1.5, 0.9, seed=2)})
        args = lambda out: ["modes", two, "--out", out, "--vectors", "--dos"]  # noqa: E731
        tag = "[modes r0] "
    else:
        fmt = quartic.FORMAT
        mf = os.path.join(d, "two_modes.h5")
        if not os.path.exists(mf):
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                assert main(["modes", fx.two, "--out", mf, "--vectors", "--quiet"]) == 0
        args = lambda out: ["quartic", fx.two, "--modes-file", mf, "--out", out,  # noqa: E731
                            "--modes", "all", "--deltas", "1e-6:1e-2:9"]
        tag = "[quartic] "
    ref = os.path.join(d, "ref.h5")
    r = run_subprocess(args(ref) + ["--quiet"], 300)
    assert r.rc == 0, r.err
    rows, problems = [], []
    out = os.path.join(d, "o.h5")
    log = os.path.join(d, "stderr.txt")
    for sig in sigs:
        for moment in moments:
            if os.path.exists(out):
                os.remove(out)
            with open(log, "w") as fh:
                p = subprocess.Popen([PY, "-m", "ellipslepc", *args(out), "--force"], env=env(),
                                     stdout=subprocess.DEVNULL, stderr=fh, text=True)
                if moment == "mid":
                    pred = lambda: tag in open(log).read()  # noqa: E731
                    delay = 0.0
                else:
                    pred = lambda: True  # noqa: E731
                    delay = 0.0 if moment == "start" else float(moment)
                rc, _, sent = _kill_when(p, pred, sig, after=delay)
            se = open(log).read()
            what = f"{cmd} {sig.name} at {moment}" + (" s" if moment not in ("start", "mid") else "")
            prob = []
            if not _status_ok(sig, rc, se):
                prob.append(f"status {rc}: {se.strip()[-200:]}")
            if os.path.exists(out):
                try:
                    prob += _same_results(out, ref, fmt)
                except Exception as e:  # noqa: BLE001
                    prob.append(f"output corrupt: {e}")
            if sig != signal.SIGKILL and _tmp_files(d):
                prob.append(f"left {_tmp_files(d)}")
            rows.append((what, rc, sent, 0, int(os.path.exists(out))))
            problems += [f"{what}: {x}" for x in prob]
            if moment != moments[-1]:
                continue
            r = run_subprocess(args(out) + ["--force", "--quiet"], 300)
            if r.rc != 0:
                problems.append(f"{what}: rerun status {r.rc}: {r.err[-200:]}")
            else:
                problems += [f"{what}: rerun: {x}" for x in _same_results(out, ref, fmt)]
                if _tmp_files(d):
                    problems.append(f"{what}: rerun left {_tmp_files(d)}")
    return rows, problems


def test_study_killed_at_several_moments_resumes(tmp_path):
    """SIGTERM in the first task, SIGKILL after 2 and SIGTERM after 4 finished tasks (each a
    resume of the previous run), then the rerun: same results as an uninterrupted study."""
    rows, problems = study_faults(str(tmp_path), plan=((signal.SIGTERM, 0), (signal.SIGKILL, 2),
                                                       (signal.SIGTERM, 4)))
    assert not problems, problems
    assert all(sent for _, _, sent, _, _ in rows), rows       # every fault was injected
    assert [r[4] for r in rows] == sorted(r[4] for r in rows)  # shards only accumulate
    assert rows[0][4] <= 1 and rows[-1][4] >= 4


def test_pack_seeds_killed_resumes(tmp_path):
    rows, problems = sweep_faults(str(tmp_path), plan=((signal.SIGKILL, 1), (signal.SIGTERM, 2)),
                                  seeds="1-3")
    assert not problems, problems
    assert all(sent for _, _, sent, _, _ in rows), rows


@pytest.mark.parametrize("cmd", ["modes", "quartic"])
def test_modes_and_quartic_killed_leave_nothing_or_the_whole_file(fx, tmp_path, cmd):
    rows, problems = single_write_faults(fx, str(tmp_path), cmd, moments=("mid",))
    assert not problems, problems
    assert all(sent for _, _, sent, _, _ in rows), rows        # killed while computing
    assert [r[4] for r in rows] == [0, 0], rows                 # nothing written before the end


@pytest.mark.mpi
def test_mpi_one_rank_failing_ends_the_job(fx, tmp_path):
    if shutil.which("mpirun") is None:
        pytest.skip("no mpirun")
    out = str(tmp_path / "m.h5")
    t0 = time.time()
    p = subprocess.run(["mpirun", "-n", "2", PY, os.path.join(ROOT, "tests", "mpi_fail_check.py"),
                        fx.two, out], env=env(), capture_output=True, text=True, timeout=180)
    took = time.time() - t0
    assert p.returncode != 0
    assert "[rank 1] ellipslepc: internal error (RuntimeError: injected failure on rank 1)" in p.stderr
    assert "Traceback" not in p.stderr
    assert not os.path.exists(out) and not _clean(str(tmp_path))
    assert took < 120


@pytest.mark.mpi
def test_mpi_usage_error_ends_promptly(tmp_path):
    out = str(tmp_path / "p.h5")
    t0 = time.time()
    p = subprocess.run(["mpirun", "-n", "2", PY, "-m", "ellipslepc", "pack", "--n", "1", "--out", out],
                       env=env(), capture_output=True, text=True, timeout=180)
    assert p.returncode == 2, p.stderr
    assert "--n must be >= 2" in p.stderr and "Traceback" not in p.stderr
    assert time.time() - t0 < 120 and os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------ edge cases

def _relaxed(N, dim, alpha, phi, seed=1, model="pw"):
    """A random overlapping configuration relaxed to force balance (jammed-like, V > 0)."""
    from ellipslepc.relax import relax, to_packing
    from ellipslepc.mechanics.potential import system_from_packing
    from ellipslepc.core.packing import random_packing
    pk = random_packing(N, dim, alpha, phi, seed=seed)
    pk.contact_model = model
    system = system_from_packing(pk)
    r = relax(system, pk.mass, pk.inertia, ftol=1e-11)
    return to_packing(system, pk.mass, pk.inertia, np.nan, np.nan, seed, {}), r


def _touching(N, A=0.5, B=0.5, gap=-1e-6):
    """N particles in a row along x, neighbours overlapping by -gap, box 4 A_max wide."""
    from ellipslepc.core.packing import Packing
    L = max(4.0 * A, N * 2 * A + 1.0)
    pos = np.c_[np.arange(N) * (2 * A + gap) + 0.5, np.full(N, L / 2)]
    ori = np.tile([1.0, 0.0], (N, 1))
    return Packing(pos, ori, np.tile([A, B], (N, 1)), np.array([L, L]))


@pytest.mark.parametrize("alpha", [1.0, 1.0 + 1e-12, 10.0], ids=["1", "1+1e-12", "10"])
def test_alpha_edges_dense_spectrum(alpha):
    from ellipslepc import spectra
    pk, r = _relaxed(64 if alpha < 5 else 200, 2, alpha, 1.0)
    assert pk.alpha == alpha or abs(pk.alpha - alpha) <= 1e-15
    m = spectra.analyse(pk, solver="dense", dos=False)
    w = m.datasets["eigenvalues"]
    assert np.all(np.isfinite(w)) and w.shape == (3 * pk.N,)
    assert np.all(np.diff(m.nontrivial()) >= 0)
    if alpha == 1.0:   # disks: every rotation is an exact zero row, dropped
        assert m.attrs["n_dropped"] >= pk.N
    else:              # 1 + 1e-12: rotations couple (tiny), nothing is dropped by accident
        assert m.attrs["n_dropped"] < pk.N


@pytest.mark.parametrize("N", [2, 3])
def test_two_and_three_touching_particles(N, tmp_path):
    from ellipslepc import spectra
    from ellipslepc.cli import main
    from ellipslepc.io import write_packings
    pk = _touching(N, A=0.75, B=0.5)
    m = spectra.analyse(pk, solver="dense", dos=True)
    w = m.datasets["eigenvalues"]
    assert np.all(np.isfinite(w)) and m.attrs["n_contacts"] >= 0
    f = str(tmp_path / "t.h5")
    write_packings(f, {"/t": pk})
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["modes", f, "--out", str(tmp_path / "m.h5"), "--quiet", "--dos"]) == 0
        assert main(["info", f]) == 0


def test_all_rattlers(tmp_path):
    """A dilute packing: every particle a rattler (a few rattler-rattler overlaps remain)."""
    from ellipslepc import spectra
    from ellipslepc.core.packing import random_packing
    pk = random_packing(40, 2, 1.5, 0.05, seed=2)
    m = spectra.analyse(pk, solver="dense", dos=True)
    assert m.attrs["n_contacts"] == 0
    assert m.attrs["n_rattlers"] == pk.N and m.attrs["n_quartic"] == 0
    assert np.all(np.isfinite(m.datasets["eigenvalues"]))


def test_gay_berne_file_analysed_with_perram_wertheim(tmp_path):
    from ellipslepc.cli import main
    from ellipslepc.io import read_packing, write_packings
    from ellipslepc import spectra
    pk, r = _relaxed(48, 2, 1.5, 1.0, model="gb")
    assert pk.contact_model == "gb"
    f = str(tmp_path / "gb.h5")
    write_packings(f, {"/g": pk})
    with contextlib.redirect_stdout(io.StringIO()):
        for model in ("gb", "pw"):
            assert main(["modes", f, "--out", str(tmp_path / f"m_{model}.h5"), "--contact", model,
                         "--quiet"]) == 0
    a = spectra.read_modes(str(tmp_path / "m_gb.h5"))["/g"]["eigenvalues"]
    b = spectra.read_modes(str(tmp_path / "m_pw.h5"))["/g"]["eigenvalues"]
    # a different contact law: another (finite) spectrum of the same size, not an error
    assert a.shape == b.shape and np.all(np.isfinite(b)) and not np.array_equal(a, b)


def test_clustered_eigenvalues_tiled_slepc_equals_dense():
    """A 2x2 tiling: every band 4-fold or 2-fold degenerate; SLEPc finds every copy."""
    from ellipslepc import spectra
    from ellipslepc.core.packing import tile_packing
    pk, r = _relaxed(32, 2, 1.3, 1.0)
    t = tile_packing(pk, (2, 2))
    dense = spectra.analyse(t, solver="dense", dos=False, quantities="m")
    sl = spectra.analyse(t, solver="slepc", nev=24, dos=False, quantities="m")
    wd = dense.datasets["eigenvalues"][~dense.datasets["trivial"]][:24]
    ws = sl.datasets["eigenvalues"][~sl.datasets["trivial"]][:24]
    scale = np.abs(dense.datasets["eigenvalues"]).max()
    assert np.allclose(ws, wd, rtol=0, atol=1e-10 * scale), (ws, wd)


@pytest.mark.slow
def test_dphi_1e9_near_the_round_off_floor(tmp_path):
    from ellipslepc.relax import jam
    res = jam(16, 2, 1.5, dphis=(1e-9,), seed=1)
    pk = res.packings[1e-9]
    assert abs(pk.dphi - 1e-9) < 1e-10
    assert pk.extra_attrs.get("converged", 1)


# ------------------------------------------------------------------------------ determinism

def relax_modes_threads(d, threads=("1", "2"), N=32):
    """relax + modes of one random start with NUMBA_NUM_THREADS = each of `threads` (warm
    cache); returns [(positions, eigenvalues)]."""
    from ellipslepc import spectra
    from ellipslepc.io import read_packing
    raw = os.path.join(d, "raw.h5")
    if not os.path.exists(raw):
        assert run_subprocess(["random", "--n", str(N), "--phi", "1.0", "--out", raw]).rc == 0
    outs = []
    for t in threads:
        e = env()
        e["NUMBA_NUM_THREADS"] = t
        r, m = os.path.join(d, f"r{t}.h5"), os.path.join(d, f"m{t}.h5")
        # both commands in one process (one start-up): main() as the command line calls it
        code = ("import sys, numba; from ellipslepc.cli import main; "
                f"assert numba.config.NUMBA_NUM_THREADS == {int(t)}; "
                f"sys.exit(main(['relax', {raw!r}, '--out', {r!r}, '--minimizer', 'auto', "
                f"'--ftol', '1e-11', '--force']) or main(['modes', {r!r}, '--out', {m!r}, "
                "'--quiet', '--force']))")
        p = subprocess.run([PY, "-c", code], env=e, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        outs.append((read_packing(r).position,
                     spectra.read_modes(m)["/random"]["eigenvalues"]))
    return outs


def test_thread_count_changes_nothing_beyond_round_off(tmp_path):
    """NUMBA_NUM_THREADS = 1 against 2 (warm cache): relax + modes agree to 1e-12 (positions)
    and 1e-10 relative (eigenvalues)."""
    (pa, wa), (pb, wb) = relax_modes_threads(str(tmp_path))
    assert pa.shape == pb.shape and wa.shape == wb.shape
    assert np.allclose(pa, pb, rtol=0, atol=1e-12), np.abs(pa - pb).max()
    assert np.allclose(wa, wb, rtol=0, atol=1e-10 * np.abs(wa).max()), np.abs(wa - wb).max()


@pytest.mark.slow
def test_numba_cache_and_threads_change_nothing(fx, tmp_path):
    """relax + modes with a cold numba cache and 2 threads vs the warm cache and 1 thread."""
    raw = str(tmp_path / "raw.h5")
    assert run_subprocess(["random", "--n", "64", "--phi", "1.0", "--out", raw]).rc == 0
    outs = []
    for k, (cache, threads) in enumerate(((str(tmp_path / "cold"), "2"), (None, "1"))):
        e = env()
        e["NUMBA_NUM_THREADS"] = threads
        if cache:
            e["NUMBA_CACHE_DIR"] = cache
        r, m = str(tmp_path / f"r{k}.h5"), str(tmp_path / f"m{k}.h5")
        for args in (["relax", raw, "--out", r, "--minimizer", "auto", "--ftol", "1e-11"],
                     ["modes", r, "--out", m, "--quiet"]):
            p = subprocess.run([PY, "-m", "ellipslepc", *args], env=e, capture_output=True,
                               text=True, timeout=900)
            assert p.returncode == 0, p.stderr
        outs.append((r, m))
    from ellipslepc import spectra
    from ellipslepc.io import read_packing
    a, b = read_packing(outs[0][0]), read_packing(outs[1][0])
    assert np.allclose(a.position, b.position, rtol=0, atol=1e-12)
    wa = spectra.read_modes(outs[0][1])["/random"]["eigenvalues"]
    wb = spectra.read_modes(outs[1][1])["/random"]["eigenvalues"]
    assert np.allclose(wa, wb, rtol=0, atol=1e-10 * np.abs(wa).max())


# ------------------------------------------------------------------------------ issue 16: resume state and locks
#
# Class 2: a resume happens only when OUT.parts holds the manifest of an interrupted run of the
# same command with the same parameters; anything else there is refused in one line that says
# what to remove, and nothing (OUT, OUT.parts) is touched.  Class 3: one run per OUT at a time
# (an flock on OUT.lock, released by the kernel when the process dies).

PACK16 = ["pack", "--n", "16", "--quiet"]


def _tree(d):
    """{relative path: bytes or 'dir'} of everything under d (what a refused run must keep)."""
    out = {}
    for root, dirs, files in os.walk(d):
        for x in dirs:
            out[os.path.relpath(os.path.join(root, x), d)] = "dir"
        for x in files:
            p = os.path.join(root, x)
            out[os.path.relpath(p, d)] = "fifo" if not os.path.isfile(p) else open(p, "rb").read()
    return out


def _refused(r, rc=2, *needles):
    lines = [ln for ln in r.err.strip().splitlines() if ln.strip()]
    assert r.rc == rc and len(lines) == 1, (r.rc, r.err)
    assert "Traceback" not in r.err and "internal error" not in r.err, r.err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _parts_maker(manifest=None, **named):
    """A maker(OUT) of OUT.parts holding ``manifest`` (bytes) and files {name: bytes, "FIFO"
    or "DIR"} (``__`` in a name stands for ``.``)."""
    def make(out):
        os.makedirs(out + ".parts", exist_ok=True)
        if manifest is not None:
            named["params__json"] = manifest
        for name, data in named.items():
            path = os.path.join(out + ".parts", name.replace("__", "."))
            if data == "FIFO":
                os.mkfifo(path)
            elif data == "DIR":
                os.mkdir(path)
            else:
                with open(path, "wb") as fh:
                    fh.write(data)
    return make


def parts_cases(fx, manifest):
    """(name, maker(OUT), needle): OUT.parts that is no resumable run of `pack --n 16`
    (``manifest``: the one that run writes)."""
    shard = open(fx.good, "rb").read()
    m = _parts_maker
    return [
        ("shards, no manifest (a merge killed half-way, before)", m(seed1__h5=shard),
         "no manifest"),
        ("a checkpoint, no manifest", m(seed1__onset__ckpt=b"x"), "no manifest"),
        ("a stray file, no manifest", m(notes__txt=b"mine"), "no manifest"),
        ("manifest is not JSON", m(b"{not json"), "manifest"),
        ("manifest is a list", m(b"[1, 2]"), "manifest"),
        ("manifest is a FIFO", m("FIFO"), "regular"),
        ("manifest is a directory", m("DIR"), "regular"),
        ("manifest of another command", m(b'{"command": "study", "config_digest": "x"}'),
         "study"),
        ("manifest with other parameters", m(b'{"command": "pack", "n": 99}'),
         "other parameters"),
        ("matching manifest + a stray file", m(manifest, notes__txt=b"mine"), "notes.txt"),
        ("matching manifest + a FIFO shard", m(manifest, seed1__h5="FIFO"), "seed1.h5"),
        ("matching manifest + a directory shard", m(manifest, seed1__h5="DIR"), "seed1.h5"),
        ("OUT.parts is a file", lambda out: open(out + ".parts", "wb").write(b"x"),
         "not a directory"),
    ]


@pytest.fixture(scope="module")
def pack_manifest(tmp_path_factory):
    return pack_manifest_bytes(str(tmp_path_factory.mktemp("manifest")))


def pack_manifest_bytes(d):
    """The manifest `pack --n 16` writes (from a run killed once it wrote it)."""
    out = os.path.join(d, "p.h5")
    p = _start(PACK16 + ["--out", out])
    _kill_when(p, lambda: os.path.exists(os.path.join(out + ".parts", "params.json")),
               signal.SIGKILL)
    with open(os.path.join(out + ".parts", "params.json"), "rb") as fh:
        return fh.read()


def run_parts_cases(fx, d, manifest):
    """[(name, ok, why)] of every OUT.parts that is no resumable run: refused in one line
    that says what to remove, with OUT and OUT.parts untouched."""
    rows = []
    for k, (name, make, needle) in enumerate(parts_cases(fx, manifest)):
        c = os.path.join(d, f"c{k}")
        os.makedirs(c)
        out = os.path.join(c, "p.h5")
        shutil.copy(fx.good, out)                       # an OUT that must survive
        make(out)
        before = _tree(c)
        r = run_subprocess(PACK16 + ["--out", out, "--force"], timeout=60)
        try:
            line = _refused(r, 2, needle)
            why = ("message does not say what to remove" if "remove" not in line else
                   "OUT or OUT.parts changed" if _tree(c) != before else "")
        except AssertionError as e:
            why = " ".join(str(e).split())[:300]
        rows.append((name, not why, why))
    return rows


def test_pack_resumes_only_its_own_manifest(fx, tmp_path, pack_manifest):
    """`pack` treated any OUT.parts/ without its manifest as a resume and overwrote OUT."""
    rows = run_parts_cases(fx, str(tmp_path), pack_manifest)
    bad = [(n, why) for n, ok, why in rows if not ok]
    assert not bad, bad


def test_pack_empty_parts_starts_afresh_and_a_finished_merge_is_completed(fx, tmp_path,
                                                                          pack_manifest):
    """An empty OUT.parts (killed before the manifest) starts afresh; OUT.parts whose every
    seed is done next to the OUT its merge wrote (killed before the removal) is completed by
    a rerun without --force; a renamed parts directory of a killed removal is cleaned up."""
    out = str(tmp_path / "p.h5")
    os.makedirs(out + ".parts")
    r = run_subprocess(PACK16 + ["--out", out], timeout=120)
    assert r.rc == 0, r.err
    assert not os.path.exists(out + ".parts")
    from ellipslepc.io import read_packings
    ref = read_packings(out)
    # the state a kill between the merge and the removal leaves: OUT and the whole OUT.parts
    q = str(tmp_path / "q.h5")
    _parts_maker(pack_manifest, seed1__h5=open(out, "rb").read())(q)
    shutil.copy(out, q)
    os.makedirs(q + ".parts.tmp-999999999")            # a killed removal's renamed directory
    r = run_subprocess(PACK16 + ["--out", q], timeout=120)
    assert r.rc == 0, r.err
    assert "resuming" in r.err
    assert sorted(os.listdir(str(tmp_path))) == ["p.h5", "q.h5"], os.listdir(str(tmp_path))
    got = read_packings(q)
    assert list(got) == list(ref)
    # but a resume whose seeds are not all done does not replace an OUT it did not write
    p = _start(PACK16 + ["--out", q, "--seeds", "1-3", "--force"])
    _kill_when(p, lambda: os.path.exists(q + ".parts/params.json"), signal.SIGKILL)
    before = open(q, "rb").read()
    r = run_subprocess(PACK16 + ["--out", q, "--seeds", "1-3"], timeout=60)
    _refused(r, 2, "exists", "--force")
    assert open(q, "rb").read() == before


def test_study_parts_refused_unless_its_own(tmp_path):
    cfg = str(tmp_path / "s.toml")
    with open(cfg, "w") as fh:
        fh.write(FAULT_STUDY)
    out = str(tmp_path / "r.h5")
    for name, content, needle in [
        ("no manifest", {"task00000.h5": b"x"}, "no manifest"),
        ("another configuration", {"params.json": b'{"command": "study", "config_digest": "0"}'},
         "another configuration"),
        ("a pack run", {"params.json": b'{"command": "pack", "n": 16}'}, "pack"),
    ]:
        os.makedirs(out + ".parts")
        for x, data in content.items():
            with open(os.path.join(out + ".parts", x), "wb") as fh:
                fh.write(data)
        before = _tree(str(tmp_path))
        r = run_subprocess(["study", cfg, "--out", out, "--quiet", "--no-figures"], timeout=60)
        line = _refused(r, 2, needle)
        assert "remove" in line, line
        assert _tree(str(tmp_path)) == before, name
        shutil.rmtree(out + ".parts")
    # --partial only reads: on a study never started it makes nothing
    r = run_subprocess(["study", cfg, "--out", out, "--quiet", "--partial", "--no-figures"],
                       timeout=60)
    assert r.rc == 0, r.err
    assert sorted(os.listdir(str(tmp_path))) == ["s.toml"]


def test_two_runs_on_one_out_the_second_refuses_at_once(tmp_path):
    """No lock: the second run silently "resumed", redid the work and then failed."""
    out = str(tmp_path / "p.h5")
    args = PACK16 + ["--seeds", "1-3", "--dphi", "1e-4", "--out", out]
    first = _start(args)
    assert _wait_for(lambda: os.path.exists(out + ".parts/params.json"), 60)
    t0 = time.time()
    r = run_subprocess(args, timeout=60)
    _refused(r, 1, "in use", str(first.pid))
    assert time.time() - t0 < 20
    so, se = first.communicate(timeout=300)
    assert first.returncode == 0, se
    assert "done already" not in se
    assert sorted(os.listdir(str(tmp_path))) == ["p.h5"]         # the lock file is gone
    # and every other writing command takes the same lock
    os.remove(out)
    with open(out + ".lock", "wb") as fh:      # a dead run's lock file (kill -9): reused
        fh.write(b"ellipslepc run lock\npid 999999999\n")
    r = run_subprocess(["random", "--n", "16", "--out", out], timeout=60)
    assert r.rc == 0, r.err
    assert sorted(os.listdir(str(tmp_path))) == ["p.h5"]


def test_a_held_lock_blocks_every_writer(fx, tmp_path):
    import fcntl
    out = str(tmp_path / "o.h5")
    with open(out + ".lock", "wb") as fh:
        fh.write(b"ellipslepc run lock\npid 12345\n")
        fh.flush()
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        for args in (["random", "--n", "16", "--out", out],
                     ["relax", fx.good, "--out", out],
                     ["modes", fx.good, "--out", out, "--quiet"],
                     ["quartic", fx.good, "--modes-file", fx.modes, "--out", out, "--quiet"],
                     PACK16 + ["--out", out]):
            r = run_subprocess(args, timeout=60)
            _refused(r, 1, "in use", "12345")
            assert sorted(os.listdir(str(tmp_path))) == ["o.h5.lock"], args
    # a file of that name that is not our lock is never taken over (nor removed)
    os.remove(out + ".lock")
    with open(out + ".lock", "w") as fh:
        fh.write("my notes\n")
    r = run_subprocess(["random", "--n", "16", "--out", out], timeout=60)
    _refused(r, 2, "not a lock file")
    assert open(out + ".lock").read() == "my notes\n"


def test_lock_is_released_by_kill_9_and_the_rerun_resumes(tmp_path):
    out = str(tmp_path / "p.h5")
    args = PACK16 + ["--seeds", "1-3", "--out", out]
    p = _start(args)
    rc, se, sent = _kill_when(p, lambda: len(_done_shards(out + ".parts", "seed")) >= 1,
                              signal.SIGKILL)
    assert sent and os.path.exists(out + ".lock")
    r = run_subprocess(args, timeout=300)
    assert r.rc == 0, r.err
    assert "resuming" in r.err
    assert sorted(os.listdir(str(tmp_path))) == ["p.h5"]


def test_study_slices_share_out_each_locks_its_own(tmp_path):
    """`--slice K/M` runs of one study run side by side; the same slice twice, or a merging
    run while a slice runs, refuses at once."""
    cfg = str(tmp_path / "s.toml")
    with open(cfg, "w") as fh:
        fh.write(FAULT_STUDY)
    out = str(tmp_path / "r.h5")
    base = ["study", cfg, "--out", out, "--no-figures"]
    a = _start(base + ["--slice", "0/2"])
    assert _wait_for(lambda: os.path.exists(out + ".parts/slice0of2.lock"), 60)
    b = _start(base + ["--slice", "1/2"])
    r = run_subprocess(base + ["--slice", "0/2"], timeout=60)
    _refused(r, 1, "in use", "slice 0/2")
    r = run_subprocess(base, timeout=60)
    _refused(r, 1, "in use")
    for p in (a, b):
        so, se = p.communicate(timeout=300)
        assert p.returncode == 0, se
    r = run_subprocess(base + ["--quiet"], timeout=300)          # the merge
    assert r.rc == 0, r.err
    assert sorted(os.listdir(str(tmp_path))) == ["r.h5", "s.toml"]


# ------------------------------------------------------------------------------ issue 16: sizes, special files, bad values
#
# Class 4: every size a user controls is bounded by the memory models before anything is
# allocated; walks over a file's objects visit each once; input that is not a regular file is
# refused.  Class 5: bad values are never an "internal error": a UTF-8 byte-order mark is read,
# integers beyond 64 bits, nev beyond the degrees of freedom and bad PETSc options are refused
# up front, each in one line.

def _quick(args, rc, needle=None, timeout=60, cwd=None, env_extra=None):
    """Run the CLI in a subprocess: refused promptly, one line, nothing left in cwd."""
    e = env()
    e.update(env_extra or {})
    t0 = time.time()
    p = subprocess.run([PY, "-m", "ellipslepc", *map(str, args)], capture_output=True,
                       text=True, timeout=timeout, env=e, cwd=cwd)
    r = Result(p.returncode, p.stdout, p.stderr, None, time.time() - t0)
    line = _refused(r, rc, *([needle] if needle else []))
    return r, line


def _toml(d, text, name="s.toml"):
    path = os.path.join(d, name)
    with open(path, "w") as fh:
        fh.write(text)
    return path


BASE_STUDY = ('name = "t"\n[study]\ndims = [2]\nN = [12]\nalpha = [1.5]\ndphi = [1e-4]\n'
              'samples = 1\nquartic = false\n')


@dataclass
class Probe:
    """One refused input of issue 16: the command line, the status, words the one line must
    hold, extra environment, and what may stay in the directory afterwards (its inputs)."""
    cls: int
    name: str
    args: List[str]
    rc: int
    needles: List[str] = field(default_factory=list)
    env: Optional[dict] = None
    keep: List[str] = field(default_factory=list)


def _declared_huge(path, kind="packing"):
    """A small file whose datasets declare 1e10 rows (chunked, never written)."""
    with h5py.File(path, "w") as f:
        if kind == "packing":
            g = f.create_group("g")
            g.attrs["format"] = "ellipslepc-packing"
            for name, cols in (("position", 2), ("orientation", 2), ("semi_axes", 2)):
                g.create_dataset(name, shape=(10 ** 10, cols), dtype="f8", chunks=(1024, cols))
            g["box"] = np.ones(2)
        else:
            f.attrs["format"] = "ellipslepc-study"
            f.attrs["format_version"] = 1
            g = f.create_group("t/onset")
            g.attrs["task"] = "t"
            g.create_dataset("eigenvalues", shape=(10 ** 11,), dtype="f8", chunks=(4096,))
    assert os.path.getsize(path) < 1 << 20


def size_probes(fx, d):
    """Class 4: sizes a user controls (`pack --seeds 0-100000000000` built the range: the OOM
    killer ended it at 24 GB, SIGTERM ignored meanwhile; bins, delta grids, frames, study
    samples and N likewise; datasets whose declared size was read before any check)."""
    out = os.path.join(d, "o")
    huge_n = _toml(d, BASE_STUDY.replace("N = [12]", "N = [10000000000]"), "n.toml")
    many = _toml(d, BASE_STUDY.replace("samples = 1", "samples = 1000000000000"), "m.toml")
    pk = os.path.join(d, "huge.h5")
    _declared_huge(pk)
    res = os.path.join(d, "huge_res.h5")
    _declared_huge(res, "results")
    keep = ["n.toml", "m.toml", "huge.h5", "huge_res.h5"]
    oom = ["out of memory"]
    P = lambda name, args, *needles: Probe(4, name, args, 1, oom + list(needles), keep=keep)  # noqa
    return [
        P("pack --seeds 0-1e11", ["pack", "--n", "16", "--seeds", "0-100000000000", "--out",
                                  out + ".h5"], "seeds"),
        P("pack --seeds 1,0-1e13", ["pack", "--n", "16", "--seeds", "1,0-9999999999999",
                                    "--out", out + ".h5"], "seeds"),
        P("random --n 1e10", ["random", "--n", "10000000000", "--out", out + ".h5"], "random"),
        P("modes --bins 1e12", ["modes", fx.good, "--out", out + ".h5", "--dos", "--bins",
                                "1000000000000"], "bins"),
        P("quartic --deltas with 1e10 points", ["quartic", fx.good, "--modes-file", fx.modes,
                                                "--out", out + ".h5", "--deltas",
                                                "1e-9:1e-1:10000000000"], "deltas"),
        P("export --frames 1e9", ["export", fx.good, "--out", out + ".xyz", "--animate", "1",
                                  "--frames", "1000000000"], "frame"),
        P("study N = [1e10] (was built before any check)",
          ["study", huge_n, "--out", out + ".h5", "--no-figures"], "N = 1"),
        P("study samples = 1e12", ["study", many, "--out", out + ".h5", "--no-figures"],
          "results"),
        P("study --partial, samples = 1e12", ["study", many, "--out", out + ".h5",
                                              "--partial"], "results"),
        Probe(4, "quartic --modes 0-1e11", ["quartic", fx.good, "--modes-file", fx.modes,
                                            "--out", out + ".h5", "--modes", "0-100000000000"],
              2, ["--modes"], keep=keep),
    ] + [P(f"{args[0]} of a file declaring 1e10 rows", args, "declared") for args in (
        ["info", pk], ["relax", pk, "--out", out + ".h5"], ["modes", pk, "--out", out + ".h5"],
        ["matrix", pk, "--out", out + ".npz"], ["export", pk, "--out", out + ".xyz"],
        ["figures", res, "--out", out], ["export", res, "--out", out + ".xyz"])]


def special_input_probes(fx, d):
    """Class 4: input that is not a regular file (a FIFO as input hung every reader)."""
    fifo = os.path.join(d, "in.h5")
    if not os.path.exists(fifo):
        os.mkfifo(fifo)
    o = os.path.join(d, "o")
    return [Probe(4, f"{' '.join(a[:1])} with a FIFO as {what}", a, 2, ["FIFO"], keep=["in.h5"])
            for what, a in (
                ("input", ["info", fifo]), ("input", ["relax", fifo, "--out", o + ".h5"]),
                ("input", ["modes", fifo, "--out", o + ".h5"]),
                ("input", ["matrix", fifo, "--out", o + ".npz"]),
                ("packing file", ["quartic", fifo, "--modes-file", fx.modes, "--out", o + ".h5"]),
                ("modes file", ["quartic", fx.good, "--modes-file", fifo, "--out", o + ".h5"]),
                ("input", ["export", fifo, "--out", o + ".xyz"]),
                ("results file", ["figures", fifo, "--out", o]),
                ("study file", ["study", fifo, "--out", o + ".h5"]))]


def bad_value_probes(fx, d):
    """Class 5: seeds beyond 64 bits (refused after the work, leaving OUT.parts), nev against
    the degrees of freedom, PETSc options (13 lines for -options_file /missing), MPI's session
    directory (51 lines for a read-only TMPDIR)."""
    o = os.path.join(d, "o")
    big = str(2 ** 64)
    seed_study = _toml(d, BASE_STUDY.replace("samples = 1", f"samples = 3\nseed0 = {2 ** 63 - 2}"),
                       "seed.toml")
    keep = ["seed.toml"]
    slepc = ["modes", fx.good, "--out", o + ".h5", "--solver", "slepc", "--nev", "3"]
    P = lambda name, args, needle, env=None: Probe(5, name, args, 2, [needle], env, keep)  # noqa
    return [
        P("pack --seed 2**64", ["pack", "--n", "16", "--seed", big, "--out", o + ".h5"], "2**63"),
        P("pack --seeds 1,2**64", ["pack", "--n", "16", "--seeds", f"1,{big}", "--out",
                                   o + ".h5"], "2**63"),
        P("pack --seeds across 2**63", ["pack", "--n", "16", "--seeds",
                                        f"{2 ** 63 - 2}-{2 ** 63 + 5}", "--out", o + ".h5"],
          "2**63"),
        P("study seed0 + samples beyond 2**63", ["study", seed_study, "--out", o + ".h5",
                                                 "--no-figures"], "64 bits"),
        P("modes --solver slepc, default nev > DOFs", ["modes", fx.good, "--out", o + ".h5",
                                                       "--solver", "slepc"], "--nev"),
        P("-options_file /nonexistent", slepc + ["-options_file", "/nonexistent/options"],
          "options file"),
        P("-eps_nev abc", slepc + ["-eps_nev", "abc"], "abc"),
        P("-st_type bogus", slepc + ["-st_type", "bogus"], "bogus"),
        P("-ksp_type bogus (matrix)", ["matrix", fx.good, "--out", o + ".petsc", "-ksp_type",
                                       "bogus"], "bogus"),
        P("-tao_type bogus", slepc + ["-tao_type", "bogus"], "bogus"),
        P("TMPDIR not writable (modes)", slepc, "TMPDIR", {"TMPDIR": "/proc/sys"}),
        P("TMPDIR missing (pack)", ["pack", "--n", "16", "--out", o + ".h5"], "TMPDIR",
          {"TMPDIR": os.path.join(d, "none")}),
    ]


def run_probes(probes, d, timeout=60):
    """[(probe, ok, why)]: each refused promptly in one line, nothing left but its inputs."""
    rows = []
    for pr in probes:
        try:
            r, line = _quick(pr.args, pr.rc, None, timeout=timeout, env_extra=pr.env)
            missing = [n for n in pr.needles if n not in line]
            left = sorted(set(os.listdir(d)) - set(pr.keep))
            why = (f"message does not name {missing}: {line}" if missing else
                   f"took {r.seconds:.0f} s" if r.seconds > 30 else
                   f"left {left}" if left else "")
        except AssertionError as e:
            why = " ".join(str(e).split())[:300]
        except subprocess.TimeoutExpired:
            why = f"still running after {timeout} s"
        rows.append((pr, not why, why))
        for x in set(os.listdir(d)) - set(pr.keep):      # keep the next probe's listing clean
            p = os.path.join(d, x)
            shutil.rmtree(p, ignore_errors=True) if os.path.isdir(p) else os.remove(p)
    return rows


def test_every_user_size_is_bounded_before_allocating(fx, tmp_path):
    rows = run_probes(size_probes(fx, str(tmp_path)), str(tmp_path))
    bad = [(pr.name, why) for pr, ok, why in rows if not ok]
    assert not bad, bad


def test_input_that_is_not_a_regular_file_is_refused(fx, tmp_path):
    rows = run_probes(special_input_probes(fx, str(tmp_path)), str(tmp_path), timeout=30)
    bad = [(pr.name, why) for pr, ok, why in rows if not ok]
    assert not bad, bad


def test_bad_values_are_refused_up_front_in_one_line(fx, tmp_path):
    rows = run_probes(bad_value_probes(fx, str(tmp_path)), str(tmp_path))
    bad = [(pr.name, why) for pr, ok, why in rows if not ok]
    assert not bad, bad


def _linked(path, packing=True):
    """A file whose groups link to each other (hard links: a cycle), plus a soft link to the
    root, an external link to a FIFO and, when ``packing``, one real packing group."""
    from ellipslepc.io import write_packings
    if packing:
        write_packings(path, {"/data/g": _good_arrays(2)}, overwrite=True)
    with h5py.File(path, "a") as f:
        a = f.require_group("a")
        b = a.create_group("b")
        b["up"] = a                 # a -> b -> a ...
        a["self"] = a
        b["root"] = f["/"]
        f["soft"] = h5py.SoftLink("/a")
        fifo = path + ".fifo"
        if not os.path.exists(fifo):
            os.mkfifo(fifo)
        f["ext"] = h5py.ExternalLink(fifo, "/")


def test_a_walk_visits_each_object_once(tmp_path):
    """A file whose groups link to each other was walked forever."""
    p = str(tmp_path / "loop.h5")
    _linked(p)
    r = run_subprocess(["info", p], timeout=60)
    assert r.rc == 0, r.err
    assert r.out.count("/data/g") == 1
    from ellipslepc.io import list_packings
    assert list_packings(p) == ["/data/g"]
    q = str(tmp_path / "loop_only.h5")
    _linked(q, packing=False)
    _quick(["info", q], 2, "no packings", timeout=60)
    _quick(["figures", q, "--out", str(tmp_path / "f")], 2, None, timeout=60)


def test_a_study_file_with_a_byte_order_mark_is_read(tmp_path):
    cfg = str(tmp_path / "bom.toml")
    with open(cfg, "wb") as fh:
        fh.write(b"\xef\xbb\xbf" + FAULT_STUDY.encode())
    plain = str(tmp_path / "plain.toml")
    with open(plain, "w") as fh:
        fh.write(FAULT_STUDY)
    r = run_subprocess(["study", cfg, "--out", str(tmp_path / "r.h5"), "--partial",
                        "--no-figures", "--quiet"], timeout=60)
    assert r.rc == 0, r.err
    from ellipslepc.cli.study import read_config
    (a, ta, _), (b, tb, _) = read_config(cfg), read_config(plain)
    from ellipslepc.studies import config_digest
    assert config_digest(a) == config_digest(b) and ta == tb


# ------------------------------------------------------------------------------ issue 16: generators
#
# Property-based (hypothesis): argument vectors for every command, with values drawn from
# numbers that do and do not fit, non-numbers and outputs of every kind (new, existing with and
# without --force, FIFO, directory, symbolic link, an input, a missing or file parent); and
# damaged HDF5 structures (groups that link to each other, soft and external links, datasets of
# any shape, dtype and declared size, attributes that lie).  The property is the contract: exit
# status 0, 1 or 2; otherwise one line, no traceback, no "internal error"; no temporaries or
# locks left; no FIFO, directory or link replaced; no input changed; no existing file replaced
# without --force.  Runs in-process under ELLIPSLEPC_MEMORY_LIMIT=256M (any size that is
# accepted then runs briefly) with a timeout per example.

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

GEN_EXAMPLES = int(os.environ.get("ELLIPSLEPC_GEN_EXAMPLES", "40"))
GEN_LIMIT = "256M"

NUMBERS = st.one_of(
    st.sampled_from(["0", "1", "2", "3", "-1", "16", "0.5", "1.5", "1e-4", "1e-12", "nan", "inf",
                     "-inf", "1e308", "-0", "", "abc", "1,2", "1-3", "3-1", "0-99999999999",
                     "1e-9:1e-1:3", "1e-9:1e-1:9999999999", str(2 ** 63), str(2 ** 64),
                     str(10 ** 30), "0x10", " 5", "1_0", "low", "all", "M", "pw", "gb", "auto",
                     "fire", "dense", "slepc", "m", "both", "fixed", "bs", "/g", "/nope"]),
    st.integers(min_value=-10 ** 20, max_value=10 ** 20).map(str),
    st.floats(allow_nan=True, allow_infinity=True, width=64).map(repr),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
            max_size=6),
)

#: per command: (its options that take a value, its fixed arguments(fx, d) -> (args, inputs),
#: the output's suffix; None: no output)
GEN_COMMANDS = {
    "random": (["--dim", "--n", "--alpha", "--phi", "--ratio", "--large-fraction", "--seed"],
               lambda fx, d: ([], []), ".h5"),
    "info": (["--contact"], lambda fx, d: ([d["good"]], [d["good"]]), None),
    "relax": (["--minimizer", "--ftol", "--contact", "--checkpoint-every"],
              lambda fx, d: ([d["good"], "--quiet"], [d["good"]]), ".h5"),
    "matrix": (["--which", "--group", "--contact"],
               lambda fx, d: ([d["good"]], [d["good"]]), ".npz"),
    "modes": (["--solver", "--nev", "--bins", "--quantities", "--group", "--contact"],
              lambda fx, d: ([d["good"], "--quiet", "--dos"], [d["good"]]), ".h5"),
    "quartic": (["--modes", "--deltas", "--delta-unit", "--network", "--group"],
                lambda fx, d: ([d["good"], "--modes-file", d["modes"], "--quiet"],
                               [d["good"], d["modes"]]), ".h5"),
    "export": (["--group", "--modes", "--animate", "--frames", "--amplitude"],
               lambda fx, d: ([d["good"]], [d["good"]]), ".xyz"),
    "pack": (["--dim", "--alpha", "--dphi", "--seed", "--seeds", "--contact", "--vtol", "--ratio",
              "--large-fraction"],
             lambda fx, d: (["--n", "16", "--quiet", "--minimizer", "auto"], []), ".h5"),
}
OUTPUT_KINDS = ["new", "existing", "existing+force", "fifo+force", "dir+force",
                "symlink+force", "input+force", "missing-dir", "parent-is-file"]


#: values a careful user gives (so that generated runs get past the parser and reach the
#: checks and the work); any other value comes from NUMBERS
VALID = {"--dim": ["2", "3"], "--n": ["16", "24", "2", "3"], "--alpha": ["1", "1.5", "2", "10"],
         "--phi": ["0.3", "0.8", "1.5"], "--ratio": ["1", "1.4", "3"],
         "--large-fraction": ["0", "0.3", "1"], "--seed": ["0", "1", str(2 ** 63 - 1)],
         "--contact": ["pw", "gb"], "--minimizer": ["auto", "fire"], "--ftol": ["1e-6", "1e-30"],
         "--checkpoint-every": ["0.001", "300"], "--which": ["M", "H", "S"],
         "--group": ["/g", "/nope"], "--solver": ["dense", "slepc", "auto"],
         "--nev": ["1", "3", "46", "47", "100"], "--bins": ["3", "50", "100000"],
         "--quantities": ["all", "m"], "--modes": ["low", "all", "3", "3,5", "0-5", "0", "1"],
         "--deltas": ["1e-4", "1e-6:1e-2:3", "1e300"], "--delta-unit": ["bs", "abs"],
         "--network": ["fixed", "both"], "--animate": ["1", "3", "1000"],
         "--frames": ["1", "3", "100000"], "--amplitude": ["0.1", "1e6"],
         "--dphi": ["1e-4", "1e-6"], "--seeds": ["1-2", "1,3", str(2 ** 63 - 2) + "-" +
                                                 str(2 ** 63 - 1)],
         "--vtol": ["1e-16", "1e-3"]}


def option_values(o):
    valid = st.sampled_from(VALID.get(o, ["1"]))
    return st.one_of(valid, valid, valid, NUMBERS)


@st.composite
def argument_vectors(draw):
    cmd = draw(st.sampled_from(sorted(GEN_COMMANDS)))
    opts, _, suffix = GEN_COMMANDS[cmd]
    chosen = draw(st.lists(st.sampled_from(opts), max_size=3, unique=True))
    values = [(o, draw(option_values(o))) for o in chosen]
    kind = draw(st.sampled_from(OUTPUT_KINDS)) if suffix else None
    extra = draw(st.sampled_from([[], [], [], [], [], ["--bogus"], ["--force"]]))
    return cmd, values, kind, extra


def _gen_case(fx, d, cmd, values, kind, extra):
    """(args, inputs, output, what the output was before)."""
    good = os.path.join(d, "good.h5")
    shutil.copy(fx.good, good)
    modes = os.path.join(d, "modes.h5")
    shutil.copy(fx.modes, modes)
    opts, fixed, suffix = GEN_COMMANDS[cmd]
    args, inputs = fixed(fx, dict(good=good, modes=modes))
    out = None
    if suffix:
        out = os.path.join(d, "out" + suffix)
        base = kind.split("+")[0]
        if base == "existing":
            with open(out, "wb") as fh:
                fh.write(b"existing")
        elif base == "fifo":
            os.mkfifo(out)
        elif base == "dir":
            os.mkdir(out)
        elif base == "symlink":
            os.symlink(good, out)
        elif base == "input":
            out = inputs[0] if inputs else out
        elif base == "missing-dir":
            out = os.path.join(d, "no", "such", "out" + suffix)
        elif base == "parent-is-file":
            out = os.path.join(good, "out" + suffix)
        args = args + ["--out", out] + (["--force"] if kind.endswith("+force") else [])
    for o, v in values:
        args.append(f"{o}={v}")
    return [cmd] + args + list(extra), inputs, out


def _snapshot(d):
    snap = {}
    for root, dirs, files in os.walk(d):
        for x in dirs + files:
            p = os.path.join(root, x)
            st_ = os.lstat(p)
            if os.path.islink(p):
                snap[p] = ("link", os.readlink(p))
            elif os.path.isdir(p):
                snap[p] = ("dir",)
            elif not os.path.isfile(p):
                snap[p] = ("special", st_.st_mode)
            else:
                with open(p, "rb") as fh:
                    snap[p] = ("file", fh.read())
    return snap


def _inproc(args, timeout=60):
    from ellipslepc.cli import main
    so, se = io.StringIO(), io.StringIO()

    def alarm(*_):
        raise _Timeout()
    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    rc, exc = None, None
    try:
        with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
            rc = main(list(args))
    except _Timeout:
        exc = f"still running after {timeout} s"
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 1
    except BaseException as e:  # noqa: BLE001
        exc = f"{type(e).__name__}: {e}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    return Result(rc, so.getvalue(), se.getvalue(), exc)


def judge_generated(args, inputs, out, before, after, r):
    """Problems with one generated run (an empty list: the contract holds)."""
    bad = []
    if r.exc:
        return [f"exception escaped: {r.exc}"]
    if r.rc not in (0, 1, 2):
        bad.append(f"exit status {r.rc}")
    lines = [ln for ln in r.err.strip().splitlines() if ln.strip()]
    if r.rc != 0 and len(lines) != 1:
        bad.append(f"{len(lines)} lines on stderr")
    if "Traceback" in r.err or "internal error" in r.err:
        bad.append("traceback or internal error: " + r.err.strip()[-200:])
    left = [p for p in after if ".tmp-" in os.path.basename(p) or p.endswith(".lock")]
    if left:
        bad.append(f"left {left}")
    for p, was in before.items():
        now = after.get(p)
        if p in inputs and now != was:
            bad.append(f"input {p} changed")
        elif was[0] in ("link", "dir", "special") and (now is None or now[0] != was[0]):
            bad.append(f"{was[0]} {p} replaced")
        elif p == out and was[0] == "file" and now != was and \
                not (r.rc == 0 and "--force" in args):
            bad.append(f"existing {p} replaced without --force")
    if r.rc != 0 and out is not None and out not in before and os.path.lexists(out):
        bad.append(f"refused, but wrote {out}")
    return bad


def run_generated(fx, d, case):
    cmd, values, kind, extra = case
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    args, inputs, out = _gen_case(fx, d, cmd, values, kind, extra)
    before = _snapshot(d)
    old = os.environ.get("ELLIPSLEPC_MEMORY_LIMIT")
    os.environ["ELLIPSLEPC_MEMORY_LIMIT"] = GEN_LIMIT
    try:
        r = _inproc(args)
    finally:
        if old is None:
            os.environ.pop("ELLIPSLEPC_MEMORY_LIMIT", None)
        else:
            os.environ["ELLIPSLEPC_MEMORY_LIMIT"] = old
    return args, r, judge_generated(args, inputs, out, before, _snapshot(d), r)


GENERATED = []      # (args, result, problems) of every generated run (the bench counts them)


@settings(max_examples=GEN_EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(case=argument_vectors())
def _check_generated_vector(fx_dir, case):
    fx, d = fx_dir
    args, r, bad = run_generated(fx, d, case)
    GENERATED.append((args, r, bad))
    assert not bad, (args, bad, r.err[-300:])


def test_generated_argument_vectors(fx, tmp_path):
    """Hypothesis: argument vectors of every writing command and outputs of every kind."""
    _check_generated_vector((fx, str(tmp_path / "gen")))


# damaged HDF5 structures -----------------------------------------------------------

NAMES = st.sampled_from(["g", "a", "b", "position", "orientation", "semi_axes", "box", "mass",
                         "inertia", "eigenvalues", "x"])
SHAPES = st.sampled_from([(), (0,), (3,), (24,), (24, 2), (24, 3), (23, 2), (2,), (24, 1),
                          "huge"])
DTYPES = st.sampled_from(["f8", "f4", "i4", "u1", "S3", "?", "c16", "compound"])


@st.composite
def damaged_files(draw):
    """A description of an HDF5 file: nodes (groups and datasets) and links between groups."""
    n_groups = draw(st.integers(1, 5))
    groups = ["/"] + [f"/{draw(NAMES)}{k}" if draw(st.booleans()) else f"/{draw(NAMES)}"
                      for k in range(n_groups)]
    datasets = draw(st.lists(st.tuples(st.integers(0, n_groups), NAMES, SHAPES, DTYPES,
                                       st.sampled_from([None, 0.5, np.nan, np.inf, -1.0, 0.0])),
                             max_size=8))
    attrs = draw(st.lists(st.tuples(st.integers(0, n_groups),
                                    st.sampled_from(["format", "format_version", "N", "dim",
                                                     "alpha", "seed", "contact_model"]),
                                    st.sampled_from(["ellipslepc-packing", b"ellipslepc-packing",
                                                     "ellipslepc-modes", 1, 2, -1, 24, 10 ** 12,
                                                     1.5, "pw", "x", np.nan])),
                          max_size=6))
    links = draw(st.lists(st.tuples(st.integers(0, n_groups), st.integers(0, n_groups),
                                    st.sampled_from(["hard", "soft", "dangling", "external",
                                                     "external-fifo"])), max_size=4))
    real = draw(st.one_of(st.none(), st.integers(0, n_groups)))   # where a real packing goes
    return groups, datasets, attrs, links, real


def make_damaged(path, desc, good_arrays):
    groups, datasets, attrs, links, real = desc
    with h5py.File(path, "w") as f:
        made = []
        for g in groups:
            made.append(f.require_group(g) if g != "/" else f)
        if real is not None:        # a real packing, which the damage below may hit
            r = made[real]
            for k, v in good_arrays.items():
                if k not in r:
                    r[k] = v
            r.attrs["format"] = "ellipslepc-packing"
        for k, (gi, name, shape, dtype, value) in enumerate(datasets):
            g = made[gi]
            if name in g:
                continue
            if shape == "huge":
                g.create_dataset(name, shape=(10 ** 10, 2), dtype="f8", chunks=(256, 2))
                continue
            if dtype == "compound":
                data = np.zeros(shape, dtype=[("x", "f8"), ("y", "f8")])
            elif dtype == "S3":
                data = np.full(shape, b"abc", dtype="S3")
            else:
                with np.errstate(invalid="ignore"):
                    data = np.full(shape, 0.5 if value is None else value).astype(dtype)
            g[name] = data
        for gi, key, value in attrs:
            made[gi].attrs[key] = value
        for k, (src, dst, kind) in enumerate(links):
            g, name = made[src], f"link{k}"
            if name in g:
                continue
            if kind == "hard":
                g[name] = made[dst]
            elif kind == "soft":
                g[name] = h5py.SoftLink(made[dst].name)
            elif kind == "dangling":
                g[name] = h5py.SoftLink("/nowhere")
            elif kind == "external":
                g[name] = h5py.ExternalLink(os.path.join(os.path.dirname(path), "missing.h5"), "/")
            else:
                fifo = os.path.join(os.path.dirname(path), "fifo")
                if not os.path.exists(fifo):
                    os.mkfifo(fifo)
                g[name] = h5py.ExternalLink(fifo, "/")


DAMAGED = []


@settings(max_examples=GEN_EXAMPLES * 2, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(desc=damaged_files())
def _check_damaged(fx_dir, desc):
    fx, d = fx_dir
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    path = os.path.join(d, "damaged.h5")
    make_damaged(path, desc, fx.arrays)
    problems = []
    for args in (["info", path], ["export", path, "--out", os.path.join(d, "o.xyz")],
                 ["quartic", fx.good, "--modes-file", path, "--out", os.path.join(d, "q.h5"),
                  "--quiet"]):
        before = _snapshot(d)
        old = os.environ.get("ELLIPSLEPC_MEMORY_LIMIT")
        os.environ["ELLIPSLEPC_MEMORY_LIMIT"] = GEN_LIMIT
        try:
            r = _inproc(args, timeout=30)
        finally:
            if old is None:
                os.environ.pop("ELLIPSLEPC_MEMORY_LIMIT", None)
            else:
                os.environ["ELLIPSLEPC_MEMORY_LIMIT"] = old
        bad = judge_generated(args, [path], None, before, _snapshot(d), r)
        DAMAGED.append((args, r, bad))
        problems += [(args[0], b) for b in bad]
        for p in (os.path.join(d, "o.xyz"), os.path.join(d, "q.h5")):
            if os.path.exists(p):
                os.remove(p)
    assert not problems, (desc, problems)


def test_generated_damaged_hdf5(fx, tmp_path):
    """Hypothesis: damaged HDF5 structures into the readers (info, export, quartic's modes
    file): refused in one line or read, never walked forever, never an internal error."""
    _check_damaged((fx, str(tmp_path / "dmg")))
