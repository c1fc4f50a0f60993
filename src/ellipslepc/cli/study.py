"""`ellipslepc study CONFIG.toml`: run (or resume) a study, then draw its figures and report."""
from __future__ import annotations

import os
import stat
import sys

import h5py

from .. import memory
from ..core.geometry import dof_per_particle
from ..io import atomic
from ..studies import config as study_config
from ..studies import runner as study
from ..studies.scene import write_figures_report
from .args import (UsageError, check_output_dir, check_outputs, file_kind, output_lock,
                   start_petsc)
from .figures import side_outputs

HELP = "run a study from a TOML file (resumable, MPI), results to HDF5, figures and report"


def add_arguments(p):
    p.add_argument("config", help="study file (TOML, docs/studies.md)")
    p.add_argument("--out", default=None,
                   help="results file (default: out/<name>/results.h5)")
    p.add_argument("--figures", default=None,
                   help="figure directory (default: next to the results, figures/)")
    p.add_argument("--no-figures", action="store_true", help="only the results file")
    p.add_argument("--partial", action="store_true",
                   help="run nothing: merge the finished tasks of a study in progress "
                        "(results marked partial) and draw them")
    p.add_argument("--max-tasks", type=int, default=None,
                   help="run at most this many new tasks per rank, then stop (resumable)")
    p.add_argument("--slice", default=None, metavar="K/M",
                   help="only tasks with index %% M == K (job arrays: element K of M); no merge")
    p.add_argument("--force", action="store_true",
                   help="replace an existing results file, report and figure files")
    p.add_argument("--quiet", action="store_true")


def own_results(out, digest):
    """Whether ``out`` is this study's own earlier output, which a rerun may replace without
    --force: a results file of the same configuration that is partial (``--partial``) or whose
    merge was interrupted before ``OUT.parts`` was removed."""
    if file_kind(out) is not None or not os.path.isfile(out):
        return False
    try:
        with h5py.File(out, "r") as f:
            if f.attrs.get("format") not in (study.FORMAT, study.FORMAT.encode()):
                return False
            same = f.attrs.get("config_digest") in (digest, digest.encode())
            partial = int(f.attrs.get("partial", 0)) != 0
    except Exception:   # noqa: BLE001 - not a readable study results file: not ours
        return False
    return same and (partial or os.path.isdir(out + ".parts"))


def _paths(a, cfg):
    """(results file, figure directory, report) of a run."""
    out = a.out or os.path.join("out", cfg.name, "results.h5")
    figdir = a.figures or os.path.join(os.path.dirname(os.path.abspath(out)), "figures")
    rep = os.path.normpath(os.path.join(figdir, "..", "report.md") if a.figures is None
                           else os.path.join(figdir, "report.md"))
    return out, figdir, rep


def _comm():
    try:
        from mpi4py import MPI
    except ImportError:  # pragma: no cover
        return None
    return MPI.COMM_WORLD if MPI.COMM_WORLD.Get_size() > 1 else None


#: a study file is a few kB; anything much larger is not one
MAX_CONFIG_BYTES = 1 << 20
#: seeds are stored as 64-bit integer attributes
MAX_SEED = 2 ** 63 - 1
BOM = b"\xef\xbb\xbf"


def read_config(path):
    """(StudyConfig, TOML text, bytes of its results) of a study file, as
    studies.config.load_config, but read as a
    user's editor saves it (a UTF-8 byte-order mark is dropped), only from a regular file of
    sane size, and with every size the file sets bounded before anything is built
    (:func:`check_study_sizes`); StudyError otherwise."""
    err = study_config.StudyError
    try:
        st = os.stat(path)
    except OSError:
        raise err(f"{path}: no such study file") from None
    if stat.S_ISDIR(st.st_mode):
        raise err(f"{path}: is a directory, not a study file")
    if not stat.S_ISREG(st.st_mode):
        raise err(f"{path}: is {file_kind(path) or 'not a regular file'}, not a study file")
    if st.st_size > MAX_CONFIG_BYTES:
        raise err(f"{path}: {st.st_size} bytes is not a study file (at most {MAX_CONFIG_BYTES})")
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_CONFIG_BYTES + 1)
        if data.startswith(BOM):
            data = data[len(BOM):]
        text = data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise err(f"{path}: cannot read: {e}") from None
    cfg = study_config.parse_config(text, where=path)
    need = check_study_sizes(cfg, path)
    study_config.check_sizes(cfg)        # builds a packing of every N: only after the bounds
    return cfg, text, need


