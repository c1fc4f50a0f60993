"""Pictures of packings and modes (studies.pictures, `ellipslepc show`): what is drawn is what the
packing holds -- one ellipse per particle (plus periodic images), one line per contact of the
rattler-free network, one mark per rattler, arrows for a mode, exact sections in 3D."""
from __future__ import annotations

import math
import os
import subprocess
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ellipslepc import spectra  # noqa: E402
from ellipslepc.core.contacts import contact_stats  # noqa: E402
from ellipslepc.core.packing import Packing  # noqa: E402
from ellipslepc.io import write_packings  # noqa: E402
from ellipslepc.mechanics.potential import system_from_packing  # noqa: E402
from ellipslepc.relax import jam  # noqa: E402
from ellipslepc.studies.pictures import (draw_packing, ellipse_outline_2x2,  # noqa: E402
                                         largest_dphi_group, mode_vector)

PY = sys.executable


@pytest.fixture(scope="module")
def packs():
    out = {}
    for dim, N in ((2, 40), (3, 40)):
        res = jam(N, dim, 1.3, dphis=(1e-4,), seed=3)
        out[dim] = res.packings
    return out


def _artists(ax):
    particles = [p for p in ax.patches if p.get_gid() == "particle"]
    contacts = [c for c in ax.collections if c.get_gid() == "contacts"]
    rattlers = [ln for ln in ax.lines if ln.get_gid() == "rattler"]
    quivers = [c for c in ax.collections if c.get_gid() in ("translations", "rotations")]
    return particles, contacts, rattlers, quivers


@pytest.mark.parametrize("dphi", [0.0, 1e-4])
def test_2d_picture_counts_particles_contacts_and_rattlers(packs, dphi):
    pk = packs[2][dphi]
    fig, ax = plt.subplots()
    drawn = draw_packing(ax, pk)
    particles, contacts, rattlers, _ = _artists(ax)
    fr = system_from_packing(pk).forces()
    st = contact_stats(fr.contacts, pk.N, pk.dim)
    # every particle once, each image of it a copy of the same ellipse shifted by a box vector
    centres = np.array([p.center for p in particles])
    wrapped = np.mod(centres, pk.box)
    keys = {tuple(np.round(c / pk.box, 9) % 1.0) for c in wrapped}
    assert drawn.particles == pk.N and len(keys) == pk.N
    assert len(particles) == drawn.images >= pk.N
    widths = sorted({round(p.width, 12) for p in particles})
    assert set(widths) <= {round(2 * a, 12) for a in pk.semi_axes[:, 0]}
    assert len(contacts) == 1 and len(contacts[0].get_segments()) == st.n_contacts
    assert drawn.rattlers == len(rattlers) == st.n_rattlers
    # line widths grow with the contact force
    lw = np.asarray(contacts[0].get_linewidths())
    assert lw.max() > lw.min()
    plt.close(fig)


def test_mode_arrows_and_lowest_mode_selection(packs, tmp_path):
    pk = packs[2][1e-4]
    r = spectra.analyse(pk, solver="dense", vectors=True, dos=False)
    v, omega = mode_vector(r, 1)
    nt = np.nonzero(~np.asarray(r.datasets["trivial"]))[0]
    assert omega == pytest.approx(math.sqrt(r.datasets["eigenvalues"][nt[0]]) * r.attrs["omega_unit"])
    assert mode_vector(r, len(r.datasets["vector_index"]) + 1) is None
    fig, ax = plt.subplots()
    drawn = draw_packing(ax, pk, vector=v)
    *_, quivers = _artists(ax)
    assert len(quivers) == 2 and drawn.arrows == 2 * pk.N
    U = quivers[0].U
    assert np.abs(U).max() > 0
    plt.close(fig)


def test_3d_section_is_exact():
    """A sphere of radius R cut at height t: a circle of radius sqrt(R^2 - t^2) at its centre;
    a spheroid along z cut at t: the circle of radius B sqrt(1 - t^2 / A^2)."""
    L = 10.0
    pos = np.array([[2.0, 2.0, 5.3], [7.0, 7.0, 4.0], [5.0, 2.0, 9.9]])
    mu = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    semi = np.array([[1.0, 1.0], [2.0, 0.5], [1.0, 1.0]])
    pk = Packing(pos, mu, semi, np.full(3, L))
    fig, ax = plt.subplots()
    drawn = draw_packing(ax, pk)
    particles, *_ = _artists(ax)
    assert drawn.particles == 2                     # the third sphere (z = 9.9) is not cut
    by_centre = {tuple(np.round(p.center, 9)): p for p in particles}
    s = by_centre[(2.0, 2.0)]
    assert s.width == pytest.approx(2 * math.sqrt(1 - 0.3**2), rel=1e-12)
    assert s.height == pytest.approx(s.width, rel=1e-12)
    z = by_centre[(7.0, 7.0)]
    assert z.width == pytest.approx(2 * 0.5 * math.sqrt(1 - 1.0 / 4.0), rel=1e-12)
    plt.close(fig)
    # a tilted spheroid: the outline of the 2x2 block is the ellipse of that quadratic form
    w, h, ang = ellipse_outline_2x2(np.array([[4.0, 0.0], [0.0, 1.0]]))
    assert (w, h, ang % 180) == (4.0, 2.0, 0.0)


