"""The command line (layer 8, the top): :func:`main` and one module per command; shared
argument checks in :mod:`.args`.  Every command is a thin layer over the Python API."""
from .main import main

__all__ = ["main"]
