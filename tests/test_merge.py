"""Where a period-2m branch merges with the period-m orbit (the PD of that orbit): the merge test
of :mod:`hybridcont.orbits.switching` ends the branch there with BP, never SN, at the PD value, and
the branch does not go on along its own copy shifted by m forcing periods.

Independent truths: the PD of the period-1 orbit computed on the period-1 branch (another BVP, a
multiplier through -1), the period a simulation settles to on both sides of the merge, and the
stored points themselves (no two far apart along the branch are the same orbit).  Repros from the
BOARD (explore2 19:14 and 19:38, lead 19:45)."""
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import hybridcont as hc
from hybridcont.cli.app import main

ROOT = Path(__file__).resolve().parents[1]
CLEARANCE = ROOT / "problems" / "clearance"
CAPSULE = ROOT / "problems" / "capsule"


def continued(run_file, out, *sets):
    args = ["continue", str(run_file), "--out", str(out), "--no-plot", "--quiet", "--json"]
    for s in sets:
        args += ["--set", s]
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    return s.get("branches", [s]), {b.name: b for b in hc.load_branches(out)}


def labelled(summary, label):
    return sorted(p["param"] for p in summary["special_points"] if p["label"] == label)


def no_retrace(branch, skip=3, tol=1e-6):
    """No two points more than ``skip`` apart along the branch are the same orbit (the parameter
    and every monitor equal to ``tol`` relative: the monitors do not see a shift of the phase)."""
    names = sorted(branch.monitors)
    X = np.column_stack([branch.param] + [np.asarray(branch[n], float) for n in names])
    X = X / (1.0 + np.max(np.abs(X), axis=0))
    for i in range(len(X)):
        d = np.max(np.abs(X[i + skip + 1:] - X[i]), axis=1) if i + skip + 1 < len(X) else np.array([np.inf])
        assert np.min(d) > tol, f"point {i} (at {branch.param[i]:.9g}) is traced again at point " \
                                f"{i + skip + 1 + int(np.argmin(d))}"


def settled_period(prob, branch, q, kmax=4):
    """Period (in forcing periods) of the attractor a simulation at ``q`` reaches from the stored
    orbit nearest to it."""
    j = min(branch.profiles, key=lambda i: abs(branch.param[int(i)] - q))
    prof = branch.profile(j)
    pv = np.asarray(prof["parameters"], float)
    pv[prob.system.parameter_names.index(branch.parameter)] = q * (1e-3 if branch.unit == "ms" else 1.0)
    z0 = np.asarray(prof["segments"][0][0], float)
    sim = hc.simulate(prob.system, pv, z0, periods=600, mode0=str(prof["modes"][0]))
    per = prob.system.periodic_mask
    P = np.asarray(sim.poincare_z)[-4 * kmax:, per]
    for k in range(1, kmax + 1):
        if np.max(np.abs(P[-1] - P[-1 - k])) < 1e-6:
            return k
    return None


def test_period_two_start_ends_at_both_merges_at_the_period_one_doublings(tmp_path):
    """explore2 19:14: at d = 0.1, A = 0.5 the start simulation lands on a period-2 orbit; both ends
    of its branch are merges (BP at the PDs of the period-1 orbit), not folds, and the branch does not
    come back along its shifted copy ('closed' before)."""
    run = CLEARANCE / "runs" / "continue_T.toml"
    (two,), brs = continued(run, tmp_path / "p2.h5", "d=0.1", "A=0.5")
    (one,), _ = continued(run, tmp_path / "p1.h5", "d=0.1", "A=0.5", "T=9.3s", "continuation.range=7.7s,9.4s")
    pds = labelled(one, "PD")
    assert len(pds) == 2
    assert labelled(two, "SN") == []
    ends = two["coverage"]["ends"]
    assert [e["reason"] for e in ends] == ["merge", "merge"]
    merges = sorted(e["param"] for e in ends)
    assert labelled(two, "BP") == pytest.approx(merges, abs=1e-12)
    assert merges == pytest.approx(pds, abs=1e-7)
    br = brs["T"]
    assert all(len(s.split(" | ")) in (6, 8) for s in br.signatures)
    no_retrace(br)
    prob = hc.load_problem(CLEARANCE)
    # period 2 just inside the merges, period 1 just outside (the PDs are supercritical)
    assert settled_period(prob, br, merges[0] + 0.05) == 2 and settled_period(prob, br, merges[1] - 0.05) == 2
    assert settled_period(prob, br, merges[0] - 0.05) == 1 and settled_period(prob, br, merges[1] + 0.05) == 1


