"""Minimisers on small random overlapping configurations: FIRE, Newton polish, damped MD."""
import numpy as np
import pytest

from ellipslepc.relax import fire_minimize, md_minimize, newton_polish, residual
from ellipslepc.mechanics.potential import system_from_packing
from ellipslepc.core.packing import random_packing


def config(dim, seed=4):
    pk = random_packing(24 if dim == 2 else 40, dim, 1.5, 0.9 if dim == 2 else 0.72, seed=seed)
    return pk, system_from_packing(pk)


@pytest.mark.parametrize("dim", [2, 3])
def test_fire_then_newton_reach_the_floor_and_agree_with_md(dim):
    pk, s = config(dim)
    V0 = s.energy()
    r = fire_minimize(s, pk.mass, pk.inertia, ftol=1e-8)
    assert r.converged and r.residual <= 1e-8 and r.energy < V0
    res, it = newton_polish(s)
    assert res < 1e-13, res          # the double-precision floor, ~1e-14 here
    assert it < 30
    # balance recomputed from scratch: forces and torques
    f = s.forces().force
    assert np.abs(f[:, :dim]).max() < 1e-13 and np.abs(f[:, dim:]).max() < 1e-13
    # damped MD from the same FIRE start lands in the same minimum
    pk2, s2 = config(dim)
    fire_minimize(s2, pk2.mass, pk2.inertia, ftol=1e-8)
    m = md_minimize(s2, pk2.mass, pk2.inertia, ktol=1e-26)
    assert m.converged
    dx = s2.position - s.position
    dx -= s.box * np.rint(dx / s.box)
    dx -= dx.mean(axis=0)                 # a uniform translation is a zero mode
    assert np.abs(dx).max() < 1e-6 * s.semi_axes[:, 1].min()
    assert s2.energy() == pytest.approx(s.energy(), rel=1e-8)


def test_md_residual_scales_as_sqrt_of_kinetic_tolerance():
    """Fig. 18b's knob: force accuracy ~ sqrt(K_tol)."""
    out = []
    for ktol in (1e-16, 1e-20):
        pk, s = config(2)
        r = md_minimize(s, pk.mass, pk.inertia, ktol=ktol)
        assert r.converged
        out.append(residual(s)[0])
    ratio = out[0] / out[1]
    assert 20 < ratio < 500, out      # sqrt(1e4) = 100


def test_fire_vstop_reports_unjammed():
    pk = random_packing(24, 2, 1.5, 0.4, seed=1)
    s = system_from_packing(pk)
    r = fire_minimize(s, pk.mass, pk.inertia, ftol=0.0, vstop=1e-16)
    assert r.status in ("energy below vstop", "converged")
    assert s.energy() / pk.N <= 1e-16


@pytest.mark.parametrize("dim", [2, 3])
def test_progress_returns_do_not_change_the_fire_trajectory(dim, monkeypatch):
    """FIRE returns to Python every PROGRESS_STEPS steps; those returns must be invisible."""
    import ellipslepc.relax.fire as mn
    pk, s1 = config(dim)
    r1 = fire_minimize(s1, pk.mass, pk.inertia, ftol=1e-9)
    seen = []
    monkeypatch.setattr(mn, "PROGRESS_STEPS", 7)
    pk, s2 = config(dim)
    r2 = fire_minimize(s2, pk.mass, pk.inertia, ftol=1e-9,
                       progress=lambda *a: seen.append(a))
    assert r1.steps == r2.steps and r1.rebuilds == r2.rebuilds
    assert np.array_equal(s1.position, s2.position)
    assert np.array_equal(s1.orientation, s2.orientation)
    assert len(seen) >= r2.steps // 7 - r2.rebuilds - 1
    assert all(stage == "fire" and np.isfinite(v) and res > 0 and c[0].shape == (pk.N, dim)
               for stage, _, v, res, c in seen)
    assert [k for _, k, _, _, _ in seen] == sorted(k for _, k, _, _, _ in seen)


