"""Robustness counts (issues 7 and 16): `./run bench robustness [--flips K] [--no-write]`
(ELLIPSLEPC_GEN_EXAMPLES: hypothesis examples per generator, default 200).

Runs the tables of tests/test_robustness.py -- every bad input x every subcommand, full disk,
SIGTERM/SIGKILL during writes, one MPI rank failing -- plus byte-flip fuzzing of a packing file
(each batch in a subprocess with a timeout: libhdf5 can hang on a corrupt file), and the
generators of issue 16 by class (outputs, resume state, locks, sizes and special files, bad
values, write failures; hypothesis argument vectors and damaged HDF5 structures), and writes
the counts into docs/robustness.md between the `<!-- counts -->` markers.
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
# hypothesis examples per generator of issue 16 (the tests run 40)
os.environ.setdefault("ELLIPSLEPC_GEN_EXAMPLES", "200")
import test_robustness as T  # noqa: E402
import test_outputs as O  # noqa: E402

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


def _call(fn, *args):
    """(ok, why) of a test function run as a probe."""
    try:
        fn(*args)
        return True, ""
    except BaseException as e:  # noqa: BLE001 - a failed probe, whatever it raised
        if type(e).__name__ == "Skipped":
            return None, str(e)
        return False, " ".join(str(e).split())[:300]


def issue16(fx, d):
    """{class: (description, tried, handled, problems)} of issue 16's generators."""
    import pathlib
    out = {}

    def tmp(name):
        p = pathlib.Path(d) / name
        p.mkdir(parents=True, exist_ok=True)
        return p
    files = O.build_files(os.path.join(d, "o_files"))
    # class 1: outputs
    rows = []
    for cmd in sorted(O.WRITERS):
        for kind in ("fifo", "symlink", "directory"):
            rows.append((f"{cmd} --force onto a {kind}", *_call(
                O.test_force_never_replaces_what_is_not_a_regular_file, files,
                tmp(f"c1_{cmd}_{kind}"), cmd, kind)))
    for cmd in ("relax", "modes", "matrix", "export", "quartic"):
        for how in ("same path", "./ path", "hard link", "symbolic link"):
            rows.append((f"{cmd}: output = input ({how})", *_call(
                O.test_an_output_is_never_an_input, files, tmp(f"c1_{cmd}_{how}"), cmd, how)))
    for name, fn, extra in [
            ("study onto a packing file", O.test_study_does_not_replace_a_packing_file, ()),
            ("study --out = its study file", O.test_study_config_is_never_its_output, ()),
            ("figures --report = the results", O.test_figures_report_is_never_the_results_file,
             ()),
            ("study beside a report.md", O.test_study_side_outputs_need_force, ()),
            ("study rerun of a finished study", O.test_study_rerun_of_a_finished_study_needs_force,
             ()),
            ("matrix beside a .info", O.test_matrix_petsc_info_is_a_side_output, ())] + [
            (f"figures beside {e}", O.test_figures_side_outputs_need_force, (e,))
            for e in ("report.md", "figures/fig05.png", "figures/fig05.pdf")]:
        rows.append((name, *_call(fn, files, tmp("c1_" + name.replace(" ", "_")), *extra)))
    out[1] = ("outputs: no replacement without --force, --force only on regular files, an "
              "output never an input, side outputs checked", rows)
    # class 2: resume state
    man = T.pack_manifest_bytes(str(tmp("c2_manifest")))
    rows = [(n, ok, why) for n, ok, why in T.run_parts_cases(fx, str(tmp("c2_parts")), man)]
    for name, fn, args in [
            ("empty OUT.parts, an interrupted merge",
             T.test_pack_empty_parts_starts_afresh_and_a_finished_merge_is_completed, (man,)),
            ("study OUT.parts of another kind", T.test_study_parts_refused_unless_its_own, ())]:
        a_ = (fx, tmp("c2_" + name[:10].replace(" ", "_")), *args) if args else \
            (tmp("c2_" + name[:10].replace(" ", "_")),)
        rows.append((name, *_call(fn, *a_)))
    out[2] = ("resume only from a matching manifest; anything else in OUT.parts refused", rows)
    # class 3: locks (each a fault: a second run, a held lock, a kill -9)
    rows = [(name, *_call(fn, *args)) for name, fn, args in [
        ("two pack runs on one OUT", T.test_two_runs_on_one_out_the_second_refuses_at_once,
         (tmp("c3_two"),)),
        ("every writer against a held lock", T.test_a_held_lock_blocks_every_writer,
         (fx, tmp("c3_held"))),
        ("kill -9, then the rerun", T.test_lock_is_released_by_kill_9_and_the_rerun_resumes,
         (tmp("c3_kill"),)),
        ("study slices side by side, the same slice twice, a merge meanwhile",
         T.test_study_slices_share_out_each_locks_its_own, (tmp("c3_slices"),))]]
    out[3] = ("one run per OUT (flock), slices share it", rows)
    # class 4: sizes and special files
    rows = [(pr.name, ok, why) for pr, ok, why in
            T.run_probes(T.size_probes(fx, str(tmp("c4_sizes"))), str(tmp("c4_sizes")))]
    rows += [(pr.name, ok, why) for pr, ok, why in
             T.run_probes(T.special_input_probes(fx, str(tmp("c4_fifo"))), str(tmp("c4_fifo")),
                          timeout=30)]
    rows.append(("groups linking to each other", *_call(T.test_a_walk_visits_each_object_once,
                                                          tmp("c4_loop"))))
    out[4] = ("sizes bounded before allocating, each object walked once, special files refused",
              rows)
    # class 5: bad values
    rows = [(pr.name, ok, why) for pr, ok, why in
            T.run_probes(T.bad_value_probes(fx, str(tmp("c5"))), str(tmp("c5")))]
    rows.append(("study file with a byte-order mark", *_call(
        T.test_a_study_file_with_a_byte_order_mark_is_read, tmp("c5_bom"))))
    out[5] = ("bad values refused up front in one line", rows)
    # class 6: write failures (a full tmpfs)
    rows = []
    for cmd in ("matrix-petsc", "matrix-npz", "export", "random", "modes"):
        rows.append((f"{cmd} on a full disk", *_full(O.test_full_disk_is_one_line_with_the_path,
                                                     files, tmp(f"c6_{cmd}"), cmd)))
    rows.append(("figures + report on a full disk", *_full(
        O.test_figures_on_a_full_disk_leave_nothing, files, tmp("c6_figs"))))
    rows.append(("figures into a file / read-only directory", *_call(
        O.test_figures_output_directory_is_a_file_or_read_only, files, tmp("c6_ro"))))
    out[6] = ("write failures: one line with the path, status 1, nothing left", rows)
    # generators
    T.GENERATED.clear()
    T.DAMAGED.clear()
    ok1, why1 = _call(T._check_generated_vector, (fx, os.path.join(d, "gen")))
    ok2, why2 = _call(T._check_damaged, (fx, os.path.join(d, "dmg")))
    out["gen"] = [("argument vectors (hypothesis)", T.GENERATED, why1),
                  ("damaged HDF5 structures x info, export, quartic (hypothesis)", T.DAMAGED,
                   why2)]
    return out


