"""Real MPI runs (mpirun -n 2), kept in CI."""
import os
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, mpi_env

pytestmark = pytest.mark.mpi
MPIRUN = shutil.which("mpirun")


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not installed")
def test_petsc_aij_on_two_ranks_equals_serial_csr():
    script = os.path.join(ROOT, "tests", "mpi_check_assembly.py")
    p = subprocess.run([MPIRUN, "-n", "2", sys.executable, script], env=mpi_env(),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "MPI-ASSEMBLY ranks=2" in p.stdout, p.stdout + p.stderr