@pytest.mark.parametrize("dim", [2, 3])
def test_chunked_compiled_loops_give_the_same_fire_and_md_runs(dim, monkeypatch):
    """The compiled loops return to Python every CHUNK_SECONDS (signals): with one step per
    call FIRE and damped MD must end bitwise where one long call ends."""
    import ellipslepc.relax.fire as mn
    runs = []
    for seconds in (1e9, 0.0):               # 0: every call does one step
        monkeypatch.setattr(mn, "CHUNK_SECONDS", seconds)
        pk, s = config(dim)
        r = fire_minimize(s, pk.mass, pk.inertia, ftol=1e-9, maxsteps=3000)
        pk2, s2 = config(dim, seed=5)
        m = md_minimize(s2, pk2.mass, pk2.inertia, ktol=1e-14, maxsteps=4000)
        runs.append((r, s.position.copy(), s.orientation.copy(),
                     m, s2.position.copy(), s2.orientation.copy()))
    (r1, x1, u1, m1, y1, v1), (r2, x2, u2, m2, y2, v2) = runs
    assert r1.steps == r2.steps > 100 and r1.energy == r2.energy and r1.status == r2.status
    assert m1.steps == m2.steps > 100 and m1.energy == m2.energy and m1.status == m2.status
    for a, b in ((x1, x2), (u1, u2), (y1, y2), (v1, v2)):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("dim", [2, 3])
def test_newton_step_by_mumps_equals_superlu(dim, monkeypatch):
    """Large systems solve the Newton step with MUMPS: same polish, same floor as spsolve."""
    import ellipslepc.relax.newton as mn
    out = []
    for threshold in (10**9, 0):
        monkeypatch.setattr(mn, "NEWTON_MUMPS_MIN_N", threshold)
        pk, s = config(dim)
        fire_minimize(s, pk.mass, pk.inertia, ftol=1e-6)
        calls = []
        res, it = newton_polish(s, progress=lambda *a: calls.append(a))
        assert res < 1e-13, res
        assert len(calls) == it or len(calls) == it - 1     # one line per accepted step
        out.append(s.position.copy())
    dx = out[1] - out[0]
    dx -= s.box * np.rint(dx / s.box)
    dx -= dx.mean(axis=0)
    assert np.abs(dx).max() < 1e-9 * s.semi_axes[:, 1].min()


def test_auto_relax_is_insensitive_to_one_ulp_and_lbfgs_reaches_the_floor():
    """auto (FIRE + Newton) lands on the same minimum when the input moves by one ulp (so
    1- and 2-rank runs agree); lbfgs (TAO lmvm + Newton) reaches a balanced minimum too."""
    from ellipslepc.relax import relax
    from ellipslepc.mechanics.potential import System
    out = {}
    for how in ("auto", "lbfgs"):
        for eps in (0.0, 1.0):
            pk = random_packing(120, 2, 1.5, 0.92, seed=3)
            s = System(pk.position + eps * np.spacing(pk.position), pk.orientation,
                       pk.semi_axes, pk.box, skin=0.3 * pk.semi_axes[:, 1].min())
            r = relax(s, pk.mass, pk.inertia, ftol=1e-13, minimizer=how)
            assert r.converged and residual(s)[0] <= 1e-12, (how, r)
            out[how, eps] = s.position.copy()
    dx = out["auto", 1.0] - out["auto", 0.0]
    dx -= pk.box * np.rint(dx / pk.box)
    dx -= dx.mean(axis=0)
    assert np.abs(dx).max() < 1e-12


def _fire_energy_after(steps, vtol):
    """V after `steps` steps of the FIRE run that relax(stop="vtol") makes (same start, same
    parameters, so bitwise the same trajectory, cut short by maxsteps)."""
    pk, s = config(2)
    r = fire_minimize(s, pk.mass, pk.inertia, ftol=1e-15, ftol_rel=0.0, vstop=vtol, dvtol=vtol,
                      maxsteps=steps)
    assert r.status == "maxsteps" and r.steps == steps
    return r.energy


def test_vtol_stop_is_the_papers_rule_and_sets_the_accuracy():
    """stop = "vtol" (paper Sec. II B, Fig. 18a): FIRE ends at V/N <= V_tol or at a relative
    energy change |V_{t+1} - V_t| / V_t <= V_tol between successive steps; V_tol = 1e-8 ends
    sooner, and less balanced, than 1e-16."""
    from ellipslepc.relax import relax
    from ellipslepc.relax.driver import measured_residual
    out = {}
    for vtol in (1e-8, 1e-16):
        pk, s = config(2)
        r = relax(s, pk.mass, pk.inertia, vstop=vtol, stop="vtol")
        assert r.converged and r.steps > 2, r
        V1 = r.energy                     # V at the last evaluation, where FIRE stopped
        # the rule holds at the stop ...
        V0 = _fire_energy_after(r.steps - 1, vtol)
        if r.status == "energy change below V_tol":
            assert abs(V1 - V0) <= vtol * V0, (vtol, V0, V1)
        else:
            assert r.status == "energy below vstop" and V1 / pk.N <= vtol
        # ... and did not one step before
        Vm = _fire_energy_after(r.steps - 2, vtol)
        assert abs(V0 - Vm) > vtol * Vm and V0 / pk.N > vtol
        out[vtol] = (r.steps, measured_residual(s)[1])
    (n8, res8), (n16, res16) = out[1e-8], out[1e-16]
    assert n8 < n16 and res8 > 10 * res16, out


