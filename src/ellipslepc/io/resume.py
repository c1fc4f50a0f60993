"""The one checkpoint/resume mechanism of every long command (pack, relax, study).

Contract: the resume state of a command writing ``OUT`` lives next to it, in documented places
that users' scripts rely on (docs/packing.md, "Progress and resume"; docs/studies.md):

* ``OUT.parts/`` (:class:`PartsDir`) -- a parameter manifest ``params.json`` and one shard per
  finished unit of work (a seed of ``pack``, a task of ``study``) plus in-progress state
  checkpoints.  A rerun of the same command with a matching manifest skips the finished shards;
  when everything is done the shards are merged into ``OUT`` and the directory is removed.
* ``OUT.ckpt`` (``relax``) and the ``PREFIX.*.ckpt`` files of the jamming protocol -- one file
  each, rewritten atomically (:func:`save_state` for arrays, the packing writer for packings).

Every file here is written through :mod:`ellipslepc.io.atomic`, so a kill at any moment leaves
either the previous state or the new one.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Dict, Mapping, Optional, Tuple

import numpy as np

from . import atomic
from .packings import read_packings, write_packings
from .results import packing_digest

__all__ = ["PartsDir", "PackingCheckpoint", "save_state", "load_state"]


class PartsDir:
    """``OUT.parts/``: the manifest and shards of an interrupted (or running) command."""

    MANIFEST = "params.json"

    def __init__(self, out: str):
        self.out = os.fspath(out)
        self.path = self.out + ".parts"
        self.manifest_path = os.path.join(self.path, self.MANIFEST)

    def exists(self) -> bool:
        return os.path.isdir(self.path)

    def read_manifest(self) -> Optional[dict]:
        """The manifest, or None when there is none."""
        if not os.path.exists(self.manifest_path):
            return None
        with open(self.manifest_path) as fh:
            return json.load(fh)

    def start(self, manifest: dict) -> None:
        """Create the directory and write the manifest (atomically)."""
        os.makedirs(self.path, exist_ok=True)
        atomic.write_text(self.manifest_path, json.dumps(manifest))

    @staticmethod
    def differences(old: dict, new: dict):
        """Keys whose values differ between two manifests (compared as JSON)."""
        new = json.loads(json.dumps(new))
        return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))

    def shard(self, name: str) -> str:
        """Path of the shard (or checkpoint) ``name`` inside the directory."""
        return os.path.join(self.path, name)

    def remove(self) -> None:
        """Remove every file of the directory and the directory (after the merge)."""
        for name in os.listdir(self.path):
            os.remove(os.path.join(self.path, name))
        os.rmdir(self.path)


class PackingCheckpoint:
    """``OUT.ckpt`` of ``relax``: a packing file holding the packings finished so far and the
    live state of the one in progress, each tagged with the digest of its input packing
    (``relax_source``) and whether it is finished (``relax_done``)."""

    _TAGS = ("relax_done", "relax_source")

    def __init__(self, out: str):
        self.path = os.fspath(out) + ".ckpt"

    def read(self, inputs: Mapping[str, object]) -> Dict[str, Tuple[object, bool]]:
        """{group: (Packing, done)} for the groups whose input is unchanged (same digest)."""
        if not os.path.exists(self.path):
            return {}
        try:
            saved = read_packings(self.path)
        except (OSError, ValueError):      # atomic writes: only a file written by others
            return {}
        out = {}
        for g, pk in saved.items():
            src = inputs.get(g)
            if src is not None and pk.extra_attrs.get("relax_source") == packing_digest(src) \
                    and pk.N == src.N:
                out[g] = (pk, bool(pk.extra_attrs.get("relax_done", 0)))
        return out

    @classmethod
    def untagged(cls, packing):
        """The packing without the checkpoint's tags (a finished packing as it is stored)."""
        return dataclasses.replace(packing, extra_attrs={
            k: v for k, v in packing.extra_attrs.items() if k not in cls._TAGS})

    def write(self, done: Mapping[str, object], inputs: Mapping[str, object], current=None):
        """Rewrite the checkpoint: the finished packings ``done`` and, when given, ``current``
        = (group, input packing, position, orientation) of the one in progress."""
        keep = {h: dataclasses.replace(q, extra_attrs=dict(
            q.extra_attrs, relax_done=1, relax_source=packing_digest(inputs[h])))
            for h, q in done.items()}
        if current is not None:
            g, pk, position, orientation = current
            keep[g] = dataclasses.replace(
                pk, position=np.mod(position, pk.box), orientation=np.array(orientation),
                extra_attrs=dict(pk.extra_attrs, relax_done=0, relax_source=packing_digest(pk)))
        write_packings(self.path, keep, overwrite=True)

    def remove(self) -> None:
        if os.path.exists(self.path):
            os.remove(self.path)


def save_state(path: str, **arrays) -> None:
    """Write a state checkpoint (an .npz of arrays) atomically."""
    with atomic.atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def load_state(path: Optional[str]) -> Optional[dict]:
    """The arrays of the state checkpoint at ``path``, or None when there is none (or it cannot
    be read: with atomic writes that only happens to a file written by something else)."""
    if path is None or not os.path.exists(path):
        return None
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError):
        return None
