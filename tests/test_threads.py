"""The command line runs Numba's loops on one thread unless NUMBA_NUM_THREADS asks otherwise
(a thread per core made a one-rank relax slower: docs/packing.md, "Large N")."""
from __future__ import annotations

import os
import subprocess
import sys

CODE = ("import numba\n"
        "from ellipslepc.cli import main\n"
        "try:\n    main(['--version'])\nexcept SystemExit:\n    pass\n"
        "print(numba.get_num_threads(), numba.config.NUMBA_NUM_THREADS)\n")


def _threads(env):
    p = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    return [int(x) for x in p.stdout.split()[-2:]]


def test_one_thread_unless_asked():
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_NUM_THREADS"}
    used, available = _threads(env)
    assert used == 1
    if available >= 2:          # an explicit setting is respected
        used, _ = _threads(dict(env, NUMBA_NUM_THREADS="2"))
        assert used == 2
