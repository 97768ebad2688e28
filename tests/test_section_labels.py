"""An event that moves across the Poincare section is no grazing.

problems/clearance at d = 0.1: three of the grazing tests that fire along the branch do so because
a contact's entry or exit passes the section s = T (a segment of zero length next to the section),
not because a guard touches zero.  They are reported MS ("moves across the Poincare section").
Truth: three periods simulated from the point's orbit with T moved to either side read the same
events over two periods from mid-period to mid-period (the sequence from the section is only
rotated), while across a true grazing the events change.
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
from click.testing import CliRunner

import hybridcont as hc
from hybridcont.cli.app import main

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "problems" / "clearance" / "runs" / "continue_T.toml"


def _events(prob, T, z0, mode0):
    pv = prob.pvec(prob.parameter_values(None, {"T": T, "d": 0.1}))
    sim = hc.simulate(prob.system, pv, z0, periods=3, mode0=mode0)
    # the events in two periods counted from mid-period to mid-period (away from the section,
    # where the event that moves across it may fall on either side of a window's edge)
    return Counter(s.exit for s in sim.segments if 0.5 * T <= s.t1 < 2.5 * T and s.duration > 1e-9)


def test_events_across_the_section_are_not_grazings(tmp_path):
    out = tmp_path / "cl.h5"
    r = CliRunner().invoke(main, ["continue", str(RUN), "--set", "d=0.1", "--out", str(out), "--no-plot", "--quiet",
                                  "--json"], catch_exceptions=False)
    assert r.exit_code == 0
    sp = json.loads(r.output)["special_points"]
    across = [s for s in sp if s["label"] == "MS" and "Poincare section" in s["info"]]
    grazings = [s for s in sp if s["label"] == "GR"]
    assert len(across) == 3 and len(grazings) == 3, [(s["label"], s["param"], s["info"]) for s in sp]
    prob = hc.load_problem(RUN.parents[1])
    br = hc.load_branches(out)[0]
    for s in across + grazings[-1:]:
        prof = br.profile(s["index"])
        z0, mode0 = np.asarray(prof["segments"][0][0], float), str(prof["modes"][0])
        below, above = (_events(prob, s["param"] + d, z0, mode0) for d in (-2e-3, 2e-3))
        if s["label"] == "MS":
            assert below == above, (s["param"], below, above)
        else:
            assert below != above, (s["param"], below, above)
