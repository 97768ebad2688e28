"""The forced oscillator in a clearance (problems/clearance): soft stops on both sides of a gap,
x'' + c x' + x + k2 (x - d - g)_+ + k2 (x - d + g)_- = A cos(2 pi s / T), written from the README
alone (Shaw & Holmes, J. Sound Vib. 90 (1983) one-sided; Natsiavas, J. Sound Vib. 134 (1989)).

Independent truths: inside the gap the orbit is the linear oscillator's, of amplitude
a(T) = A / sqrt((1 - w^2)^2 + (c w)^2), w = 2 pi / T, centred at 0: it touches the stop nearer to 0
(at distance g - |d|) where a(T) = g - |d|, on both sides of the resonance; a fold of the
two-contact orbit is where a simulation from that orbit jumps to the linear one; every stable
stored orbit is checked against the attractor a simulation from it reaches."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import hybridcont as hc
from hybridcont.cli.app import main

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "problems" / "clearance"
RUN = PROBLEM / "runs" / "continue_T.toml"
C, A, G = 0.1, 0.3, 1.0


def touching_periods(amp):
    """The two drive periods at which the linear orbit's amplitude is ``amp`` (short, long)."""
    disc = math.sqrt((2 - C * C) ** 2 - 4 * (1 - (A / amp) ** 2))
    return tuple(2 * math.pi / math.sqrt(((2 - C * C) + s * disc) / 2) for s in (1, -1))


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def continued(tmp_path, *sets):
    out = tmp_path / "clearance.h5"
    args = ["continue", RUN, "--out", out, "--no-plot", "--quiet", "--json"]
    for s in sets:
        args += ["--set", s]
    res = run(*args)
    return res, (json.loads(res.stdout) if res.stdout.strip().startswith("{") else None), out


def test_touching_periods_are_those_of_the_linear_orbit():
    for amp in (0.9, 1.0):
        for T in touching_periods(amp):
            w = 2 * math.pi / T
            assert A / math.hypot(1 - w * w, C * w) == pytest.approx(amp, rel=1e-12)
    prob = hc.load_problem(PROBLEM)
    res = hc.simulate_problem(prob, T=9.0, x0={"x": 0.0}, periods=300)
    w = 2 * math.pi / 9.0
    den = (1 - w * w) ** 2 + (C * w) ** 2
    x_at_section = A * (1 - w * w) / den  # Re(A / (1 - w^2 + i c w)) at s = 0
    assert res.poincare_z[-1][0] == pytest.approx(x_at_section, abs=1e-9)


def test_offset_gap_whole_branch_against_linear_orbit_and_simulation(tmp_path):
    """d = 0.1: the left stop (at -0.9) is met first on both sides of the resonance."""
    res, s, out = continued(tmp_path, "d=0.1")
    assert res.exit_code == 0, res.output
    assert s["coverage"]["fraction"] == pytest.approx(1.0)
    sp = s["special_points"]
    t_short, t_long = touching_periods(G - 0.1)
    gr_left = [p["param"] for p in sp if p["label"] == "GR" and "hit_left" in p["info"]]
    assert gr_left and min(abs(t - t_long) for t in gr_left) < 2e-6  # default mesh: ~5e-7
    # where the left contact of the orbit coming from short periods vanishes: the linear orbit
    ms = [p["param"] for p in sp if p["label"] in ("MS", "GR")]
    assert min(abs(t - t_short) for t in ms) < 2e-6
    folds = sorted(p["param"] for p in sp if p["label"] == "SN")
    assert len(folds) == 2
    br = hc.load_branches(out)[0]
    prob = hc.load_problem(PROBLEM)
    per = prob.system.periodic_mask
    # the lower fold of the two-contact orbit: just above it a simulation from the fold's orbit
    # stays with both contacts, just below it falls onto the linear orbit
    low = folds[0]
    assert 3.9 < low < 4.1
    prof = br.profile(br.point(next(sp_.name for sp_ in br.special_points("SN") if abs(sp_.param - low) < 1e-12)).index)
    z0 = np.asarray(prof["segments"][0][0], float)
    for T, contacts in ((low + 0.02, True), (low - 0.01, False)):
        pv = prob.pvec(prob.parameter_values(None, {"T": T, "d": 0.1}))
        sim = hc.simulate(prob.system, pv, z0, periods=400, mode0=str(prof["modes"][0]))
        modes = {seg.mode for seg in sim.segments[-20:]}
        assert ("right" in modes and "left" in modes) is contacts, (T, modes)
    # stable stored orbits are the attractors simulations from them reach
    checked = 0
    for idx in br.profiles:
        i = int(idx)
        if not br.stable[i]:
            continue
        mu = float(br.data["points"]["mu_max"][i])
        if mu > 0.95:
            continue
        prof = br.profile(i)
        z0 = np.asarray(prof["segments"][0][0], float)
        sim = hc.simulate(prob.system, np.asarray(prof["parameters"], float), z0 + 1e-7 * per,
                          periods=300, mode0=str(prof["modes"][0]))
        assert np.max(np.abs(sim.poincare_z[-1][per] - z0[per])) < 1e-6, br.param[i]
        checked += 1
    assert checked >= 10
    # no point computed twice (a branch that turned back would re-trace its own points)
    X = np.column_stack([br.param, br["x_max"], br["x_min"]])
    for i in range(len(X)):
        near = np.all(np.abs(X[i + 3:] - X[i]) < 1e-7, axis=1)
        assert not near.any(), br.param[i]


