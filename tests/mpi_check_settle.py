"""Run under mpirun: settle (relax.protocol; the onset's window steps and jam's ladder) with
FIRE's pair forces shared over the ranks ends in bitwise the state of the same settle on one
rank, and every rank holds that state (its Newton iterations run replicated)."""
import math
import sys
from types import SimpleNamespace

import numpy as np

from ellipslepc.parallel import init

init(sys.argv)
from mpi4py import MPI  # noqa: E402

from ellipslepc.mechanics.potential import system_from_packing  # noqa: E402
from ellipslepc.relax import jam, protocol  # noqa: E402
from ellipslepc.relax.driver import measured_residual  # noqa: E402
from ellipslepc.relax.fire import floor  # noqa: E402

comm = MPI.COMM_WORLD
on = jam(32, 2, 1.5, dphis=(), seed=1).onset        # serial, the same on every rank


def grown():
    """The onset grown by dphi = 1e-6 and not relaxed: a jammed state above its floor."""
    s = system_from_packing(on)
    s.semi_axes = protocol._scaled(on.semi_axes.copy(), on.phi, on.phi + 1e-6, 2)
    s.set_configuration(s.position.copy(), s.orientation.copy())
    return s, SimpleNamespace(energy=s.energy(), residual=measured_residual(s)[0])


inertia = protocol.settle_inertia(on.inertia, 1.0, 1.5)
one, r = grown()
r1, steps1 = protocol.settle(one, on.mass, inertia, r, protocol.V_TOL, math.inf)
two, r = grown()
r2, steps2 = protocol.settle(two, on.mass, inertia, r, protocol.V_TOL, math.inf, comm=comm)
same = (steps1 == steps2 > 0 and np.array_equal(one.position, two.position)
        and np.array_equal(one.orientation, two.orientation) and r1.residual == r2.residual
        and r2.residual <= 10 * floor(two))
states = comm.allgather(two.position.tobytes() + two.orientation.tobytes())
ok = bool(comm.allreduce(int(same), op=MPI.MIN)) and all(x == states[0] for x in states)
if comm.Get_rank() == 0:
    print(f"settle: {steps1} / {steps2} FIRE steps, residual {r1.residual:.3g} / "
          f"{r2.residual:.3g}, bitwise the same state on every rank: {ok}")
    if ok:
        print(f"MPI-SETTLE ranks={comm.Get_size()} ok")
sys.exit(0 if ok else 1)
