"""Studies: many packings, their spectra and quartic response, in one resumable MPI run.

A study is a TOML file (docs/studies.md).  It expands into *tasks*, one per (series, dim, N,
alpha, variant, seed); a variant is a contact model / minimiser / tolerance choice.  A task makes
the onset packing and the dphi ladder (relax.protocol.jam), the modes of every packing
(spectra.analyse, with eigenvectors) and the quartic response of the lowest modes at the chosen
dphi (quartic.analyse).  The MPI ranks (COMM_WORLD) take the tasks as they come; each finished
task is written atomically to its own shard OUT.parts/task<k>.h5, and a task in progress keeps
its protocol state in OUT.parts/task<k>.jam.*.ckpt (rewritten between protocol steps once a
minute has passed, and after each dphi), so a killed study restarts where it stopped, the task
it was in included.  When every task is done one rank merges the shards into OUT (atomically).

Results file (format "ellipslepc-study", version 1): root attrs format, format_version, config
(the TOML text), config_digest, n_tasks, n_done, partial, wall_time; one group per packing
/<task id>/<onset|dphi...> with the summary attributes (ATTRS) and the arrays the figures need
(DATASETS, quartic_* for the quartic curves) plus the packing itself (position, orientation,
semi_axes, box, mass, inertia), so that the packings can be exported from the results alone.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import h5py
import numpy as np

from .. import interrupt, spectra
from ..analysis import quartic
from ..errors import SolveError
from ..spectra.nullspace import COUNT_ERROR
from ..io import atomic
from ..io.packings import packing_group, plain_value
from ..io.results import write_groups
from ..io.resume import LockedError, PartsDir, ResumeError, RunLock
from ..relax.protocol import CHECKPOINT_TAILS, jam, remove_checkpoints
from .config import (QuarticConfig, StudyConfig, StudyError, Task, Variant, config_digest,
                     expand_tasks, parse_config)

FORMAT = "ellipslepc-study"
FORMAT_VERSION = 1
#: the root group of the packings whose analysis failed (LEFT_OUT/<task>/<onset|dphi...>): their
#: configurations as packing groups (io.packings.packing_group) with the reason in the attribute
#: analysis_error, so that they can be analysed again without making them again
LEFT_OUT = "left_out"


# ------------------------------------------------------------------------------- one packing

#: summary attributes of every packing group
ATTRS = ("series", "task", "dim", "N", "alpha", "dphi", "phi", "phi_J", "seed", "contact",
         "minimizer", "vtol", "ktol", "stop", "variant", "z", "z_iso", "n_contacts", "n_iso",
         "n_rattlers", "n_quartic", "nz_rule", "h_gap", "omega_unit", "omega_1", "omega_2",
         "omega_3", "energy_per_n", "residual", "delta_unit", "delta_star_low", "n_modes_quartic",
         "md_kinetic", "md_floor", "n_negative")
#: arrays kept from spectra.analyse
DATASETS = ("eigenvalues", "trivial", "h_projection", "s_projection", "translational",
            "h_eigenvalues", "s_eigenvalues", "dos_edges", "dos")
#: arrays kept from quartic.analyse (stored as quartic_<name>)
QUARTIC_DATASETS = ("mode_index", "eigenvalue", "delta", "dV_fixed", "dV_free", "n_new",
                    "n_broken", "delta_star", "c4", "first_new_contact_delta",
                    "first_open_delta", "quartic_band", "null_defect")


def quartic_deltas(packing_delta_unit, q: QuarticConfig):
    """The delta grid of [quartic] (per_decade points a decade), in the packing's units."""
    lo, hi = math.log10(q.delta_min), math.log10(q.delta_max)
    n = max(2, int(round((hi - lo) * q.per_decade)) + 1)
    return np.logspace(lo, hi, n) * packing_delta_unit


def variant_info(v: Variant, series, task, alpha=None):
    """The attributes of a packing group that say which series, task and variant made it, and
    the aspect ratio the task asked for (`alpha`, stored as given; None: the packing's own)."""
    info = dict(series=series, task=task, minimizer=v.minimizer, vtol=v.vtol, ktol=v.ktol,
                stop=v.stop, variant=v.label)
    if v.inertia_scale != 1.0:          # (only then: the default groups' attributes unchanged)
        info["inertia_scale"] = str(v.inertia_scale)
    if v.protocol != "paper":
        info["protocol"] = v.protocol
    if alpha is not None:
        info["alpha"] = float(alpha)
    return info


