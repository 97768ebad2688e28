"""A period-2 branch started from a simulation (not switched at a PD) ends where it merges.

On the clearance problem (problems/clearance, d = 0.1, A = 0.5) the start simulation at T = 9 s
lands on a period-2 orbit.  Its family lives between the two period doublings of the period-1
orbit; at both ends the period-2 family folds in T where it meets the period-1 orbit traversed
twice.  Both halves must end there as merges (BP), not as folds followed by a re-trace of the
copy shifted by one forcing period.  Truth: simulation - just inside each end the attractor has
period 2, just outside it period 1 (explore2's simulated sweep: period 1 at T = 7.8 and 9.3 s,
period 2 at every T in 7.9 .. 9.2 s).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from click.testing import CliRunner

import hybridcont as hc
from hybridcont.cli.app import main

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "problems" / "clearance" / "runs" / "continue_T.toml"


def _period(prob, T, z0, mode0):
    pv = prob.pvec(prob.parameter_values(None, {"T": T, "d": 0.1, "A": 0.5}))
    sim = hc.simulate(prob.system, pv, z0, periods=600, mode0=mode0)
    per = prob.system.periodic_mask
    Z = np.array(sim.poincare_z[-8:])[:, per]
    return 1 if np.max(np.abs(Z[1:] - Z[:-1])) < 1e-6 else 2 if np.max(np.abs(Z[2:] - Z[:-2])) < 1e-6 else 0


def test_period_two_start_ends_at_both_merges(tmp_path):
    out = tmp_path / "p2.h5"
    r = CliRunner().invoke(main, ["continue", str(RUN), "--set", "d=0.1", "--set", "A=0.5", "--out", str(out),
                                  "--no-plot", "--quiet", "--json"], catch_exceptions=False)
    js = json.loads(r.output)
    assert r.exit_code == 0
    ends = js["coverage"]["ends"]
    assert [e["reason"] for e in ends] == ["merge", "merge"], ends
    special = [(s["label"], s["param"]) for s in js["special_points"]]
    assert not [q for lab, q in special if lab == "SN"], special
    merges = sorted(q for lab, q in special if lab == "BP")
    assert len(merges) == 2 and 7.8 < merges[0] < 7.9 and 9.2 < merges[1] < 9.3, special
    prob = hc.load_problem(RUN.parents[1])
    br = hc.load_branches(out)[0]
    prof = br.profile(int(next(iter(br.profiles))))
    z0, mode0 = np.asarray(prof["segments"][0][0], float), str(prof["modes"][0])
    for T, k in ((merges[0] - 0.03, 1), (merges[0] + 0.03, 2), (merges[1] - 0.03, 2), (merges[1] + 0.03, 1)):
        assert _period(prob, T, z0, mode0) == k, (T, k)
