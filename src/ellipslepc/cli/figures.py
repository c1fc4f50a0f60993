"""`ellipslepc figures RESULTS.h5`: the paper's Figs. 5-20, scaling fits and a Markdown report."""
from __future__ import annotations

import os

import sys

from .. import memory
from ..io.results import declared_file_bytes
from ..studies.config import FitsConfig, StudyError
from ..studies.figures import FIGURES
from ..studies.runner import read_studies
from ..studies.scene import figure_files, write_figures_report
from .args import UsageError, check_output_dir, check_outputs, file_kind, output_lock

HELP = "draw Figs. 5-20 (PNG, PDF), fit the scaling laws and write the report of a study"


def add_arguments(p):
    p.add_argument("results", nargs="+",
                   help="study results file (ellipslepc study); several: their packings are "
                        "pooled (a study and its extension with more seeds), the first one's "
                        "configuration gives the fits and figures")
    p.add_argument("--out", default=None,
                   help="figure directory (default: figures/ next to the results)")
    p.add_argument("--report", default=None,
                   help="report path (default: report.md in the figure directory's parent)")
    p.add_argument("--only", default=None,
                   help="comma-separated figure names (e.g. fig09,fig15); default: all")
    p.add_argument("--fit-alpha-max", type=float, default=None,
                   help="scaling fits over alpha - 1 <= this (default: the study's [fits])")
    p.add_argument("--fit-alpha-min", type=float, default=None,
                   help="scaling fits over alpha - 1 > this (default: the study's [fits])")
    p.add_argument("--force", action="store_true",
                   help="replace an existing report and existing figure files")
    p.add_argument("--quiet", action="store_true")


def side_outputs(figdir, report, only=None, option="--out"):
    """[(option, path)]: the report and every figure file a run would write (checked before
    any work by :func:`args.check_outputs`; other files in the figure directory are left
    alone; when the directory does not exist yet, none of them does)."""
    return [("--report", report)] + [(option, p) for p in figure_files(figdir, only)
                                     if os.path.isdir(figdir)]


def run(a, petsc_args):
    for path in a.results:
        kind = file_kind(path)
        if kind is not None and kind != "a symbolic link":
            raise UsageError(f"ellipslepc figures: {path} is {kind}, not a results file")
    if len(set(map(os.path.realpath, a.results))) < len(a.results):
        raise UsageError("ellipslepc figures: a results file is given twice")
    first = a.results[0]
    figdir = a.out or os.path.join(os.path.dirname(os.path.abspath(first)), "figures")
    parent = os.path.dirname(os.path.abspath(figdir))
    rep = a.report or os.path.join(parent, "report.md")
    only = None
    if a.only:
        only = [x.strip() for x in a.only.split(",") if x.strip()]
        bad = [x for x in only if x not in FIGURES]
        if bad or not only:
            raise UsageError(f"ellipslepc figures: --only: unknown figure(s) {', '.join(bad)} "
                             f"(known: {', '.join(FIGURES)})")

    def check():
        try:
            check_output_dir(figdir, "--out")
            check_outputs(side_outputs(figdir, rep, only), a.force, inputs=list(a.results))
        except UsageError as e:
            raise UsageError(f"ellipslepc figures: {e}") from None

    # one run per report (report.md.lock): two figures runs into one directory would mix files
    with output_lock(rep, check):
        return _draw(a, figdir, rep, only)


def _draw(a, figdir, rep, only):
    files = [p for p in a.results if os.path.isfile(p)]
    what = f"figures of {', '.join(a.results)}"
    if files:
        memory.check(what, sum(memory.estimate_figures(p) for p in files))
        memory.check_declared(what, 2.0 * sum(declared_file_bytes(p) for p in files))
    try:
        res = read_studies(a.results)
    except StudyError as e:
        raise UsageError(f"ellipslepc figures: {e}") from None
    if not res.records:
        raise UsageError(f"ellipslepc figures: {', '.join(a.results)}: no packings in the "
                         "results file")
    if a.fit_alpha_max is not None or a.fit_alpha_min is not None:
        try:
            f = res.config.fits
        except Exception:
            f = FitsConfig()
        lo = f.alpha_min if a.fit_alpha_min is None else a.fit_alpha_min
        hi = f.alpha_max if a.fit_alpha_max is None else a.fit_alpha_max
        if not (lo >= 0 and hi > lo):
            raise UsageError("ellipslepc figures: need 0 <= --fit-alpha-min < --fit-alpha-max")
        res.fit_range = (float(lo), float(hi))
    drawn, path = write_figures_report(res, figdir, rep, only=only, progress=None if a.quiet
                                       else (lambda m: print(m, file=sys.stderr, flush=True)))
    n = sum(1 for d in drawn.values() if d.get("files"))
    print(f"{n} figures in {figdir} (PNG and PDF); report {os.path.normpath(path)}")
    return 0
