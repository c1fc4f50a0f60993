"""What every command shares: the argument parser that fails in one line, the argument checks,
the output check, and the split of PETSc options from ours.

Contract: bad input raises :class:`~ellipslepc.errors.UsageError` (exit status 2, one line).
"""
from __future__ import annotations

import argparse
import math
import os

from ..errors import UsageError

__all__ = ["PETSC_PREFIXES", "UsageError", "Parser", "split_petsc_args", "finite", "positive_int",
           "check_output"]

PETSC_PREFIXES = ("-eps_", "-st_", "-tao_", "-mat_", "-ksp_", "-pc_", "-log_", "-options_",
                  "-malloc", "-info", "-help_petsc")


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no usage dump
        raise UsageError(f"{self.prog}: {message}")

def split_petsc_args(argv):
    """Separate PETSc options (-eps_*, -st_*, ... and everything after `--`) from ours."""
    ours, petsc = [], []
    k = 0
    while k < len(argv):
        a = argv[k]
        if a == "--":
            petsc.extend(argv[k + 1:])
            break
        if a.startswith(PETSC_PREFIXES):
            petsc.append(a)
            if k + 1 < len(argv) and not argv[k + 1].startswith("-"):
                petsc.append(argv[k + 1])
                k += 1
        else:
            ours.append(a)
        k += 1
    return ours, petsc

def finite(name):
    def conv(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
        return v
    return conv

def positive_int(name, minimum=1):
    def conv(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"{name} must be >= {minimum}, got {v}")
        return v
    return conv

def check_output(path, force):
    """An output we may write: parent exists and is writable, no clobbering without --force."""
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(parent):
        raise UsageError(f"--out: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"--out: directory {parent} is not writable")
    if os.path.exists(path) and not force:
        raise UsageError(f"--out: {path} exists (use --force to overwrite)")
