"""`ellipslepc quartic PACK.h5 --modes-file MODES.h5 --out Q.h5`: energy along modes (issue 5).

Perturbs every packing of PACK.h5 along eigenvectors of M read from MODES.h5 (written by
`ellipslepc modes --vectors`; the groups must match, checked by packing digest) and writes
Delta V / N against delta, the Eq. 22 fit, delta*, the contact-network changes and the H/S
decomposition (docs/quartic.md, docs/format.md "Quartic files").
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np

from .. import memory
from ..analysis import quartic as q
from ..io.packings import read_packing, read_packings
from ..io.results import list_results
from .args import UsageError, check_output, count_ranges, output_lock

HELP = "energy response along modes, delta*, contact changes (docs/quartic.md)"


def add_arguments(p):
    p.add_argument("file", help="packing file")
    p.add_argument("--modes-file", required=True, help="modes file with eigenvectors (--vectors)")
    p.add_argument("--modes", default="low",
                   help="low (the quartic band; default), all (every stored non-trivial "
                        "vector), spread:K (K modes evenly spaced across the quartic band) "
                        "or a list of indices into eigenvalues, e.g. 3,5,10-12")
    p.add_argument("--deltas", default=None, nargs="+",
                   help="amplitudes (> 0), or LO:HI:COUNT for log-spaced ones; default "
                        "1e-9:1e-1:33 in units of --delta-unit bs")
    p.add_argument("--delta-unit", choices=("file", "bs"), default="bs",
                   help="unit of --deltas: file (the file's length x sqrt(mass)) or bs "
                        "(b_s sqrt(m), b_s = 2 B_min, the default); the output is in file units")
    p.add_argument("--network", choices=("both", "fixed"), default="both",
                   help="fixed: only the original contact network (skip the free one)")
    p.add_argument("--relax", action="store_true",
                   help="also relax the degrees of freedom orthogonal to the mode (dV_relaxed)")
    p.add_argument("--direct", action="store_true",
                   help="also the naive difference of totals V(u') - V(u) (dV_direct)")
    p.add_argument("--group", default=None, help="only this packing group")
    p.add_argument("--out", required=True)
    p.add_argument("--force", action="store_true")
    p.add_argument("--quiet", action="store_true")


def parse_deltas(tokens):
    """['1e-8', '1e-6'] or ['1e-9:1e-1:33'] -> list of floats (UsageError on bad input)."""
    out = []
    for t in tokens:
        if ":" in t:
            parts = t.split(":")
            try:
                lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
                if len(parts) != 3:
                    raise ValueError
            except (ValueError, IndexError):
                raise UsageError(f"--deltas: expected LO:HI:COUNT, got {t!r}") from None
            if not (lo > 0 and hi > 0 and math.isfinite(lo) and math.isfinite(hi)):
                raise UsageError(f"--deltas: delta must be > 0, got {t!r}")
            if n < 1:
                raise UsageError(f"--deltas: COUNT must be >= 1, got {t!r}")
            # the grid's size before it is built (1e-9:1e-1:10000000000 took the machine down)
            memory.check(f"--deltas {t} ({n} points)", memory.estimate_deltas(len(out) + n))
            out.extend(np.logspace(math.log10(lo), math.log10(hi), n).tolist())
        else:
            try:
                v = float(t)
            except ValueError:
                raise UsageError(f"--deltas: not a number: {t!r}") from None
            if not (math.isfinite(v) and v > 0):
                raise UsageError(f"--deltas: delta must be finite and > 0, got {t}")
            out.append(v)
    return out


def check_outputs_of(a):
    if not a.out.endswith((".h5", ".hdf5")):
        raise UsageError("--out: the quartic file must end in .h5 or .hdf5")
    check_output(a.out, a.force, inputs=[a.file, a.modes_file])


def run(a, petsc_args):
    with output_lock(a.out, lambda: check_outputs_of(a)):
        return cmd_quartic(a, petsc_args)


def cmd_quartic(a, petsc_args):
    deltas = parse_deltas(a.deltas) if a.deltas else None
    packs = {a.group: read_packing(a.file, a.group)} if a.group else read_packings(a.file)
    if not packs:
        raise UsageError(f"{a.file}: holds no packings")
    try:
        have = set(list_results(a.modes_file, q.MODES_FORMAT))
    except ValueError as e:
        raise UsageError(f"--modes-file: {e}") from None
    if a.modes not in ("low", "all"):          # an index list: its size before it is built
        count, top = count_ranges(a.modes)
        n_max = max(pk.N * pk.d_f for pk in packs.values())
        if count > n_max or (top is not None and top >= n_max):
            raise UsageError(f"ellipslepc quartic: --modes {a.modes}: more or higher indices "
                             f"than the {n_max} modes of the largest packing")
    plans = {}
    # every check before any work: nothing is written on bad input
    for g, pk in packs.items():
        if g not in have:
            raise UsageError(f"--modes-file: {a.modes_file} has no modes group {g} "
                             f"(it does not belong to {a.file})")
        try:
            modes = q.read_modes_for(a.modes_file, g, pk)
            idx = q.select_modes(modes, a.modes)
            ref_units = q.Reference(pk, reach=1e-300)
            if deltas is None:
                dl = q.default_deltas(ref_units)
            else:
                scale = ref_units.delta_unit if a.delta_unit == "bs" else 1.0
                dl = q.check_deltas(np.asarray(deltas) * scale, pk)
        except q.QuarticInputError as e:
            raise UsageError(f"ellipslepc quartic: {g}: {e}") from None
        plans[g] = (modes, idx, dl)
    for g, pk in packs.items():
        modes, idx, dl = plans[g]
        memory.check(f"quartic of {g} (N = {pk.N}, {pk.dim}D, {len(idx)} modes)",
                     memory.estimate_quartic(pk.N, pk.dim, len(idx), len(idx), len(dl)))
    results = {}
    t0 = time.perf_counter()
    networks = ("fixed", "free") if a.network == "both" else ("fixed",)
    for g, pk in packs.items():
        modes, idx, dl = plans[g]
        r = q.analyse(pk, modes, select=idx, deltas=dl, networks=networks, relax=a.relax,
                      direct=a.direct)
        results[g] = r
        if not a.quiet:
            at = r.attrs
            print(f"[quartic] {g}: {len(idx)} modes, n_quartic={at['n_quartic']}, "
                  f"<delta*>_low = {at['delta_star_low'] / at['delta_unit_bs']:.4g} b_s "
                  f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)
    q.write_quartic(a.out, results, packing_file=a.file, modes_file=a.modes_file,
                    overwrite=a.force)
    print(f"wrote {a.out}: {len(results)} quartic group(s)")
    return 0
