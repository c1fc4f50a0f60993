"""Keep a long study's finished shards in the repository, gzip-compressed, so that it resumes
in a later checkout (out/ is not in git).

    ./run py studies/runs/keep_shards.py out/paper-3d/results.h5.parts \
        studies/runs/paper-3d/results.h5.parts

Copies params.json (refused if the kept one is another study's) and every finished task<k>.h5
not yet kept; a kept shard is never replaced.  The protocol checkpoints of the tasks in progress
(task<k>.jam.onset.ckpt, .jam.ladder.ckpt) are copied too, replacing older kept ones, so that
such a task goes on from there in a later checkout; those of a task whose shard is kept are
removed.  A copy has the same groups, datasets and
attributes (datasets of more than 64 elements gzip level 6 with shuffle); it is compared with
its source (NaNs equal) before it is committed under its name.  Resume with

    mkdir -p out/paper-3d && cp -r studies/runs/paper-3d/results.h5.parts out/paper-3d/
    ./run mpi 2 -m ellipslepc study studies/paper-3d.toml --out out/paper-3d/results.h5 --no-figures
"""
import glob
import os
import sys

import h5py
import numpy as np

from ellipslepc.io import atomic


def copy(src, dst):
    with h5py.File(src, "r") as fi, h5py.File(dst, "w") as fo:
        def rec(gi, go):
            for k, v in gi.attrs.items():
                go.attrs[k] = v
            for name, obj in gi.items():
                if isinstance(obj, h5py.Group):
                    rec(obj, go.create_group(name))
                    continue
                kw = (dict(compression="gzip", compression_opts=6, shuffle=True)
                      if obj.shape != () and obj.size > 64 else {})
                d = go.create_dataset(name, data=obj[()], **kw)
                for k, v in obj.attrs.items():
                    d.attrs[k] = v
        rec(fi, fo)


def same(v, w):
    v, w = np.asarray(v), np.asarray(w)
    if v.dtype.kind == "f":
        return v.shape == w.shape and np.array_equal(v, w, equal_nan=True)
    return np.array_equal(v, w)


def differences(a_path, b_path):
    bad = []
    with h5py.File(a_path, "r") as a, h5py.File(b_path, "r") as b:
        def cmp(name, o):
            if isinstance(o, h5py.Dataset) and not same(o[()], b[name][()]):
                bad.append(name)
            bad.extend(f"{name}@{k}" for k, v in o.attrs.items() if not same(v, b[name].attrs[k]))
        a.visititems(cmp)
        bad.extend(f"@{k}" for k, v in a.attrs.items() if not same(v, b.attrs[k]))
    return bad


def main(src, dst):
    with open(os.path.join(src, "params.json"), "rb") as fh:
        params = fh.read()
    kept = os.path.join(dst, "params.json")
    if os.path.exists(kept):
        with open(kept, "rb") as fh:
            if fh.read() != params:
                sys.exit(f"keep_shards: {kept} is the manifest of another study than {src}; "
                         "nothing copied")
    else:
        os.makedirs(dst, exist_ok=True)
        atomic.write_bytes(kept, params)
    for p in sorted(glob.glob(os.path.join(src, "task*.h5"))):
        q = os.path.join(dst, os.path.basename(p))
        if os.path.exists(q):           # kept already: never replaced
            continue
        with atomic.atomic_path(q) as tmp:
            copy(p, tmp)
            bad = differences(p, tmp)
            if bad:                     # the temporary is removed, nothing kept
                sys.exit(f"keep_shards: the copy of {p} differs from it: {bad[:3]}")
        print(f"{os.path.basename(p)}: {os.path.getsize(p)} -> {os.path.getsize(q)} bytes")
    for p in sorted(glob.glob(os.path.join(src, "task*.jam.*.ckpt"))):
        name = os.path.basename(p)
        if os.path.exists(os.path.join(dst, name.split(".")[0] + ".h5")):
            continue                    # the task is done: its checkpoint is not needed
        with open(p, "rb") as fh:
            data = fh.read()
        atomic.write_bytes(os.path.join(dst, name), data)
        print(f"{name}: {len(data)} bytes (a task in progress)")
    for q in sorted(glob.glob(os.path.join(dst, "task*.jam.*.ckpt"))):
        if os.path.exists(os.path.join(dst, os.path.basename(q).split(".")[0] + ".h5")):
            os.remove(q)
            print(f"{os.path.basename(q)}: removed (its task is kept)")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
