"""Hybrid periodic-orbit BVPs of the capsule: agreement with simulation, Floquet multipliers
against finite differences of the simulator's Poincare map, collocation convergence order,
and the first special points of the paper's T-continuation against an independent computation
(shooting on exact flows and COCO's hspo: GR1 72.277125, F1 72.283092, GR3 72.184012,
F3 72.123093 ms)."""
from pathlib import Path

import numpy as np
import pytest

from hybridcont import ProblemDefinitionError, load_problem, simulate
from hybridcont.core.continuation import ContinuationSettings
from hybridcont.orbits.floquet import floquet_multipliers
from hybridcont.orbits.driver import OrbitSettings, continue_orbits
from hybridcont.orbits.bvp import HybridOrbitBVP, SegmentSpec, Signature
from orbit_checks import stability_by_simulation

ROOT = Path(__file__).resolve().parents[1]
STARTS = {  # initial conditions (capsule at rest at switch-on) of the three attractors at T = 72.2 ms
    "front_back": {"Xr": "1mm"},
    "front": {"Xr": "3mm", "Vr": "-100mm/s"},
    "none": {"Xr": "1.5mm", "Vr": "-112mm/s"},
}


@pytest.fixture(scope="module")
def capsule():
    P = load_problem(ROOT / "problems" / "capsule")
    pv = P.pvec(P.parameter_values("aluminium", {"T": "72.2ms"}))
    sims = {k: simulate(P.system, pv, P.initial_state(x0, pv), periods=300) for k, x0 in STARTS.items()}
    return P, pv, sims


@pytest.mark.parametrize("which", list(STARTS))
def test_bvp_agrees_with_simulation(capsule, which):
    P, pv, sims = capsule
    r = sims[which]
    bvp, U0 = HybridOrbitBVP.from_simulation(r, ntst=20, ncol=4, monitors=P.orbit_monitors)
    n = P.system.n
    assert bvp.n_equations == bvp.n_unknowns == len(bvp.signature) * (n * (20 * 4 + 1) + 1)
    U = bvp.solve(U0, pv)
    # durations (event times) and the states at every segment end agree with the exact-flow simulation
    assert np.max(np.abs(bvp.durations(U) - bvp.durations(U0))) < 1e-8
    ends_bvp = np.array([X[-1] for X, _ in bvp.unpack(U)])
    ends_sim = np.array([X[-1] for X, _ in bvp.unpack(U0)])
    assert np.max(np.abs(ends_bvp - ends_sim)) < 1e-8
    # monitors against the simulator's own summary
    mon = bvp.monitor_values(U, pv)
    sm = P.summarize(r.steady, pv)
    assert mon["Vavg"] == pytest.approx(sm["Vavg"], abs=1e-8)
    assert mon["Tc"] == pytest.approx(sm["Tc"], abs=1e-8)


@pytest.mark.parametrize("which", list(STARTS))
def test_multipliers_against_finite_differences(capsule, which):
    P, pv, sims = capsule
    r = sims[which]
    bvp, U0 = HybridOrbitBVP.from_simulation(r, ntst=20, ncol=4)
    U = bvp.solve(U0, pv)
    mu = floquet_multipliers(bvp, U, pv)
    z = r.poincare_z[-1].copy()
    idx = [P.system.state_index(s) for s in ("vm", "xr", "vr")]
    h = 1e-7
    J = np.zeros((3, 3))
    for j, k in enumerate(idx):
        zp, zm = z.copy(), z.copy()
        zp[k] += h
        zm[k] -= h
        fp = simulate(P.system, pv, zp, periods=1).poincare_z[-1][idx]
        fm = simulate(P.system, pv, zm, periods=1).poincare_z[-1][idx]
        J[:, j] = (fp - fm) / (2 * h)
    fd = np.linalg.eigvals(J)
    a = np.sort_complex(np.round(np.asarray(mu), 12))
    b = np.sort_complex(np.round(fd, 12))
    assert len(a) == len(b)
    assert np.max(np.abs(np.sort(np.abs(a)) - np.sort(np.abs(b)))) < 1e-6
    assert np.max(np.abs(np.sort(a.real) - np.sort(b.real))) < 1e-6