def test_switched_branch_merges_after_its_fold_at_the_subcritical_doubling(tmp_path):
    """explore2 19:38: switched at the supercritical PD 5.8865, the period-2 branch folds at 5.3503
    and merges with period 1 at the other (subcritical) PD 5.3667, reached moving up in T, where the
    copy would leave moving down: BP there, no SN, and no point of the copy traced."""
    run = CLEARANCE / "runs" / "pd_T.toml"
    (one, two), brs = continued(run, tmp_path / "pd.h5", "d=0.1", "k2=50", "T=5.3s", "continuation.range=5.3s,6s",
                                "start.x0={x=1.0129,v=0.5411,s=0}", "switch.occurrence=2")
    pds = labelled(one, "PD")
    assert len(pds) == 2
    folds = labelled(two, "SN")
    assert len(folds) == 1 and folds[0] < pds[0]
    end = two["coverage"]["ends"][-1]
    assert end["reason"] == "merge" and end["param"] == pytest.approx(pds[0], abs=1e-7)
    assert labelled(two, "BP") == pytest.approx(sorted(pds), abs=1e-7)  # its start and its merge
    no_retrace(brs["period2"])


@pytest.mark.slow
def test_capsule_period_two_start_merges_at_the_period_one_doublings(tmp_path):
    """lead 19:45: intestine, Pd = 253.3333333 mN: the start lands on period 2; the branch merged
    0.41 ms late (it followed the doubled period-1 orbit to that orbit's fold).  Truth: the PDs of the
    period-1 branch (continued from a period-1 start) and simulation on both sides."""
    run = CAPSULE / "runs" / "fig5.toml"
    sets = ("surface=intestine", "Pd=253.3333333mN")
    (two,), brs = continued(run, tmp_path / "p2.h5", *sets)
    (one,), _ = continued(run, tmp_path / "p1.h5", *sets, "T=85ms", "continuation.range=60ms,86ms",
                          'start.x0={Xr="-1.861 mm", Vr="-169.1 mm/s"}')
    pds = labelled(one, "PD")
    ends = two["coverage"]["ends"]
    assert [e["reason"] for e in ends] == ["range end", "merge"] or [e["reason"] for e in ends] == ["merge"] * 2
    merges = sorted(e["param"] for e in ends if e["reason"] == "merge")
    for q in merges:
        assert min(abs(q - p) for p in pds) < 1e-6
    assert 61.2 < merges[0] < 61.22
    br = brs["fig5"]
    no_retrace(br)
    prob = hc.load_problem(CAPSULE)
    assert settled_period(prob, br, merges[0] + 0.1) == 2
    assert settled_period(prob, br, merges[0] - 0.1) == 1
    # the merge point is the period-1 orbit traversed twice: its monitors are those of the period-1
    # branch's PD (the capsule's drift goes on over the second traversal: Vavg was halved there)
    for s in two["special_points"]:
        if s["label"] == "BP":
            pd = min((p for p in one["special_points"] if p["label"] == "PD"), key=lambda p: abs(p["param"] - s["param"]))
            v, v1 = s["monitors"]["Vavg"], pd["monitors"]["Vavg"]
            assert abs(v - v1) < 1e-5 * max(1.0, abs(v1)), (s["param"], v, v1)
