"""Two-parameter continuation: the fold F1 continued in (D, T) with the minimally augmented
fold condition (exact second derivatives from CasADi) agrees with one-parameter continuations
in T at fixed D; along the fold curve a Floquet multiplier stays at 1."""
from pathlib import Path

import numpy as np
import pytest

from hybridcont import load_problem, simulate
from hybridcont.core.continuation import ContinuationSettings
from hybridcont.orbits.driver import OrbitSettings, continue_orbits

ROOT = Path(__file__).resolve().parents[1]
OS = OrbitSettings(ntst=10, ncol=4, detect_pd=False, detect_ns=False)


def _f1_at(P, D):
    """F1 by one-parameter continuation in T from the non-impacting orbit at D."""
    pv = P.pvec(P.parameter_values("aluminium", {"T": "71.0ms", "D": D}))
    r = simulate(P.system, pv, P.initial_state({"Xr": "1.5mm", "Vr": "-112mm/s"}, pv), periods=300)
    st = ContinuationSettings(ds=0.05, ds_min=1e-9, ds_max=0.5, max_steps=30, direction=1)
    br = continue_orbits(P, pv, r, parameter="T", settings=st, orbit_settings=OS, bounds=(71.0, 73.0),
                         callback=lambda op, b: None)
    sn = [s for s in br.special if s.label == "SN"]
    return sn[0], br


def test_fold_curve_matches_one_parameter_runs():
    P = load_problem(ROOT / "problems" / "capsule")
    sn, br = _f1_at(P, 0.5)
    bvp = br.bvps[sn.signature_id]
    st = ContinuationSettings(ds=0.02, ds_min=1e-9, ds_max=0.1, max_steps=30, direction=1, newton_max_iter=15)
    curve = continue_orbits(P, sn.pvec, (bvp, sn.U), parameter="D", extra_parameters=["T"], active={"fold": 0.0},
                            settings=st, orbit_settings=OS, bounds=(0.5, 0.505))
    D = curve.params
    T = curve.monitor("T")
    assert D[-1] == pytest.approx(0.505) and np.all(np.diff(D) > 0)
    # multiplier 1 all along the fold curve
    for p in curve.points:
        assert np.min(np.abs(np.asarray(p.multipliers) - 1.0)) < 1e-5
    # against independent one-parameter runs at fixed D
    for Dk in (0.505,):
        ref, _ = _f1_at(P, Dk)
        Tk = np.interp(Dk, D, T)
        assert abs(Tk - ref.param) < 0.01, (Dk, Tk, ref.param)


_X0S = ({"Xr": "1mm"}, {"Xr": "2mm"}, {"Xr": "-2mm", "Vr": "-100mm/s"}, {"Xr": "1.5mm", "Vr": "-112mm/s"},
        {"Xr": "0mm"}, {"Xr": "-1mm"})


def _fold_at(P, D, T0, impacting, direction, lo, hi):
    """The fold of a one-parameter run in T at fixed D from a simulated attractor at T0: the
    front-and-back impacting one (impacting=True) or the non-impacting one; the basins are
    intertwined, so several initial states are tried."""
    pv = P.pvec(P.parameter_values("aluminium", {"T": f"{T0}ms", "D": D}))
    for x0 in _X0S:
        r = simulate(P.system, pv, P.initial_state(x0, pv), periods=300)
        s = P.summarize(r.steady, pv)
        if (s["Tc_k2"] > 0 and s["Tc_k3"] > 0) if impacting else s["Tc"] == 0:
            break
    else:
        raise AssertionError(f"no {'impacting' if impacting else 'non-impacting'} attractor at D={D}, T={T0}")
    st = ContinuationSettings(ds=0.05, ds_min=1e-9, ds_max=0.5, max_steps=150, direction=direction)
    br = continue_orbits(P, pv, r, parameter="T", settings=st, orbit_settings=OS, bounds=(lo, hi))
    sn = [s for s in br.special if s.label == "SN"]
    assert sn, (D, [(s.label, s.param) for s in br.special])
    return sn[0], br


@pytest.mark.slow
def test_both_fold_curves_at_three_duty_cycles():
    """fig7b's acceptance: F1 and F2 continued in (D, T) agree with one-parameter runs in T at
    three values of D to 0.01 ms."""
    P = load_problem(ROOT / "problems" / "capsule")
    # F1 from the non-impacting orbit below it, F2 from the front-and-back impacting orbit above it
    starts = {"F1": (71.0, False, 1), "F2": (62.0, True, -1)}
    for name, (T0, impacting, direction) in starts.items():
        lo, hi = (T0, T0 + 3.0) if direction > 0 else (T0 - 6.0, T0)
        sn, br = _fold_at(P, 0.5, T0, impacting, direction, lo, hi)
        st = ContinuationSettings(ds=0.02, ds_min=1e-9, ds_max=0.1, max_steps=80, direction=-1, newton_max_iter=15)
        curve = continue_orbits(P, sn.pvec, (br.bvps[sn.signature_id], sn.U), parameter="D", extra_parameters=["T"],
                                active={"fold": 0.0}, settings=st, orbit_settings=OS, bounds=(0.48, 0.5))
        D, T = curve.params, curve.monitor("T")
        assert D.min() == pytest.approx(0.48)
        for Dk in (0.48, 0.49, 0.495):
            order = np.argsort(D)
            Tk = float(np.interp(Dk, D[order], T[order]))
            T0k = Tk - 1.0 if direction > 0 else Tk + 5.0
            lo, hi = (T0k, Tk + 1.0) if direction > 0 else (Tk - 1.0, T0k)
            ref, _ = _fold_at(P, Dk, T0k, impacting, direction, lo, hi)
            assert abs(Tk - ref.param) < 0.01, (name, Dk, Tk, ref.param)
