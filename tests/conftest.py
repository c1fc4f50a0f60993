import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))


def unrelaxed_rescaled(on, dphi):
    """A settle start: the onset packing `on` with its sizes rescaled from phi to phi + dphi
    and not relaxed, as a System, and the (energy, residual) record settle takes."""
    from types import SimpleNamespace
    from ellipslepc.mechanics.potential import system_from_packing
    from ellipslepc.relax import protocol
    from ellipslepc.relax.driver import measured_residual
    s = system_from_packing(on)
    s.semi_axes = protocol._scaled(on.semi_axes.copy(), on.phi, on.phi + dphi, on.dim)
    s.set_configuration(s.position.copy(), s.orientation.copy())
    return s, SimpleNamespace(energy=s.energy(), residual=measured_residual(s)[0])


def random_configuration(rng, N, dim, alpha=1.5, phi=1.0, ratio=1.4, frac_large=1 / 3):
    """Random overlapping configuration of a bidisperse (2D) or monodisperse (3D) system.

    phi is the nominal packing fraction (sum of particle volumes / box volume); values near 1
    give many overlaps.  Returns position, orientation, semi_axes, box.
    """
    if dim == 2:
        B = np.where(rng.random(N) < frac_large, ratio, 1.0) * 0.5
    else:
        B = np.full(N, 0.5)
    A = alpha * B
    vol = np.sum(np.pi * A * B) if dim == 2 else np.sum(4.0 / 3.0 * np.pi * A * B * B)
    L = (vol / phi) ** (1.0 / dim)
    L = max(L, 4.0 * A.max() * 1.0001)
    pos = rng.random((N, dim)) * L
    mu = rng.normal(size=(N, dim))
    mu /= np.linalg.norm(mu, axis=1)[:, None]
    return pos, mu, np.stack([A, B], axis=1), np.full(dim, L)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def mpi_env():
    env = dict(os.environ)
    env.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               OMPI_MCA_rmaps_base_oversubscribe="1")
    return env


def session_pids(sid):
    """The processes of session ``sid`` (a Popen started with start_new_session=True)."""
    pids = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        # after the command name: state, ppid, pgrp, session; a zombie is already dead
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(name))
    return pids


def kill_session(p, timeout=60.0):
    """SIGKILL every process of the session that ``p`` (started with start_new_session=True)
    leads, and wait until none is left.  Killing mpirun's process group is not enough: Open MPI
    puts each rank in a process group of its own, so a rank of a killed mpirun may still run (and
    hold the output's lock) for a while."""
    import signal
    import time
    t0 = time.time()
    while True:
        pids = session_pids(p.pid)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        p.poll()
        if not pids:
            break
        if time.time() - t0 > timeout:
            raise AssertionError(f"processes {pids} of the killed run are still alive")
        time.sleep(0.05)
    p.wait()
