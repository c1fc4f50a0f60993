"""File formats and the one atomic writer (layer 2, above :mod:`ellipslepc.core`).

* :mod:`~ellipslepc.io.atomic` -- temporary name, fsync, rename: every write of every command;
* :mod:`~ellipslepc.io.resume` -- the one checkpoint/resume mechanism (``OUT.parts/``,
  ``OUT.ckpt``, state checkpoints);
* :mod:`~ellipslepc.io.packings` -- HDF5 packing files (docs/format.md);
* :mod:`~ellipslepc.io.results` -- HDF5 results files keyed by packing group, with a digest;
* :mod:`~ellipslepc.io.xyz` -- extended XYZ frames for OVITO.

The packing-file API is re-exported here (``from ellipslepc.io import read_packing``).
"""
from .packings import (FORMAT, FORMAT_VERSION, REQUIRED_DATASETS, PackingFormatError,
                       append_packing, list_packings, read_packing, read_packings,
                       write_packings)
from .results import (ResultsFormatError, check_digest, list_results, packing_digest,
                      read_results, write_groups, write_results)

__all__ = ["FORMAT", "FORMAT_VERSION", "REQUIRED_DATASETS", "PackingFormatError",
           "append_packing", "list_packings", "read_packing", "read_packings", "write_packings",
           "ResultsFormatError", "check_digest", "list_results", "packing_digest",
           "read_results", "write_groups", "write_results"]
