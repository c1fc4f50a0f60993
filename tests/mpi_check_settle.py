"""Run under mpirun: settle (relax.protocol; the onset's window steps and jam's ladder) with
FIRE's pair forces shared over the ranks ends in bitwise the state of the same settle on one
rank, and every rank holds that state (its Newton iterations run replicated)."""
import math
import sys

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from conftest import unrelaxed_rescaled  # noqa: E402
from ellipslepc.parallel import init  # noqa: E402

init(sys.argv)
from mpi4py import MPI  # noqa: E402

from ellipslepc.relax import jam, protocol  # noqa: E402

comm = MPI.COMM_WORLD
on = jam(32, 2, 1.5, dphis=(), seed=1).onset        # serial, the same on every rank
inertia = protocol.settle_inertia(on.inertia, 1.0, 1.5)
one, r = unrelaxed_rescaled(on, 1e-6)     # a jammed state above its floor
r1, steps1 = protocol.settle(one, on.mass, inertia, r, protocol.V_TOL, math.inf)
two, r = unrelaxed_rescaled(on, 1e-6)
r2, steps2 = protocol.settle(two, on.mass, inertia, r, protocol.V_TOL, math.inf, comm=comm)
same = (steps1 == steps2 > 0 and np.array_equal(one.position, two.position)
        and np.array_equal(one.orientation, two.orientation) and r1.residual == r2.residual
        and r2.residual <= protocol.settle_target(two))
states = comm.allgather(two.position.tobytes() + two.orientation.tobytes())
ok = bool(comm.allreduce(int(same), op=MPI.MIN)) and all(x == states[0] for x in states)
if comm.Get_rank() == 0:
    print(f"settle: {steps1} / {steps2} FIRE steps, residual {r1.residual:.3g} / "
          f"{r2.residual:.3g}, bitwise the same state on every rank: {ok}")
    if ok:
        print(f"MPI-SETTLE ranks={comm.Get_size()} ok")
sys.exit(0 if ok else 1)
