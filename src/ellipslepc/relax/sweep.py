"""Packing sweeps over seeds: spread over MPI ranks, resumable after kill -9.

Each finished seed is written atomically to its own shard, OUT.parts/seed<S>.h5; a restarted sweep
skips seeds whose shard exists.  When every seed is done, one rank merges the shards into OUT
(atomically) and removes them, so OUT is complete and identical whatever the rank count.
"""
from __future__ import annotations

import os
import sys
import time

from .. import interrupt
from ..errors import InputError, SolveError
from ..io.packings import list_packings, read_packings, write_packings
from ..io.resume import PartsDir
from .protocol import jam, remove_checkpoints


#: the files a sweep keeps in OUT.parts/: one shard per finished seed and the protocol's
#: checkpoints of the seeds in progress (io.resume.PartsDir refuses anything else there)
SHARD_NAMES = (r"seed[0-9]+[.]h5", r"seed[0-9]+[.](?:onset|ladder)[.]ckpt")


def parts_dir(out):
    """The resume state of ``pack --out OUT``: ``OUT.parts/`` (:class:`io.resume.PartsDir`)."""
    return PartsDir(out, command="pack", shards=SHARD_NAMES)


def group_name(alpha, seed, dphi):
    tail = "onset" if dphi == 0 else f"dphi{dphi:.3g}"
    return f"/alpha{alpha:g}/seed{seed}/{tail}"


def parse_seeds(text):
    """'1-16', '3', '1,4,9-11' -> sorted list of ints."""
    out = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise InputError(f"--seeds: empty range {part!r}")
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
        except ValueError as e:
            if str(e).startswith("--seeds"):
                raise
            raise InputError(f"--seeds: expected seeds like 1-16 or 1,3,5, got {part!r}") from None
    if not out:
        raise InputError("--seeds: no seed given")
    if min(out) < 0:
        raise InputError(f"--seeds: seeds must be >= 0, got {min(out)}")
    return sorted(out)


def _progress(rank, seed, every=2.0):
    t0 = time.perf_counter()
    last = [0.0]

    def cb(k, phi, vn, direction, step):
        now = time.perf_counter()
        if k < 0 or now - last[0] >= every:
            last[0] = now
            what = f"dphi={step:.1e}" if k < 0 else f"step {k} {'compress' if direction > 0 else 'decompress'} dphi_step={step:.2e}"
            print(f"[rank {rank}] seed {seed}: {what} phi={phi:.10f} V/N={vn:.3e} "
                  f"[{now - t0:.0f} s]", file=sys.stderr, flush=True)
    return cb


def run_sweep(out, seeds, N, dim, alpha, dphis, comm=None, quiet=False, **jam_kw):
    """Make the packings of every seed; rank r takes seeds r, r+size, ...  Returns #packings."""
    rank, size = (0, 1) if comm is None else (comm.Get_rank(), comm.Get_size())
    pdir = parts_dir(out)
    parts = pdir.path
    if rank == 0:
        os.makedirs(parts, exist_ok=True)
    if comm is not None:
        comm.Barrier()
    failed = []
    # one seed on several ranks: they all work on that packing (pair forces split over them)
    shared = comm is not None and size > 1 and len(seeds) == 1
    mine = seeds if shared else seeds[rank::size]
    for seed in mine:
        interrupt.check()     # a SIGTERM whose exception was swallowed: no more seeds
        shard = os.path.join(parts, f"seed{seed}.h5")
        if os.path.exists(shard):
            if not quiet and (rank == 0 or not shared):
                print(f"[rank {rank}] seed {seed}: done already ({shard})", file=sys.stderr)
            continue
        talk = not quiet and (rank == 0 or not shared)
        ckpt = os.path.join(parts, f"seed{seed}")       # resumable state (jamming.jam)
        try:
            res = jam(N, dim, alpha, dphis=dphis, seed=seed,
                      progress=_progress(rank, seed) if talk else None,
                      comm=comm if shared else None, checkpoint=ckpt, **jam_kw)
        except SolveError as e:
            failed.append((seed, str(e)))
            print(f"[rank {rank}] seed {seed}: FAILED: {e}", file=sys.stderr, flush=True)
            continue
        bad = [d for d, pk in res.packings.items()
               if d > 0 and not pk.extra_attrs.get("converged", 1)]
        if bad:
            failed.append((seed, f"minimisation did not converge (or the packing unjammed) "
                                 f"at dphi {bad}"))
            print(f"[rank {rank}] seed {seed}: NOT CONVERGED at dphi {bad}; not stored",
                  file=sys.stderr, flush=True)
            continue
        if rank == 0 or not shared:
            write_packings(shard, {group_name(alpha, seed, d): pk
                                   for d, pk in res.packings.items()}, overwrite=True)
            remove_checkpoints(ckpt)
        if talk:
            print(f"[rank {rank}] seed {seed}: phi_J = {res.onset.phi_J:.10f}, "
                  f"{len(res.packings)} packings, {res.wall_time:.1f} s", file=sys.stderr,
                  flush=True)
    if comm is not None:
        comm.Barrier()
        lists = comm.allgather(failed)
        failed = lists[0] if shared else sum(lists, [])     # shared: every rank has the same
    n = 0
    if rank == 0:
        shards = [os.path.join(parts, f"seed{s}.h5") for s in seeds]
        missing = [s for s, p in zip(seeds, shards) if not os.path.exists(p)]
        if not missing:
            merged = {}
            for p in shards:
                merged.update(read_packings(p))
            write_packings(out, merged, overwrite=True)
            pdir.remove()                            # the shards and the parameter manifest
            n = len(list_packings(out))
    if comm is not None:
        n = comm.bcast(n, root=0)
    if failed:
        raise SolveError("; ".join(f"seed {s}: {m}" for s, m in failed))
    return n
