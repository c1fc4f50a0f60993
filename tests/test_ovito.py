"""The extended-XYZ export (`ellipslepc export`, io/xyz.py) opened by OVITO itself.

Needs the `ovito` module (the optional extra: ``pip install -e '.[viz]'``, docs/hpc.md
"Visualising packings and modes (OVITO)"); without it the module is skipped, as in the default
CI.  A 2D and a 3D jammed packing with their two lowest modes are exported as a user would do
it, then read by ``ovito.io.import_file``:

* the frame count, the particle count, the cell and periodicity, Position and Aspherical Shape
  are the packing's;
* the mode columns arrive as the properties mode_k (translation, 3 components) and mode_k_rot
  (1 component in 2D, 3 in 3D) with the packing's mode displacements;
* Orientation (OVITO's quaternion X, Y, Z, W with W the real part), turned into a rotation
  matrix, takes local x onto the particle's axis mu from the packing file (as an axis: sign
  free), and the other component order (W, X, Y, Z) would not;
* what OVITO draws agrees: its POV-Ray scene export writes every ellipsoid as a unit sphere
  with the 4x3 matrix OVITO computes from Orientation and Aspherical Shape; the image of local x
  is mu x A, the other two axes have length B;
* a Tachyon (software) rendering of each packing works headless, with no display and no GPU.
"""
from __future__ import annotations

import os
import re

import numpy as np
import pytest

ovito = pytest.importorskip("ovito", reason="ovito not installed (pip install -e '.[viz]')")
from ovito.io import export_file, import_file  # noqa: E402
from ovito.vis import TachyonRenderer, Viewport  # noqa: E402

from ellipslepc.cli import main  # noqa: E402
from ellipslepc.io import read_packings  # noqa: E402
from ellipslepc.studies.export import lowest_modes, mode_displacements  # noqa: E402

# (dim, N, alpha): small enough for seconds, 4 A_max below the unit box
CASES = {2: (16, 1.5), 3: (32, 1.5)}
MODES = 2


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def exported(request, tmp_path_factory):
    """(dim, {group: Packing}, path of the .xyz) of a packing file exported with its modes."""
    dim = request.param
    N, alpha = CASES[dim]
    d = tmp_path_factory.mktemp(f"ovito{dim}d")
    h5, xyz = str(d / "packs.h5"), str(d / "packs.xyz")
    assert main(["pack", "--dim", str(dim), "--n", str(N), "--alpha", str(alpha),
                 "--dphi", "1e-4", "--seed", "1", "--out", h5]) == 0
    assert main(["export", h5, "--modes", str(MODES), "--out", xyz]) == 0
    return dim, read_packings(h5), xyz


def open_frames(path):
    """ovito.io.import_file with every frame: its automatic detection of the frames of a
    multi-frame XYZ file sometimes (one run in three here, after earlier pipelines were in the
    scene) finds one frame only; multiple_frames=True scans the file every time."""
    return import_file(path, multiple_frames=True)


def rotation_matrix(q):
    """Rotation matrices (n, 3, 3) of unit quaternions q = (x, y, z, w), w the real part."""
    x, y, z, w = np.asarray(q, dtype=float).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def axes3(pk):
    mu = np.asarray(pk.orientation, dtype=float)
    return np.column_stack([mu, np.zeros(pk.N)]) if pk.dim == 2 else mu


def wrapped3(pk):
    pos = np.mod(np.asarray(pk.position, dtype=float), np.asarray(pk.box, dtype=float))
    return np.column_stack([pos, np.zeros(pk.N)]) if pk.dim == 2 else pos


def test_ovito_reads_count_cell_shape_and_modes(exported):
    dim, packs, xyz = exported
    pipeline = open_frames(xyz)
    assert pipeline.source.num_frames == len(packs) == 2       # onset + dphi 1e-4
    for frame, (group, pk) in enumerate(packs.items()):
        data = pipeline.compute(frame)
        p = data.particles
        assert p.count == pk.N
        for name in ("Position", "Aspherical Shape", "Orientation", "Radius"):
            assert name in p, (name, list(p.keys()))
        cell = np.asarray(data.cell[...])
        L = np.asarray(pk.box, dtype=float)
        assert np.allclose(np.diag(cell[:, :3])[:dim], L, rtol=1e-15)
        assert tuple(data.cell.pbc) == ((True, True, False) if dim == 2 else (True,) * 3)
        assert np.allclose(p["Position"], wrapped3(pk), rtol=0, atol=1e-11)
        A, B = pk.semi_axes[:, 0], pk.semi_axes[:, 1]
        assert np.allclose(p["Aspherical Shape"], np.column_stack([A, B, B]), rtol=1e-11)
        # the mode columns are the packing's lowest non-trivial modes (real displacements)
        ev, V, idx, unit = lowest_modes(pk, MODES)
        for k, (t, rot) in enumerate(mode_displacements(pk, V), start=1):
            mt, mr = np.asarray(p[f"mode_{k}"]), np.asarray(p[f"mode_{k}_rot"])
            assert mt.shape == (pk.N, 3)
            assert mr.shape == ((pk.N,) if dim == 2 else (pk.N, 3))
            assert np.allclose(mt, t, rtol=0, atol=1e-7 * np.abs(t).max())
            assert np.allclose(mr, rot, rtol=0, atol=1e-7 * np.abs(rot).max())


