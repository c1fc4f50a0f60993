"""Packing data model and its HDF5 format (docs/format.md)."""
import math
import os

import h5py
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st, HealthCheck

from ellipslepc.io import packings as eio
from ellipslepc.io import (PackingFormatError, append_packing, list_packings, read_packing,
                           read_packings, write_packings)
from ellipslepc.core.packing import Packing, packing_fraction

META = ("phi_J", "dphi", "energy", "seed", "contact_model", "phi", "alpha", "dim", "N")
ARRAYS = ("position", "orientation", "semi_axes", "box", "mass", "inertia")


def make(dim=2, n=6, rs=0, **attrs):
    rng = np.random.default_rng(rs)
    big = rng.random(n) < 0.5
    B = np.where(big, 0.07, 0.05)
    A = 1.8 * B
    return Packing.from_arrays(rng.random((n, dim)) * 1.2 - 0.1, rng.normal(size=(n, dim)),
                               np.c_[A, B], np.ones(dim), **attrs)


def same_scalar(a, b):
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b


def assert_same(p, q):
    for name in ARRAYS:
        a, b = getattr(p, name), getattr(q, name)
        assert a.dtype == b.dtype == np.float64 and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), name
    for name in META:
        assert same_scalar(getattr(p, name), getattr(q, name)), name
    assert p.extra_attrs.keys() == q.extra_attrs.keys()
    for k, v in p.extra_attrs.items():
        assert np.array_equal(v, q.extra_attrs[k]) and type(v) is type(q.extra_attrs[k]), k


def no_temp_files(directory):
    return not [f for f in os.listdir(directory) if ".tmp-" in f]


# ----------------------------------------------------------------------------- model

def test_model_basics_2d_and_3d():
    p2 = make(2, n=4)
    assert (p2.dim, p2.N, p2.d_f) == (2, 4, 3)
    assert p2.alpha == pytest.approx(1.8, rel=1e-15)
    assert np.all(p2.mass == 1.0)
    A, B = p2.semi_axes.T
    np.testing.assert_allclose(p2.inertia, (A**2 + B**2) / 4, rtol=1e-15)
    assert p2.phi == pytest.approx(np.sum(np.pi * A * B))
    assert np.all((p2.position >= 0) & (p2.position < 1))
    np.testing.assert_allclose(np.linalg.norm(p2.orientation, axis=1), 1.0, rtol=1e-15)

    p3 = make(3, n=5, rs=1)
    assert (p3.dim, p3.N, p3.d_f) == (3, 5, 5)
    A, B = p3.semi_axes.T
    np.testing.assert_allclose(p3.inertia, (A**2 + B**2) / 5, rtol=1e-15)
    assert p3.phi == pytest.approx(np.sum(4 / 3 * np.pi * A * B**2))
    assert packing_fraction(p3.semi_axes, [2.0, 1.0, 1.0], 3) == pytest.approx(p3.phi / 2)


def test_alpha_mixed_is_mean_and_wrap_edge():
    p = Packing.from_arrays([[-1e-300, 0.5], [0.3, 0.2]], [[0, 3.0], [1, 1]],
                            [[0.2, 0.1], [0.3, 0.1]], [2.0, 2.0], mass=[2.0, 1.0])
    assert p.alpha == pytest.approx(2.5)
    assert p.position[0, 0] == 0.0  # -tiny wraps to 0, not to L
    assert np.array_equal(p.orientation[0], [0.0, 1.0])
    assert p.inertia[0] == pytest.approx(2.0 * (0.04 + 0.01) / 4)


