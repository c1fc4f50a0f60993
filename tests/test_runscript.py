"""`./run test` spreads the test files over pytest-xdist workers, one per core (at most 4),
unless told otherwise: ELLIPSLEPC_TEST_WORKERS=1, or -n / --pdb among the pytest arguments."""
from __future__ import annotations

import os
import subprocess

import pytest

from conftest import ROOT

ONE = "tests/test_fits.py::test_alpha_range_compares_aspect_ratios_with_a_tolerance"


def run_test(*args, workers):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    env["ELLIPSLEPC_TEST_WORKERS"] = str(workers)
    p = subprocess.run([os.path.join(ROOT, "run"), "test", ONE, "-p", "no:cacheprovider", *args],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert "1 passed" in p.stdout
    return p.stdout


def test_run_test_uses_workers_unless_told_not_to():
    pytest.importorskip("xdist")
    assert "created: 2/2 workers" in run_test(workers=2)
    assert "workers" not in run_test(workers=1)
    assert "workers" not in run_test("-n", "0", workers=2)      # the user's -n wins
    assert "workers" not in run_test("--pdb", workers=2)
