"""Keep a long study's finished shards in the repository, gzip-compressed, so that it resumes
in a later checkout (out/ is not in git).

    ./run py studies/runs/keep_shards.py out/paper-3d/results.h5.parts \
        studies/runs/paper-3d/results.h5.parts

Copies params.json and every finished task<k>.h5 not yet kept (same groups, datasets and
attributes; datasets of more than 64 elements gzip level 6 with shuffle), then reads each copy
back and compares it with its source (NaNs equal).  Resume with

    mkdir -p out/paper-3d && cp -r studies/runs/paper-3d/results.h5.parts out/paper-3d/
    ./run mpi 2 -m ellipslepc study studies/paper-3d.toml --out out/paper-3d/results.h5 --no-figures
"""
import glob
import os
import shutil
import sys

import h5py
import numpy as np


def copy(src, dst):
    with h5py.File(src, "r") as fi, h5py.File(dst + ".tmp", "w") as fo:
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
    os.replace(dst + ".tmp", dst)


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
    os.makedirs(dst, exist_ok=True)
    shutil.copy2(os.path.join(src, "params.json"), os.path.join(dst, "params.json"))
    for p in sorted(glob.glob(os.path.join(src, "task*.h5"))):
        q = os.path.join(dst, os.path.basename(p))
        if os.path.exists(q):
            continue
        copy(p, q)
        bad = differences(p, q)
        if bad:
            os.remove(q)
            sys.exit(f"keep_shards: {q} differs from {p}: {bad[:3]}")
        print(f"{os.path.basename(p)}: {os.path.getsize(p)} -> {os.path.getsize(q)} bytes")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
