"""Make the spectra of a study's kept packings again and compare them with the stored ones: a
check that the process which stored them ran the right kernels.

    ./run py studies/runs/recheck_spectra.py studies/runs/finite-size/results.h5.parts

For every stored packing (the onset and the ladder) the eigenvalues of M, H and S and the
zero-mode count of H are made again from its configuration (ellipslepc.spectra.analyse, dense,
as the study makes them) in this process, and the relative force residual is measured again.
One line per packing: the largest difference of the sorted eigenvalues of M, H and S over the
largest eigenvalue of each, n_quartic stored / now, and the residual stored / now.  Written for
the Numba cache fault of 2026-12-18 (docs/robustness.md, "Numba's cache"), where a process
that had loaded the 3D kernels first computed 2D contact derivatives with the 3D body.  Reads
only; the exit status is 1 if any packing differs by more than --tol, else 0.
"""
import argparse
import glob
import os
import sys

import h5py
import numpy as np

from ellipslepc import spectra
from ellipslepc.io import read_packings
from ellipslepc.mechanics.potential import system_from_packing
from ellipslepc.relax.driver import measured_residual
from ellipslepc.studies.runner import LEFT_OUT

KEYS = ("eigenvalues", "h_eigenvalues", "s_eigenvalues")


def recheck(g, pk):
    """(largest relative difference over KEYS, n_quartic stored, now, residual stored, now) of
    the packing pk stored in the h5py group g."""
    old = {k: np.sort(g[k][()]) for k in KEYS if k in g}
    nq_old = int(g.attrs.get("n_quartic", -1))
    res_old = float(g.attrs.get("residual", np.nan))
    # "try": a count without a gap now is a difference (n_quartic -1), not a stop
    m = spectra.analyse(pk, solver="dense", dos=False, zero_count="try")
    diff = 0.0
    for k, w in old.items():
        new = np.sort(np.asarray(m.datasets[k]))
        scale = max(float(np.max(np.abs(w))), 1e-300)
        diff = max(diff, float(np.max(np.abs(new - w))) / scale if new.shape == w.shape
                   else np.inf)
    res_new = measured_residual(system_from_packing(pk))[1]
    return diff, nq_old, int(m.attrs.get("n_quartic", -1)), res_old, res_new


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("parts", nargs="+")
    ap.add_argument("--tol", type=float, default=1e-8,
                    help="largest accepted relative difference of the eigenvalues")
    a = ap.parse_args(argv)
    bad = n = 0
    worst = 0.0
    for parts in a.parts:
        for path in sorted(glob.glob(os.path.join(parts, "task*.h5"))):
            packings = read_packings(path)
            with h5py.File(path, "r") as f:
                for name, pk in packings.items():
                    if name.startswith(f"/{LEFT_OUT}/"):    # not analysed: nothing to compare
                        continue
                    diff, nq0, nq1, r0, r1 = recheck(f[name], pk)
                    off = diff > a.tol or nq0 != nq1
                    bad += off
                    n += 1
                    worst = max(worst, diff)
                    print(f"{os.path.basename(path)} {name:42s} d_eig={diff:9.2e} "
                          f"n_quartic {nq0}/{nq1} residual {r0:9.2e}/{r1:9.2e}"
                          f"{'  DIFFERS' if off else ''}", flush=True)
    print(f"{n} packings; {bad} differ (tol {a.tol:g}); largest relative eigenvalue "
          f"difference {worst:.3g}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