@pytest.mark.parametrize("kwargs, field", [
    (dict(semi_axes=[[0.1, 0.2]]), "semi_axes: major axis smaller than minor axis"),
    (dict(semi_axes=[[0.1, 0.0]]), "semi_axes: minor axis must be positive"),
    (dict(semi_axes=[[0.1, -0.1]]), "semi_axes: minor axis must be positive"),
    (dict(position=[[np.nan, 0.1]]), "position: non-finite"),
    (dict(position=[[np.inf, 0.1]]), "position: non-finite"),
    (dict(orientation=[[0.0, 0.0]]), "orientation: zero-length vector at particle 0"),
    (dict(box=[0.3, 1.0]), "box: 0.3 is shorter than 4*A_max = 0.4"),
    (dict(box=[-1.0, 1.0]), "box: lengths must be positive"),
    (dict(box=[1.0, 1.0, 1.0]), "box: expected shape"),
    (dict(orientation=[[1.0, 0.0, 0.0]]), "orientation: expected shape"),
    (dict(position=np.zeros((0, 2))), "position: a packing needs N >= 1"),
    (dict(position=np.zeros((1, 4))), "position: must have shape (N, d)"),
    (dict(mass=[0.0]), "mass: must be positive"),
    (dict(inertia=[-1.0]), "inertia: must be positive"),
    (dict(contact_model="xx"), "contact_model:"),
    (dict(seed=1.5), "seed:"),
    (dict(extra_attrs={"phi": 0.5}), "extra_attrs: key 'phi'"),
    (dict(note="a\x00b"), "extra_attrs: value of 'note' contains a NUL"),
])
def test_validation_names_field(kwargs, field):
    args = dict(position=[[0.5, 0.5]], orientation=[[1.0, 0.0]], semi_axes=[[0.1, 0.05]], box=[1.0, 1.0])
    args.update(kwargs)
    with pytest.raises(ValueError) as info:
        Packing.from_arrays(**args)
    assert str(info.value).startswith(field)


def test_from_arrays_refuses_derived_attrs():
    with pytest.raises(ValueError, match="phi"):
        Packing.from_arrays([[0.5, 0.5]], [[1.0, 0.0]], [[0.1, 0.05]], [1.0, 1.0], phi=0.3)


# ----------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("dim", [2, 3])
def test_round_trip(tmp_path, dim):
    p = make(dim, n=7, rs=dim, phi_J=0.8412, dphi=1e-6, energy=3.5e-13, seed=42,
             contact_model="gb", protocol="compress", steps=12, tol=[1e-14, 1e-12])
    fn = tmp_path / "p.h5"
    write_packings(fn, {"/alpha1.8/seed42/dphi1e-06": p})
    assert list_packings(fn) == ["/alpha1.8/seed42/dphi1e-06"]
    q = read_packing(fn)
    q.extra_attrs["tol"] = list(q.extra_attrs["tol"])  # lists come back as arrays
    assert_same(p, q)
    with h5py.File(fn, "r") as f:
        g = f["/alpha1.8/seed42/dphi1e-06"]
        assert g.attrs["format"] == "ellipslepc-packing" and g.attrs["format_version"] == 1
        assert g.attrs["dim"] == dim and g.attrs["N"] == 7 and g.attrs["phi"] == p.phi
        for name in ARRAYS:
            assert g[name].dtype == np.float64


def test_several_packings_per_file_and_append(tmp_path):
    ps = {f"/alpha1.8/seed{s}/dphi1e-0{k}": make(2 + s % 2, n=3 + s, rs=s)
          for s in range(3) for k in (4, 6)}
    fn = tmp_path / "many.h5"
    write_packings(fn, ps)
    got = read_packings(fn)
    assert list(got) == list(ps)  # file order = write order
    for k in ps:
        assert_same(ps[k], got[k])
    extra = make(3, n=2, rs=9)
    append_packing(fn, "more/one", extra)
    assert list_packings(fn) == list(ps) + ["/more/one"]
    assert_same(extra, read_packing(fn, "/more/one"))
    with pytest.raises(ValueError, match="already holds"):
        append_packing(fn, "/more/one", extra)
    with pytest.raises(PackingFormatError, match="holds 7 packings"):
        read_packing(fn)
    new = tmp_path / "new.h5"
    append_packing(new, "/x", extra)  # creates the file
    assert list_packings(new) == ["/x"]
    assert no_temp_files(tmp_path)