def analyse_packing(pk, cfg: StudyConfig, info, do_quartic, progress=None, spread=None):
    """(datasets, attrs) of one packing: spectra + (optionally) quartic response (of the
    modes of :func:`quartic_selection`; `spread`: the series' quartic_spread)."""
    sp = cfg.spectra
    model = pk.contact_model
    # a packing minimised only to V_tol (stop = "vtol", Fig. 18a) need not have a clean null
    # space of H: its zero count is tried (n_quartic = -1 without a gap), its modes kept
    loose = pk.extra_attrs.get("stop", "floor") != "floor"
    m = spectra.analyse(pk, solver=sp.solver, nev=sp.nev, vectors=do_quartic, dos=True,
                        model=model, bins=sp.bins, zero_count="try" if loose else "require")
    ds = {k: np.asarray(m.datasets[k]) for k in DATASETS if k in m.datasets}
    at = dict(info)
    ea = pk.extra_attrs
    # alpha: the value the task asked for (A/B of the semi-axes is it only to round-off, e.g.
    # 1.0499999999999998 for 1.05); without one, A/B to 10 digits
    alpha = float(info["alpha"]) if info.get("alpha") is not None \
        else float(f"{float(pk.alpha):.10g}")
    at.update(dim=pk.dim, N=pk.N, alpha=alpha, dphi=float(pk.dphi), phi=float(pk.phi),
              phi_J=float(pk.phi_J), seed=int(pk.seed), contact=model,
              energy_per_n=float(pk.energy / pk.N), residual=float(ea.get("residual", math.nan)))
    # damped MD (minimizer md, ladder packings): K/N reached, and whether double precision
    # stopped it above K_tol (relax.fire.md_minimize, "round-off floor")
    at["md_kinetic"] = float(ea.get("md_kinetic", math.nan))
    at["md_floor"] = int(ea.get("md_status", "") == "round-off floor")
    for k in ("z", "z_iso", "n_contacts", "n_iso", "n_rattlers", "n_quartic", "nz_rule",
              "h_gap", "omega_unit", "omega_1", "omega_2", "omega_3", "n_negative"):
        v = m.attrs.get(k, math.nan)
        at[k] = v if v is not None else math.nan
    at["delta_star_low"] = math.nan
    at["n_modes_quartic"] = 0
    if do_quartic and (cfg.quartic.wanted or spread) and at["n_quartic"] >= 0:
        qd = _quartic(pk, m, cfg, progress, spread)
        if qd is not None:
            qds, qat = qd
            for k in QUARTIC_DATASETS:
                if k in qds:
                    ds["quartic_" + k] = np.asarray(qds[k])
            at["delta_unit"] = float(qat["delta_unit_bs"])
            at["delta_star_low"] = float(qat["delta_star_low"]) / at["delta_unit"]
            at["n_modes_quartic"] = int(len(qds["mode_index"]))
    ds.update(position=pk.position, orientation=pk.orientation, semi_axes=pk.semi_axes,
              box=pk.box, mass=pk.mass, inertia=pk.inertia)
    return ds, at


def quartic_selection(nontrivial, n_quartic, q: QuarticConfig, spread=None):
    """Indices (into eigenvalues) of the modes the study analyses: the lowest
    ``q.band_modes(n_quartic)`` non-trivial modes (every band mode for modes = "band"), then
    the `above_band` modes just above the band; with `spread` (a series' quartic_spread),
    instead `spread` modes evenly spaced across the band (quartic.band_spread, Fig. 20);
    without a band, the lowest non-trivial mode."""
    nt = np.asarray(nontrivial, dtype=np.int64)
    nq = int(n_quartic)
    if len(nt) == 0:
        return np.zeros(0, dtype=np.int64)
    if spread and nq > 0:
        return quartic.band_spread(nt, nq, spread)
    low = list(nt[: q.band_modes(nq)]) if nq > 0 else [nt[0]]
    above = list(nt[nq: nq + q.above_band]) if nq > 0 else []
    return np.array(sorted(set(int(k) for k in low + above)), dtype=np.int64)


