"""HDF5 files of packings (format "ellipslepc-packing", version 1; see docs/format.md).

A file holds any number of packings, one HDF5 group each, at any group path. A packing group
holds the datasets ``position``, ``orientation``, ``semi_axes``, ``box``, ``mass``, ``inertia``
and the attributes ``dim``, ``N``, ``alpha``, ``phi``, ``phi_J``, ``dphi``, ``energy``, ``seed``,
``contact_model``, ``format``, ``format_version`` plus every entry of ``Packing.extra_attrs``.

Writes are atomic (:mod:`ellipslepc.io.atomic`): a temporary file ``<path>.tmp-<pid>`` in the
same directory is written, flushed to disk and renamed over ``path``; a crash leaves either the
old file or the new one, never a half-written file. :func:`append_packing` copies the existing file to the
temporary name first, so its cost grows with the file size (fine up to about 1 GB).

Reading problems (missing, non-HDF5, truncated or corrupt file, a group that is not a packing,
missing datasets, wrong shapes or dtypes, invalid values) raise :class:`PackingFormatError`.
"""
from __future__ import annotations

import os
import stat
from contextlib import contextmanager
from typing import Dict, Iterator, List, Mapping, Optional

import h5py
import numpy as np

from .. import memory
from ..core.packing import Packing
from ..errors import FormatError, InputError, OutputExistsError
from . import atomic

__all__ = ["PackingFormatError", "H5_ERRORS", "norm_group", "plain_value", "open_readonly",
           "find_groups", "walk_objects", "object_key", "declared_bytes", "FORMAT",
           "FORMAT_VERSION", "REQUIRED_DATASETS", "write_packings", "append_packing", "read_packing", "read_packings", "list_packings"]

FORMAT = "ellipslepc-packing"
FORMAT_VERSION = 1
REQUIRED_DATASETS = ("position", "orientation", "semi_axes", "box")
OPTIONAL_DATASETS = ("mass", "inertia")
# Errors h5py raises for unreadable, truncated or corrupt files and objects.
H5_ERRORS = (OSError, KeyError, RuntimeError, TypeError, ValueError)


class PackingFormatError(FormatError):
    """A file, group or field that is not a valid packing. ``path``, ``group``, ``field`` say where."""

    def __init__(self, path, group: Optional[str], field: Optional[str], problem: str):
        problem = " ".join(str(problem).split())  # one line (h5py messages hold newlines)
        self.path, self.group, self.field, self.problem = str(path), group, field, problem
        where = f"{self.path}"
        if group is not None:
            where += f", group {group!r}"
        if field is not None:
            where += f", field {field!r}"
        super().__init__(f"{where}: {problem}")


def norm_group(group: str) -> str:
    """Absolute group path without trailing slash ("/" for the root)."""
    parts = [p for p in str(group).split("/") if p]
    return "/" + "/".join(parts)


# ----------------------------------------------------------------------------- writing

def packing_group(p: Packing):
    """(datasets, attrs) of packing ``p`` as a packing group stores them (docs/format.md): what
    :func:`read_packings` reads back, for writers that compose a file of several kinds of group
    (io.results.write_groups)."""
    datasets = {name: np.asarray(getattr(p, name), dtype=np.float64)
                for name in REQUIRED_DATASETS + OPTIONAL_DATASETS}
    attrs = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "dim": p.dim, "N": p.N, "alpha": p.alpha, "phi": p.phi,
        "phi_J": p.phi_J, "dphi": p.dphi, "energy": p.energy, "seed": p.seed,
        "contact_model": p.contact_model,
    }
    attrs.update(p.extra_attrs)
    return datasets, attrs


def _write_group(f: h5py.File, group_path: str, p: Packing) -> None:
    """Write packing ``p`` into ``f`` at ``group_path`` (creating groups in creation order)."""
    g = f
    for part in [q for q in group_path.split("/") if q]:
        g = g[part] if part in g else g.create_group(part, track_order=True)
    datasets, attrs = packing_group(p)
    for name, data in datasets.items():
        if name in g:
            raise InputError(f"group {group_path!r} already holds {name!r}")
        g.create_dataset(name, data=data)
    for key, value in attrs.items():
        g.attrs[key] = value


def _checked(packings: Mapping[str, Packing]) -> Dict[str, Packing]:
    out: Dict[str, Packing] = {}
    for group, p in packings.items():
        if not isinstance(p, Packing):
            raise InputError(f"group {group!r}: expected a Packing, got {type(p).__name__}")
        g = norm_group(group)
        if g in out:
            raise InputError(f"group {group!r} given twice")
        p.validate()
        out[g] = p
    return out


def write_packings(path, packings: Mapping[str, Packing], overwrite: bool = False) -> None:
    """Write ``{group_path: Packing}`` to a new HDF5 file ``path``, atomically.

    Raises ``FileExistsError`` if ``path`` exists and ``overwrite`` is False.
    """
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise OutputExistsError(f"{path} exists (pass overwrite=True to replace it)")
    items = _checked(packings)
    size = atomic.nbytes([getattr(p, k) for p in items.values()
                    for k in REQUIRED_DATASETS + OPTIONAL_DATASETS])
    with atomic.h5_file(path, size, track_order=True) as f:
        for group, p in items.items():
            _write_group(f, group, p)


