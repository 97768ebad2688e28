"""A contact phase with a continuous (soft) force that vanishes at a grazing.

The penetration is quadratic in the contact's duration, so the old sequence's BVP folds exactly at
the grazing (its fold test is located at the same point as the grazing test).  The restart must
continue the branch the way it came, drop that fold, and must not take the grazing of the guard
that ends the segment before the contact for a grazing inside that segment (no second contact is
inserted there).  Truths: the segment's guard from the BVP's own profile; on the clearance problem
(problems/clearance) explore2's fixed points of the simulated one-period map, which are continuous
and monotone in T through both grazings with the contact gone beyond (no fold), and a simulation
of one period from the stored orbits there.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main
from hybridcont.orbits import neighbours
from hybridcont.orbits.bvp import HybridOrbitBVP
from hybridcont.simulation.simulator import SimulationOptions, simulate

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "problems" / "clearance" / "runs" / "continue_T.toml"


def _soft_stop_orbit(T):
    from test_restarts import soft_stop

    P = soft_stop()
    pv = np.array([0.1, 10.0, 0.5, 0.3, T])
    res = simulate(P.system, pv, [0.1, 0.0, 0.0], periods=400, mode0="free",
                   options=SimulationOptions(stop_at_steady=True, min_periods=5, steady_tol=1e-12))
    bvp, U0 = HybridOrbitBVP.from_simulation(res, ntst=10, ncol=4)
    return P, pv, bvp, bvp.solve(U0, pv)


def test_no_grazing_inside_a_segment_whose_own_exit_rises_to_its_end():
    """README soft stop.  At T = 9.87 s (one contact per period, entered after the section) the
    first segment, free, ends on its own exit 'hit', whose guard x - g rises up to that end: no
    grazing inside it (None, so no contact is inserted there).  At T = 10 s (no contact) the
    guard has an interior maximum below zero: that is where it comes closest to firing."""
    P, pv, bvp, U = _soft_stop_orbit(9.87)
    assert bvp.signature.describe() == "free --hit | contact --hit | free --period"
    X = bvp.states_at(U, 0, np.linspace(0.0, 1.0, 401))
    assert np.all(np.diff(X[-40:, 0]) > 0) and np.argmax(X[:, 0]) == 400  # x rises up to the contact
    assert neighbours._grazing_time(P.system, bvp, U, pv, 0, "hit") is None
    P, pv, bvp, U = _soft_stop_orbit(10.0)
    assert bvp.signature.describe() == "free --period"
    X = bvp.states_at(U, 0, np.linspace(0.0, 1.0, 4001))
    j = int(np.argmax(X[:, 0]))
    assert 0 < j < 4000
    assert neighbours._grazing_time(P.system, bvp, U, pv, 0, "hit") == pytest.approx(j / 4000, abs=1e-3)


def _continued(tmp_path, *sets):
    out = tmp_path / "clearance.h5"
    args = ["continue", str(RUN), "--out", str(out), "--no-plot", "--quiet", "--json"]
    for s in sets:
        args += ["--set", s]
    r = CliRunner().invoke(main, args, catch_exceptions=False)
    return r.exit_code, json.loads(r.output)


@pytest.mark.slow
@pytest.mark.parametrize("sets, T_graze, beyond", [
    (("d=0.05",), 5.48381062, [(5.4839, (-0.931725, 0.515024)), (5.49, (-0.928216, 0.500917))]),
    (("d=0.1", "A=0.15"), 5.7412827, [(5.7414, (-0.587996, 0.954322)), (5.75, (-0.597148, 0.937128))]),
], ids=["d=0.05", "d=0.1,A=0.15"])
def test_soft_contact_vanishing_on_an_unstable_branch_goes_on_without_a_fold(tmp_path, sets, T_graze, beyond):
    code, js = _continued(tmp_path, *sets)
    assert code == 0 and js["coverage"]["fraction"] > 0.999999
    special = [(s["label"], s["param"]) for s in js["special_points"]]
    assert any(lab == "GR" and abs(q - T_graze) < 1e-6 for lab, q in special), special
    assert not any(lab == "SN" and abs(q - T_graze) < 1e-4 for lab, q in special), special
    # beyond the grazing the branch is the orbit without that contact (three segments), a real
    # orbit: one period simulated from each stored orbit there comes back to it, with x and v at
    # the section next to explore2's fixed points of the simulated map at T_graze + 1e-4 .. 1e-2
    import hybridcont as hc

    br = hc.load_branches(tmp_path / "clearance.h5")[0]
    prob = hc.load_problem(RUN.parents[1])
    per = prob.system.periodic_mask
    checked = 0
    for idx in br.profiles:
        i = int(idx)
        prof = br.profile(i)
        if not (T_graze - 1e-7 < br.param[i] < beyond[-1][0] + 0.2 and len(prof["modes"]) == 3):
            continue
        z0 = np.asarray(prof["segments"][0][0], float)
        pv = np.asarray(prof["parameters"], float)
        sim = hc.simulate(prob.system, pv, z0, periods=1, mode0=str(prof["modes"][0]))
        assert np.max(np.abs(sim.poincare_z[-1][per] - z0[per])) < 1e-6, br.param[i]
        T_near, (x, v) = min(beyond, key=lambda b: abs(b[0] - br.param[i]))
        if abs(T_near - br.param[i]) < 2e-3:
            assert z0[:2] == pytest.approx([x, v], abs=2e-2)
        checked += 1
    assert checked >= 1


def test_a_point_with_a_segment_run_backwards_is_refused():
    """The driver never records a point whose segment has a negative duration beyond rounding
    (1e-9 of the period, as the HDF5 reader allows): such a BVP solution is no orbit of the
    system.  Rounding-level negatives (a segment stored at zero at an MS point) pass."""
    from types import SimpleNamespace

    from hybridcont.orbits.driver import _negative_duration
    from hybridcont.orbits.signature import OrbitSettings, SignatureProblem

    P, pv, bvp, U = _soft_stop_orbit(9.87)
    sp = SignatureProblem(P, bvp, pv, ["T"], [1.0], OrbitSettings(ntst=10, ncol=4))
    sp.set_reference(U, pv)
    k = int(bvp.offsets[1]) + bvp.colls[1].nx  # the contact's duration
    period = float(np.sum(bvp.durations(U)))
    for dur, refused in ((-1e-6 * period, True), (-1e-13 * period, False), (0.3, False)):
        V = U.copy()
        V[k] = dur
        why = _negative_duration(sp, SimpleNamespace(u=sp.join(V, pv)))
        assert (why is not None) is refused, (dur, why)
        if refused:
            assert "segment 1 (contact)" in why
