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

from .. import memory
from ..errors import FormatError, OutputExistsError
from . import atomic
from .packings import (H5_ERRORS, declared_bytes, find_groups, norm_group, open_readonly,
                       plain_value)

__all__ = ["ResultsFormatError", "packing_digest", "write_groups", "write_results", "check_digest",
           "read_results", "list_results", "declared_file_bytes"]


class ResultsFormatError(FormatError):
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


def write_groups(path, groups: Mapping[str, Group], root_attrs: Optional[Mapping[str, object]] = None,
                 group_format: Optional[str] = None, track_order: bool = False,
                 bool_as_int8: bool = False) -> None:
    """The one HDF5 results writer: ``{group_path: (datasets, attrs)}`` and root attributes,
    atomically (:func:`ellipslepc.io.atomic.h5_file`).  Datasets and attributes that are None
    are skipped; ``bool_as_int8`` stores boolean attributes as int8; ``group_format`` is written as every group's
    ``format`` attribute when given."""
    size = atomic.nbytes([d for datasets, _ in groups.values() for d in datasets.values()
                          if d is not None])
    kw = dict(track_order=True) if track_order else {}
    with atomic.h5_file(os.fspath(path), size, **kw) as f:
        for k, v in (root_attrs or {}).items():
            if v is not None:
                f.attrs[k] = v
        for gpath, (datasets, attrs) in groups.items():
            g = f
            for part in [q for q in norm_group(gpath).split("/") if q]:
                g = g[part] if part in g else g.create_group(part, **kw)
            if group_format is not None:
                g.attrs["format"] = group_format
            for name, data in datasets.items():
                if data is not None:
                    g.create_dataset(name, data=np.asarray(data))
            for k, v in attrs.items():
                if v is None:
                    continue
                if bool_as_int8 and isinstance(v, (bool, np.bool_)):
                    v = np.int8(bool(v))
                g.attrs[k] = v


def write_results(path, fmt: str, version: int, groups: Mapping[str, Group],
                  root_attrs: Optional[Mapping[str, object]] = None, overwrite=False) -> None:
    """Write ``{group_path: (datasets, attrs)}`` atomically to ``path`` as format ``fmt``.

    Datasets are numpy arrays (written as given; None values are skipped); attribute values
    that are None are skipped.  Raises FileExistsError unless ``overwrite``.
    """
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise OutputExistsError(f"{path} exists (pass overwrite=True to replace it)")
    root = {"format": fmt, "format_version": int(version)}
    root.update({k: v for k, v in (root_attrs or {}).items() if v is not None})
    write_groups(path, groups, root, group_format=fmt + "-group", track_order=True)


def _open(path, fmt):
    f = open_readonly(path, ResultsFormatError, "results file")
    got = plain_value(f.attrs.get("format"))
    if got != fmt:
        f.close()
        raise ResultsFormatError(path, None, "format", f"expected {fmt!r}, got {got!r}")
    return f


def list_results(path, fmt: str):
    """Group paths of the result groups in ``path`` (file order)."""
    path = os.fspath(path)
    f = _open(path, fmt)
    try:
        found = find_groups(f, lambda g: plain_value(g.attrs.get("format")) == fmt + "-group")
    except H5_ERRORS as exc:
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
    groups = list_results(path, fmt) if group is None else [norm_group(group)]
    f = _open(path, fmt)
    out = {}
    try:
        root = {k: plain_value(f.attrs[k]) for k in f.attrs}
        total = 0                  # what reading the datasets will allocate, before reading
        for gp in groups:
            g = f.get(gp) if gp != "/" else f
            if isinstance(g, h5py.Group):
                total += sum(declared_bytes(g[n]) for n in g
                             if isinstance(g.get(n), h5py.Dataset)
                             and (datasets is None or n in datasets))
        memory.check_declared(f"reading {path}", 2.0 * total)
        for gp in groups:
            g = f.get(gp) if gp != "/" else f
            if not isinstance(g, h5py.Group) or plain_value(g.attrs.get("format")) != fmt + "-group":
                raise ResultsFormatError(path, gp, None, f"no {fmt} group here")
            names = [n for n in g if isinstance(g.get(n), h5py.Dataset)]
            if datasets is not None:
                names = [n for n in names if n in datasets]
            data = {n: g[n][()] for n in names}
            attrs = {k: plain_value(g.attrs[k]) for k in g.attrs}
            out[gp] = (data, attrs)
    except ResultsFormatError:
        raise
    except H5_ERRORS as exc:
        raise ResultsFormatError(path, None, None, f"cannot read the file (corrupt? {exc})") from None
    finally:
        f.close()
    return root, out


def declared_file_bytes(path) -> int:
    """The bytes every dataset of the HDF5 file ``path`` declares (each object once): what
    reading it whole allocates, for a memory check before reading (0 if it cannot be read)."""
    try:
        f = open_readonly(os.fspath(path), ResultsFormatError, "results file")
    except ResultsFormatError:
        return 0
    try:
        return declared_bytes(f)
    except H5_ERRORS:
        return 0
    finally:
        f.close()
