"""FIRE's rotational inertia against the cost of one jammed protocol step near spheres.

The minima of V do not depend on the masses FIRE integrates with, only the path to them does:
scaling every moment of inertia by c < 1 speeds up the rotations, which near spheres are the
softest directions of V (their stiffness goes to zero with alpha - 1).  This replays the
paper's protocol (relax.protocol.find_onset) of one packing up to its first jammed step (the
first with V/N > 2 V_tol), then relaxes that step from the same start once per c, as the
protocol does (relax with vstop = V_tol, vabove = 2 V_tol), and prints one line per c: FIRE
steps, Newton iterations, the status, V/N at the decision, wall and CPU seconds.

    ./run bench inertia [--dim 3] [--n 512] [--alpha 1.001] [--seed 2] [--c 1,1e-3]

One thread (NUMBA_NUM_THREADS=1); the replay costs as much as the protocol up to that step
(3D N = 512, alpha = 1.001: about 5 minutes).  A c whose step takes longer than --tmax seconds
is stopped after the FIRE chunk that passes it (line "stopped").
"""
import argparse
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from ellipslepc.core.packing import packing_fraction, random_packing  # noqa: E402
from ellipslepc.relax import driver, protocol  # noqa: E402
from ellipslepc.relax.protocol import V_TOL  # noqa: E402


class _Found(Exception):
    pass


class _Stop(Exception):
    pass


def first_jammed_start(pk):
    """(position, orientation, semi_axes) at the start of pk's first jammed protocol step."""
    real = protocol.relax
    seen = {}

    def relax(system, *a, **kw):
        start = (system.position.copy(), system.orientation.copy(), system.semi_axes.copy())
        r = real(system, *a, **kw)
        if r.energy / system.N > 2 * V_TOL:
            seen["start"] = start
            raise _Found
        return r
    protocol.relax = relax
    try:
        protocol.find_onset(pk)
    except _Found:
        return seen["start"]
    finally:
        protocol.relax = real
    raise SystemExit("inertia: the protocol found the onset without a jammed step")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="./run bench inertia", description=__doc__.split("\n")[0])
    ap.add_argument("--dim", type=int, default=3, choices=(2, 3))
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--alpha", type=float, default=1.001)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--c", default="1,1e-3", help="inertia scales, comma-separated")
    ap.add_argument("--tmax", type=float, default=1800.0)
    a = ap.parse_args(argv)
    try:
        scales = [float(x) for x in a.c.split(",")]
    except ValueError:
        print(f"inertia: --c must be numbers separated by commas, got {a.c!r}", file=sys.stderr)
        return 2
    pk = random_packing(a.n, a.dim, a.alpha, 0.2, seed=a.seed)
    t = time.perf_counter()
    pos, mu, semi = first_jammed_start(pk)
    phi = packing_fraction(semi, pk.box, a.dim)
    print(f"d{a.dim} N{a.n} alpha {a.alpha} seed {a.seed}: first jammed step at phi = {phi:.10f}"
          f" (replay {time.perf_counter() - t:.0f} s)", flush=True)
    fire, newton = driver.fire_minimize, driver.newton_polish
    for c in scales:
        count = dict(its=0)
        t0, c0 = time.perf_counter(), time.process_time()

        def fm(*args, **kw):
            r = fire(*args, **kw)
            if time.perf_counter() - t0 > a.tmax:
                raise _Stop
            return r

        def nw(*args, **kw):
            r = newton(*args, **kw)
            count["its"] += r.iterations
            return r
        driver.fire_minimize, driver.newton_polish = fm, nw
        system = protocol._system(pos, mu, semi, pk.box, "pw")
        try:
            r = driver.relax(system, pk.mass, c * pk.inertia, vstop=V_TOL,
                             ftol=1e-15 * semi[:, 1].min(), vabove=2 * V_TOL)
            what = (f"FIRE steps {r.steps}, Newton its {count['its']}, {r.status}, "
                    f"V/N = {r.energy / a.n:.6e}")
        except _Stop:
            what = "stopped"
        finally:
            driver.fire_minimize, driver.newton_polish = fire, newton
        print(f"  c = {c:g}: {what}; wall {time.perf_counter() - t0:.1f} s, "
              f"CPU {time.process_time() - c0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
