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
