"""Termination requests (layer 0, imports nothing).

Contract: the command line's SIGTERM/SIGHUP handler calls :func:`request` and then raises
:class:`Terminated` wherever Python happens to be.  Code between that point and the command's
end may swallow the exception (a library that catches BaseException and carries on, a C
extension that clears a pending error); the run would then go on as if no signal had come and
write the results of a computation the exception cut short.  While a request stands,
:func:`check` raises :class:`Terminated` again: the atomic writers (io.atomic) call it before
they commit a file, and the study and seed loops before each task, so a run that was asked to
end writes nothing more and stops at the next task at the latest.
"""
from __future__ import annotations

from typing import Optional

__all__ = ["Terminated", "request", "requested", "clear", "check"]


class Terminated(KeyboardInterrupt):
    """SIGTERM (or SIGHUP) received: unwinds like Ctrl-C so temporary files are removed."""


_requested: Optional[str] = None


def request(name: str) -> None:
    """Record that the process was asked to end (``name``: the signal's name)."""
    global _requested
    _requested = str(name)


def requested() -> Optional[str]:
    """The signal name of a standing request, or None."""
    return _requested


def clear() -> None:
    """Forget a request (the command line, when its command has ended)."""
    global _requested
    _requested = None


def check() -> None:
    """Raise :class:`Terminated` while a request stands."""
    if _requested is not None:
        raise Terminated(_requested)
