"""The period-doubling condition of two-parameter continuation: the BVP Jacobian with the
wrap-around condition made anti-periodic (HybridOrbitBVP.pd_jacobian) is singular exactly at a
Floquet multiplier -1.  Checked against the multipliers of the Floquet module (an independent
path: segment transfer matrices and saltation matrices), its exact gradient against finite
differences, and the PD curve in (D, T) against one-parameter runs at fixed T."""
from pathlib import Path

import numpy as np
import pytest

from hybridcont import load_problem, simulate
from hybridcont.core.continuation import ContinuationSettings
from hybridcont.orbits.floquet import floquet_multipliers
from hybridcont.orbits.driver import OrbitSettings, continue_orbits
from hybridcont.orbits.signature import SignatureProblem
from hybridcont.orbits.bvp import HybridOrbitBVP
from hybridcont.model.units import si_factor

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def orbit():
    P = load_problem(ROOT / "problems" / "capsule")
    pv = P.pvec(P.parameter_values("intestine", {"Pd": "275.8mN", "f": "18.5Hz", "D": 0.475}))
    r = simulate(P.system, pv, P.initial_state({"Xr": "1mm"}, pv), periods=300)
    bvp, U0 = HybridOrbitBVP.from_simulation(r, ntst=10, ncol=4, monitors=P.orbit_monitors)
    return P, pv, bvp, bvp.solve(U0, pv)


def test_pd_condition_locates_the_multiplier_minus_one(orbit):
    """The zero in D of the bordered PD condition (a secant iteration on Newton-solved orbits)
    is where the Floquet module's multipliers (an independent path: segment transfer matrices
    and saltation matrices) pass through -1: the PD2 of the paper's Fig. 9 (D = 0.4734)."""
    P, pv, bvp, U = orbit
    iD = P.system.parameter_names.index("D")
    params = ["D", "T"]
    fac = [si_factor(P.system.parameter(q).shown_unit) for q in params]
    sp = SignatureProblem(P, bvp, pv, params, fac, OrbitSettings(ntst=10, ncol=4))
    state = {"U": U}

    def g_at(D):
        p = pv.copy()
        p[iD] = D
        state["U"] = bvp.solve(state["U"], p)
        return sp.conditions.pd(sp.join(state["U"], p))[0], p

    D0, D1 = 0.475, 0.472
    g0, _ = g_at(D0)
    g1, _ = g_at(D1)
    assert np.sign(g0) != np.sign(g1)  # one zero between: PD2 only
    for _ in range(30):
        D2 = D1 - g1 * (D1 - D0) / (g1 - g0)
        D0, g0 = D1, g1
        g1, p = g_at(D2)
        D1 = D2
        if abs(D1 - D0) < 1e-12:
            break
    mu = floquet_multipliers(bvp, state["U"], p)
    assert np.min(np.abs(mu + 1.0)) < 1e-8
    assert D1 == pytest.approx(0.4734, abs=1e-4)


def test_pd_condition_gradient_against_finite_differences(orbit):
    P, pv, bvp, U = orbit
    params = ["D", "T"]
    fac = [si_factor(P.system.parameter(q).shown_unit) for q in params]
    sp = SignatureProblem(P, bvp, pv, params, fac, OrbitSettings(ntst=10, ncol=4))
    sp.pd_condition = True
    u = sp.join(U, pv)
    g, grad = sp.conditions.pd(u)
    rng = np.random.default_rng(3)
    for _ in range(3):
        d = rng.standard_normal(len(u))
        d /= np.linalg.norm(d)
        h = 1e-6
        fd = (sp.conditions.pd(u + h * d)[0] - sp.conditions.pd(u - h * d)[0]) / (2 * h)
        assert grad @ d == pytest.approx(fd, rel=1e-5, abs=1e-9)


def _pd_in_D(P, T_ms):
    """PD of the period-1 orbit by one-parameter continuation in D at fixed T."""
    pv = P.pvec(P.parameter_values("intestine", {"Pd": "275.8mN", "T": f"{T_ms}ms", "D": 0.48}))
    r = simulate(P.system, pv, P.initial_state({"Xr": "1mm"}, pv), periods=300)
    st = ContinuationSettings(ds=0.02, ds_min=1e-9, ds_max=0.1, max_steps=40, direction=-1)
    br = continue_orbits(P, pv, r, parameter="D", settings=st, orbit_settings=OrbitSettings(detect_ns=False),
                         bounds=(0.466, 0.48))
    pds = [s for s in br.special if s.label == "PD"]
    return pds[0], br


@pytest.mark.slow
def test_pd_curve_matches_one_parameter_runs():
    """PD2 of fig9 continued in (D, T) with {pd = 0}: a multiplier stays at -1 along the curve,
    and at two other values of T the curve agrees with the PD of a one-parameter run in D."""
    P = load_problem(ROOT / "problems" / "capsule")
    pd0, br0 = _pd_in_D(P, 1e3 / 18.5)
    pv = pd0.pvec
    st = ContinuationSettings(ds=0.01, ds_min=1e-9, ds_max=0.05, max_steps=40, direction=-1, newton_max_iter=15)
    curve = continue_orbits(P, pv, (br0.bvps[pd0.signature_id], pd0.U), parameter="D", extra_parameters=["T"], active={"pd": 0.0},
                            settings=st, orbit_settings=OrbitSettings(detect_pd=False, detect_ns=False),
                            bounds=(0.466, 0.48))
    for p in curve.points:
        assert np.min(np.abs(np.asarray(p.multipliers) + 1.0)) < 1e-6
    D, T = curve.params, curve.monitor("T")
    assert np.ptp(T) > 0.2, "the PD curve should move in T over the D range"
    for frac in (0.3, 0.8):
        Tk = float(T[0] + frac * (T[-1] - T[0]))
        ref, _ = _pd_in_D(P, Tk)
        order = np.argsort(T)
        Dk = float(np.interp(Tk, T[order], D[order]))
        assert abs(Dk - ref.param) < 1e-5, (Tk, Dk, ref.param)
