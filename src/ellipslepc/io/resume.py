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

import json
import os
from typing import Optional

import numpy as np

from . import atomic

__all__ = ["PartsDir", "save_state", "load_state"]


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