def test_collocation_error_order(capsule):
    """Event times of the front-contact orbit converge at the Gauss superconvergence order 2m."""
    P, pv, sims = capsule
    r = sims["front"]
    errs = []
    for ntst in (2, 4, 8):
        bvp, U0 = HybridOrbitBVP.from_simulation(r, ntst=ntst, ncol=2)
        U = bvp.solve(U0, pv)
        errs.append(np.max(np.abs(bvp.durations(U) - bvp.durations(U0))))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.3), (errs, orders)


def test_signature_mismatch_refused(capsule):
    P, pv, _ = capsule
    with pytest.raises(ProblemDefinitionError, match="leads to mode"):
        HybridOrbitBVP(P.system, Signature([SegmentSpec("NC-Vc0-ON", "drive_off"), SegmentSpec("NC-Vc0-ON", "drive_off")]))


def test_first_special_points_of_fig5():
    """From the stable non-impacting orbit at 72.0 ms, increasing T: GR1, F1, GR3, F3 in this order,
    each within 1e-6 ms of the independent values; the stability changes at F1 and F3."""
    P = load_problem(ROOT / "problems" / "capsule")
    pv = P.pvec(P.parameter_values("aluminium", {"T": "72.0ms"}))
    r = simulate(P.system, pv, P.initial_state({"Xr": "1.5mm", "Vr": "-112mm/s"}, pv), periods=300)
    st = ContinuationSettings(ds=0.05, ds_min=1e-9, ds_max=0.5, max_steps=60, direction=1)
    seen = []

    def stop_after_f3(op, br):
        seen.append(op)

    br = continue_orbits(P, pv, r, parameter="T", settings=st, orbit_settings=OrbitSettings(ntst=10, ncol=4),
                         bounds=(72.0, 72.3), callback=stop_after_f3)
    expected = [("GR", 72.277125), ("SN", 72.283092), ("GR", 72.184012), ("SN", 72.123093)]
    found = []
    for lab, ref in expected:
        cands = [s for s in br.special if s.label == lab and abs(s.param - ref) < 1e-6]
        assert cands, (lab, ref, [(s.label, s.param) for s in br.special])
        found.append(cands[0])
    # in the paper's order along the branch (other mode-sequence changes may lie between)
    assert [s.index for s in found] == sorted(s.index for s in found)
    f1, f3 = found[1].index, found[3].index
    # stable before F1, unstable between F1 and F3, stable after F3
    assert all(p.stable for p in br.points[: f1 - 1])
    assert not any(p.stable for p in br.points[f1 + 2: f3 - 1])
    assert br.points[f3 + 2].stable


def test_stability_agrees_with_simulation():
    """On the branch from 72.0 ms: stable points stay on their orbit under simulation, unstable
    points (between F1 and F3) leave it."""
    P = load_problem(ROOT / "problems" / "capsule")
    pv = P.pvec(P.parameter_values("aluminium", {"T": "72.0ms"}))
    r = simulate(P.system, pv, P.initial_state({"Xr": "1.5mm", "Vr": "-112mm/s"}, pv), periods=300)
    st = ContinuationSettings(ds=0.05, ds_min=1e-9, ds_max=0.5, max_steps=40, direction=1)
    kept = []
    br = continue_orbits(P, pv, r, parameter="T", settings=st,
                         orbit_settings=OrbitSettings(ntst=10, ncol=4, profile_every=1), bounds=(72.0, 72.3),
                         callback=lambda op, b: kept.append((op, b.bvps[op.signature_id])))
    checked = stability_by_simulation(P, kept[1::3], periods=200)
    assert checked[True] >= 2 and checked[False] >= 2, checked