def _quartic(pk, m, cfg: StudyConfig, progress=None, spread=None):
    """Quartic response of the modes of :func:`quartic_selection` (quartic.analyse, fixed and
    free networks)."""
    q = cfg.quartic
    modes = quartic.modes_from_group(m.datasets, m.attrs, pk)
    idx = quartic_selection(modes.nontrivial, modes.n_quartic, q, spread)
    if len(idx) == 0:
        return None
    ref = quartic.Reference(pk, reach=1e-300, model=pk.contact_model)
    deltas = quartic_deltas(ref.delta_unit, q)
    r = quartic.analyse(pk, modes=modes, select=idx, deltas=deltas,
                        networks=("fixed", "free") if q.free else ("fixed",),
                        model=pk.contact_model, progress=progress)
    return r.datasets, r.attrs


def run_task(task: Task, cfg: StudyConfig, progress=None, log=None, checkpoint=None):
    """All packing groups of one task: ({group: (datasets, attrs)}, wall time, skipped dphi,
    uncounted dphi).  skipped: every dphi left out (0 for the onset); uncounted: those of them
    whose analysis failed (the zero-mode count of H without a clear gap), which the report
    counts against the N_z rule; their configurations are groups under /LEFT_OUT/.
    checkpoint: jam's path prefix of resumable protocol state (relax.protocol.jam; the caller
    removes it once the task's shard is written), so that a task stopped in its onset search
    or ladder goes on from there, with the same packings.  The wall time is that of this
    call."""
    v = task.variant
    t0 = time.perf_counter()
    res = jam(task.N, task.dim, task.alpha, dphis=task.dphi, seed=task.seed, model=v.contact,
              vtol=v.vtol, minimizer=v.minimizer, ktol=v.ktol, progress=progress, stop=v.stop,
              checkpoint=checkpoint, inertia_scale=v.inertia_scale, protocol=v.protocol)
    out = {}
    left = {}
    info = variant_info(v, task.series, task.name, alpha=task.alpha)
    skipped = []
    uncounted = []
    for dphi, pk in sorted(res.packings.items()):
        if dphi > 0 and not pk.extra_attrs.get("converged", 1):
            # keep the other packings of the ladder; this one is left out (and said so)
            skipped.append(dphi)
            if log is not None:
                log(f"dphi{dphi:.3g}: minimisation did not converge (or the packing unjammed): "
                    "left out")
            continue
        do_q = task.quartic and any(math.isclose(dphi, x, rel_tol=1e-9, abs_tol=0.0)
                                    or (x == 0.0 and dphi == 0.0) for x in task.quartic_dphi)
        tag = "onset" if dphi == 0 else f"dphi{dphi:.3g}"
        try:
            ds, at = analyse_packing(pk, cfg, info, do_q, spread=task.quartic_spread)
        except SolveError as e:
            # one packing whose analysis is not reliable (e.g. no clear gap in the zero-mode
            # count of H) is left out and said so; the task keeps its other packings
            skipped.append(dphi)
            uncounted.append(dphi)
            ds, at = packing_group(pk)
            left[f"/{LEFT_OUT}/{task.name}/{tag}"] = (ds, dict(at, **info,
                                                                analysis_error=str(e)))
            if log is not None:
                log(f"{tag}: analysis failed, left out: {e}")
            continue
        at["wall_time_jam"] = float(res.wall_time)
        out[f"/{task.name}/{tag}"] = (ds, at)
        if log is not None:
            log(f"{tag}: phi={pk.phi:.8f} z={at['z']:.3f} N_z={at['n_quartic']} "
                f"N_iso-N_c={at['n_iso'] - at['n_contacts']} omega_1={at['omega_1']:.3g}"
                + (f" delta*={at['delta_star_low']:.3g}" if do_q else ""))
    if not out or len([d for d in skipped if d > 0]) == len(task.dphi) > 0:
        raise NothingToKeep(f"no packing to keep: not converged, unjammed or not analysable at "
                            f"dphi {skipped}", skipped, uncounted, left)
    out.update(left)
    return out, time.perf_counter() - t0, skipped, uncounted


class NothingToKeep(SolveError):
    """run_task's failure when no packing of the task is kept: carries its skipped and
    uncounted dphi, which the task's shard keeps (shard_failures counts the uncounted ones),
    and the groups of the packings whose analysis failed (/LEFT_OUT/...)."""

    def __init__(self, message, skipped, uncounted, left=None):
        super().__init__(message)
        self.skipped, self.uncounted = list(skipped), list(uncounted)
        self.left = dict(left or {})


# ------------------------------------------------------------------------------- files

