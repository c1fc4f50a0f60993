"""`ellipslepc study CONFIG.toml`: run (or resume) a study, then draw its figures and report."""
from __future__ import annotations

import os
import sys

from .. import memory
from ..parallel import init
from ..studies import config as study_config
from ..studies import runner as study
from ..studies.figures import draw_all
from ..studies.report import write_report
from .args import UsageError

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
    p.add_argument("--quiet", action="store_true")


def _comm():
    try:
        from mpi4py import MPI
    except ImportError:  # pragma: no cover
        return None
    return MPI.COMM_WORLD if MPI.COMM_WORLD.Get_size() > 1 else None


def run(a, petsc_args):
    try:
        cfg, text = study_config.load_config(a.config)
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
    out = a.out or os.path.join("out", cfg.name, "results.h5")
    parent = os.path.dirname(os.path.abspath(out))
    comm = _comm()
    if not a.partial:               # memory (issue 7): its largest task on every rank at once
        size = 1 if comm is None else comm.Get_size()
        memory.check(f"study {cfg.name} (its largest task{f' x {size} ranks' if size > 1 else ''})",
                     size * study_config.estimate_study(cfg))
    rank = 0 if comm is None else comm.Get_rank()
    if not os.path.isdir(parent):
        if a.out is not None:
            raise UsageError(f"ellipslepc study: --out: directory {parent} does not exist")
        if rank == 0:
            os.makedirs(parent, exist_ok=True)
    if not os.access(parent if os.path.isdir(parent) else ".", os.W_OK):
        raise UsageError(f"ellipslepc study: --out: directory {parent} is not writable")
    if petsc_args:
        init(["ellipslepc"] + list(petsc_args))
    if comm is not None:
        comm.Barrier()
    n_tasks = len(study_config.expand_tasks(cfg))
    if rank == 0 and not a.quiet:
        print(f"study {cfg.name}: {n_tasks} tasks on {1 if comm is None else comm.Get_size()}"
              f" rank(s) -> {out}", file=sys.stderr, flush=True)
    try:
        r = study.run_study(cfg, text, out, comm=comm, partial=a.partial, quiet=a.quiet,
                            max_tasks=a.max_tasks, slice_=slice_)
    except study_config.StudyError as e:
        raise UsageError(f"ellipslepc study: {e}") from None
    status = 0
    if rank == 0:
        print(f"study {cfg.name}: {r['n_done']}/{r['n_tasks']} tasks done"
              + (f", {len(r['failed'])} failed" if r["failed"] else "")
              + (f"; results in {out}" if r["merged"] else "; not merged yet (resume to finish)"))
        if r["merged"] and not a.no_figures:
            figdir = a.figures or os.path.join(os.path.dirname(os.path.abspath(out)), "figures")
            res = study.read_study(out)
            drawn = draw_all(res, figdir, progress=None if a.quiet else
                             (lambda m: print(m, file=sys.stderr, flush=True)))
            rep = write_report(res, drawn, os.path.join(figdir, "..", "report.md")
                               if a.figures is None else os.path.join(figdir, "report.md"),
                               figdir)
            print(f"figures in {figdir}; report {os.path.normpath(rep)}")
    if comm is not None:
        status = comm.bcast(status, root=0)
    return status
