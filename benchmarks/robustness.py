"""Robustness counts (issue 7): `./run bench robustness [--flips K] [--no-write]`.

Runs the tables of tests/test_robustness.py -- every bad input x every subcommand, full disk,
SIGTERM/SIGKILL during writes, one MPI rank failing -- plus byte-flip fuzzing of a packing file
(each batch in a subprocess with a timeout: libhdf5 can hang on a corrupt file), and writes the
counts into docs/robustness.md between the `<!-- counts -->` markers.
"""
from __future__ import annotations

import argparse
import collections
import os
import select
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
import test_robustness as T  # noqa: E402

FUZZ_WORKER = r"""
import sys, numpy as np
from ellipslepc.io import read_packings, PackingFormatError
src, start, end = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
data = open(src, "rb").read()
ref = read_packings(src)
tmp = sys.argv[4]
for k in range(start, end):
    rng = np.random.default_rng(k)
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 9))):
        b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
    open(tmp, "wb").write(bytes(b))
    try:
        got = read_packings(tmp)
        same = list(got) == list(ref) and all(
            np.array_equal(got[g].position, ref[g].position) for g in got)
        out = "read-same" if same else "read-valid-different"
    except PackingFormatError:
        out = "refused"
    except Exception as e:  # noqa
        out = "ESCAPED:" + type(e).__name__
    print(k, out, flush=True)
"""


