"""Two-parameter continuation: the fold F1 continued in (D, T) with the minimally augmented
fold condition (exact second derivatives from CasADi) agrees with one-parameter continuations
in T at fixed D; along the fold curve a Floquet multiplier stays at 1."""
from pathlib import Path

import numpy as np
import pytest

from hybridcont import load_problem, simulate
from hybridcont.continuation import ContinuationSettings
from hybridcont.orbits import OrbitSettings, continue_orbits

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
