"""./run bench quartic_band: the cost of the quartic response of a whole band (issue 14).

The paper-scale studies analyse every mode of the quartic band (``[quartic] modes = "band"``),
which is most of a 3D N = 512 study task.  This times ``analysis.quartic.analyse`` on one
packing: the band's modes (or --modes K of them, evenly spread over the band) on the study's
delta grid (--per-decade points a decade from 1e-9 to 1e-1 b_s sqrt(m)), after the spectrum.

The packing: --packing FILE [--group G] (a packing file or a study's results file or shard:
its groups hold the packing), or made here with --dim/--n/--alpha/--dphi/--seed (relax.jam).
--save OUT.npz keeps the datasets (to compare two versions of the code bitwise; an
existing file only with --force).
Prints one line per stage, the wall times, the per-mode cost, the load average and peak RSS.
"""
import argparse
import os
import resource
import sys
import time

import numpy as np

from ellipslepc import spectra
from ellipslepc.analysis import quartic as q
from ellipslepc.errors import EllipslepcError
from ellipslepc.io import read_packing
from ellipslepc.relax import jam
from ellipslepc.studies.config import QuarticConfig
from ellipslepc.studies.runner import quartic_deltas


def main(argv=None):
    ap = argparse.ArgumentParser(prog="./run bench quartic_band")
    ap.add_argument("--packing")
    ap.add_argument("--group")
    ap.add_argument("--dim", type=int, default=3)
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--alpha", type=float, default=1.01)
    ap.add_argument("--dphi", type=float, default=1e-6)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--modes", type=int, default=0, help="0: the whole band")
    ap.add_argument("--per-decade", type=int, default=2)
    ap.add_argument("--save")
    ap.add_argument("--force", action="store_true", help="replace an existing --save file")
    a = ap.parse_args(argv)
    if a.packing is None and a.group is not None:
        ap.error("--group needs --packing")
    if a.save and os.path.exists(a.save) and not a.force:
        ap.error(f"--save {a.save} exists (--force replaces it)")
    try:
        return run(a)
    except EllipslepcError as e:
        print(f"quartic_band: {e}", file=sys.stderr)
        return 2


def run(a):
    t0 = time.perf_counter()
    if a.packing:
        pk = read_packing(a.packing, a.group)
        what = f"{a.packing}:{a.group}"
    else:
        pk = jam(a.n, a.dim, a.alpha, dphis=(a.dphi,), seed=a.seed).packings[a.dphi]
        what = f"jam({a.n}, {a.dim}, {a.alpha}, dphi={a.dphi:g}, seed={a.seed})"
    t1 = time.perf_counter()
    m = spectra.analyse(pk, solver="auto", vectors=True, model=pk.contact_model)
    modes = q.modes_from_group(m.datasets, m.attrs, pk)
    nq = int(modes.n_quartic)
    if nq <= 0:
        print(f"quartic_band: {what} has no quartic band (n_quartic = {nq})", file=sys.stderr)
        return 2
    band = modes.nontrivial[:nq]
    idx = band if a.modes <= 0 or a.modes >= nq else \
        band[np.linspace(0, nq - 1, a.modes).astype(int)]
    t2 = time.perf_counter()
    # the study's grid ([quartic] delta_min .. delta_max, per_decade points a decade)
    deltas = quartic_deltas(q.Reference(pk, reach=1e-300).delta_unit,
                            QuarticConfig(per_decade=a.per_decade))
    r = q.analyse(pk, modes=modes, select=idx, deltas=deltas, networks=("fixed", "free"),
                  model=pk.contact_model)
    t3 = time.perf_counter()
    if a.save:
        np.savez(a.save, **{k: np.asarray(v) for k, v in r.datasets.items()})
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"packing: {what}, dim {pk.dim}, N {pk.N}, band {nq} modes, {len(idx)} analysed, "
          f"{len(deltas)} deltas")
    print(f"packing {t1 - t0:.1f} s, spectrum {t2 - t1:.1f} s, quartic {t3 - t2:.1f} s "
          f"({1e3 * (t3 - t2) / len(idx):.1f} ms a mode), <delta*> "
          f"{r.attrs['delta_star_low'] / r.attrs['delta_unit_bs']:.4g} b_s")
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}, peak RSS {rss:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
