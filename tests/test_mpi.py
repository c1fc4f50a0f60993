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


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not installed")
def test_shared_fire_and_distributed_newton_on_two_ranks():
    """FIRE with the pair forces shared over 2 ranks: bitwise the serial trajectory.  Newton
    with forces, rows of M and MUMPS split over 2 ranks: the same step on every rank, the same
    minimum as the serial polish (up to a uniform translation and the rattlers) at the floor."""
    script = os.path.join(ROOT, "tests", "mpi_check_relax.py")
    p = subprocess.run([MPIRUN, "-n", "2", sys.executable, script], env=mpi_env(),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "MPI-RELAX ranks=2 ok" in p.stdout, p.stdout + p.stderr


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not installed")
def test_settle_on_two_ranks_is_the_one_rank_settle():
    """relax.protocol.settle (the onset's window steps and jam's ladder) with FIRE shared over
    2 ranks: bitwise the state of the one-rank settle, on every rank."""
    script = os.path.join(ROOT, "tests", "mpi_check_settle.py")
    p = subprocess.run([MPIRUN, "-n", "2", sys.executable, script], env=mpi_env(),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "MPI-SETTLE ranks=2 ok" in p.stdout, p.stdout + p.stderr


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not installed")
def test_default_scene_on_two_ranks(tmp_path):
    """`./run` runs this: packings made on 2 ranks, table printed, N_z = N_iso - N_c."""
    p = subprocess.run([MPIRUN, "-n", "2", sys.executable, "-m", "ellipslepc"], env=mpi_env(),
                       capture_output=True, text=True, timeout=900, cwd=str(tmp_path))
    assert p.returncode == 0, p.stdout + p.stderr
    rows = [ln.split() for ln in p.stdout.splitlines()
            if ln.strip() and ln.split()[0] in ("1.05", "2")]
    assert len(rows) == 6, p.stdout
    for r in rows:
        assert r[7] == r[8], r          # N_z(H) == N_iso - N_c
        assert r[-1] == "True"          # M symmetric
    assert (tmp_path / "out" / "default" / "packings.h5").exists()
