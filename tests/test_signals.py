"""A SIGTERM that lands while C code runs a Python callback (Numba writing its cache through
llvmlite) must still end the command with its one line, not an "Exception ignored" traceback.
An exception Python cannot raise (here: from __del__) goes to sys.unraisablehook the same way."""
from __future__ import annotations

import subprocess
import sys

CODE = r'''
import importlib
m = importlib.import_module("ellipslepc.cli.main")
m._install_signals()
class D:
    def __del__(self):
        raise EXC
d = D()
del d
print("carried on")
'''


def _run(exc):
    code = CODE.replace("EXC", exc)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)


def test_terminated_inside_a_callback_ends_with_one_line():
    p = _run('m.Terminated("SIGTERM")')
    assert p.returncode == 143
    assert "carried on" not in p.stdout
    assert p.stderr.strip().splitlines() == [
        "ellipslepc: terminated (SIGTERM); finished results are kept, rerun to resume"]


def test_other_unraisable_errors_are_still_reported():
    p = _run('ValueError("other")')
    assert p.returncode == 0 and "carried on" in p.stdout
    assert "ValueError: other" in p.stderr


FIRE = r'''
import importlib, sys, time
m = importlib.import_module("ellipslepc.cli.main")
m._install_signals()
from ellipslepc.core.packing import random_packing
from ellipslepc.mechanics.potential import system_from_packing
from ellipslepc.relax.fire import fire_minimize
pk = random_packing(20000, 2, 1.5, 0.92, seed=3)
s = system_from_packing(pk)
fire_minimize(s, pk.mass, pk.inertia, ftol=1e-6, maxsteps=20)    # compiled (or cached) now
print("running", flush=True)
try:
    fire_minimize(s, pk.mass, pk.inertia, ftol=0.0, maxsteps=10**9)
except m.Terminated:
    print("stopped", time.time(), flush=True)
    sys.exit(143)
'''


def test_sigterm_ends_a_long_fire_run_within_a_second():
    """A FIRE run on 20,000 ellipses does 1000 steps (one progress stretch) in several seconds;
    the compiled loop returns every CHUNK_SECONDS, so SIGTERM is handled within about that."""
    import signal
    import time
    p = subprocess.Popen([sys.executable, "-c", FIRE], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "running", p.stderr.read()
        time.sleep(1.5)
        sent = time.time()
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 143 and out.split()[0] == "stopped", (out, err)
    assert float(out.split()[1]) - sent < 1.0, (out, sent)


SWALLOW = r'''
import importlib, os, signal, sys, time
m = importlib.import_module("ellipslepc.cli.main")
from ellipslepc.studies import runner
real = runner.run_task
calls = []

def run_task(task, *a, **kw):
    calls.append(task.index)
    if len(calls) == 2:                 # a library that catches everything and carries on
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.5)
        except BaseException:
            pass
    return real(task, *a, **kw)

runner.run_task = run_task
sys.exit(m.main(["study", sys.argv[1], "--out", sys.argv[2], "--no-figures"]))
'''

STUDY = """name = "swallow"
[study]
dims = [2]
N = [16]
alpha = [1.05, 1.5]
dphi = [1e-5]
samples = 2
quartic = false
"""


def test_a_swallowed_sigterm_still_ends_the_study_and_commits_nothing_more(tmp_path):
    """SIGTERM lands in a task and a library swallows its exception: the task goes on, but
    neither its shard nor the results file is written, the study stops before the next task
    with status 143, and a rerun resumes from the first task's shard."""
    import os
    cfg = tmp_path / "s.toml"
    cfg.write_text(STUDY)
    out = tmp_path / "r.h5"
    parts = tmp_path / "r.h5.parts"
    p = subprocess.run([sys.executable, "-c", SWALLOW, str(cfg), str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 143, p.stderr[-2000:]
    assert p.stderr.strip().splitlines()[-1].startswith("ellipslepc: terminated (SIGTERM)")
    assert "task 3/4" not in p.stderr
    assert not out.exists()
    shards = sorted(f for f in os.listdir(parts) if f.endswith(".h5"))
    assert shards == ["task00000.h5"], shards
    assert not [f for f in os.listdir(parts) if ".tmp-" in f]
    r = subprocess.run([sys.executable, "-m", "ellipslepc", "study", str(cfg), "--out", str(out),
                        "--no-figures", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and out.exists(), r.stderr[-2000:]


def test_the_atomic_writers_commit_nothing_after_a_swallowed_sigterm(tmp_path):
    code = r'''
import importlib, os, signal, sys, time
m = importlib.import_module("ellipslepc.cli.main")
from ellipslepc.io import atomic
m._install_signals()
try:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(0.5)
except BaseException:
    pass
try:
    atomic.write_text(sys.argv[1], "x")
except m.Terminated:
    print("refused")
with open(sys.argv[2], "w") as fh:
    fh.write("old")
try:
    with atomic.staged() as s:
        with open(s.file(sys.argv[2]), "w") as fh:
            fh.write("new")
except m.Terminated:
    print("refused")
'''
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    p = subprocess.run([sys.executable, "-c", code, str(a), str(b)], capture_output=True,
                       text=True, timeout=120)
    assert p.stdout.split() == ["refused", "refused"], p.stderr
    assert not a.exists() and b.read_text() == "old"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["b.txt"]