def test_defaults_filled_in_for_minimal_file(tmp_path):
    fn = tmp_path / "minimal.h5"
    with h5py.File(fn, "w") as f:
        g = f.create_group("hand")
        g["position"] = [[0.1, 0.2, 0.3], [1.5, -0.2, 0.9]]
        g["orientation"] = [[0.0, 0.0, 2.0], [1.0, 1.0, 0.0]]
        g["semi_axes"] = [[0.2, 0.1], [0.15, 0.15]]
        g["box"] = np.array([1, 1, 1], dtype=np.int32)
    p = read_packing(fn)
    assert list_packings(fn) == ["/hand"]
    assert np.array_equal(p.mass, [1.0, 1.0])
    np.testing.assert_allclose(p.inertia, [(0.04 + 0.01) / 5, 0.045 / 5], rtol=1e-15)
    np.testing.assert_allclose(p.position[1], [0.5, 0.8, 0.9], rtol=1e-15)
    assert np.array_equal(p.orientation[0], [0.0, 0.0, 1.0])
    assert math.isnan(p.phi_J) and math.isnan(p.dphi) and math.isnan(p.energy)
    assert p.seed == -1 and p.contact_model == "pw" and p.extra_attrs == {}


# ----------------------------------------------------------------------------- bad files

def test_missing_and_not_hdf5(tmp_path):
    with pytest.raises(PackingFormatError, match="does not exist"):
        read_packing(tmp_path / "nope.h5")
    bad = tmp_path / "text.h5"
    bad.write_text("this is not HDF5\n" * 100)
    with pytest.raises(PackingFormatError, match="not a readable HDF5 file") as info:
        read_packings(bad)
    assert str(bad) in str(info.value)
    with pytest.raises(PackingFormatError):
        list_packings(bad)
    with pytest.raises(PackingFormatError):
        append_packing(bad, "/g", make())