def append_packing(path, group_path: str, packing: Packing) -> None:
    """Add one packing group to ``path`` (created if missing), atomically.

    The existing file is copied to a temporary file, the group is added there, and the copy
    replaces the original. Raises ``ValueError`` if ``group_path`` already exists in the file
    and :class:`PackingFormatError` if the existing file is not readable HDF5.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        write_packings(path, {group_path: packing})
        return
    group = norm_group(group_path)
    (packing,) = _checked({group: packing}).values()
    with _open(path):  # refuse to copy a file that is not HDF5
        pass
    size = atomic.nbytes([getattr(packing, k) for k in REQUIRED_DATASETS + OPTIONAL_DATASETS])
    with atomic.h5_file(path, size, source=path) as f:
        if group in f and (group == "/" or any(k in f[group] for k in REQUIRED_DATASETS)):
            raise InputError(f"{path}: group {group!r} already holds a packing")
        _write_group(f, group, packing)


# ----------------------------------------------------------------------------- reading

def open_readonly(path: str, error=None, what="packing file") -> h5py.File:
    """``h5py.File(path, "r")``, every failure to open raised as ``error(path, None, None, msg)``
    (default PackingFormatError): missing, a directory, not HDF5, truncated or corrupt."""
    error = PackingFormatError if error is None else error
    if not os.path.exists(path):
        raise error(path, None, None, "file does not exist")
    if os.path.isdir(path):
        raise error(path, None, None, f"is a directory, not a {what}")
    kind = _special(path)
    if kind is not None:         # h5py would wait on a FIFO forever
        raise error(path, None, None, f"is {kind}, not a {what} (only regular files are read)")
    try:
        return h5py.File(path, "r")
    except H5_ERRORS as exc:
        raise error(path, None, None,
                    f"not a readable HDF5 file (not HDF5, truncated or corrupt: {exc})") from None


@contextmanager
def _open(path: str) -> Iterator[h5py.File]:
    """Open ``path`` read-only, turning every failure to open into PackingFormatError."""
    with open_readonly(path) as f:
        yield f


def _is_packing(g: h5py.Group) -> bool:
    if _text(g.attrs.get("format")) == FORMAT:
        return True
    return all(isinstance(g.get(name), h5py.Dataset) for name in REQUIRED_DATASETS)


def _special(path: str) -> Optional[str]:
    """What ``path`` is when it is not a regular file (a FIFO, a device, a socket), else None."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    for test, name in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def object_key(obj):
    """An identity of an HDF5 object that is the same through every hard link to it."""
    try:
        info = h5py.h5o.get_info(obj.id)
        return (info.fileno, info.addr)
    except (AttributeError, TypeError, ValueError, RuntimeError, KeyError):
        return ("id", hash(obj.id))


def walk_objects(f: h5py.File):
    """(path, object) of every group and dataset of ``f`` reached by hard links, each object
    once (groups that link to each other, or to themselves, are not walked forever), in file
    order: root first, depth first.  Soft and external links are not followed (the writers
    never make them; an external link could name any file)."""
    seen = set()
    stack = [("", f)]
    while stack:
        prefix, obj = stack.pop()
        k = object_key(obj)
        if k in seen:
            continue
        seen.add(k)
        yield prefix or "/", obj
        if isinstance(obj, h5py.Group):
            children = []
            for key in obj:
                if not isinstance(obj.get(key, getlink=True), h5py.HardLink):
                    continue
                child = obj.get(key)
                if isinstance(child, (h5py.Group, h5py.Dataset)):
                    children.append((f"{prefix}/{key}", child))
            stack.extend(reversed(children))


def find_groups(f: h5py.File, predicate) -> List[str]:
    """Paths of the groups of ``f`` for which ``predicate(group)`` holds, in file order (root
    first, depth first), each group once (:func:`walk_objects`)."""
    return [p for p, obj in walk_objects(f) if isinstance(obj, h5py.Group) and predicate(obj)]


def declared_bytes(obj) -> int:
    """Bytes the datasets under ``obj`` (a file, group or dataset) declare, as float64 where
    they would be read as such: what reading them whole allocates, known before reading."""
    if isinstance(obj, h5py.Dataset):
        try:
            return int(np.prod(obj.shape, dtype=np.float64)) * max(int(obj.dtype.itemsize), 8) \
                if obj.shape is not None else 0
        except (TypeError, ValueError):
            return 0
    return sum(declared_bytes(o) for _, o in walk_objects(obj) if isinstance(o, h5py.Dataset))