def test_stop_rules_refuse_bad_input():
    from ellipslepc.errors import InputError
    from ellipslepc.relax import relax
    from ellipslepc.relax.protocol import jam
    pk, s = config(2)
    for kw, msg in ((dict(stop="bogus"), "stop: must be one of floor, vtol"),
                    (dict(stop="vtol", minimizer="md", vstop=1e-8), "needs minimizer"),
                    (dict(stop="vtol"), "V_tol = vstop > 0")):
        with pytest.raises(InputError, match=msg):
            relax(s, pk.mass, pk.inertia, **kw)
    with pytest.raises(InputError, match="needs minimizer"):
        jam(12, 2, 1.05, dphis=[1e-5], stop="vtol", minimizer="md")


@pytest.fixture(scope="module")
def fig18b_start():
    """Fig. 18b's packing class: 2D N = 12, alpha = 1.05, the onset compressed by dphi = 1e-5
    (the start of the ladder's damped MD)."""
    from ellipslepc.relax.protocol import jam
    on = jam(12, 2, 1.05, dphis=(), seed=2).onset

    def start():
        from ellipslepc.mechanics.potential import System
        from ellipslepc.relax.driver import SKIN
        semi = on.semi_axes * ((on.phi_J + 1e-5) / on.phi_J) ** 0.5
        return System(on.position, on.orientation, semi, on.box,
                      skin=SKIN * float(semi[:, 1].min()))
    return on, start


def test_md_reaches_k_tol_1e24_near_jamming_with_near_critical_damping(fig18b_start):
    """Damped MD (Eqs. 3-4) with b/m = 2 omega_min reaches K/N < 1e-24; the contact-time
    damping 1/t_c, overdamped for the soft modes (decay omega_min^2 t_c), does not in as many
    steps."""
    from ellipslepc.relax.fire import lowest_mode
    on, start = fig18b_start
    s = start()
    w2 = lowest_mode(s, on.mass, on.inertia)
    tc = 2.0 * s.semi_axes[:, 1].min() * np.sqrt(on.mass.min() / s.eps)
    assert 0 < np.sqrt(w2) * tc < 0.1            # soft modes: far below the contact frequency
    r = md_minimize(s, on.mass, on.inertia, ktol=1e-24)
    assert r.converged and r.status == "converged" and r.kinetic < 1e-24, r
    assert r.gamma == pytest.approx(2.0 * np.sqrt(w2))
    slow = md_minimize(start(), on.mass, on.inertia, ktol=1e-24, gamma=1.0 / tc,
                       maxsteps=r.steps)
    assert not slow.converged and slow.kinetic > 100 * 1e-24, slow


def test_md_reports_the_round_off_floor_of_k(fig18b_start):
    """K/N = 1e-32 is below what double precision sustains for this packing (positions resolve
    one ulp, the residual stays at a few times floor(system)): MD stops there and says so."""
    from ellipslepc.relax.driver import floor
    from ellipslepc.relax.fire import MD_FLOOR_RESIDUAL
    on, start = fig18b_start
    s = start()
    r = md_minimize(s, on.mass, on.inertia, ktol=1e-32, maxsteps=3_000_000)
    assert r.status == "round-off floor" and not r.converged, r
    assert r.steps < 3_000_000 and 1e-32 < r.kinetic < 1e-26, r
    assert r.residual <= MD_FLOOR_RESIDUAL * floor(s)
    # the ladder keeps that packing, marked with the K/N reached
    from ellipslepc.relax.protocol import jam
    pk = jam(12, 2, 1.05, dphis=[1e-5], seed=2, minimizer="md", ktol=1e-32).packings[1e-5]
    ea = pk.extra_attrs
    assert ea["md_status"] == "round-off floor" and ea["converged"] == 1
    assert ea["md_kinetic"] > 1e-32


