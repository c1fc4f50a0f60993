"""The kept shards of a study with a packing not at the round-off floor, and (with --set-aside)
those shards moved out of the parts directory, so that the study makes those tasks again.

    ./run py studies/runs/off_floor.py studies/runs/finite-size/results.h5.parts
    ./run py studies/runs/off_floor.py out/finite-size/results.h5.parts --set-aside DIR

For every packing of every task<k>.h5 (the onset and the ladder) its residual,
max_i max(|F_i|, |T_i| / B_i) measured again from its stored configuration, over the settle
target, 10x the floor scale (ellipslepc.relax.protocol.settle_target): above 1, the packing was
stored from a state the polish left above the floor, which the protocol now minimises on
(relax.protocol.settle: find_onset's window steps, jam's ladder), so that task's packings would
not be found again by today's code (damped MD's and the V_tol rule's packings, kept as they
end, are not measured).  One line per packing; the exit status is 0.
--set-aside DIR moves the shards with a packing above 1 into DIR (created; a shard already there
is refused, nothing moved), together with their tasks' protocol checkpoints.  --ladder: only
the ladder packings count, for shards whose onsets today's code makes alike (made from 7310b36
on, where find_onset settles its window steps: an onset above the target is then one settle
kept as it stood).
"""
import argparse
import glob
import os
import shutil
import sys

import h5py

from ellipslepc.mechanics.potential import System
from ellipslepc.relax.driver import measured_residual
from ellipslepc.relax.protocol import settle_target


def as_they_end(attrs):
    """A packing the protocol keeps as its minimiser ends it, not at the floor: damped MD's
    (minimizer md) and the paper's V_tol stop rule's (stop vtol).  Not measured."""
    return attrs.get("minimizer") == "md" or attrs.get("stop") == "vtol"


def packings(path):
    """(group name, residual over target, relative residual, V/N) of each packing in a shard."""
    out = []
    with h5py.File(path, "r") as f:
        def visit(name, o):
            if (isinstance(o, h5py.Group) and "position" in o and "semi_axes" in o
                    and not as_they_end(o.attrs)):
                s = System(o["position"][()], o["orientation"][()], o["semi_axes"][()],
                           o["box"][()])
                res, rel = measured_residual(s)
                out.append((name, res / settle_target(s), rel, s.energy() / s.N))
        f.visititems(visit)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("parts")
    ap.add_argument("--set-aside", metavar="DIR")
    ap.add_argument("--ladder", action="store_true",
                    help="only the ladder packings count (shards whose onsets are today's)")
    a = ap.parse_args(argv)
    if not os.path.isdir(a.parts):
        print(f"off_floor: {a.parts}: no such directory", file=sys.stderr)
        return 2
    off = []
    for p in sorted(glob.glob(os.path.join(a.parts, "task*.h5"))):
        for name, ratio, rel, vn in packings(p):
            counts = not (a.ladder and name.endswith("/onset"))
            flag = ("OFF" if counts else "(onset)") if ratio > 1 else ""
            print(f"{os.path.basename(p)} {name:44s} V/N={vn:.4e} residual {rel:.1e} of the "
                  f"contact force, {ratio:8.2f}x the target {flag}")
            if ratio > 1 and counts:
                off.append(p)
    print(f"{len(set(off))} shard(s) with a packing above the target")
    if a.set_aside and off:
        os.makedirs(a.set_aside, exist_ok=True)
        moves = []
        for p in sorted(set(off)):
            stem = os.path.basename(p)[:-len(".h5")]
            for q in [p] + glob.glob(os.path.join(a.parts, stem + ".jam.*.ckpt")):
                dst = os.path.join(a.set_aside, os.path.basename(q))
                if os.path.exists(dst):
                    print(f"off_floor: {dst} exists; nothing moved", file=sys.stderr)
                    return 2
                moves.append((q, dst))
        for q, dst in moves:
            shutil.move(q, dst)
            print(f"set aside {q} -> {dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