def _check_declared(path: str, f: h5py.File, groups) -> None:
    """memory.check of the datasets the packing groups ``groups`` declare, before any read."""
    total = 0
    for group in groups:
        g = f.get(group) if group != "/" else f
        if isinstance(g, h5py.Group):
            for name in REQUIRED_DATASETS + OPTIONAL_DATASETS:
                ds = g.get(name)
                if isinstance(ds, h5py.Dataset):
                    total += declared_bytes(ds)
    memory.check_declared(f"reading {path}", 2.0 * total)


def _find(f: h5py.File) -> List[str]:
    """Group paths of every packing in ``f``, in file order (root first, depth first)."""
    return find_groups(f, _is_packing)


def _text(value):
    return value.decode("utf-8") if isinstance(value, bytes) else value


def plain_value(value):
    """HDF5 attribute value as a plain Python value (numpy scalars -> Python, bytes -> str)."""
    value = _text(value)
    if isinstance(value, np.generic):
        value = _text(value.item())
    return value


def _read_group(path: str, f: h5py.File, group: str) -> Packing:
    def fail(field, problem):
        return PackingFormatError(path, group, field, problem)

    g = f.get(group) if group != "/" else f
    if g is None:
        raise fail(None, "no such group")
    if not isinstance(g, h5py.Group):
        raise fail(None, "is a dataset, not a packing group")
    missing = [n for n in REQUIRED_DATASETS if not isinstance(g.get(n), h5py.Dataset)]
    if len(missing) == len(REQUIRED_DATASETS):
        raise fail(None, "is not a packing group (it has none of the datasets "
                   + ", ".join(REQUIRED_DATASETS) + ")")
    if missing:
        raise fail(missing[0], "required dataset is missing (a packing group needs "
                   + ", ".join(REQUIRED_DATASETS) + ")")

    arrays = {}
    for name in REQUIRED_DATASETS + OPTIONAL_DATASETS:
        if name not in g:
            arrays[name] = None
            continue
        ds = g[name]
        if not isinstance(ds, h5py.Dataset):
            raise fail(name, "is not a dataset")
        if ds.dtype.kind not in "fiu":
            raise fail(name, f"dtype must be floating point (float64), got {ds.dtype}")
        try:
            data = ds[()]
        except H5_ERRORS as exc:
            raise fail(name, f"cannot read the data (corrupt file? {exc})") from None
        arrays[name] = np.asarray(data, dtype=np.float64)

    attrs = {key: plain_value(g.attrs[key]) for key in g.attrs}

    fmt = attrs.pop("format", FORMAT)
    if fmt != FORMAT:
        raise fail("format", f"expected {FORMAT!r}, got {fmt!r}")
    version = attrs.pop("format_version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise fail("format_version", f"unsupported version {version!r} (this code reads {FORMAT_VERSION})")
    pos = arrays["position"]
    for key, actual in (("dim", pos.shape[1] if pos.ndim == 2 else None),
                        ("N", pos.shape[0] if pos.ndim == 2 else None)):
        if key in attrs and actual is not None and attrs[key] != actual:
            raise fail(key, f"attribute says {attrs[key]!r} but position has shape {pos.shape}")
    for key in ("dim", "N", "alpha", "phi"):  # derived: recomputed from the arrays
        attrs.pop(key, None)

    meta = {k: attrs.pop(k) for k in ("phi_J", "dphi", "energy", "seed", "contact_model") if k in attrs}
    try:
        return Packing(**arrays, **meta, extra_attrs=attrs)
    except ValueError as exc:
        field, _, problem = str(exc).partition(": ")
        raise fail(field if problem else None, problem or str(exc)) from None


@contextmanager
def _guard(path: str, group: Optional[str] = None) -> Iterator[None]:
    """Turn any stray h5py error inside the block into PackingFormatError."""
    try:
        yield
    except PackingFormatError:
        raise
    except H5_ERRORS as exc:
        raise PackingFormatError(path, group, None, f"cannot read the file (corrupt? {exc})") from None


def list_packings(path) -> List[str]:
    """Group paths of the packings in ``path`` (groups with ``format`` = "ellipslepc-packing"
    or with the datasets position, orientation, semi_axes and box)."""
    path = os.fspath(path)
    with _open(path) as f, _guard(path):
        return _find(f)


def read_packings(path) -> Dict[str, Packing]:
    """Every packing in ``path`` as an insertion-ordered dict ``{group_path: Packing}``."""
    path = os.fspath(path)
    with _open(path) as f:
        with _guard(path):
            groups = _find(f)
            _check_declared(path, f, groups)
        out = {}
        for g in groups:
            with _guard(path, g):
                out[g] = _read_group(path, f, g)
        return out


def read_packing(path, group: Optional[str] = None) -> Packing:
    """The packing at ``group`` in ``path``; with ``group=None`` the file must hold exactly one."""
    path = os.fspath(path)
    with _open(path) as f:
        if group is None:
            with _guard(path):
                groups = _find(f)
            if len(groups) != 1:
                raise PackingFormatError(path, None, None,
                                         f"holds {len(groups)} packings {groups}; pass group= to choose one")
            group = groups[0]
        group = norm_group(group)
        with _guard(path, group):
            _check_declared(path, f, [group])
            return _read_group(path, f, group)