def test_jam_with_stop_vtol_makes_less_balanced_packings_at_larger_v_tol():
    """jam(stop="vtol"): every minimisation (protocol and ladder) ends by the paper's rule, so
    the V_tol = 1e-8 packing (Fig. 18a) is far less balanced than the 1e-16 one; the default
    jam stores no stop attribute."""
    from ellipslepc.relax.protocol import jam
    res = {}
    for vtol in (1e-8, 1e-16):
        pk = jam(12, 2, 1.05, dphis=[1e-7], seed=2, vtol=vtol, stop="vtol").packings[1e-7]
        assert pk.extra_attrs["stop"] == "vtol" and pk.extra_attrs["converged"] == 1
        res[vtol] = pk.extra_attrs["residual"]
    assert res[1e-8] > 100 * res[1e-16], res
    pk = jam(12, 2, 1.05, dphis=[1e-7], seed=2).packings[1e-7]
    assert "stop" not in pk.extra_attrs and pk.extra_attrs["residual"] < res[1e-16]


def _compressed(seed=4):
    """A 2D N = 24 packing well above jamming, FIRE-relaxed to 1e-6, and its polished energy."""
    pk, s = config(2, seed=seed)
    fire_minimize(s, pk.mass, pk.inertia, ftol=1e-6)
    start = (s.position.copy(), s.orientation.copy())
    res, _ = newton_polish(s)
    assert res < 1e-13
    return s, start, s.energy()


def test_newton_decrement_decides_only_above_the_true_minimum():
    """vabove: "above" is returned only when the polished minimum really lies above vabove, and
    sooner than the polish to the floor; just above the minimum it never fires."""
    s, start, vmin = _compressed()
    N = s.N
    assert vmin / N > 1e-8                   # jammed: a positive-energy minimum
    full = None
    for frac, fires in ((1.01, False), (2.0, False), (0.5, True), (0.9, True)):
        s.set_configuration(*start)
        r = newton_polish(s, vabove=frac * vmin / N)
        assert (r.status == "above") == fires, (frac, r.status)
        if fires:
            assert s.energy() >= vmin * (1 - 1e-12)   # stopped short of the minimum, above it
            if full is not None:
                assert r.iterations < full
        else:
            assert r.residual < 1e-13             # polished to the floor as without vabove
            full = r.iterations
    s.set_configuration(*start)
    r = newton_polish(s)
    assert r.status in ("floor", "ftol") and r.iterations >= 2


def test_newton_stall_rule_stops_steps_that_change_nothing(monkeypatch):
    """Steps that are accepted but barely lower the residual (here: a solver returning a tiny
    steepest-descent step) end as "stalled" after STALL_WINDOW iterations when stall_above is
    given, and run to maxit without it."""
    import ellipslepc.relax.newton as mn
    s, start, _ = _compressed()
    monkeypatch.setattr(mn, "_solve",
                        lambda A, b, comm=None, factor=None: (1e-9 * b / abs(A.diagonal()).max(),
                                                              -1))
    s.set_configuration(*start)
    r = newton_polish(s, maxit=40, stall_above=0.0)
    assert r.status == "stalled" and r.iterations == mn.STALL_WINDOW
    s.set_configuration(*start)
    r = newton_polish(s, maxit=40)
    assert r.status == "maxit" and r.iterations == 40
    # such steps lower V by less than its round-off: floor_stall calls that the floor
    s.set_configuration(*start)
    r = newton_polish(s, maxit=40, floor_stall=True)
    assert r.status == "floor" and mn.STALL_WINDOW <= r.iterations < 40
    # a real polish is never taken for a stall above the floor scale, nor stopped above it
    # (with stall_above = 0 a polish that sits at the floor for STALL_WINDOW noisy steps is
    # "stalled" by construction; that depends on round-off)
    monkeypatch.undo()
    for kw in (dict(stall_above=1e-13), dict(floor_stall=True)):
        s.set_configuration(*start)
        r = newton_polish(s, **kw)
        assert r.status != "stalled" and r.residual < 1e-13