def test_truncated_file(tmp_path):
    fn = tmp_path / "t.h5"
    write_packings(fn, {"/a": make(3, n=200), "/b": make(2, n=300)})
    size = os.path.getsize(fn)
    with open(fn, "r+b") as fh:
        fh.truncate(size // 2)
    for reader in (read_packings, list_packings, read_packing):
        with pytest.raises(PackingFormatError) as info:
            reader(fn)
        assert str(fn) in str(info.value)


def _hand_file(fn, **override):
    data = dict(position=np.zeros((2, 2)) + 0.3, orientation=np.eye(2),
                semi_axes=np.array([[0.1, 0.05]] * 2), box=np.ones(2))
    data.update(override)
    with h5py.File(fn, "w") as f:
        g = f.create_group("g")
        for k, v in data.items():
            if v is not None:
                g[k] = v
        g.attrs["format"] = "ellipslepc-packing"


@pytest.mark.parametrize("override, field, text", [
    (dict(box=None), "box", "required dataset is missing"),
    (dict(box=np.ones(3)), "box", "expected shape"),
    (dict(semi_axes=np.ones((2, 3)) * 0.1), "semi_axes", "expected shape"),
    (dict(position=np.array([[0.3, np.nan], [0.3, 0.3]])), "position", "non-finite"),
    (dict(orientation=np.array([b"ab", b"cd"])), "orientation", "dtype"),
    (dict(mass=np.ones(3)), "mass", "expected shape"),
    (dict(semi_axes=np.array([[0.05, 0.1]] * 2)), "semi_axes", "alpha < 1"),
])
def test_bad_group_names_file_group_field(tmp_path, override, field, text):
    fn = tmp_path / "bad.h5"
    _hand_file(fn, **override)
    with pytest.raises(PackingFormatError) as info:
        read_packing(fn, "/g")
    e = info.value
    assert (e.path, e.group, e.field) == (str(fn), "/g", field)
    assert text in str(e) and str(fn) in str(e) and "'/g'" in str(e)
    with pytest.raises(PackingFormatError):
        read_packings(fn)


def test_group_that_is_not_a_packing(tmp_path):
    fn = tmp_path / "p.h5"
    write_packings(fn, {"/a/b": make()})
    with pytest.raises(PackingFormatError, match="is not a packing group"):
        read_packing(fn, "/a")
    with pytest.raises(PackingFormatError, match="no such group"):
        read_packing(fn, "/zzz")
    with pytest.raises(PackingFormatError, match="not a packing"):
        read_packing(fn, "/a/b/box")
    with h5py.File(fn, "r+") as f:
        f["/a/b"].attrs["format_version"] = 7
    with pytest.raises(PackingFormatError, match="format_version"):
        read_packing(fn)


# ----------------------------------------------------------------------------- atomic writes

def _crash_on_second_group(monkeypatch):
    real = eio._write_group
    calls = []

    def flaky(f, group, p):
        calls.append(group)
        if len(calls) == 2:
            real(f, group + "_partial", p)  # some data really hit the temporary file
            raise RuntimeError("simulated crash")
        real(f, group, p)

    monkeypatch.setattr(eio, "_write_group", flaky)


def test_atomic_write_crash_new_file(tmp_path, monkeypatch):
    fn = tmp_path / "new.h5"
    _crash_on_second_group(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        write_packings(fn, {"/a": make(), "/b": make()})
    assert not fn.exists()
    assert no_temp_files(tmp_path)


def test_atomic_write_crash_keeps_old_file(tmp_path, monkeypatch):
    fn = tmp_path / "old.h5"
    write_packings(fn, {"/old": make(3)})
    before = fn.read_bytes()
    _crash_on_second_group(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        write_packings(fn, {"/a": make(), "/b": make()}, overwrite=True)
    assert fn.read_bytes() == before
    assert no_temp_files(tmp_path)

    monkeypatch.setattr(eio, "_write_group", lambda *a: (_ for _ in ()).throw(RuntimeError("boom")))
    with pytest.raises(RuntimeError, match="boom"):
        append_packing(fn, "/c", make())
    assert fn.read_bytes() == before
    assert no_temp_files(tmp_path)
    assert list_packings(fn) == ["/old"]


def test_file_exists_without_overwrite(tmp_path):
    fn = tmp_path / "x.h5"
    write_packings(fn, {"/a": make()})
    before = fn.read_bytes()
    with pytest.raises(FileExistsError):
        write_packings(fn, {"/b": make()})
    assert fn.read_bytes() == before
    write_packings(fn, {"/b": make(3)}, overwrite=True)
    assert list_packings(fn) == ["/b"]


# ----------------------------------------------------------------------------- property test

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


@st.composite
def packings(draw):
    dim = draw(st.sampled_from([2, 3]))
    n = draw(st.integers(1, 20))
    B = np.array(draw(st.lists(st.floats(1e-3, 1.0), min_size=n, max_size=n)))
    A = B * np.array(draw(st.lists(st.floats(1.0, 5.0), min_size=n, max_size=n)))
    box = 4 * A.max() * np.array(draw(st.lists(st.floats(1.0, 10.0), min_size=dim, max_size=dim)))
    pos = np.array(draw(st.lists(finite, min_size=n * dim, max_size=n * dim))).reshape(n, dim)
    ori = np.array(draw(st.lists(st.floats(-1e3, 1e3), min_size=n * dim, max_size=n * dim))).reshape(n, dim)
    ori[np.max(np.abs(ori), axis=1) == 0, 0] = 1.0
    mass = draw(st.none() | st.just(np.array(draw(st.lists(st.floats(0.1, 10.0), min_size=n, max_size=n)))))
    attrs = draw(st.fixed_dictionaries({}, optional={
        "phi_J": st.floats(0.0, 1.0), "dphi": st.floats(1e-9, 1e-1), "energy": st.floats(0.0, 1.0),
        "seed": st.integers(0, 2**62), "contact_model": st.sampled_from(["pw", "gb"]),
        "label": st.text(st.characters(blacklist_characters="\x00"), max_size=10), "count": st.integers(-10, 10)}))
    return Packing.from_arrays(pos, ori, np.c_[A, B], box, mass=mass, **attrs)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(p=packings())
def test_property_round_trip(tmp_path, p):
    fn = tmp_path / "h.h5"
    write_packings(fn, {"/g": p}, overwrite=True)
    q = read_packing(fn, "/g")
    assert_same(p, q)
    assert np.all((q.position >= 0) & (q.position < q.box))