def write_study_groups(path, groups, root_attrs):
    """Atomic write of {group: (datasets, attrs)} with root attrs (io.results.write_groups)."""
    write_groups(path, groups, root_attrs, bool_as_int8=True)


def _packing_groups(f):
    out = []

    def visit(name, obj):
        if hasattr(obj, "attrs") and "task" in obj.attrs and "eigenvalues" in obj:
            out.append("/" + name)
    f.visititems(visit)
    return sorted(out)


def _left_out_groups(f):
    """The groups of packings whose analysis failed (/LEFT_OUT/<task>/<tag>; a task's name
    holds its series: <series>/<name>)."""
    if LEFT_OUT not in f:
        return []
    out = []

    def visit(name, obj):
        if isinstance(obj, h5py.Group) and "position" in obj:
            out.append(f"/{LEFT_OUT}/{name}")
    f[LEFT_OUT].visititems(visit)
    return sorted(out)


def _merge(out, shards, root_attrs):
    """Copy the packing groups of every shard, and those of its packings whose analysis failed
    (/LEFT_OUT/), into `out`, atomically (io's writer)."""
    size = sum(os.path.getsize(p) for p in shards) + 65536
    with atomic.h5_file(out, size) as fo:
        for k, v in root_attrs.items():
            if v is not None:
                fo.attrs[k] = v
        for p in shards:
            with h5py.File(p, "r") as fi:
                for g in _packing_groups(fi) + _left_out_groups(fi):
                    parent = g.rsplit("/", 1)[0] or "/"
                    fo.require_group(parent)
                    fi.copy(fi[g], fo[parent], name=g.rsplit("/", 1)[1])


#: the files a study keeps in OUT.parts/: one shard per finished task, the claims of the ranks
#: and the protocol checkpoints of the tasks in progress (io.resume.PartsDir refuses anything
#: else there)
SHARD_NAMES = (r"task[0-9]{5,}[.]h5", r"task[0-9]{5,}[.]claim",
               r"task[0-9]{5,}[.]jam[.](?:onset|ladder)[.]ckpt")


def _claim(parts, task, run_id):
    """Claim `task` for this rank of the run `run_id` (O_EXCL: one rank wins); False when a
    rank of this run has it.  A claim left by an earlier, interrupted run is taken over (rank
    0 removes those before the ranks start, see _run_tasks)."""
    path = os.path.join(parts, f"task{task.index:05d}.claim")
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as fh:
        fh.write(run_id)
    return True


def parts_dir(out):
    """The resume state of ``study --out OUT``: ``OUT.parts/`` (:class:`io.resume.PartsDir`)."""
    return PartsDir(out, command="study", shards=SHARD_NAMES)


def _complete(out, digest):
    """Whether ``out`` is already the complete results of this study (a --partial merge
    running late must not replace it with less)."""
    try:
        with h5py.File(out, "r") as f:
            return (plain_value(f.attrs.get("config_digest")) == digest
                    and not int(f.attrs.get("partial", 1)))
    except Exception:  # noqa: BLE001 - missing or unreadable: not complete
        return False


def shard_path(parts, task):
    return os.path.join(parts, f"task{task.index:05d}.h5")     # PartsDir(out).shard(...)


def checkpoint_prefix(parts, task):
    """jam's checkpoint prefix of `task` (SHARD_NAMES: taskNNNNN.jam.onset.ckpt, ...)."""
    return os.path.join(parts, f"task{task.index:05d}.jam")


def _left_out(skipped, uncounted):
    """The failure-list message of a task that kept some of its packings."""
    other = [d for d in skipped if d not in uncounted]
    return "; ".join(([f"left out dphi {other} (not converged or unjammed)"] if other else [])
                     + ([f"left out dphi {uncounted} ({UNCOUNTED})"] if uncounted else []))


#: why a packing or task is in a study's `uncounted` list
UNCOUNTED = "its zero-mode count of H had no clear gap"


