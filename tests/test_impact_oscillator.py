"""The second reference problem: the forced linear oscillator with a rigid stop.

``problems/impact_oscillator`` is Example 15.2 of Dankowicz & Schilder, "Recipes
for Continuation" (COCO's hspo demo ``impact``): x1' = x2, x2' = A cos(x3) - c x2
- k x1, x3' = w; impact at x1 = d with x2 -> -e x2; phase reset x3 -> x3 - 2 pi at
x3 = pi; k = 1, c = 0.1, w = 1, d = 1, e = 0.8.  It exercises what the capsule does
not: a non-identity reset (the impact), and a non-affine mode (cos x3), i.e. the
simulator's general DOP853 path and the variational path of the Floquet module.

Independent truths used here:

* an event-driven scipy ``solve_ivp`` run (event times);
* finite differences of the simulator's Poincare map (Floquet multipliers);
* the closed form of the period-one impacting orbits: the flow is linear, so with
  the pre-impact velocity v the orbit through (d, -e v) at the impact must satisfy
  (I - Phi) zp = (d, v) - Phi (d, -e v) (Phi = exp(T [[0, 1], [-k, -c]]), T = 2 pi / w,
  zp the particular solution at the impact), and |(zp_1, zp_2 / w)| = A / sqrt(D),
  D = (k - w^2)^2 + (c w)^2.  Hence A(v) = sqrt(D) |alpha + beta v| (linear in v
  inside the norm): A(0) = sqrt(D) d (grazing: 0.1 here), and the fold is the
  minimum of A(v), A = 0.0999707536283 at v = 0.00411153;
* the non-impacting orbit (w = k = 1): x1 = (A / c) sin(x3), multipliers of
  modulus exp(-c T / 2); the grazing curve A = d sqrt(D(w)).

The fast tier takes about 15 s; the full (w, A) grazing curve and the
demonstration of the restart-direction bug of orbits.py are ``slow``.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

from hybridcont.core.continuation import ContinuationSettings, Event
from hybridcont.orbits.floquet import floquet_multipliers, monodromy
from hybridcont.orbits.driver import OrbitSettings, continue_orbits
from hybridcont.orbits.bvp import HybridOrbitBVP
from hybridcont.model.problem import load_problem, read_toml
from hybridcont.simulation.simulator import SimulationOptions, simulate

PROBLEM = Path(__file__).resolve().parents[1] / "problems" / "impact_oscillator"
PI = math.pi
# a state at the Poincare section (x3 = -pi) close to the A = 1 impacting orbit
Z_NEAR = [-0.98095516, -0.29070974, -PI]
A_GRAZE = 0.1


# --------------------------------------------------------------------------
# closed forms
# --------------------------------------------------------------------------
def _D(k, c, w):
    return (k - w * w) ** 2 + (c * w) ** 2


def impacting_line(k=1.0, c=0.1, w=1.0, d=1.0, e=0.8):
    """(alpha, beta, sqrt(D)): period-one impacting orbits have A(v) = sqrt(D) |alpha + beta v|."""
    T = 2 * PI / w
    Phi = sla.expm(np.array([[0.0, 1.0], [-k, -c]]) * T)
    I2 = np.eye(2)
    W = np.diag([1.0, 1.0 / w])
    alpha = W @ np.linalg.solve(I2 - Phi, np.array([d, 0.0]) - Phi @ np.array([d, 0.0]))
    beta = W @ np.linalg.solve(I2 - Phi, np.array([0.0, 1.0]) - Phi @ np.array([0.0, -e]))
    return alpha, beta, math.sqrt(_D(k, c, w))


def A_of_impact_velocity(v, **kw):
    alpha, beta, sD = impacting_line(**kw)
    return sD * np.linalg.norm(alpha + beta * v)


def fold_closed_form(**kw):
    """(A, v) at the fold of the impacting branch: the minimum of A(v)."""
    alpha, beta, sD = impacting_line(**kw)
    v = -float(alpha @ beta) / float(beta @ beta)
    return sD * math.sqrt(float(alpha @ alpha) - float(alpha @ beta) ** 2 / float(beta @ beta)), v


def grazing_amplitude(w, k=1.0, c=0.1, d=1.0):
    return d * np.sqrt(_D(k, c, np.asarray(w, float)))


# --------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def P():
    return load_problem(PROBLEM)


@pytest.fixture(scope="module")
def pv(P):
    return P.pvec(P.parameter_values("recipes"))


@pytest.fixture(scope="module")
def sim(P, pv):
    """Simulated impacting orbit at A = 1 (steady to 1e-12 at the section)."""
    return simulate(P.system, pv, Z_NEAR, periods=100,
                    options=SimulationOptions(stop_at_steady=True, min_periods=3, steady_tol=1e-12))


@pytest.fixture(scope="module")
def orbit(P, pv, sim):
    bvp, U0 = HybridOrbitBVP.from_simulation(sim, ntst=10, ncol=4, monitors=P.orbit_monitors)
    return bvp, U0, bvp.solve(U0, pv)


def _settings_A(**kw):
    base = dict(ds=0.05, ds_max=0.2, max_steps=300, direction=-1)
    base.update(kw)
    return ContinuationSettings(**base)


@pytest.fixture(scope="module")
def branch_A(P, pv, orbit):
    """The one-parameter continuation in A from 1 down to 0.01 (PD/NS detection off:
    the multipliers of every trial point of every location cost 0.3 s each)."""
    bvp, _, U = orbit
    t0 = time.perf_counter()
    br = continue_orbits(P, pv, (bvp, U), parameter="A", settings=_settings_A(),
                         orbit_settings=OrbitSettings(ntst=10, ncol=4, detect_pd=False, detect_ns=False),
                         bounds=(0.01, 1.0), events=[Event("VZ", "v_post", 0.0)])
    br.wall_time = time.perf_counter() - t0
    return br


# --------------------------------------------------------------------------
# the problem definition
# --------------------------------------------------------------------------
def test_problem_definition(P, pv):
    S = P.system
    assert S.state_names == ["x1", "x2", "x3"]
    assert P.parameter_values("recipes") == dict(k=1.0, c=0.1, A=1.0, w=1.0, d=1.0, e=0.8)
    assert not S.is_affine("free")  # cos(x3): the general integration / variational paths
    exits = {ex.name: ex for ex in S.mode("free").exits}
    assert set(exits) == {"impact", "phase"} and S.poincare == "phase"
    z = np.array([1.0, 0.5, 0.3])
    k_imp = [ex.name for ex in S.mode("free").exits].index("impact")
    k_ph = [ex.name for ex in S.mode("free").exits].index("phase")
    assert np.allclose(np.array(S.reset_function("free", k_imp)(z, pv)).ravel(), [1.0, -0.4, 0.3], atol=1e-15)
    assert np.allclose(np.array(S.reset_function("free", k_ph)(z, pv)).ravel(), [1.0, 0.5, 0.3 - 2 * PI], atol=1e-15)
    assert abs(float(S.period_function()(pv)) - 2 * PI) < 1e-15


# --------------------------------------------------------------------------
# (1) simulation against an independent event-driven solve_ivp run
# --------------------------------------------------------------------------
def _reference_events(p, z0, t_end):
    A, c, k, w, d, e = (p[n] for n in ("A", "c", "k", "w", "d", "e"))

    def rhs(t, z):
        return [z[1], A * math.cos(z[2]) - c * z[1] - k * z[0], w]

    def wall(t, z):
        return z[0] - d

    def phase(t, z):
        return z[2] - PI

    for ev in (wall, phase):
        ev.terminal, ev.direction = True, 1
    t, z, events = 0.0, np.array(z0, float), []
    while t < t_end:
        sol = solve_ivp(rhs, (t, t_end), z, method="DOP853", rtol=1e-13, atol=1e-15, events=[wall, phase])
        hits = [(sol.t_events[i][0], i) for i in range(2) if len(sol.t_events[i]) and sol.t_events[i][0] > t]
        if not hits:
            break
        t, i = min(hits)
        z = sol.y_events[i][0].copy()
        if i == 0:
            z[1] = -e * z[1]
        else:
            z[2] -= 2 * PI
        events.append((t, "impact" if i == 0 else "phase"))
    return events


def test_simulation_matches_solve_ivp_event_times(P, pv):
    z0 = [0.0, 0.0, -PI]  # a transient: several impacts before the orbit settles
    t_end = 10 * PI
    r = simulate(P.system, pv, z0, t_end=t_end)
    ref = _reference_events(P.parameter_values("recipes"), z0, t_end)
    got = [(ev[0], ev[2]) for ev in r.events]
    assert sum(1 for _, nm in ref if nm == "impact") >= 4
    assert [nm for _, nm in got] == [nm for _, nm in ref]
    assert max(abs(a[0] - b[0]) for a, b in zip(got, ref)) < 1e-8


def test_simulated_steady_orbit_is_period_one_impacting(P, pv, sim):
    st = sim.steady
    assert st is not None and st.k == 1 and st.error < 1e-11
    assert [(s.mode, s.exit) for s in st.segments] == [("free", "impact"), ("free", "phase")]
    assert abs(st.period - 2 * PI) < 1e-12
    # the closed form: the orbit's pre-impact velocity v gives A(v) = 1
    v = st.segments[0].z1[1]
    assert abs(A_of_impact_velocity(v) - 1.0) < 1e-9


# --------------------------------------------------------------------------
# (2) BVP from simulation, Floquet multipliers against the Poincare map
# --------------------------------------------------------------------------
def test_bvp_from_simulation_agrees_with_simulation(P, pv, sim, orbit):
    bvp, U0, U = orbit
    assert np.max(np.abs(bvp.residual(U, pv))) < 1e-10
    # durations and the states at the mesh points (where Gauss collocation is superconvergent)
    assert np.max(np.abs(bvp.durations(U) - bvp.durations(U0))) < 1e-8
    for c, (X, _), (X0, _) in zip(bvp.colls, bvp.unpack(U), bvp.unpack(U0)):
        mesh = np.arange(0, c.npts, c.ncol)
        assert np.max(np.abs(X[mesh] - X0[mesh])) < 1e-8
    mons = bvp.monitor_values(U, pv)
    seg = sim.steady.segments[0]
    assert abs(mons["v_post"] - (-0.8 * seg.z1[1])) < 1e-8
    assert abs(mons["v_impact"] - seg.z1[1]) < 1e-8
    assert abs(mons["x1_max"] - 1.0) < 1e-12 and abs(mons["period"] - 2 * PI) < 1e-10
    # every basis value, on a mesh fine enough for the interior collocation error
    bvp40, V0 = HybridOrbitBVP.from_simulation(sim, ntst=40, ncol=4, monitors=P.orbit_monitors)
    V = bvp40.solve(V0, pv)
    assert np.max(np.abs(V - V0)) < 1e-8


def _poincare_map(P, pv, x):
    r = simulate(P.system, pv, [x[0], x[1], -PI], periods=1, mode0="free")
    return r.poincare_z[-1][:2]


def test_monitor_gradients_match_finite_differences(P, pv, orbit):
    """dM/dU and dM/dp of the orbit monitors (built when first asked, apart from the values that
    every evaluation carries) against central differences of the monitor values at the orbit."""
    bvp, _, U = orbit
    m, mU, mp = bvp.monitors(U, pv)
    assert np.allclose(m, [bvp.monitor_values(U, pv)[k] for k in bvp.monitor_names], rtol=0, atol=0)

    def central(f, x, j):  # central difference of the monitor values along coordinate j of x
        h = 1e-6 * (1.0 + abs(x[j]))
        up, dn = x.copy(), x.copy()
        up[j] += h
        dn[j] -= h
        return (np.array(list(f(up).values())) - np.array(list(f(dn).values()))) / (2 * h)

    rng = np.random.default_rng(2)
    for j in list(rng.choice(bvp.n_unknowns, 12, replace=False)) + [int(bvp.offsets[1]) - 1]:  # incl. a duration
        assert np.allclose(mU[:, j], central(lambda V: bvp.monitor_values(V, pv), U, j), rtol=1e-6, atol=1e-7)
    for i in range(len(pv)):
        assert np.allclose(mp[:, i], central(lambda q: bvp.monitor_values(U, q), pv, i), rtol=1e-6, atol=1e-7)
    assert np.any(mU != 0)


def test_floquet_multipliers_match_poincare_map_differences(P, pv, sim, orbit):
    bvp, _, U = orbit
    M = monodromy(bvp, U, pv)
    x = sim.steady.z_start[:2]
    h = 1e-5
    DP = np.empty((2, 2))
    for j in range(2):
        dx = np.zeros(2)
        dx[j] = h
        DP[:, j] = (_poincare_map(P, pv, x + dx) - _poincare_map(P, pv, x - dx)) / (2 * h)
    # perturbations within the section stay in it: M restricted to (x1, x2) is the Poincare map's Jacobian
    assert np.max(np.abs(M[:2, :2] - DP)) < 1e-6
    assert np.max(np.abs(M[2, :2])) < 1e-10
    mu = floquet_multipliers(bvp, U, pv)
    ref = np.linalg.eigvals(DP)
    assert len(mu) == 2
    assert np.max(np.abs(np.sort_complex(mu) - np.sort_complex(ref))) < 1e-6
    assert np.all(np.abs(mu) < 1)  # the A = 1 impacting orbit is stable


# --------------------------------------------------------------------------
# (3) continuation in A: fold, grazing, non-impacting orbit
# --------------------------------------------------------------------------
def _impacting_points(br):
    return [p for p in br.points if len(br.signatures[p.signature_id]) == 2]


def test_branch_A_fold_located(branch_A):
    br = branch_A
    folds = [p for p in br.special if p.label == "SN"]
    assert len(folds) == 1, [(p.label, p.param) for p in br.special]
    A_fold, v_fold = fold_closed_form()
    assert abs(A_fold - 0.0999707536283) < 1e-12
    sn = folds[0]
    print(f"\nfold: A = {sn.param:.12f} (closed form {A_fold:.12f}), v_impact = {sn.monitors['v_impact']:.9f}")
    assert abs(sn.param - A_fold) < 1e-8
    assert abs(sn.param - 0.09997) < 1e-5
    assert abs(sn.monitors["v_impact"] - v_fold) < 1e-6
    # one multiplier passes through 1 at the fold; stable before it, unstable after it
    assert np.min(np.abs(sn.multipliers - 1.0)) < 1e-4
    before = [p for p in br.points[:sn.index] if p.label is None]
    assert before and all(p.stable for p in before)
    between = [p for p in br.points[sn.index + 1:] if p.label is None and p.signature_id == sn.signature_id]
    assert all(not p.stable for p in between)


def test_branch_A_impacting_orbits_match_closed_form(branch_A):
    pts = [p for p in _impacting_points(branch_A) if p.monitors["v_impact"] > 0]
    assert len(pts) >= 8
    dev = max(abs(p.param - A_of_impact_velocity(p.monitors["v_impact"])) for p in pts)
    assert dev < 1e-8, dev
    for p in pts:
        assert abs(p.monitors["v_post"] + 0.8 * p.monitors["v_impact"]) < 1e-12
        assert abs(p.monitors["x1_max"] - 1.0) < 1e-12


def test_branch_A_grazing_at_A_0_1(branch_A):
    br = branch_A
    first_gr = next(p for p in br.special if p.label == "GR")
    sn = next(p for p in br.special if p.label == "SN")
    # the user event v_post = 0 falls on the same point as GR; when GR is located first on the
    # step its restart ends the run before VZ is recorded (see the report), so VZ is optional
    vz = [p for p in br.special if p.label == "VZ" and p.index < first_gr.index + 2]
    print(f"\ngrazing: A = {first_gr.param!r} (GR)" + (f", {vz[0].param!r} (VZ, v_post = 0)" if vz else "")
          + f"; run {br.wall_time:.1f} s, {len(br.points)} points")
    assert sn.index < first_gr.index  # in the order of the branch: fold, then grazing
    assert "grazing: impact in segment" in first_gr.info  # segment 0 (its end) or 1 (its start): same point
    for p in [first_gr] + vz:
        assert abs(p.param - A_GRAZE) < 1e-8
        assert abs(p.monitors["v_post"]) < 1e-10
        assert len(br.signatures[p.signature_id]) == 2
        # the grazing orbit is the non-impacting orbit of amplitude d: x1 = sin(x3), x2 = cos(x3)
        assert abs(p.monitors["x1_start"]) < 1e-8 and abs(p.monitors["x2_start"] + 1.0) < 1e-8
    # unstable between the fold and the grazing: the saltation matrix blows up as v_post -> 0
    assert not first_gr.stable and np.max(np.abs(first_gr.multipliers)) > 1e6


def _amplitude(bvp, U):
    """max x1 of the collocation polynomial (grid, then bounded refinement)."""
    best = -np.inf
    for i in range(bvp.S):
        tau = np.linspace(0, 1, 2001)
        x1 = bvp.states_at(U, i, tau)[:, 0]
        j = int(np.argmax(x1))
        a, b = tau[max(j - 1, 0)], tau[min(j + 1, len(tau) - 1)]
        r = minimize_scalar(lambda t: -bvp.states_at(U, i, [t])[0, 0], bounds=(a, b), method="bounded",
                            options={"xatol": 1e-12})
        best = max(best, x1[j], -r.fun)
    return best


def test_branch_A_continues_on_non_impacting_orbit_to_0_01(branch_A):
    br = branch_A
    assert br.status == 1, br.message
    last = br.points[-1]
    assert last.label == "EP" and abs(last.param - 0.01) < 1e-12
    sid = last.signature_id
    assert [s.exit for s in br.signatures[sid]] == ["phase"]  # one segment: no impact
    piece = [p for p in br.points if p.signature_id == sid]
    assert min(p.param for p in piece) < 0.0100001 and max(p.param for p in piece) > 0.0999
    T = 2 * PI
    for p in piece:
        A = p.param
        # x1 = 10 A sin(x3): at the section (x3 = -pi) the state is (0, -10 A)
        # (collocation error: one segment over a whole period with ntst = 10, about 2e-8 relative in x1)
        assert abs(p.monitors["x2_start"] + 10 * A) < 1e-8 * max(1.0, 10 * A)
        assert abs(p.monitors["x1_start"]) < 1e-7 * 10 * A
        assert p.monitors["v_post"] == 0.0 and p.monitors["x1_max"] <= 1.0 + 1e-9
        assert p.stable and np.max(np.abs(np.abs(p.multipliers) - math.exp(-0.1 * T / 2))) < 1e-8
    # the amplitude A / sqrt((k - w^2)^2 + (c w)^2) = 10 A, from the collocation polynomial
    bvp = br.bvps[sid]
    amp = _amplitude(bvp, last.U)
    assert abs(amp - 10 * last.param) < 1e-6 * 10 * last.param


# --------------------------------------------------------------------------
# (4) the grazing orbit continued in (w, A)
# --------------------------------------------------------------------------
def _grazing_curve(P, branch_A, direction, w_bounds, max_steps=200):
    gr = next(p for p in branch_A.special if p.label == "GR")  # the first: the grazing impacting orbit
    bvp = branch_A.bvps[gr.signature_id]
    return continue_orbits(P, gr.pvec, (bvp, gr.U), parameter="w", extra_parameters=("A",),
                           active={"v_post": 0.0},
                           settings=ContinuationSettings(ds=0.05, ds_max=0.1, max_steps=max_steps, direction=direction),
                           orbit_settings=OrbitSettings(ntst=10, ncol=4, check_validity=False, detect_pd=False,
                                                        detect_ns=False),
                           bounds=w_bounds)


def _check_grazing_curve(br):
    w = br.params
    A = br.monitor("A")
    dev = A - grazing_amplitude(w)
    assert np.max(np.abs(br.monitor("v_post"))) < 1e-10
    assert np.max(np.abs(br.monitor("x1_max") - 1.0)) < 1e-12
    return float(np.max(np.abs(dev)))


def test_grazing_curve_near_w_1(P, branch_A):
    br = _grazing_curve(P, branch_A, +1, (0.9, 1.1), max_steps=4)
    assert len(br.points) >= 4 and br.params[-1] > 1.03
    assert _check_grazing_curve(br) < 1e-8


@pytest.mark.slow
def test_grazing_curve_w_0_2_to_1_41(P, branch_A):
    t0 = time.perf_counter()
    down = _grazing_curve(P, branch_A, -1, (0.2, 1.1))
    up = _grazing_curve(P, branch_A, +1, (0.9, 1.41))
    wall = time.perf_counter() - t0
    for br in (down, up):
        assert br.status == 1, br.message
    assert abs(down.params[-1] - 0.2) < 1e-12 and abs(up.params[-1] - 1.41) < 1e-12
    dev = max(_check_grazing_curve(down), _check_grazing_curve(up))
    print(f"\ngrazing curve: {len(down.points) + len(up.points)} points, max |A - sqrt((1-w^2)^2 + (0.1 w)^2)| = "
          f"{dev:.3g}, {wall:.1f} s")
    assert dev < 1e-8


# --------------------------------------------------------------------------
# the restart after the grazing: the branch turns back there (the impacting and the
# non-impacting orbits both live on A <= 0.1); one restart, no spurious points
# --------------------------------------------------------------------------
@pytest.mark.slow
def test_branch_A_single_grazing_restart(P, pv, sim):
    ntst = 20
    bvp, U0 = HybridOrbitBVP.from_simulation(sim, ntst=ntst, ncol=4, monitors=P.orbit_monitors)
    U = bvp.solve(U0, pv)
    br = continue_orbits(P, pv, (bvp, U), parameter="A", settings=_settings_A(),
                         orbit_settings=OrbitSettings(ntst=ntst, ncol=4, detect_pd=False, detect_ns=False),
                         bounds=(0.01, 1.0))
    labels = [p.label for p in br.special]
    assert labels == ["SN", "GR", "EP"], [(p.label, p.param) for p in br.special]
    assert len(br.signatures) == 2
    assert abs(br.points[-1].param - 0.01) < 1e-12
    assert all(p.monitors["x1_max"] <= 1.0 + 1e-9 for p in br.points)


# --------------------------------------------------------------------------
# run files
# --------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["continue_A", "grazing_wA"])
def test_run_files_are_consistent(P, name):
    from hybridcont.runs.runfile import load_run

    run = load_run(PROBLEM / "runs" / f"{name}.toml")  # checks the allowed keys
    assert (PROBLEM / "runs" / run["problem"]).resolve() == PROBLEM and run["set"] in P.parameter_sets
    cont = run["continuation"]
    names = P.system.parameter_names
    assert cont["parameter"] in names
    for q in list(run.get("fixed", {})) + list(cont.get("extra_parameters", [])):
        assert q in names
    lo, hi = cont["range"]
    assert lo < hi
    mons = {"v_post", "v_impact", "x1_max", "x1_start", "x2_start", "period"} | set(names)
    used = set(cont.get("active", {})) | {ev["monitor"] for ev in run.get("monitors", {}).get("events", [])}
    used |= set(run.get("plot", {}).get("y", []))
    assert used <= mons
    assert run["out"].endswith(".h5")
    if "file" in run.get("start", {}):  # the grazing run starts from the one-parameter run's output
        assert run["start"]["file"] == load_run(PROBLEM / "runs" / "continue_A.toml")["out"]


# ----------------------------------------------------------------------------
# (5) the generic grazing condition {graze:<exit> = 0} on the non-impacting orbit
# ----------------------------------------------------------------------------
def test_generic_grazing_condition_follows_the_exact_grazing_curve(P):
    """The non-impacting orbit held at tangency with the stop (largest value of the impact guard
    over the orbit = 0, exact gradient by the envelope theorem) and continued in (w, A) lies on
    the closed-form grazing curve A = d sqrt((k - w^2)^2 + (c w)^2)."""
    from hybridcont.orbits.signature import SignatureProblem
    from hybridcont.model.units import si_factor

    pv = P.pvec(P.parameter_values("recipes", {"A": 0.05, "w": 1.2}))
    z0 = [0.0, 0.0, -PI]
    sim = simulate(P.system, pv, z0, periods=200, options=SimulationOptions(stop_at_steady=True, steady_tol=1e-12))
    bvp, U0 = HybridOrbitBVP.from_simulation(sim, ntst=10, ncol=4, monitors=P.orbit_monitors)
    U = bvp.solve(U0, pv)
    assert len(bvp.signature) == 1  # non-impacting
    # the exact gradient of the condition against central differences
    params = ["w", "A"]
    fac = [si_factor(P.system.parameter(q).shown_unit) for q in params]
    sp = SignatureProblem(P, bvp, pv, params, fac, OrbitSettings(ntst=10, ncol=4))
    u = sp.join(U, pv)
    val, grad = sp.conditions.graze(u, "impact")
    amp = 0.05 / math.sqrt(_D(1.0, 0.1, 1.2))
    assert val == pytest.approx(amp - 1.0, abs=1e-7)  # max x1 - d (collocation error 2.5e-8 at ntst = 10)
    rng = np.random.default_rng(5)
    for _ in range(3):
        dv = rng.standard_normal(len(u))
        dv /= np.linalg.norm(dv)
        h = 1e-6
        fd = (sp.conditions.graze(u + h * dv, "impact")[0] - sp.conditions.graze(u - h * dv, "impact")[0]) / (2 * h)
        assert grad @ dv == pytest.approx(fd, rel=1e-5, abs=1e-8)
    # the curve: A is corrected onto the grazing at w = 1.2, then followed up to w = 1.5
    st = ContinuationSettings(ds=0.02, ds_max=0.05, max_steps=60, direction=1)
    curve = continue_orbits(P, pv, (bvp, U), parameter="w", extra_parameters=["A"], active={"graze:impact": 0.0},
                            settings=st, orbit_settings=OrbitSettings(ntst=10, ncol=4, detect_pd=False,
                                                                      detect_ns=False), bounds=(1.2, 1.5))
    w = curve.params
    A = curve.monitor("A")
    assert w[-1] == pytest.approx(1.5) and len(w) > 5
    assert np.max(np.abs(A - grazing_amplitude(w))) < 1e-6
