"""How far the zero-mode count of H stands from its refusal threshold (GAP_MIN), packing by
packing, in a study's kept shards: the margin a change of GAP_MIN would have.

    ./run py studies/runs/gap_margin.py studies/runs/finite-size/results.h5.parts \
        studies/runs/paper-3d/results.h5.parts

For every stored packing (the onset and the ladder) the count of the rattler-free contacts is
made again from its configuration, as the study's analysis makes it
(ellipslepc.spectra.nullspace.h_zero_modes: G = B B^T of the rattler-free contacts on the
non-trivial DOFs of the non-rattlers, every eigenvalue, dense). Gap ratios r_k as in that module
(nullspace.gap_ratios: r_k = a_{k+1} / max(a_k, eps ||G||)) over the candidates whose zeros lie
below ZERO_REL ||G||. One line per packing: the accepted k = n_ss and its r_k (or the refusal),
the largest other ratio (the runner-up a lower GAP_MIN would have to stay above), a_1 / ||G||,
and the square of the packing's relative force residual (the level a force-balance error puts
the lowest zero of G at). Then the smallest accepted ratio and the largest runner-up over all
packings. Reads only; the exit status is 0.
"""
import argparse
import glob
import os
import sys

import numpy as np

from ellipslepc.errors import SolveError
from ellipslepc.mechanics.assembly import contact_order
from ellipslepc.io import read_packings
from ellipslepc.mechanics.potential import system_from_packing
from ellipslepc.relax.driver import measured_residual
from ellipslepc.spectra.common import counting
from ellipslepc.spectra.nullspace import (GAP_MIN, gap_count, gap_ratios, gram_rows,
                                         inf_norm, quartic_contacts)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from off_floor import as_they_end  # noqa: E402


def lowest_of_g(pk, system, cnt):
    """(eigenvalues, ||G||_inf) of G of the rattler-free contacts (nullspace.quartic_contacts,
    in the count's contact order), every eigenvalue (dense)."""
    pairs, lam, keep = quartic_contacts(pk, cnt)
    cpairs, perm = contact_order(pairs)
    G = gram_rows(pk, system, cpairs, np.asarray(lam, dtype=float)[perm], keep, 0, len(cpairs))
    return np.linalg.eigvalsh(G.toarray()), inf_norm(G)


def margin(pk):
    """(k, r_k, runner-up ratio, a_1 / ||G||, rel residual^2, refused) of one packing."""
    system = system_from_packing(pk)
    cnt = counting(pk)
    rel = measured_residual(system)[1]
    w, scale = lowest_of_g(pk, system, cnt)
    try:
        gap_count(w, scale, len(w))
        refused = False
    except SolveError:
        refused = True
    r, valid, _ = gap_ratios(w, scale)
    r = np.where(valid, r, 0.0)
    k = int(np.argmax(r))
    other = float(np.max(np.delete(r, k))) if len(r) > 1 else 0.0
    return k, float(r[k]), other, float(np.sort(np.abs(w))[0] / scale), rel ** 2, refused


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("parts", nargs="+")
    a = ap.parse_args(argv)
    rows = []
    for parts in a.parts:
        for path in sorted(glob.glob(os.path.join(parts, "task*.h5"))):
            for name, pk in read_packings(path).items():
                if as_they_end(pk.extra_attrs):       # not minimised to the floor
                    continue
                k, rk, other, a1, rho2, err = margin(pk)
                rows.append((rk, other, err))
                print(f"{os.path.basename(path)} {name:42s} n_ss={k} r={rk:9.3g} runner-up "
                      f"{other:9.3g} a_1/||G||={a1:9.3g} rho^2={rho2:9.3g}"
                      f"{'  REFUSED' if err else ''}", flush=True)
    acc = [r for r, _, e in rows if not e]
    print(f"{len(rows)} packings, {len(acc)} counted (GAP_MIN {GAP_MIN:g}); smallest accepted "
          f"ratio {min(acc):.3g}; largest runner-up {max(o for _, o, _ in rows):.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
