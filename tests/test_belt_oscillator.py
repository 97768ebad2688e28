"""The belt-driven friction oscillator (problems/belt_oscillator): an AUTONOMOUS stick-slip limit
cycle (no forcing; the Poincare section is the slip transition and the period is free), written
from the README alone (Popp & Stelter 1990; Leine et al. 1998).

Independent truths: with c = 0 and constant kinetic friction (a = 0) the period is exactly
P = pi + 2 atan(vb / delta) + 2 delta / vb, delta = mus - m0 (a circle of slip, a stick back at the
belt's speed); with velocity weakening (a > 0, c > 0) the period of the attractor a simulation
reaches, and the stick phase vanishing exactly at mus = m0."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import hybridcont as hc
from hybridcont.cli.app import main

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "problems" / "belt_oscillator"
RUN = PROBLEM / "runs" / "continue_vb.toml"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def exact_period(vb, delta=0.5):
    return math.pi + 2 * math.atan(vb / delta) + 2 * delta / vb


def test_period_of_the_autonomous_cycle_in_belt_speed_is_exact(tmp_path):
    out = tmp_path / "vb.h5"
    res = run("continue", RUN, "--out", out, "--no-plot", "--quiet", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["coverage"]["fraction"] == pytest.approx(1.0)
    br = hc.load_branches(out)[0]
    exact = np.array([exact_period(v) for v in br.param])
    assert np.max(np.abs(br["period"] - exact)) < 1e-7
    assert br.param.min() == pytest.approx(0.05) and br.param.max() == pytest.approx(3.0)
    assert br.stable.all()  # the stick phase collapses the state: the nontrivial multiplier is 0
    # the start simulation agrees too: the time between two slips
    prob = hc.load_problem(PROBLEM)
    sim = hc.simulate_problem(prob, vb=1.3, x0={"x": 1.5, "v": 1.3}, mode="stick", periods=5)
    assert np.diff(sim.poincare_t)[-1] == pytest.approx(exact_period(1.3), abs=1e-9)


def test_velocity_weakening_cycle_against_simulation(tmp_path):
    out = tmp_path / "vb_a.h5"
    res = run("continue", RUN, "--set", "a=0.5", "--set", "c=0.1", "--out", out, "--no-plot", "--quiet", "--json")
    assert res.exit_code == 0, res.output
    br = hc.load_branches(out)[0]
    prob = hc.load_problem(PROBLEM)
    checked = 0
    for idx in br.profiles:
        prof = br.profile(int(idx))
        pv = np.asarray(prof["parameters"], float)
        z0 = np.asarray(prof["segments"][0][0], float)
        sim = hc.simulate(prob.system, pv, z0 + np.array([1e-6, 0.0]), periods=40, mode0=str(prof["modes"][0]))
        assert np.max(np.abs(np.asarray(sim.poincare_z[-1]) - z0)) < 1e-8, br.param[int(idx)]
        assert np.diff(sim.poincare_t)[-1] == pytest.approx(br["period"][int(idx)], rel=1e-8)
        checked += 1
    assert checked >= 5


def test_the_stick_phase_vanishes_at_the_kinetic_friction_level(tmp_path):
    """Down in mus the stick lasts 2 (mus - m0) / vb: the family ends at mus = m0 = 1 (below it the
    block slips for ever in this model; a simulation there chatters)."""
    out = tmp_path / "mus.h5"
    res = run("continue", RUN, "--set", "continuation.parameter=mus", "--set", "continuation.range=0.8N,2N",
              "--out", out, "--no-plot", "--quiet", "--json")
    s = json.loads(res.stdout)
    down = [e for e in s["coverage"]["ends"] if e["direction"] == "down"][0]
    assert down["param"] == pytest.approx(1.0, abs=1e-7)
    br = hc.load_branches(out)[0]
    exact = np.array([exact_period(0.5, d) for d in br.param - 1.0])
    keep = br.param > 1.0 + 1e-6
    assert np.max(np.abs(br["period"][keep] - exact[keep])) < 1e-7