def test_ovito_orientation_takes_local_x_onto_the_particle_axis(exported):
    dim, packs, xyz = exported
    pipeline = open_frames(xyz)
    for frame, (group, pk) in enumerate(packs.items()):
        p = pipeline.compute(frame).particles
        assert tuple(p["Orientation"].component_names) == ("X", "Y", "Z", "W")
        q = np.asarray(p["Orientation"], dtype=float)
        assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-11)
        mu = axes3(pk)
        ex = rotation_matrix(q) @ np.array([1.0, 0.0, 0.0])
        # an axis: mu and -mu are the same particle
        assert np.allclose(np.abs(np.sum(ex * mu, axis=1)), 1, atol=1e-10), group
        if dim == 2:          # a turn about z: the ellipse stays in its plane
            assert np.allclose(q[:, :2], 0) and np.allclose(ex[:, 2], 0)
        # the test tells the conventions apart: read as (W, X, Y, Z) it fails
        wrong = rotation_matrix(np.roll(q, -1, axis=1)) @ np.array([1.0, 0.0, 0.0])
        assert np.mean(np.abs(np.abs(np.sum(wrong * mu, axis=1)) - 1) > 1e-3) > 0.5


def _povray_ellipsoids(path):
    """[(matrix 3x3 in OVITO's axes, translation)] of the ellipsoids of an OVITO POV-Ray scene.
    POV-Ray maps a point p to p M + t (rows of M: images of the local axes) in its left-handed
    frame, which OVITO's exporter makes from its own by swapping y and z."""
    text = open(path).read()
    out = []
    for m in re.finditer(r"sphere \{ <0,0,0>, 1\s.*?matrix <([^>]*)>", text, re.S):
        v = np.array([float(x) for x in m.group(1).split(",")])
        M, t = v[:9].reshape(3, 3), v[9:]
        swap = [0, 2, 1]
        out.append((M[swap][:, swap], t[swap]))
    return out


def test_ovito_draws_each_ellipsoid_along_its_axis(exported, tmp_path):
    """What OVITO renders: the transformation of every ellipsoid in its POV-Ray scene."""
    dim, packs, xyz = exported
    pipeline = open_frames(xyz)
    pipeline.add_to_scene()
    try:
        for frame, (group, pk) in enumerate(packs.items()):
            pov = str(tmp_path / f"frame{frame}.pov")
            export_file(pipeline, pov, "povray", frame=frame)
            ell = _povray_ellipsoids(pov)
            assert len(ell) == pk.N, (len(ell), pk.N)
            pos, mu = wrapped3(pk), axes3(pk)
            A, B = pk.semi_axes[:, 0], pk.semi_axes[:, 1]
            for M, t in ell:
                i = int(np.argmin(np.linalg.norm(pos - t, axis=1)))
                assert np.linalg.norm(pos[i] - t) < 1e-6
                lengths = np.linalg.norm(M, axis=1)
                assert np.allclose(lengths, [A[i], B[i], B[i]], rtol=1e-6), (lengths, A[i], B[i])
                assert abs(abs(M[0] @ mu[i]) / A[i] - 1) < 1e-6, (group, i, M[0], mu[i])
    finally:
        pipeline.remove_from_scene()


def test_ovito_renders_headless(exported, tmp_path):
    """Tachyon, OVITO's software ray tracer: an image without a display or a GPU."""
    dim, packs, xyz = exported
    pipeline = open_frames(xyz)
    pipeline.add_to_scene()
    try:
        vp = Viewport(type=Viewport.Type.Top if dim == 2 else Viewport.Type.Perspective)
        vp.zoom_all()
        png = tmp_path / "packing.png"
        img = vp.render_image(size=(160, 120), filename=str(png), renderer=TachyonRenderer())
        assert png.stat().st_size > 1000
        # not a blank picture: the particles are drawn (QImage of the rendering)
        colours = {img.pixel(x, y) for x in range(0, 160, 4) for y in range(0, 120, 4)}
        assert len(colours) > 10
    finally:
        pipeline.remove_from_scene()


def test_ovito_plays_a_mode_animation(exported, tmp_path):
    """`export --animate 1`: one frame per phase, the positions move along the mode."""
    dim, packs, xyz = exported
    h5 = os.path.join(os.path.dirname(xyz), "packs.h5")
    anim = str(tmp_path / "mode1.xyz")
    assert main(["export", h5, "--animate", "1", "--frames", "4", "--out", anim]) == 0
    pipeline = open_frames(anim)
    assert pipeline.source.num_frames == 4
    p0 = np.asarray(pipeline.compute(0).particles["Position"])
    p1 = np.asarray(pipeline.compute(1).particles["Position"])
    pk = next(iter(packs.values()))
    assert np.allclose(p0, wrapped3(pk), atol=1e-11)      # sin(0) = 0: the packing itself
    assert np.abs(p1 - p0).max() > 1e-4
