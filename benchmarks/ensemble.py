"""Onset ensembles of two settings side by side: phi_J, z and the cost per seed.

    ./run bench ensemble --dim 3 --n 256 --alpha 1.01 --seeds 1-16 --inertia-scale 1,alpha
                         [--protocol paper,regrow] [--settings paper/1,regrow/alpha]
                         [--dphi 1e-6,1e-4]
                         [--out benchmarks/out/ensemble_3d_N256_a1.01.jsonl]

For each setting, a value of --protocol (relax.protocol.PROTOCOLS; default paper) with one of
--inertia-scale (find_onset's inertia_scale; 1: the particles' own moments of inertia), or
each pair of --settings, and
each seed, `jam` makes the onset and the ladder of
--dphi (from the smallest, as the studies' ladders go: a 3D near-sphere onset can unjam when
compressed by 1e-4 in one jump); one JSON line per (setting, seed) goes to --out as soon as it
is done: phi_J, z and N_c at the onset and at the largest dphi (contact_stats, rattlers
removed; NaN where that packing unjammed, counted in the table), the protocol steps and how
many of them grew the step (the regrow protocol's doublings), the FIRE
steps (every fire_minimize call of the protocol, onset polish and ladder), Newton iterations,
wall and CPU seconds, off_floor, the onset's residual over find_onset's target (10x the
floor scale; above 1: the onset is not at the floor), and settled, the window steps that
find_onset minimised on (relax.protocol.settle_onset) because their polish stopped above it.  A rerun with the same --out skips the lines already there, so a long
comparison goes on where it stopped; a file with rows of another case (dim, n, alpha, dphi),
or not written by this benchmark, is refused (exit 2).  The table covers the asked seeds only:
per setting the mean and standard deviation of phi_J and z,
the seeds with a settled window step, the onsets off the floor, the total FIRE steps and CPU, the seeds whose phi_J is bitwise the first setting's, and the
two-sample Kolmogorov-Smirnov p-values of phi_J and z (scipy.stats.ks_2samp) between the first
setting and each other one.  Rows without a protocol (written before --protocol) are the
paper's.  One thread
(NUMBA_NUM_THREADS=1).
"""
import argparse
import json
import os
import sys
import time
import warnings

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.stats import ks_2samp  # noqa: E402

# identical samples (two settings that reach the same packings) make the exact test fall back
# to the asymptotic one, which scipy says in a warning on every such table
warnings.filterwarnings("ignore", message="ks_2samp: Exact calculation unsuccessful")

from ellipslepc.core.contacts import contact_stats  # noqa: E402
from ellipslepc.errors import InputError  # noqa: E402
from ellipslepc.mechanics.potential import system_from_packing  # noqa: E402
from ellipslepc.relax import driver, protocol  # noqa: E402
from ellipslepc.relax.sweep import parse_seeds  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "out")


def _counted():
    """Count FIRE steps and Newton iterations of every call the protocol makes, and the window
    steps settle_onset minimised on."""
    cnt = dict(fire=0, newton=0, settled=0)
    f0, n0, s0 = driver.fire_minimize, driver.newton_polish, protocol.settle_onset

    def fire(*a, **k):
        r = f0(*a, **k)
        cnt["fire"] += r.steps
        return r

    def newton(*a, **k):
        r = n0(*a, **k)
        cnt["newton"] += r.iterations
        return r

    def settle(*a, **k):
        r, steps = s0(*a, **k)
        cnt["settled"] += steps > 0
        return r, steps
    driver.fire_minimize = protocol.fire_minimize = fire
    driver.newton_polish = protocol.newton_polish = newton
    protocol.settle_onset = settle
    return cnt


def one(dim, n, alpha, seed, dphis, proto, scale, cnt):
    cnt.update(fire=0, newton=0, settled=0)
    t, cpu = time.perf_counter(), time.process_time()
    res = protocol.jam(n, dim, alpha, dphis=dphis, seed=seed, protocol=proto,
                       inertia_scale=scale)
    wall, cpu = time.perf_counter() - t, time.process_time() - cpu
    s_on = system_from_packing(res.onset)
    on = contact_stats(s_on.forces().contacts, n, dim)
    # the onset's residual over find_onset's target, 10x the floor scale: above 1, off the floor
    off = res.onset.extra_attrs["residual_abs"] / protocol.settle_target(s_on)
    pk = res.packings[max(dphis)]
    st = contact_stats(system_from_packing(pk).forces().contacts, n, dim)
    grown = sum(b[3] > a[3] for a, b in zip(res.history, res.history[1:]))
    return dict(protocol=proto, inertia_scale=scale, seed=seed, phi_J=res.onset.phi_J,
                z_onset=on.z, z=st.z, n_contacts=int(st.n_contacts),
                unjammed=int(pk.extra_attrs.get("unjammed", 0)), steps=res.steps, grown=grown,
                off_floor=float(off), settled=cnt["settled"],
                fire=cnt["fire"], newton=cnt["newton"], wall=round(wall, 2),
                cpu=round(cpu, 2))


