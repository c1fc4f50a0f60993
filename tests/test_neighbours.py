"""Tests for ellipslepc.neighbours (candidate pairs, adjacency, Verlet list)."""
import numpy as np
import pytest

from ellipslepc.core import neighbours as nb
from ellipslepc.core.neighbours import VerletList, adjacency, candidate_pairs, minimum_image

FAST = ("kdtree", "cells", "auto")
RATIO = 1.4


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def reference_pairs(x, r, box, skin):
    """Independent numpy oracle (all pairs, same formula as the definition)."""
    x = np.asarray(x, float)
    n, d = x.shape
    r = np.broadcast_to(np.asarray(r, float), (n,))
    i, j = np.triu_indices(n, k=1)
    dr = minimum_image(x[j] - x[i], np.broadcast_to(box, (d,)))
    d2 = np.zeros(len(i))
    for k in range(d):
        d2 = d2 + dr[:, k] * dr[:, k]
    cut = r[i] + r[j] + skin
    keep = d2 < cut * cut
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


def make_config(d, n, dispersity, seed, phi=None):
    """Random centres at packing-like density, with edge and periodic cases."""
    rng = np.random.default_rng(seed)
    if dispersity == "mono":
        r = np.ones(n)
    else:
        r = np.where(rng.random(n) < 0.5, 1.0, RATIO)
    if phi is None:
        phi = 1.5 if d == 2 else 2.5
    vol = np.pi * np.sum(r**2) if d == 2 else 4.0 / 3.0 * np.pi * np.sum(r**3)
    box = np.full(d, max((vol / phi) ** (1.0 / d), 4.0 * r.max() * 1.01))
    x = rng.random((n, d)) * box
    # particles hugging the box faces (both sides, down to a few ulps, -0.0, and L)
    m = max(n // 10, 4)
    idx = rng.choice(n, size=2 * m, replace=False)
    lo, hi = idx[:m], idx[m:]
    dims = rng.integers(0, d, size=m)
    tiny = rng.choice([0.0, -0.0, 1e-300, 1e-15, 1e-9, 1e-3, 0.2], size=m)
    x[lo, dims] = tiny
    x[hi, dims] = box[dims] - tiny  # includes exactly L
    x[hi[:2], dims[:2]] = -1e-17  # wraps to L in floating point
    # pairs that only touch through the periodic boundary
    x[0] = 0.3
    x[1] = 0.3
    x[1, 0] = box[0] - 0.4  # direct distance ~L, minimum image 0.7
    # unwrapped coordinates: whole-box shifts must not matter
    shift = rng.integers(-3, 4, size=(n, d))
    shift[:2] = 0
    shift[idx[: m // 2]] = 0  # keep some edge cases (e.g. -1e-17 -> L) as they are
    shift[hi[:2]] = 0
    x = x + shift * box
    return x, r, box


def assert_well_formed(p, n):
    assert p.dtype == np.int64 and p.ndim == 2 and p.shape[1] == 2
    if len(p):
        assert np.all(p[:, 0] < p[:, 1])
        assert p.min() >= 0 and p.max() < n
        key = p[:, 0] * n + p[:, 1]
        assert np.all(np.diff(key) > 0)  # strictly lexicographic: sorted, unique


def true_contacts(x, r, box):
    """Pairs whose bounding spheres overlap (skin 0), by brute force."""
    return candidate_pairs(x, r, box, 0.0, method="brute")


def as_set(p):
    return set(map(tuple, p.tolist()))


# --------------------------------------------------------------------------- #
# minimum image
# --------------------------------------------------------------------------- #
def test_minimum_image_values():
    box = np.array([10.0, 4.0])
    dr = np.array([[6.0, 1.0], [-6.0, -3.0], [21.0, 7.9], [0.0, 0.0]])
    out = minimum_image(dr, box)
    np.testing.assert_allclose(out, [[-4.0, 1.0], [4.0, 1.0], [1.0, -0.1], [0.0, 0.0]], atol=1e-12)
    assert np.all(np.abs(out) <= box / 2)
    np.testing.assert_array_equal(minimum_image(dr, 10.0), dr - 10.0 * np.round(dr / 10.0))
    assert minimum_image(np.zeros((3, 5, 2)), box).shape == (3, 5, 2)


# --------------------------------------------------------------------------- #
# candidate pairs: every method equals brute force, exactly
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("dispersity", ["mono", "bi"])
@pytest.mark.parametrize("skin", [0.0, 0.3])
@pytest.mark.parametrize("seed", [0, 1])
def test_methods_equal_brute(d, dispersity, skin, seed):
    n = 700 if d == 2 else 900
    x, r, box = make_config(d, n, dispersity, seed)
    brute = candidate_pairs(x, r, box, skin, method="brute")
    assert_well_formed(brute, n)
    assert len(brute) > 2 * n if d == 2 else len(brute) > 5 * n
    # the brute-force kernel agrees with an independent numpy evaluation
    np.testing.assert_array_equal(brute, reference_pairs(x, r, box, skin))
    # a pair that exists only through the periodic boundary is found
    assert [0, 1] in brute.tolist()
    dr = x[brute[:, 1]] - x[brute[:, 0]]
    assert np.any(np.abs(dr) > box / 2)
    # the cell list really is a cell list here (>= 3 cells per dimension)
    assert nb._n_cells(box, 2 * r.max() + skin, n) is not None
    for method in FAST:
        p = candidate_pairs(x, r, box, skin, method=method)
        np.testing.assert_array_equal(p, brute, err_msg=method)


@pytest.mark.parametrize("d", [2, 3])
def test_methods_equal_brute_anisotropic_box(d):
    rng = np.random.default_rng(5)
    n = 500
    r = np.where(rng.random(n) < 0.5, 1.0, RATIO)
    box = np.array([30.0, 12.0, 6.0][:d]) if d == 3 else np.array([60.0, 15.0])
    x = rng.uniform(-2, 3, size=(n, d)) * box
    brute = candidate_pairs(x, r, box, 0.1, method="brute")
    assert len(brute) > 0
    for method in FAST:
        np.testing.assert_array_equal(candidate_pairs(x, r, box, 0.1, method=method), brute)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("ncell", [3, 4])
def test_exactly_three_or_four_cells(d, ncell):
    """Smallest periodic cell grids: no pair found twice through both sides."""
    rng = np.random.default_rng(10 + ncell)
    r = np.where(rng.random(400) < 0.5, 1.0, RATIO)
    skin = 0.2
    box = np.full(d, ncell * (2 * RATIO + skin) * 1.000001)
    x = rng.random((400, d)) * box
    assert np.all(nb._n_cells(box, 2 * RATIO + skin, 400) == ncell)
    brute = candidate_pairs(x, r, box, skin, method="brute")
    for method in FAST:
        np.testing.assert_array_equal(candidate_pairs(x, r, box, skin, method=method), brute)


@pytest.mark.parametrize("method", ["brute"] + list(FAST))
def test_cutoff_is_strict(method):
    """|r| == r_i + r_j + skin is not a candidate; one ulp below it is."""
    box = 40.0
    below = np.nextafter(2.0, 0.0)
    x = np.array([
        [0.5, 5.0], [2.5, 5.0],            # distance exactly 2: excluded
        [15.0, 0.0], [15.0, below],        # one ulp below 2: included
        [0.5, 20.0], [38.5, 20.0],         # exactly 2 through the boundary: excluded
        [25.0, 0.5], [25.0, 38.5 + 1e-12],  # 2 - 1e-12 through the boundary: included
    ])
    p = candidate_pairs(x, 1.0, box, 0.0, method=method)
    assert p.tolist() == [[2, 3], [6, 7]]
    np.testing.assert_array_equal(p, reference_pairs(x, 1.0, box, 0.0))


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("method", ["brute"] + list(FAST))
def test_tiny_systems(d, method):
    box = np.full(d, 4.0)
    # two particles touching through the boundary, and not touching
    x = np.zeros((2, d))
    x[1, 0] = 3.5
    np.testing.assert_array_equal(candidate_pairs(x, 1.0, box, method=method), [[0, 1]])
    x[1] = 2.0  # |r| = 2*sqrt(d) > 2
    assert candidate_pairs(x, 1.0, box, method=method).shape == (0, 2)
    assert candidate_pairs(x[:1], 1.0, box, method=method).shape == (0, 2)
    assert candidate_pairs(np.zeros((0, d)), np.zeros(0) + 1.0, box, method=method).shape == (0, 2)


@pytest.mark.parametrize("d", [2, 3])
def test_fewer_than_three_cells_falls_back(d):
    rng = np.random.default_rng(2)
    n = 40
    r = np.where(rng.random(n) < 0.5, 1.0, RATIO)
    skin = 0.5
    box = np.full(d, 4.0 * RATIO)
    box[0] = 3.2 * (2 * RATIO + skin)  # 3 cells along x only
    assert nb._n_cells(box, 2 * RATIO + skin, n) is None
    x = rng.uniform(-1.0, 2.0, size=(n, d)) * box
    brute = candidate_pairs(x, r, box, skin, method="brute")
    np.testing.assert_array_equal(brute, reference_pairs(x, r, box, skin))
    for method in FAST:
        np.testing.assert_array_equal(candidate_pairs(x, r, box, skin, method=method), brute)


def test_large_skin_cutoff_beyond_half_box():
    rng = np.random.default_rng(4)
    x = rng.random((30, 3)) * 6.0
    brute = candidate_pairs(x, 1.0, 6.0, 5.0, method="brute")
    assert len(brute) == 30 * 29 // 2  # cutoff 7 > half diagonal: everything
    for method in FAST:
        np.testing.assert_array_equal(candidate_pairs(x, 1.0, 6.0, 5.0, method=method), brute)


def test_accepts_lists_and_scalar_radius():
    x = [[0.0, 0.0], [1.5, 0.0], [5.0, 5.0]]
    p = candidate_pairs(x, 1.0, [10.0, 10.0])
    assert p.tolist() == [[0, 1]]


# --------------------------------------------------------------------------- #
# adjacency
# --------------------------------------------------------------------------- #
def check_adjacency(pairs, n, indptr, partners, pidx):
    assert indptr.shape == (n + 1,) and partners.shape == (2 * len(pairs),)
    assert pidx.shape == (2 * len(pairs),)
    assert indptr[0] == 0 and indptr[-1] == 2 * len(pairs) and np.all(np.diff(indptr) >= 0)
    deg = np.bincount(pairs.ravel(), minlength=n) if len(pairs) else np.zeros(n, int)
    np.testing.assert_array_equal(np.diff(indptr), deg)
    for k in range(n):
        row = partners[indptr[k]:indptr[k + 1]]
        assert np.all(np.diff(row) > 0)  # ascending, no repeats
        for m in range(indptr[k], indptr[k + 1]):
            assert sorted(pairs[pidx[m]].tolist()) == sorted([k, partners[m]])
    # every pair appears exactly twice, once from each end
    np.testing.assert_array_equal(np.bincount(pidx, minlength=len(pairs)), 2)


@pytest.mark.parametrize("d", [2, 3])
def test_adjacency_consistent_with_pairs(d):
    x, r, box = make_config(d, 300, "bi", seed=3)
    pairs = candidate_pairs(x, r, box, 0.2)
    out = adjacency(pairs, len(x))
    assert all(a.dtype == np.int64 for a in out)
    check_adjacency(pairs, len(x), *out)
    # round trip: the upper half of the table is the pair list
    indptr, partners, pidx = out
    owner = np.repeat(np.arange(len(x)), np.diff(indptr))
    up = partners > owner
    np.testing.assert_array_equal(np.stack([owner[up], partners[up]], 1), pairs)
    np.testing.assert_array_equal(pidx[up], np.arange(len(pairs)))


def test_adjacency_unsorted_input_and_empty():
    pairs = np.array([[3, 1], [0, 2], [1, 0], [2, 3]])
    indptr, partners, pidx = adjacency(pairs, 5)
    check_adjacency(pairs, 5, indptr, partners, pidx)
    assert partners[indptr[1]:indptr[2]].tolist() == [0, 3]
    assert indptr[4] == indptr[5]  # particle 4 has no partner
    indptr, partners, pidx = adjacency(np.empty((0, 2), np.int64), 3)
    assert indptr.tolist() == [0, 0, 0, 0] and partners.size == 0 and pidx.size == 0


def test_adjacency_validation():
    with pytest.raises(ValueError, match="pairs"):
        adjacency(np.array([[0, 5]]), 3)
    with pytest.raises(ValueError, match="pairs"):
        adjacency(np.array([[1, 1]]), 3)
    with pytest.raises(ValueError, match="pairs"):
        adjacency(np.array([0, 1, 2]), 3)
    with pytest.raises(ValueError, match="pairs"):
        adjacency(np.array([[0.0, 1.0]]), 3)


# --------------------------------------------------------------------------- #
# Verlet list
# --------------------------------------------------------------------------- #
def random_unit(rng, n, d):
    v = rng.normal(size=(n, d))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("method", ["kdtree", "cells", "brute"])
def test_verlet_small_moves_keep_list_valid(d, method):
    rng = np.random.default_rng(20 + d)
    x, r, box = make_config(d, 400, "bi", seed=7)
    skin = 0.4
    vl = VerletList(r, box, skin, method=method)
    assert vl.n_builds == 0 and vl.pairs.shape == (0, 2)
    assert vl.update(x) is True
    assert vl.n_builds == 1
    np.testing.assert_array_equal(vl.pairs, candidate_pairs(x, r, box, skin, method="brute"))
    built = vl.pairs.copy()
    x0 = x.copy()
    for step in range(6):
        # displacement from the build position: |u| <= 0.49*skin, some particles
        # exactly at that bound, plus whole-box jumps (re-wrapping by the caller)
        mag = 0.49 * skin * rng.random(len(x))
        mag[: 20] = 0.49 * skin
        xnew = x0 + mag[:, None] * random_unit(rng, len(x), d)
        jump = rng.integers(-1, 2, size=xnew.shape) * box
        xnew = xnew + jump
        assert vl.update(xnew) is False
        assert vl.n_builds == 1
        assert vl.max_displacement <= 0.5 * skin
        np.testing.assert_array_equal(vl.pairs, built)
        contacts = as_set(true_contacts(xnew, r, box))
        assert len(contacts) > 0
        assert contacts <= as_set(vl.pairs), step
    # one particle moves further than skin/2: rebuild
    xnew = x0.copy()
    xnew[5] += 0.51 * skin * random_unit(rng, 1, d)[0]
    assert vl.update(xnew) is True
    assert vl.n_builds == 2
    np.testing.assert_array_equal(vl.pairs, candidate_pairs(xnew, r, box, skin, method="brute"))
    # the reference is now the new build: the same positions need nothing
    assert vl.update(xnew) is False


@pytest.mark.parametrize("d", [2, 3])
def test_verlet_random_walk_invariant(d):
    """Along a trajectory the list always contains every overlapping pair."""
    rng = np.random.default_rng(30 + d)
    x, r, box = make_config(d, 300, "bi", seed=11)
    vl = VerletList(r, box, skin=0.3)
    vl.update(x)
    rebuilt = 0
    for _ in range(60):
        x = x + 0.03 * rng.uniform(-1, 1, size=x.shape)
        rebuilt += vl.update(x)
        assert as_set(true_contacts(x, r, box)) <= as_set(vl.pairs)
    assert rebuilt == vl.n_builds - 1 >= 1


def test_verlet_large_move_and_scalar_radius():
    box = 10.0
    x = np.array([[1.0, 1.0], [3.1, 1.0], [6.0, 6.0]])
    vl = VerletList(1.0, box, skin=0.2)
    assert vl.update(x)
    assert vl.pairs.tolist() == [[0, 1]]
    x2 = x.copy()
    x2[2] = [2.0, 2.0]  # large move into contact with both
    assert vl.update(x2)
    assert vl.n_builds == 2
    assert vl.pairs.tolist() == [[0, 1], [0, 2], [1, 2]]
    # particle count change is fine with a scalar radius (full rebuild)
    assert vl.update(np.vstack([x2, [[0.0, 9.5]]]))  # touches 0 through the corner
    assert vl.n_builds == 3
    assert vl.pairs.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2]]


# --------------------------------------------------------------------------- #
# validation
# --------------------------------------------------------------------------- #
def good():
    return np.array([[0.0, 0.0], [1.0, 1.0], [5.0, 3.0]]), np.array([1.0, 1.0, 1.2]), 10.0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_position(bad):
    x, r, box = good()
    x[1, 0] = bad
    with pytest.raises(ValueError, match="position"):
        candidate_pairs(x, r, box)
    vl = VerletList(r, box, 0.1)
    with pytest.raises(ValueError, match="position"):
        vl.update(x)
    vl.update(good()[0])
    with pytest.raises(ValueError, match="position"):
        vl.update(x)


@pytest.mark.parametrize("radius", [0.0, -1.0, np.nan, [1.0, 0.0, 1.0], [1.0, 1.0]])
def test_bad_radius(radius):
    x, _, box = good()
    with pytest.raises(ValueError, match="radius"):
        candidate_pairs(x, radius, box)
    with pytest.raises(ValueError, match="radius"):
        VerletList(radius, box, 0.1).update(x)


@pytest.mark.parametrize("box", [0.0, -10.0, np.inf, np.nan, [10.0, -1.0], [10.0, 10.0, 10.0]])
def test_bad_box(box):
    x, r, _ = good()
    with pytest.raises(ValueError, match="box"):
        candidate_pairs(x, r, box)
    with pytest.raises(ValueError, match="box"):
        VerletList(r, box, 0.1).update(x)


@pytest.mark.parametrize("box", [4.0 * 1.2 - 1e-9, [10.0, 4.5]])
def test_box_shorter_than_four_radii(box):
    x, r, _ = good()
    with pytest.raises(ValueError, match="box"):
        candidate_pairs(x, r, box)
    with pytest.raises(ValueError, match="box"):
        VerletList(r, box, 0.1)
    candidate_pairs(x, r, 4.0 * 1.2)  # exactly 4*max(radius) is allowed


def test_bad_skin_method_shape():
    x, r, box = good()
    with pytest.raises(ValueError, match="skin"):
        candidate_pairs(x, r, box, skin=-0.1)
    with pytest.raises(ValueError, match="skin"):
        VerletList(r, box, np.nan)
    with pytest.raises(ValueError, match="method"):
        candidate_pairs(x, r, box, method="octree")
    with pytest.raises(ValueError, match="method"):
        VerletList(r, box, 0.1, method="octree")
    with pytest.raises(ValueError, match="position"):
        candidate_pairs(x[:, 0], r, box)
    vl = VerletList(r, box, 0.1)
    vl.update(x)
    with pytest.raises(ValueError, match="position"):
        vl.update(x[:2])
