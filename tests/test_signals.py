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