def test_symmetric_gap_double_grazing(tmp_path):
    """d = 0: the linear orbit touches both stops at the same T; the branch must go on with both
    contacts (a simulation at T = 7.4 gives free, right, free, left)."""
    res, s, _ = continued(tmp_path, "d=0")
    t_short, t_long = touching_periods(G)
    gr = [p["param"] for p in s["special_points"] if p["label"] == "GR"]
    assert min(abs(t - t_long) for t in gr) < 2e-6
    assert res.exit_code == 0 and s["coverage"]["fraction"] == pytest.approx(1.0)


def test_period_doubling_of_the_one_contact_orbit_and_its_period_two_branch(tmp_path):
    """d = 0.4 (only the left stop is met): the one-contact orbit doubles twice; runs/pd_T.toml
    switches at the first PD onto the period-2 branch, which merges with period 1 at the second.
    Truth: a chained simulated sweep is period 1 at T = 7.825 and 8.825, period 2 at 7.95..8.7."""
    out = tmp_path / "pd.h5"
    res = run("continue", PROBLEM / "runs" / "pd_T.toml", "--out", out, "--no-plot", "--quiet", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    p1, p2 = s["branches"]
    pds = sorted(p["param"] for p in p1["special_points"] if p["label"] == "PD")
    assert len(pds) == 2 and 7.825 < pds[0] < 7.95 and 8.7 < pds[1] < 8.825
    assert p2["coverage"]["ends"][0]["reason"] == "merge"
    assert p2["coverage"]["ends"][0]["param"] == pytest.approx(pds[1], abs=1e-6)
    assert [p["label"] for p in p2["special_points"]][0] == "BP"
    prob = hc.load_problem(PROBLEM)
    per = prob.system.periodic_mask
    brs = {b.name: b for b in hc.load_branches(out)}
    one, two = brs["period1"], brs["period2"]
    assert all(len(m.split(" | ")) == 3 for m in one.signatures)
    # the period-2 orbit: twice the segments, twice the period; a stable one is the attractor
    assert len(two.signatures[0].split(" | ")) == 6
    i = int(np.argmin(np.abs(two.param - 8.3)))
    assert two["period"][i] == pytest.approx(2 * two.param[i], rel=1e-9)
    prof = two.profile(min(two.profiles, key=lambda j: abs(two.param[int(j)] - 8.3)))
    z0 = np.asarray(prof["segments"][0][0], float)
    sim = hc.simulate(prob.system, np.asarray(prof["parameters"], float), z0 + 1e-7 * per, periods=400,
                      mode0=str(prof["modes"][0]))
    P = np.asarray(sim.poincare_z)[:, per]
    assert np.max(np.abs(P[-1] - z0[per])) < 1e-6 and np.max(np.abs(P[-2] - z0[per])) > 1e-3