def test_3d_picture_counts(packs):
    pk = packs[3][1e-4]
    fig, ax = plt.subplots()
    drawn = draw_packing(ax, pk)
    particles, contacts, _, _ = _artists(ax)
    A, B = pk.semi_axes[:, 0], pk.semi_axes[:, 1]
    Qzz = (A**2 - B**2) * pk.orientation[:, 2] ** 2 + B**2
    t = 0.5 * pk.box[2] - pk.position[:, 2]
    t -= pk.box[2] * np.rint(t / pk.box[2])
    assert drawn.particles == int(np.sum(t * t < Qzz)) > 0
    plt.close(fig)


def test_largest_dphi_group(packs):
    groups = {f"/g{k}": p for k, p in enumerate(packs[2].values())}
    best = largest_dphi_group(groups)
    assert groups[best].dphi == max(p.dphi for p in groups.values())


def _show(*args):
    return subprocess.run([PY, "-m", "ellipslepc", "show", *args], capture_output=True, text=True,
                          timeout=300, env=dict(os.environ, NUMBA_NUM_THREADS="1"))


def test_show_cli(packs, tmp_path):
    f = str(tmp_path / "p.h5")
    write_packings(f, {"/onset": packs[2][0.0], "/d4": packs[2][1e-4]})
    out = str(tmp_path / "pic.png")
    p = _show(f, "--out", out)
    assert p.returncode == 0, p.stderr
    assert os.path.getsize(out) > 1000 and f"{packs[2][1e-4].N} particles" in p.stdout
    p = _show(f, "--out", out)                          # exists: refused without --force
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    p = _show(f, "--mode", "1", "--out", str(tmp_path / "q.png"))
    assert p.returncode == 2 and "--modes-file" in p.stderr
    m = str(tmp_path / "m.h5")
    spectra.write_modes(m, {"/d4": spectra.analyse(packs[2][1e-4], solver="dense", dos=False)})
    p = _show(f, "--modes-file", m, "--mode", "1", "--out", str(tmp_path / "q.png"))
    assert p.returncode == 2 and "--vectors" in p.stderr       # no eigenvectors stored
    assert not os.path.exists(tmp_path / "q.png")
    p = _show(f, "--out", str(tmp_path / "q.svg"))
    assert p.returncode == 2


def test_study_figure_of_the_packings(packs, tmp_path):
    """draw_all's extra_packings: one panel per aspect ratio of the main series, the most
    compressed packing of the first seed, with its lowest non-trivial mode; skipped without
    packings (the report then says why)."""
    from ellipslepc.studies.figures import draw_all
    from ellipslepc.studies.runner import Record, Results
    recs = []
    for dim, ladder in packs.items():
        for dphi, pk in ladder.items():
            at = dict(series="main", dim=dim, N=pk.N, alpha=1.3, dphi=dphi, seed=3,
                      phi_J=pk.phi_J, contact="pw")
            data = dict(position=pk.position, orientation=pk.orientation,
                        semi_axes=pk.semi_axes, box=pk.box, mass=pk.mass, inertia=pk.inertia)
            recs.append(Record(f"/main/d{dim}/{dphi}", at, data))
    drawn = draw_all(Results(str(tmp_path / "r.h5"), {}, recs), str(tmp_path),
                     only=["extra_packings"])
    d = drawn["extra_packings"]
    assert [os.path.basename(f) for f in d["files"]] == ["extra_packings.png",
                                                         "extra_packings.pdf"]
    assert d["note"].startswith("2 packing(s)")
    empty = draw_all(Results(str(tmp_path / "r.h5"), {}, []), str(tmp_path / "e"),
                     only=["extra_packings"])
    assert empty["extra_packings"]["files"] == [] and "skipped" in empty["extra_packings"]["note"]
