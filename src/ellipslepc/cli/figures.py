"""`ellipslepc figures RESULTS.h5`: the paper's Figs. 5-20, scaling fits and a Markdown report."""
from __future__ import annotations

import os

import sys

from .. import memory
from ..studies.config import FitsConfig, StudyError
from ..studies.figures import FIGURES, draw_all
from ..studies.report import write_report
from ..studies.runner import read_study
from .args import UsageError

HELP = "draw Figs. 5-20 (PNG, PDF), fit the scaling laws and write the report of a study"


def add_arguments(p):
    p.add_argument("results", help="study results file (ellipslepc study)")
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
    p.add_argument("--quiet", action="store_true")


def run(a, petsc_args):
    if os.path.isfile(a.results):
        memory.check(f"figures of {a.results}", memory.estimate_figures(a.results))
    try:
        res = read_study(a.results)
    except StudyError as e:
        raise UsageError(f"ellipslepc figures: {e}") from None
    if not res.records:
        raise UsageError(f"ellipslepc figures: {a.results}: no packings in the results file")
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
    figdir = a.out or os.path.join(os.path.dirname(os.path.abspath(a.results)), "figures")
    parent = os.path.dirname(os.path.abspath(figdir))
    if not os.path.isdir(parent):
        raise UsageError(f"ellipslepc figures: --out: directory {parent} does not exist")
    rep = a.report or os.path.join(parent, "report.md")
    if not os.path.isdir(os.path.dirname(os.path.abspath(rep))):
        raise UsageError(f"ellipslepc figures: --report: directory of {rep} does not exist")
    only = None
    if a.only:
        only = [x.strip() for x in a.only.split(",") if x.strip()]
        bad = [x for x in only if x not in FIGURES]
        if bad or not only:
            raise UsageError(f"ellipslepc figures: --only: unknown figure(s) {', '.join(bad)} "
                             f"(known: {', '.join(FIGURES)})")
    drawn = draw_all(res, figdir, only=only, progress=None if a.quiet else
                     (lambda m: print(m, file=sys.stderr, flush=True)))
    path = write_report(res, drawn, rep, figdir)
    n = sum(1 for d in drawn.values() if d.get("files"))
    print(f"{n} figures in {figdir} (PNG and PDF); report {os.path.normpath(path)}")
    return 0