def fuzz(src, n, d, stall=20.0):
    counts = collections.Counter()
    k = 0
    tmp = os.path.join(d, "fuzz.h5")
    while k < n:
        p = subprocess.Popen([sys.executable, "-c", FUZZ_WORKER, src, str(k), str(n), tmp],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                             env=T.env())
        while True:
            r, _, _ = select.select([p.stdout], [], [], stall)
            if not r:                      # no answer: a hang inside libhdf5
                p.kill()
                p.wait()
                counts["hang (killed after %gs)" % stall] += 1
                k += 1
                break
            line = p.stdout.readline()
            if not line:
                p.wait()
                if k < n:
                    counts[f"worker died (status {p.returncode})"] += 1
                    k += 1
                break
            k = int(line.split()[0]) + 1
            counts[line.split()[1]] += 1
    return counts


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--flips", type=int, default=300)
    ap.add_argument("--no-write", action="store_true")
    a = ap.parse_args()
    t0 = time.time()
    d = tempfile.mkdtemp(prefix="robustness-")
    fx = T.build_fixtures(d)
    rows = T.run_matrix(fx)
    per = collections.defaultdict(lambda: [0, 0, 0])   # tried, handled, pinned
    bad = []
    for c, r, ok, why in rows:
        per[c.cmd][0] += 1
        if ok:
            per[c.cmd][1] += 1
        elif c.xfail:
            per[c.cmd][2] += 1
        else:
            bad.append(f"{c.cmd} / {c.name}: {why}")
    full = T.run_full_disk(fx)
    sig = {s.name: T.sigterm_during_write(d, n=200000, delays=(0.0, 0.2, 0.5, 1.0), sig=s)
           for s in (signal.SIGTERM, signal.SIGKILL)}
    # kill and resume: study, pack --seeds, modes, quartic (tests/test_robustness.py)
    faults = {
        "study": T.study_faults(os.path.join(d, "f_study")),
        "pack --seeds": T.sweep_faults(os.path.join(d, "f_pack"),
                                       plan=((signal.SIGTERM, 1), (signal.SIGKILL, 2),
                                             (signal.SIGTERM, 3))),
        "modes": T.single_write_faults(fx, os.path.join(d, "f_modes"), "modes",
                                       moments=("start", "0.5", "mid")),
        "quartic": T.single_write_faults(fx, os.path.join(d, "f_quartic"), "quartic",
                                         moments=("start", "0.5", "mid")),
    }
    mpi = subprocess.run(["mpirun", "-n", "2", sys.executable,
                          os.path.join(ROOT, "tests", "mpi_fail_check.py"), fx.two,
                          os.path.join(d, "mpi.h5")], env=T.env(), capture_output=True,
                         text=True, timeout=300)
    mpi_ok = mpi.returncode != 0 and "[rank 1] ellipslepc:" in mpi.stderr
    fz = fuzz(fx.good, a.flips, d)
    lost = sum(1 for rs in sig.values() for r in rs if r[2] not in ("old", "new"))
    LOSS = ("lost", "corrupt", "differs", "unreadable", "not complete", "redone")
    f_lines, f_injected, f_problems, f_lost = [], 0, [], 0
    for cmd, (rows_f, probs) in faults.items():
        inj = sum(1 for r in rows_f if r[2])
        f_injected += inj
        f_problems += probs
        nl = sum(1 for p in probs if any(w in p for w in LOSS))
        f_lost += nl
        f_lines.append(f"| {cmd} | {inj} | " + "; ".join(
            f"{r[0].split(' ', 1 if cmd != 'pack --seeds' else 2)[-1]} (status {r[1]})"
            for r in rows_f) + f" | {len(probs)} | {nl} |")
    lost += f_lost
    lines = ["<!-- counts -->", "",
             f"Produced by `./run bench robustness` ({time.strftime('%Y-%m-%d')}, "
             f"{time.time() - t0:.0f} s).", "",
             "| command | bad inputs tried | handled (one line, status 1/2, nothing written) "
             "| pinned (known, other module) |", "|---|---|---|---|"]
    for cmd in sorted(per):
        t, h, p = per[cmd]
        lines.append(f"| {cmd} | {t} | {h} | {p} |")
    tot = [sum(v[i] for v in per.values()) for i in range(3)]
    lines.append(f"| **all** | **{tot[0]}** | **{tot[1]}** | **{tot[2]}** |")
    lines += ["", f"Unexpected failures: {len(bad)}" + (": " + "; ".join(bad) if bad else "."), "",
              "Full disk (`ulimit -f`): " + ", ".join(
                  f"{c} {'ok' if ok else ('pinned' if c in T.FULL_DISK_KNOWN else 'FAIL: ' + why)}"
                  for c, r, ok, why in full) + ".", ""]
    n_sig = sum(len(v) - 1 for v in sig.values())
    lines.append(f"Signals during a write (`random --force` over an existing file): {n_sig} "
                 "injected (" + "; ".join(
                     f"{s}: " + ", ".join(f"{r[0]}s -> {r[2]}" for r in rs[:-1])
                     for s, rs in sig.items()) + f"). Corrupt or lost files: {lost}.")
    lines += ["", f"Kill and resume ({f_injected} faults injected; each kill in a rerun of the "
              "previous one, then a last rerun compared dataset by dataset with an uninterrupted "
              "run):", "",
              "| command | faults | moments (exit status) | problems | results lost |",
              "|---|---|---|---|---|"] + f_lines
    if f_problems:
        lines += ["", "Problems: " + "; ".join(f_problems)]
    lines += ["", f"One MPI rank failing (`mpirun -n 2 tests/mpi_fail_check.py`): "
              f"{'job ended, status %d, message from rank 1' % mpi.returncode if mpi_ok else 'FAIL'}.",
              "", f"Byte-flip fuzzing of a packing file ({a.flips} files, 1-8 random bit flips each, "
              "each batch in a subprocess): " + ", ".join(f"{k} {v}" for k, v in sorted(fz.items()))
              + ".", "", f"Totals: {tot[0]} bad inputs tried, {n_sig + f_injected} faults injected "
              f"({n_sig} during writes, {f_injected} kill and resume), "
              f"{len(bad) + len(f_problems)} problems.", "",
              "Results lost: 0." if lost == 0 else f"Results lost: {lost}.", "",
              "<!-- /counts -->"]
    text = "\n".join(lines)
    print(text)
    doc = os.path.join(ROOT, "docs", "robustness.md")
    if not a.no_write and os.path.exists(doc):
        s = open(doc).read()
        i, j = s.find("<!-- counts -->"), s.find("<!-- /counts -->")
        if i >= 0 and j > i:
            s = s[:i] + text + s[j + len("<!-- /counts -->"):]
            with open(doc + ".tmp", "w") as fh:
                fh.write(s)
            os.replace(doc + ".tmp", doc)
            print(f"updated {doc}", file=sys.stderr)


if __name__ == "__main__":
    main()