def _full(fn, files, tmp, *args):
    d = O._small_tmpfs(tmp / "full") if _can_mount() else None
    if d is None:
        return None, "cannot mount a tmpfs"
    try:
        if args:
            return _call(fn, files, d, *args)
        return _call(fn, files, d)
    finally:
        subprocess.run(["umount", d], capture_output=True)


def _can_mount():
    return os.geteuid() == 0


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
    i16 = issue16(fx, os.path.join(d, "i16"))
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
              "Results lost: 0." if lost == 0 else f"Results lost: {lost}.", ""]
    # issue 16, by class
    lines += ["Issue 16 (second round), by class (tests/test_robustness.py, tests/test_outputs.py):",
              "", "| class | guarantee | inputs / faults tried | handled | problems |",
              "|---|---|---|---|---|"]
    t16 = h16 = faults16 = 0
    p16 = []
    for k in (1, 2, 3, 4, 5, 6):
        desc, rows16 = i16[k]
        tried = sum(1 for r in rows16 if r[1] is not None)
        handled = sum(1 for r in rows16 if r[1])
        if k in (3, 6):          # concurrent runs and kills, full disks: faults, not inputs
            faults16 += tried
        else:
            t16 += tried
            h16 += handled
        p16 += [f"class {k}: {r[0]}: {r[2]}" for r in rows16 if r[1] is False]
        lines.append(f"| {k} | {desc} | {tried} | {handled} | {tried - handled} |")
    for name, runs, why in i16["gen"]:
        nbad = sum(1 for r in runs if r[2])
        t16 += len(runs)
        h16 += len(runs) - nbad
        if why:
            p16.append(f"{name}: {why}")
        status = collections.Counter(r[1].rc for r in runs)
        lines.append(f"| gen | {name}: exit statuses " + ", ".join(
            f"{k_}: {v}" for k_, v in sorted(status.items(), key=lambda kv: str(kv[0])))
            + f" | {len(runs)} | {len(runs) - nbad} | {nbad} |")
    lines.append(f"| **all** | | **{t16} inputs, {faults16} faults** | | **{len(p16)}** |")
    if p16:
        lines += ["", "Problems: " + "; ".join(p16)]
    lines += ["", f"Totals with issue 16: {tot[0] + t16} inputs tried, {tot[1] + h16} handled; "
              f"{n_sig + f_injected + faults16} faults injected ({n_sig + f_injected} above, "
              f"{faults16} of classes 3 and 6: concurrent runs, kills and full disks); "
              f"results lost: {lost}.", "",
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