def shard_failures(shards):
    """(failed, uncounted) over the finished shards of a study, whichever run made them:
    failed, [task, message] for every task that failed or left packings out; uncounted,
    [task, dphi] for every packing whose zero-mode count had no gap, also of a task that kept
    no packing at all (its shard's uncounted_dphi), with dphi None for a task that failed whole
    at the count (runs before packings were left out one by one)."""
    failed, uncounted = [], []
    for p in shards:
        with h5py.File(p, "r") as f:
            a = {k: plain_value(f.attrs[k]) for k in ("task", "failed", "skipped_dphi",
                                                       "uncounted_dphi") if k in f.attrs}
        task = a.get("task", os.path.basename(p))
        if "failed" in a:
            failed.append([task, a["failed"]])
            if "uncounted_dphi" in a:        # nothing kept (run_task's NothingToKeep)
                uncounted.extend([task, d] for d in json.loads(a["uncounted_dphi"]))
            elif str(a["failed"]).startswith(COUNT_ERROR):
                uncounted.append([task, None])
            continue
        skipped = json.loads(a.get("skipped_dphi", "[]"))
        unc = json.loads(a.get("uncounted_dphi", "[]"))
        if skipped:
            failed.append([task, _left_out(skipped, unc)])
        uncounted.extend([task, d] for d in unc)
    return failed, uncounted


def _shard_ok(path):
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("complete", 0) == 1
    except Exception:
        return False


def run_study(cfg: StudyConfig, text, out, comm=None, partial=False, quiet=False, max_tasks=None,
              slice_=None, announce=None):
    """Run (or resume) the study `cfg` into `out`.  Returns a dict (n_tasks, n_done, failed,
    merged).  partial: merge whatever tasks are finished (a report of a study in progress);
    max_tasks: run at most this many new tasks on each rank (then stop, resumable);
    slice_ = (k, m): only the tasks with index % m == k (independent jobs of a job array share
    one OUT.parts; no merge then: a last run without slice_ merges); announce: a line rank 0
    prints once OUT.parts is checked and locked (not with quiet)."""
    rank, size = (0, 1) if comm is None else (comm.Get_rank(), comm.Get_size())
    tasks = expand_tasks(cfg)
    pdir = parts_dir(out)
    parts = pdir.path
    digest = config_digest(cfg)
    t_start = time.perf_counter()
    err = None
    lock = None
    if rank == 0:
        try:
            # a resume only with the manifest of this configuration; anything else in
            # OUT.parts is refused, saying what to remove (io.resume.PartsDir.check).
            # --partial only reads: it makes nothing when there is no run to read
            resuming = pdir.check(dict(config_digest=digest), keys=("config_digest",),
                                  label="another configuration (study file)")
            if not resuming and not partial:
                pdir.start(dict(config_digest=digest, n_tasks=len(tasks), config=text))
            if slice_ is not None:     # the slices share OUT.parts: each locks its own
                lock = RunLock(os.path.join(parts, f"slice{slice_[0]}of{slice_[1]}.lock"),
                               what=f"slice {slice_[0]}/{slice_[1]} of {out}").acquire()
        except (ResumeError, LockedError) as e:
            err = e
        except OSError as e:
            err = StudyError(f"{parts}: {e}")
    if comm is not None:
        err = comm.bcast(err, root=0)
    if err is not None:
        raise err
    if rank == 0 and announce and not quiet:
        print(announce, file=sys.stderr, flush=True)
    try:
        return _run_tasks(cfg, text, out, tasks, pdir, digest, t_start, comm, partial, quiet,
                          max_tasks, slice_)
    finally:
        if lock is not None:
            lock.release()