def _negative_eigenvalues(s):
    """Eigenvalues of M + 1e-12 max|diag M| I below zero (dense), and that matrix (CSR)."""
    import scipy.sparse as sp
    from ellipslepc.mechanics.assembly import assemble
    M = assemble(s, which=("M",))["M"]
    A = M + 1e-12 * abs(M.diagonal()).max() * sp.identity(M.shape[0], format="csr")
    return int(np.sum(np.linalg.eigvalsh(A.toarray()) < 0.0)), A


def test_kept_factorisation_refactorises_to_the_fresh_solutions(monkeypatch):
    """One Factorisation over several matrices (newton_polish convexify): the same pattern
    reuses MUMPS's analysis, a new pattern starts afresh; every solution and inertia equals a
    fresh factorisation's (and the dense count of negative eigenvalues)."""
    import scipy.sparse as sp
    import ellipslepc.relax.newton as mn
    monkeypatch.setattr(mn, "NEWTON_MUMPS_MIN_N", 0)
    pk, s = config(2)
    neg0, A = _negative_eigenvalues(s)
    b = np.sin(np.arange(A.shape[0]) + 0.5)
    scale = abs(A.diagonal()).max()
    pruned = A.tolil()
    pruned[0, A.shape[0] - 1] = pruned[A.shape[0] - 1, 0] = 1e-3 * scale   # another pattern
    mats = [A, mn._shifted(A, 0, 1e-3 * scale), mn._shifted(A, 0, 1.0 * scale),
            pruned.tocsr(), mn._shifted(pruned.tocsr(), 0, 1e-2 * scale)]
    kept = mn.Factorisation(ordering=mn.CONVEX_ORDERING)
    try:
        for B in mats:
            x, neg = mn._solve(B, b, factor=kept)
            y, neg_fresh = mn._solve(B, b)
            assert neg == neg_fresh == int(np.sum(np.linalg.eigvalsh(B.toarray()) < 0.0))
            assert np.abs(x - y).max() <= 1e-10 * np.abs(y).max()
            assert np.abs(B @ x - b).max() <= 1e-12 * scale * np.abs(x).max()
    finally:
        kept.destroy()
    assert neg0 == mn._solve(A, b)[1]


def test_convexified_newton_leaves_a_saddle_that_plain_newton_converges_onto():
    """From a random overlapping start M has ~130 negative eigenvalues.  MUMPS's LDL^T counts
    them exactly (its negative pivots); plain Newton ends near a saddle (negative eigenvalues
    left, residual far above the floor), convexify (M + tau I until no negative pivot) reaches
    a minimum at the floor, with no negative eigenvalue left."""
    import sys, os
    sys.path.insert(0, os.path.dirname(__file__))
    from conftest import random_configuration
    import ellipslepc.relax.newton as mn
    from ellipslepc.mechanics.potential import System
    from ellipslepc.relax import floor
    rng = np.random.default_rng(1)
    pos, mu, sa, box = random_configuration(rng, 200, 2, alpha=1.4, phi=1.0)
    s = System(pos, mu, sa, box)
    fire_minimize(s, maxsteps=50)
    start = (s.position.copy(), s.orientation.copy())
    neg, A = _negative_eigenvalues(s)
    assert A.shape[0] >= mn.NEWTON_MUMPS_MIN_N          # the MUMPS path, with its inertia
    assert neg > 50
    assert mn._solve(A, np.ones(A.shape[0]))[1] == neg
    plain = newton_polish(s, maxit=200)
    assert _negative_eigenvalues(s)[0] > 0 and plain.residual > 1e-6
    s.set_configuration(*start)
    cvx = newton_polish(s, maxit=200, convexify=True)
    assert cvx.residual <= 1e3 * floor(s), cvx
    assert _negative_eigenvalues(s)[0] == 0


def _stalling_polishes(monkeypatch, stalls):
    """relax's FIRE kicks and Newton polishes, recorded: the first `stalls` polishes "stall"
    at once (residual 1, no step); returns (the kicks' step caps, the polish calls)."""
    from ellipslepc.relax import driver
    from ellipslepc.relax.newton import NewtonResult
    caps, polishes = [], []
    real_fire, real_newton = driver.fire_minimize, driver.newton_polish

    def fire(*a, **k):
        if k.get("ftol_rel") == 0.0:
            caps.append(k["maxsteps"])
        return real_fire(*a, **k)

    def newton(*a, **k):
        polishes.append(1)
        if len(polishes) <= stalls:
            return NewtonResult(1.0, 1, "floor")
        return real_newton(*a, **k)
    monkeypatch.setattr(driver, "fire_minimize", fire)
    monkeypatch.setattr(driver, "newton_polish", newton)
    return caps, polishes


