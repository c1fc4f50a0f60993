"""The package's exceptions: one family, :class:`EllipslepcError` (layer 0, imports nothing).

Contract: every error the package raises on purpose belongs to this family, and the command
line turns exactly this family into its one-line messages (docs/architecture.md, "Errors"):

* :class:`InputError` (also a ``ValueError``): a value, file or argument that cannot be used
  -- exit status 2.  :class:`FormatError` (a file that is not what it claims to be) and
  :class:`UsageError` (command-line usage) and :class:`OutputExistsError` (an output that may
  not be replaced) are kinds of it.
* :class:`ResourceError` (also a ``MemoryError``): the work does not fit the memory budget --
  exit status 1, refused before any work.
* :class:`SolveError` (also a ``RuntimeError``): a minimisation or eigensolve that did not
  reach its target -- exit status 1.

Anything else reaching the command line is a bug and is reported as one "internal error" line
(the traceback with ``--debug`` or ``ELLIPSLEPC_DEBUG=1``).  The second base classes keep
``except ValueError`` / ``MemoryError`` / ``RuntimeError`` in users' scripts working.
"""
from __future__ import annotations

__all__ = ["EllipslepcError", "InputError", "FormatError", "UsageError", "OutputExistsError", "ResourceError",
           "SolveError"]


class EllipslepcError(Exception):
    """Base of every exception the package raises on purpose; ``exit_status`` for the CLI."""

    exit_status = 1


class InputError(EllipslepcError, ValueError):
    """A value, file or argument that cannot be used (exit status 2)."""

    exit_status = 2


class FormatError(InputError):
    """A file (or a group or field of it) that is not a valid file of the format it claims."""


class UsageError(InputError):
    """Command-line usage: a bad option or argument."""


class OutputExistsError(InputError, FileExistsError):
    """An output that exists and may not be replaced (no ``--force`` / ``overwrite``)."""


class ResourceError(EllipslepcError, MemoryError):
    """The work would not fit the memory budget (refused before it starts)."""

    exit_status = 1


class SolveError(EllipslepcError, RuntimeError):
    """A minimisation or an eigensolve that did not reach its target."""

    exit_status = 1