def _run_tasks(cfg, text, out, tasks, pdir, digest, t_start, comm, partial, quiet, max_tasks,
               slice_):
    rank, size = (0, 1) if comm is None else (comm.Get_rank(), comm.Get_size())
    parts = pdir.path

    def say(msg):
        if not quiet:
            print(f"[rank {rank}] {msg}", file=sys.stderr, flush=True)

    failed = []
    ran = 0
    mine = tasks if slice_ is None else [t for t in tasks if t.index % slice_[1] == slice_[0]]
    # several ranks take the tasks as they come (a claim file each), so that one slow task
    # (a 2D N = 240 alpha = 4 onset took over an hour where most take a minute) does not hold
    # up the tasks behind it; one rank takes them all in order
    shared = size > 1 and not partial
    run_id = ""
    if shared:
        if rank == 0:
            import uuid
            run_id = uuid.uuid4().hex
            for task in mine:               # claims of an interrupted run (this slice's only)
                claim = os.path.join(parts, f"task{task.index:05d}.claim")
                if os.path.exists(claim):
                    os.unlink(claim)
        run_id = comm.bcast(run_id, root=0)
    for t in mine:
        interrupt.check()     # a SIGTERM whose exception was swallowed: no more tasks
        shard = shard_path(parts, t)
        if os.path.exists(shard) and _shard_ok(shard):
            continue
        if partial or (max_tasks is not None and ran >= max_tasks):
            break
        if shared and not _claim(parts, t, run_id):
            continue
        say(f"task {t.index + 1}/{len(tasks)} {t.name}: {t.variant.label}")
        last = [0.0]

        def prog(k, phi, vn, direction, step, t=t):
            now = time.perf_counter()
            if k < 0 or now - last[0] >= 5.0:
                last[0] = now
                what = f"dphi={step:.1e} done" if k < 0 else f"step {k}"
                say(f"task {t.index + 1}/{len(tasks)}: {what} phi={phi:.10f} V/N={vn:.3e}")
        ckpt = checkpoint_prefix(parts, t)
        # a task that goes on from an earlier run's checkpoint says so: its wall_time is this
        # run's part only
        resumed = {"resumed": 1} if any(os.path.exists(ckpt + x) for x in CHECKPOINT_TAILS) \
            else {}
        if resumed:
            say(f"task {t.index + 1}/{len(tasks)}: resumed from its checkpoint")
        try:
            groups, wall, skipped, uncounted = run_task(t, cfg, progress=None if quiet else prog,
                                    log=lambda m, t=t: say(f"task {t.index + 1}/{len(tasks)} "
                                                           + m), checkpoint=ckpt)
        except Exception as err:  # noqa: BLE001 - one bad task must not hang the other ranks
            e = f"{type(err).__name__}: {err}" if not isinstance(err, RuntimeError) else str(err)
            failed.append((t.name, str(e)))
            say(f"task {t.index + 1}/{len(tasks)} {t.name}: FAILED: {e}")
            # a failed task is recorded as done (no packings) so that resuming does not loop
            more, left = {}, {}
            if isinstance(err, NothingToKeep):
                more = dict(skipped_dphi=json.dumps(err.skipped),
                            uncounted_dphi=json.dumps(err.uncounted))
                left = err.left
            write_study_groups(shard, left, dict(complete=1, failed=str(e), task=t.name, **more,
                                                 **resumed))
            remove_checkpoints(ckpt)
            ran += 1
            continue
        write_study_groups(shard, groups, dict(complete=1, task=t.name, wall_time=wall,
                                          skipped_dphi=json.dumps(skipped),
                                          uncounted_dphi=json.dumps(uncounted), **resumed))
        remove_checkpoints(ckpt)
        if skipped:
            failed.append((t.name, _left_out(skipped, uncounted)))
        ran += 1
        say(f"task {t.index + 1}/{len(tasks)} {t.name}: done in {wall:.1f} s")
    if comm is not None:
        failed = sum(comm.allgather(failed), [])
        comm.Barrier()
    merged = False
    n_done = 0
    if rank == 0:
        shards = [shard_path(parts, t) for t in tasks]
        done = [p for p in shards if os.path.exists(p) and _shard_ok(p)]
        n_done = len(done)
        complete = n_done == len(tasks)
        if slice_ is not None:
            complete = False           # the slices of a job array: a plain run merges
        if complete or (partial and done and slice_ is None and not _complete(out, digest)):
            # the failures of every run that made the shards, not only of this one
            every_failed, uncounted = shard_failures(done)
            _merge(out, done, dict(format=FORMAT, format_version=FORMAT_VERSION, config=text,
                                   config_digest=digest, name=cfg.name, n_tasks=len(tasks),
                                   n_done=n_done, partial=np.int8(not complete),
                                   failed=json.dumps(every_failed),
                                   uncounted=json.dumps(uncounted),
                                   wall_time=time.perf_counter() - t_start))
            merged = True
        if complete and not partial:   # --partial only reads: a plain run removes them
            pdir.remove()
    if comm is not None:
        n_done, merged = comm.bcast((n_done, merged), root=0)
    return dict(n_tasks=len(tasks), n_done=n_done, failed=failed, merged=merged)


# ------------------------------------------------------------------------------- reading

@dataclass
class Record:
    group: str
    attrs: Dict[str, object]
    data: Dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, k):
        return self.data[k] if k in self.data else self.attrs[k]

    def get(self, k, default=None):
        if k in self.data:
            return self.data[k]
        return self.attrs.get(k, default)