def test_stalled_polish_kicks_fire_in_growing_bursts(monkeypatch):
    """When the Newton polish stops above its target, relax runs FIRE for POLISH_KICKS[c] steps
    before polishing again (uncapped only after the last), and still reaches the floor."""
    from ellipslepc.relax import driver
    pk, s = config(2)
    caps, _ = _stalling_polishes(monkeypatch, len(driver.POLISH_KICKS))
    r = driver.relax(s, pk.mass, pk.inertia)
    assert caps == list(driver.POLISH_KICKS)
    assert r.converged and r.residual < 1e-13


@pytest.mark.parametrize("stalls", [4, 5])
def test_the_last_uncapped_fire_is_polished_too(monkeypatch, stalls):
    """After the last, uncapped FIRE relax polishes once more (a perturbed 2D N = 4096 tiling
    ended unpolished at a residual of 9.7e-7 there, and relax failed); when that polish stalls
    as well, relax gives up without another FIRE."""
    from ellipslepc.relax import driver
    pk, s = config(2)
    caps, polishes = _stalling_polishes(monkeypatch, stalls)
    r = driver.relax(s, pk.mass, pk.inertia, maxsteps=100_000)
    assert caps == list(driver.POLISH_KICKS) + [100_000]
    assert len(polishes) == len(driver.POLISH_KICKS) + 2
    if stalls == len(driver.POLISH_KICKS) + 1:
        assert r.converged and r.residual < 1e-13
    else:
        assert not r.converged


@pytest.mark.parametrize("drops, polishes", [
    # V keeps falling by 10 % per polish, converging at the 9th: relax goes on past the schedule
    ([0.9] * 8 + ["ok"], 9),
    # V stops falling after the last uncapped FIRE: relax gives up as before
    ([0.9, 0.9, 0.9, 0.9, 1.0], 5),
    # V falls by less than DESCENT_REL of it: give up
    ([0.9, 0.9, 0.9, 0.9, 1 - 1e-4], 5)])
def test_relax_goes_on_while_a_stalled_polish_still_descends(monkeypatch, drops, polishes):
    """Outside the protocol, after the polish that follows the last, uncapped FIRE, relax runs
    more uncapped cycles while each lowers V by DESCENT_REL at least (a perturbed tiling that
    rearranges far); the FIRE of such a cycle goes at least to the handover tolerance.  Stubs
    stand in for FIRE and Newton: every polish "stalls" at residual 1 until 'ok'."""
    from ellipslepc.relax import driver
    from ellipslepc.relax.fire import MinResult
    from ellipslepc.relax.newton import NewtonResult
    state = dict(v=1.0, polish=0)
    fire_tols = []

    class Sys:
        N = 4
        lam = np.zeros(3)

        def energy(self):
            return state["v"]

        def forces(self):
            return None

    def fire(system, mass, inertia, ftol=0.0, ftol_rel=0.0, maxsteps=0, **k):
        fire_tols.append(ftol)
        return MinResult("converged", True, 10, state["v"], 1.0, 5, 0, 0.0)

    def newton(system, **k):
        d = drops[state["polish"]]
        state["polish"] += 1
        if d == "ok":
            return NewtonResult(1e-14, 3, "ftol")
        state["v"] *= d
        return NewtonResult(1.0, 60, "maxit")
    monkeypatch.setattr(driver, "fire_minimize", fire)
    monkeypatch.setattr(driver, "newton_polish", newton)
    monkeypatch.setattr(driver, "floor", lambda s: 1e-16)
    monkeypatch.setattr(driver, "_fmean", lambda s, fr: 1e-2)
    r = driver.relax(Sys(), None, None, ftol=1e-12, escapes=0)
    assert state["polish"] == polishes
    assert r.converged == (drops[-1] == "ok")
    k = len(driver.POLISH_KICKS)
    # the first stage, the kicks and the first uncapped FIRE: three decades of the residual
    assert fire_tols[1:k + 2] == [1e-3] * (k + 1)
    # the descent cycles: FIRE's handover tolerance, ftol_rel x the mean contact force
    assert fire_tols[k + 2:] == [pytest.approx(1e-4 * 1e-2)] * (polishes - k - 2)