def check_study_sizes(cfg, path):
    """Every size a study file sets, before anything is built: the seeds fit 64 bits, a
    packing of every N fits the memory budget, and the study's results fit in memory (read
    whole for the figures and the report) and on disk (shards and results file)."""
    top = max(s.seed0 + s.samples - 1 for s in cfg.series)
    if top > MAX_SEED:
        raise study_config.StudyError(f"{path}: seeds up to {top} do not fit 64 bits "
                                      "(seed0 + samples - 1 must be < 2**63)")
    big = max(((N, d) for s in cfg.series for d in s.dims for N in s.N), key=lambda x: x[0] * x[1])
    memory.check(f"study {cfg.name}: a packing of N = {big[0]} ({big[1]}D)",
                 memory.estimate_random(*big))
    need = 0.0
    n_packings = 0
    for s in cfg.series:
        per_n = s.samples * len(s.alpha) * len(s.variants) * (1 + len(s.dphi))
        for d in s.dims:
            for N in s.N:
                need += memory.estimate_study_results(per_n, N * dof_per_particle(d))
                n_packings += per_n
    memory.check(f"study {cfg.name}: its results ({n_packings} packings, read whole for the "
                 "figures and the report)", need)
    return need


def run(a, petsc_args):
    try:
        cfg, text, results_bytes = read_config(a.config)
    except study_config.StudyError as e:
        raise UsageError(f"ellipslepc study: {e}") from None
    if a.max_tasks is not None and a.max_tasks < 0:
        raise UsageError("ellipslepc study: --max-tasks must be >= 0")
    slice_ = None
    if a.slice is not None:
        try:
            k, m = (int(x) for x in a.slice.split("/"))
        except ValueError:
            raise UsageError(f"ellipslepc study: --slice must be K/M, got {a.slice!r}") from None
        if not (m >= 1 and 0 <= k < m):
            raise UsageError(f"ellipslepc study: --slice K/M needs 0 <= K < M, got {a.slice}")
        slice_ = (k, m)
    out, figdir, rep = _paths(a, cfg)
    parent = os.path.dirname(os.path.abspath(out))
    comm = _comm()
    if not a.partial:               # memory (issue 7): its largest task on every rank at once
        size = 1 if comm is None else comm.Get_size()
        memory.check(f"study {cfg.name} (its largest task{f' x {size} ranks' if size > 1 else ''})",
                     size * study_config.estimate_study(cfg))
        if os.path.isdir(parent):   # disk: the shards and the results file
            atomic.space_check(os.path.abspath(out), results_bytes)
    rank = 0 if comm is None else comm.Get_rank()
    fresh = not os.path.isdir(parent) and a.out is None
    if fresh and rank == 0:       # out/<name>/ is made here: nothing in it to check
        os.makedirs(parent, exist_ok=True)

    def check():
        # every output before any work: no file replaced without --force (unless it is this
        # study's own partial or interrupted merge), none of them the study file itself
        outputs = [("--out", out)]
        if not a.no_figures:
            outputs += side_outputs(figdir, rep, option="--figures")
        try:
            if not a.no_figures:
                check_output_dir(figdir, "--figures")
            check_outputs(outputs, a.force, inputs=[a.config],
                          owned=own_results(out, study_config.config_digest(cfg)))
        except UsageError as e:
            raise UsageError(f"ellipslepc study: {e}") from None
    if a.partial:                 # reads the shards, runs nothing: no lock
        if not fresh:
            check()
        return _run(a, petsc_args, cfg, text, out, figdir, rep, comm, rank, slice_)
    # the lock of OUT for the whole run; the slices of a job array share it (each also locks
    # its own slice in run_study), a run that merges holds it alone
    with output_lock(out, None if fresh else check, shared=slice_ is not None):
        return _run(a, petsc_args, cfg, text, out, figdir, rep, comm, rank, slice_)


def _run(a, petsc_args, cfg, text, out, figdir, rep, comm, rank, slice_):
    if petsc_args:
        start_petsc(petsc_args)
    if comm is not None:
        comm.Barrier()
    n_tasks = len(study_config.expand_tasks(cfg))
    try:
        r = study.run_study(cfg, text, out, comm=comm, partial=a.partial, quiet=a.quiet,
                            max_tasks=a.max_tasks, slice_=slice_,
                            announce=f"study {cfg.name}: {n_tasks} tasks on "
                                     f"{1 if comm is None else comm.Get_size()} rank(s) -> {out}")
    except study_config.StudyError as e:
        raise UsageError(f"ellipslepc study: {e}") from None
    status = 0
    if rank == 0:
        print(f"study {cfg.name}: {r['n_done']}/{r['n_tasks']} tasks done"
              + (f", {len(r['failed'])} failed" if r["failed"] else "")
              + (f"; results in {out}" if r["merged"] else "; not merged yet (resume to finish)"))
        if r["merged"] and not a.no_figures:
            res = study.read_study(out)
            write_figures_report(res, figdir, rep, progress=None if a.quiet else
                                 (lambda m: print(m, file=sys.stderr, flush=True)))
            print(f"figures in {figdir}; report {rep}")
    if comm is not None:
        status = comm.bcast(status, root=0)
    return status
