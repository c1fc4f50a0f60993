"""Fig. 20 / App. A (issue 14): new contacts in the free network of the quartic analysis.

A constructed packing: ellipses 0 and 1 in contact, ellipse 2 on the common major axis of 1 a
gap g away.  The displacement rotates 0 (the original contact changes) and moves 2 towards 1,
so that 1 and 2 touch at delta_c = g / |e_2x|.  For identical ellipses on their common major
axis s = r / 2A (Perram-Wertheim), so the new contact's energy is (1 - r' / 2A)^2 / 2."""
import numpy as np
import pytest

from ellipslepc.analysis import quartic as q
from ellipslepc.core.packing import Packing

A, B, GAP = 0.55, 0.5, 0.05
D12 = 2 * A + GAP            # centre distance of the separated pair (1, 2)


def constructed():
    pos = [[2.0, 5.0], [3.0, 5.0], [3.0 + D12, 5.0]]
    pk = Packing.from_arrays(pos, [[1.0, 0.0]] * 3, [[A, B]] * 3, [10.0, 10.0])
    e = np.zeros(9)                 # mass-weighted (x, y, theta) per particle
    e[2 * 3 + 0] = -0.8             # particle 2 towards particle 1
    e[0 * 3 + 2] = 0.6              # rotation of particle 0 (changes contact 0-1)
    return pk, e / np.linalg.norm(e)


def new_contact_energy(pk, e, delta):
    """(1 - s_12')^2 / 2 of the pair (1, 2) after the displacement delta e (0 if apart)."""
    shift = delta * e[6] / np.sqrt(pk.mass[2])          # x of particle 2 (negative)
    s = (D12 + shift) / (2 * A)
    return 0.5 * max(1.0 - s, 0.0) ** 2


def test_constructed_geometry():
    pk, e = constructed()
    ref = q.Reference(pk)
    assert ref.contact.sum() == 1                        # only (0, 1) at the reference
    k = [tuple(p) for p in ref.pairs].index((1, 2))
    assert ref.s0[k] == pytest.approx(D12 / (2 * A), rel=1e-12)


@pytest.mark.parametrize("reach", [None, 1e-4])
def test_free_network_counts_the_new_contact(reach):
    """Before delta_c the free network equals the fixed one; after it, it is larger by the new
    contact's energy and n_new counts it -- also for a Reference whose initial candidate list
    (reach 1e-4 < g) does not hold the pair: it is extended to cover the displacement."""
    pk, e = constructed()
    ref = q.Reference(pk, reach=reach)
    if reach is not None:
        assert (1, 2) not in [tuple(p) for p in ref.pairs]
    ue = ref.mode_displacement(e)
    dc = GAP / abs(e[6])
    for delta in (0.2 * dc, 0.9 * dc, 1.1 * dc, 2.0 * dc, 3.0 * dc):
        fixed, err, n_fixed, _ = ref.energy_change(delta * ue, "fixed")
        free, err_f, n_new, _ = ref.energy_change(delta * ue, "free")
        assert fixed != 0.0 and n_fixed == 0             # the fixed network cannot gain one
        extra = new_contact_energy(pk, e, delta)
        if delta < dc:
            assert extra == 0.0 and n_new == 0
            assert abs(free - fixed) <= err + err_f
        else:
            assert extra > 0.0 and n_new == 1
            assert free - fixed == pytest.approx(extra, rel=1e-9)
            assert free - fixed > 1e3 * (err + err_f)
    assert ref.reach >= 3.0 * GAP                        # the list now covers the largest
    assert ref.contact.sum() == 1                        # and the contacts are the same


def test_analyse_first_new_contact_and_n_new():
    pk, e = constructed()
    modes = q.Modes(eigenvalues=np.array([1.0]), trivial=np.array([False]),
                    vectors=e[:, None], vector_index=np.array([0]), n_quartic=0)
    dc = GAP / abs(e[6])
    deltas = np.logspace(-4, np.log10(4 * dc), 21)
    r = q.analyse(pk, modes, select=[0], deltas=deltas)
    D = r.datasets
    d = D["delta"]
    assert D["first_new_contact_delta"][0] == pytest.approx(dc, rel=1e-5)
    np.testing.assert_array_equal(D["n_new"][0], (d > dc).astype(int))
    extra = np.array([new_contact_energy(pk, e, x) for x in d]) / pk.N
    after = d > dc
    np.testing.assert_allclose((D["dV_free"] - D["dV_fixed"])[0, after], extra[after], rtol=1e-9)
    assert np.all(np.abs(D["dV_free"] - D["dV_fixed"])[0, ~after] <= 2 * D["dV_error"][0, ~after])


def test_band_spread_takes_modes_across_the_band():
    nt = np.arange(3, 3 + 300)          # non-trivial modes after 3 trivial ones
    got = q.band_spread(nt, 240, 4)
    assert got[0] == nt[0] and got[-1] == nt[239]       # the band's lowest and highest
    steps = np.diff(got)
    assert steps.max() - steps.min() <= 1               # evenly spaced
    assert np.all(np.isin(got, nt[:240]))
    np.testing.assert_array_equal(q.band_spread(nt, 3, 5), nt[:3])
    assert list(q.band_spread(nt, 240, 1)) == [nt[0]]
    with pytest.raises(q.QuarticInputError):
        q.band_spread(nt, 240, 0)
    modes = q.Modes(eigenvalues=np.zeros(303), trivial=np.arange(303) < 3,
                    vectors=np.zeros((909, 303)), vector_index=np.arange(303), n_quartic=240)
    np.testing.assert_array_equal(q.select_modes(modes, "spread:4"), got)
