"""HDF5 files of analysis results keyed by packing group (modes files, quartic files, studies).

A results file mirrors a packing file: one HDF5 group per analysed packing, at the same group
path, holding datasets and attributes (docs/format.md, "Modes files", "Quartic files").  The root
carries ``format``, ``format_version`` and ``packing_file``; every group carries
``packing_digest``, a SHA-256 of the packing's arrays, so a results file can be checked against
the packing file it claims to belong to.

Writes are atomic like the packing files' (temporary name in the same directory, fsync, rename).
Every reading problem raises :class:`ResultsFormatError` (a ``ValueError``) naming the file, the
group and the field.
"""
from __future__ import annotations

import hashlib
import os
from typing import Dict, Mapping, Optional, Tuple

import h5py
import numpy as np

from .io import (_H5_ERRORS, _commit, _h5_writer, _nbytes, _norm_group, _plain, _temporary,
                 find_groups, open_readonly)

__all__ = ["ResultsFormatError", "packing_digest", "write_results", "read_results",
           "list_results"]


class ResultsFormatError(ValueError):
    """A results file that cannot be used; the message names file, group and field."""

    def __init__(self, path, group, field, problem):
        problem = " ".join(str(problem).split())  # one line (h5py messages hold newlines)
        self.path, self.group, self.field, self.problem = path, group, field, problem
        where = str(path)
        if group:
            where += f", group {group}"
        if field:
            where += f", {field}"
        super().__init__(f"{where}: {problem}")


def packing_digest(packing) -> str:
    """SHA-256 (hex) of position, orientation, semi_axes, box, mass and inertia (float64 bytes)."""
    h = hashlib.sha256()
    for name in ("position", "orientation", "semi_axes", "box", "mass", "inertia"):
        a = np.ascontiguousarray(getattr(packing, name), dtype=np.float64)
        h.update(name.encode())
        h.update(np.asarray(a.shape, dtype=np.int64).tobytes())
        h.update(a.tobytes())
    return h.hexdigest()


Group = Tuple[Dict[str, np.ndarray], Dict[str, object]]


def write_results(path, fmt: str, version: int, groups: Mapping[str, Group],
                  root_attrs: Optional[Mapping[str, object]] = None, overwrite=False) -> None:
    """Write ``{group_path: (datasets, attrs)}`` atomically to ``path``.

    Datasets are numpy arrays (written as given; None values are skipped); attribute values
    that are None are skipped.  Raises FileExistsError unless ``overwrite``.
    """
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists (pass overwrite=True to replace it)")
    size = _nbytes([d for datasets, _ in groups.values() for d in datasets.values()
                    if d is not None])
    with _temporary(path) as tmp:
        with _h5_writer(tmp, size, track_order=True) as f:
            f.attrs["format"] = fmt
            f.attrs["format_version"] = int(version)
            for k, v in (root_attrs or {}).items():
                if v is not None:
                    f.attrs[k] = v
            for gpath, (datasets, attrs) in groups.items():
                g = f
                for part in [q for q in _norm_group(gpath).split("/") if q]:
                    g = g[part] if part in g else g.create_group(part, track_order=True)
                g.attrs["format"] = fmt + "-group"
                for name, data in datasets.items():
                    if data is not None:
                        g.create_dataset(name, data=np.asarray(data))
                for k, v in attrs.items():
                    if v is not None:
                        g.attrs[k] = v
        _commit(tmp, path)


def _open(path, fmt):
    f = open_readonly(path, ResultsFormatError, "results file")
    got = _plain(f.attrs.get("format"))
    if got != fmt:
        f.close()
        raise ResultsFormatError(path, None, "format", f"expected {fmt!r}, got {got!r}")
    return f


def list_results(path, fmt: str):
    """Group paths of the result groups in ``path`` (file order)."""
    path = os.fspath(path)
    f = _open(path, fmt)
    try:
        found = find_groups(f, lambda g: _plain(g.attrs.get("format")) == fmt + "-group")
    except _H5_ERRORS as exc:
        raise ResultsFormatError(path, None, None, f"cannot read the file (corrupt? {exc})") from None
    finally:
        f.close()
    return found


def check_digest(path, results, packing, what="results"):
    """Raise ResultsFormatError unless every {group: obj with .attrs} was made for `packing`."""
    digest = packing_digest(packing)
    for g, r in results.items():
        if r.attrs.get("packing_digest") != digest:
            raise ResultsFormatError(path, g, "packing_digest",
                                     f"these {what} were computed for another packing")
    return results


def read_results(path, fmt: str, group: Optional[str] = None, datasets=None):
    """``(root_attrs, {group: (datasets, attrs)})``; ``group`` restricts to one group and
    ``datasets`` (names) to some datasets (missing ones are absent from the dict)."""
    path = os.fspath(path)
    groups = list_results(path, fmt) if group is None else [_norm_group(group)]
    f = _open(path, fmt)
    out = {}
    try:
        root = {k: _plain(f.attrs[k]) for k in f.attrs}
        for gp in groups:
            g = f.get(gp) if gp != "/" else f
            if not isinstance(g, h5py.Group) or _plain(g.attrs.get("format")) != fmt + "-group":
                raise ResultsFormatError(path, gp, None, f"no {fmt} group here")
            names = [n for n in g if isinstance(g.get(n), h5py.Dataset)]
            if datasets is not None:
                names = [n for n in names if n in datasets]
            data = {n: g[n][()] for n in names}
            attrs = {k: _plain(g.attrs[k]) for k in g.attrs}
            out[gp] = (data, attrs)
    except ResultsFormatError:
        raise
    except _H5_ERRORS as exc:
        raise ResultsFormatError(path, None, None, f"cannot read the file (corrupt? {exc})") from None
    finally:
        f.close()
    return root, out