@dataclass
class Results:
    path: str
    root: Dict[str, object]
    records: List[Record]
    fit_range: Optional[tuple] = None     # (alpha_min, alpha_max) overriding the config
    #: pooled results (pool_studies): the Results of every file, the first one's config rules
    sources: List["Results"] = field(default_factory=list)
    #: records left out of `records` as saddles of V (studies.fits.without_saddles)
    saddles: List[Record] = field(default_factory=list)
    #: the groups of the packings whose analysis failed (/LEFT_OUT/<task>/<tag>), kept with
    #: their configurations only
    left_out: List[str] = field(default_factory=list)

    @property
    def config(self) -> StudyConfig:
        """The study configuration, parsed again from the TOML text the file holds."""
        return parse_config(self.root["config"], where=self.path)

    def select(self, **kw):
        out = []
        for r in self.records:
            ok = True
            for k, v in kw.items():
                rv = r.attrs.get(k)
                if isinstance(v, float) and isinstance(rv, (float, np.floating)):
                    ok = math.isclose(float(rv), v, rel_tol=1e-9, abs_tol=1e-300) \
                        or (v == 0.0 and rv == 0.0)
                else:
                    ok = rv == v
                if not ok:
                    break
            if ok:
                out.append(r)
        return out


def read_study(path) -> Results:
    """Every packing record of a study results file (StudyError if it is not one)."""
    if not os.path.isfile(path):
        raise StudyError(f"{path}: no such results file")
    try:
        f = h5py.File(path, "r")
    except Exception as e:  # h5py raises OSError for non-HDF5 files
        raise StudyError(f"{path}: not an HDF5 file ({type(e).__name__})") from None
    with f:
        root = {k: plain_value(v) for k, v in f.attrs.items()}
        if root.get("format") != FORMAT:
            raise StudyError(f"{path}: not a study results file (format "
                             f"{root.get('format')!r}, expected {FORMAT!r})")
        if int(root.get("format_version", -1)) > FORMAT_VERSION:
            raise StudyError(f"{path}: format_version {root.get('format_version')} is newer "
                             f"than this program ({FORMAT_VERSION})")
        recs = []
        for g in _packing_groups(f):
            grp = f[g]
            at = {k: plain_value(v) for k, v in grp.attrs.items()}
            for b in ("nz_rule",):
                if b in at:
                    at[b] = bool(at[b])
            if "alpha" in at:   # the measured A/B of a packing: nominal to 10 digits
                at["alpha"] = float(f"{float(at['alpha']):.10g}")
            data = {k: grp[k][()] for k in grp.keys()}
            recs.append(Record(g, at, data))
        left = _left_out_groups(f)
    return Results(path, root, recs, left_out=left)


#: what has to agree for packings of several results files to be pooled: the analysis
POOLED_ALIKE = ("spectra", "quartic")


def pool_studies(results: List[Results]) -> Results:
    """One Results of the packings of several studies, e.g. a study and an extension of it with
    more seeds (a series with a later seed0): figures and report then fit them together.  The
    first file's configuration gives the fits, figures and name; every file must have analysed
    its packings alike (POOLED_ALIKE sections equal) and no packing may come twice (the same
    group name: the same series, N, alpha, variant and seed).  StudyError otherwise."""
    if len(results) == 1:
        return results[0]
    first = results[0]
    cfg0 = first.config.as_dict()
    seen = {}
    for res in results:
        cfg = res.config.as_dict()
        for key in POOLED_ALIKE:
            if cfg[key] != cfg0[key]:
                raise StudyError(f"{res.path}: its [{key}] differs from {first.path}'s: "
                                 "only packings analysed alike can be pooled")
        for r in res.records:
            if r.group in seen:
                raise StudyError(f"{r.group} is in both {seen[r.group]} and {res.path}: "
                                 "pooled studies must not share packings (give the extension "
                                 "a later seed0)")
            seen[r.group] = res.path
    root = dict(first.root)
    root["n_done"] = sum(int(r.root.get("n_done", 0)) for r in results)
    root["n_tasks"] = sum(int(r.root.get("n_tasks", 0)) for r in results)
    root["partial"] = int(any(int(r.root.get("partial", 0)) for r in results))
    root["wall_time"] = sum(float(r.root.get("wall_time", 0.0)) for r in results)
    return Results(first.path, root, [rec for r in results for rec in r.records],
                   first.fit_range, list(results),
                   left_out=[g for r in results for g in r.left_out])


def read_studies(paths) -> Results:
    """read_study of every path, pooled (pool_studies) when there are several."""
    return pool_studies([read_study(p) for p in paths])
