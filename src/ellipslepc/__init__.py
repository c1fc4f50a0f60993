"""ellipslepc: mechanics of jammed packings of frictionless ellipses and prolate ellipsoids.

The package reads bottom to top in layers (docs/architecture.md); a module imports only from
lower layers:

    errors, parallel -> core (+ memory) -> io -> mechanics -> relax, linalg -> spectra
    -> analysis -> studies -> cli

The names below are the public API, re-exported from the subpackages.
"""
from .version import __version__  # noqa: E402
from . import jitcache  # noqa: E402,F401  (before any kernel: Numba's cache per source version)

from . import analysis, core, io, linalg, mechanics, relax, spectra, studies  # noqa: E402
from .analysis import quartic  # noqa: E402
from .core import (Packing, contact_stats, packing_fraction, pair_contact,  # noqa: E402
                   random_packing, tile_packing)
from .errors import (EllipslepcError, FormatError, InputError, ResourceError,  # noqa: E402
                     SolveError, UsageError)
from .io import read_packing, read_packings, write_packings  # noqa: E402
from .mechanics import assemble, assemble_petsc, system_from_packing  # noqa: E402
from .relax import jam, relax as relax_system  # noqa: E402
from .spectra import analyse, read_modes, write_modes  # noqa: E402
from .studies import load_config, read_study, run_study  # noqa: E402

__all__ = ["__version__", "analysis", "core", "io", "linalg", "mechanics", "relax", "spectra",
           "studies", "quartic", "Packing", "contact_stats", "packing_fraction", "pair_contact",
           "random_packing", "tile_packing", "EllipslepcError", "FormatError", "InputError",
           "ResourceError", "SolveError", "UsageError", "read_packing", "read_packings",
           "write_packings", "assemble", "assemble_petsc", "system_from_packing", "jam",
           "relax_system", "analyse", "read_modes", "write_modes", "load_config", "read_study",
           "run_study"]
