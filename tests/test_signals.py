"""A SIGTERM that lands while C code runs a Python callback (Numba writing its cache through
llvmlite) must still end the command with its one line, not an "Exception ignored" traceback."""
from __future__ import annotations

import subprocess
import sys

CODE = r'''
import importlib, sys
m = importlib.import_module("ellipslepc.cli.main")
m._install_signals()
class Info:
    exc_type = m.Terminated
    exc_value = m.Terminated("SIGTERM")
    exc_traceback = None
    err_msg = None
    object = None
sys.unraisablehook(Info())
print("carried on")
'''


def test_terminated_inside_a_callback_ends_with_one_line():
    p = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert p.returncode == 143
    assert "carried on" not in p.stdout
    assert p.stderr.strip().splitlines() == [
        "ellipslepc: terminated (SIGTERM); finished results are kept, rerun to resume"]


def test_other_unraisable_errors_are_still_reported():
    code = CODE.replace('m.Terminated("SIGTERM")', 'ValueError("other")').replace(
        "exc_type = m.Terminated", "exc_type = ValueError")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "carried on" in p.stdout and "ValueError" in p.stderr