def counted(rows, key, above=0.0):
    """'k of n': the rows whose `key` is above `above` (rows written before the key was kept are
    not in n): 'settled' above 0, 'off_floor' above 1 (the onset above find_onset's target)."""
    kept = [d[key] for d in rows if key in d]
    return f"{sum(x > above for x in kept)} of {len(kept)}" if kept else "-"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, choices=(2, 3), default=3)
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--alpha", type=float, default=1.01)
    ap.add_argument("--seeds", default="1-16")
    ap.add_argument("--dphi", default="1e-6,1e-4", help="the ladder (comma-separated)")
    ap.add_argument("--inertia-scale", default="1,alpha",
                    help="comma-separated settings: numbers or 'alpha' (min(1, alpha - 1))")
    ap.add_argument("--protocol", default="paper",
                    help=f"comma-separated onset protocols ({', '.join(protocol.PROTOCOLS)})")
    ap.add_argument("--settings", default=None,
                    help="comma-separated protocol/inertia_scale pairs (paper/1,regrow/alpha) "
                         "instead of every --protocol with every --inertia-scale")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    def scale_of(x):
        try:
            return x if x == protocol.INERTIA_ALPHA else float(x)
        except ValueError:
            ap.error(f"inertia scale: a number or {protocol.INERTIA_ALPHA!r}, got {x!r}")
    if a.settings:
        pairs = [x.split("/") for x in a.settings.split(",")]
        if not all(len(p) == 2 for p in pairs):
            ap.error(f"--settings: protocol/inertia_scale pairs, got {a.settings!r}")
        pairs = [(p, scale_of(c)) for p, c in pairs]
    else:
        pairs = [(p, scale_of(c)) for p in a.protocol.split(",")
                 for c in a.inertia_scale.split(",")]
    if not {p for p, _ in pairs} <= set(protocol.PROTOCOLS):
        ap.error(f"protocol: each of {', '.join(protocol.PROTOCOLS)}, got "
                 f"{sorted({p for p, _ in pairs})}")
    dphis = tuple(sorted(float(x) for x in a.dphi.split(",")))
    for _, c in pairs:
        try:
            protocol.resolve_inertia_scale(c, a.alpha)
        except InputError as e:
            ap.error(str(e))
    out = a.out or os.path.join(OUT, f"ensemble_{a.dim}d_N{a.n}_a{a.alpha:g}.jsonl")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    case = dict(dim=a.dim, n=a.n, alpha=a.alpha, dphi=list(dphis))
    done = []
    if os.path.exists(out):
        # only this benchmark's rows of this case go on: anything else is refused, not appended to
        try:
            with open(out) as f:
                done = [json.loads(line) for line in f if line.strip()]
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            print(f"ensemble: {out} is not this benchmark's output ({e}); give another --out",
                  file=sys.stderr)
            return 2
        if not all(isinstance(d, dict) and d.get("case") == case for d in done):
            print(f"ensemble: {out} holds rows of another case or file (this one: {case}); "
                  "give another --out", file=sys.stderr)
            return 2
    def key(d):
        return f"{d.get('protocol', 'paper')}/{d['inertia_scale']}"
    settings = [f"{p}/{c}" for p, c in pairs]
    have = {(key(d), d["seed"]) for d in done}
    cnt = _counted()
    for seed in parse_seeds(a.seeds):         # seed by seed, so that a partial run is paired
        for proto, scale in pairs:
            if (f"{proto}/{scale}", seed) in have:
                continue
            row = dict(case=case, **one(a.dim, a.n, a.alpha, seed, dphis, proto, scale, cnt))
            print(json.dumps(row), flush=True)
            with open(out, "a") as f:
                f.write(json.dumps(row) + "\n")
            done.append(row)
    print(f"\n{a.dim}D N = {a.n}, alpha = {a.alpha:g}, z at dphi = {max(dphis):g} ({out})")
    print("| protocol/inertia_scale | seeds | phi_J mean | phi_J sd | z onset mean | z mean | "
          "z sd | unjammed | step grown | settled | onset off the floor | FIRE steps | Newton its | "
          "CPU s | "
          "same phi_J | KS p (phi_J) | KS p (z) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    asked = set(parse_seeds(a.seeds))
    rows = {s: [d for d in done if key(d) == s and d["seed"] in asked] for s in settings}
    first = rows[settings[0]]
    phi_first = {d["seed"]: d["phi_J"] for d in first}
    for s in settings:
        r = rows[s]
        if not r:
            continue
        phi = np.array([d["phi_J"] for d in r])
        z = np.array([d["z"] for d in r if not d["unjammed"]])
        z0 = np.array([d["z_onset"] for d in r])
        ks, same = ("", ""), ""
        if s != settings[0] and first:
            same = f"{sum(phi_first.get(d['seed']) == d['phi_J'] for d in r)} of {len(r)}"
            def jammed(rows, k):
                return [d[k] for d in rows if k == "phi_J" or not d["unjammed"]]
            ks = tuple(f"{ks_2samp(jammed(first, k), jammed(r, k)).pvalue:.2f}"
                       for k in ("phi_J", "z"))
        print(f"| {s} | {len(r)} | {phi.mean():.5f} | {phi.std(ddof=1) if len(r) > 1 else 0:.5f} "
              f"| {z0.mean():.4f} | {z.mean():.4f} | {z.std(ddof=1) if len(z) > 1 else 0:.4f} "
              f"| {sum(d['unjammed'] for d in r)} | {sum(d.get('grown', 0) > 0 for d in r)} | "
              f"{counted(r, 'settled')} | {counted(r, 'off_floor', 1.0)} | "
              f"{sum(d['fire'] for d in r):,} | {sum(d['newton'] for d in r):,} | "
              f"{sum(d['cpu'] for d in r):.0f} | {same} | {ks[0]} | {ks[1]} |")


if __name__ == "__main__":
    sys.exit(main())
