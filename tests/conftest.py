import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))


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
