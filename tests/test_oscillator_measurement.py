"""The measurement loop on the second rig: the impact oscillator (problems/impact_oscillator).

Its measurement model records a displacement x, a velocity v and the drive voltage u = cos(x3)
(a continuous drive: the phase is fitted by least squares); records set A and w.  The loop:
synthetic data with a hidden effect of its library (five physically distinct effects), compare
shows where the base model fails, diagnose names the effect, and the fit with it falls to the
noise floor.  The hidden truth draws the effect's parameter within its physical range and the
base parameters (k, c, d, e) up to 10 % off the recipes set; the null case must stay null."""
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main
from hybridcont.measure.compare import compare_runs, prepare_run
from hybridcont.measure.data import read_dataset
from hybridcont.measure.diagnose import diagnose
from hybridcont.measure.synth import synthesize_dataset
from hybridcont.model.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
OSC = str(ROOT / "problems" / "impact_oscillator")
PROBLEM = load_problem(OSC)
CONDS = [{"A": A, "w": w} for A, w in ((0.6, 0.8), (1.0, 1.0), (0.8, 1.2), (1.2, 0.7))]


def _truth(effect, seed, spread=0.10):
    m = PROBLEM.measurement
    nominal = PROBLEM.parameter_values(None, {})
    rng = np.random.default_rng(seed)
    p = {}
    if effect:
        eff = m.effects[effect]
        for q in eff.parameter_names:
            a, b = eff.range_of(q)
            p[q] = float(a + rng.uniform(0.25, 1.0) * (b - a))
    for k in m.fit_parameters:
        p[k] = nominal[k] * float(rng.uniform(1 - spread, 1 + spread))
    p["e"] = min(p["e"], 0.95)
    return p


def _data(tmp_path, effect, seed, conds=CONDS, duration=None, spread=0.10):
    folder = tmp_path / (effect or "null")
    truth = _truth(effect, seed, spread)
    synthesize_dataset(OSC, folder, conds, effects=[effect] if effect else [], parameters=truth, duration=duration,
                       seed=seed, settle="steady")
    return folder, truth


def test_declaration_and_records(tmp_path):
    """The oscillator's records hold its declared channels; the continuous drive gives the phase
    the rig started at (the record starts at rest at a random drive phase)."""
    m = PROBLEM.measurement
    assert m.channel_names == ["x", "v", "u"] and m.conditions == ("A", "w") and len(m.effects) >= 4
    synthesize_dataset(OSC, tmp_path, [{"A": 1.0, "w": 1.0}], duration=80.0, seed=2)
    truth = json.loads((tmp_path / "truth.json").read_text())
    run = read_dataset(tmp_path, PROBLEM)[0]
    assert (tmp_path / "run01.csv").read_text().splitlines()[0] == "t,x,v,u"
    prep = prepare_run(run, PROBLEM)
    P = 2 * np.pi
    assert abs((prep.u0 - truth["start_phase_s"]["run01"] + P / 2) % P - P / 2) < 1e-6
    # the noise floor of a settled record is the declared sensor noise (a record from rest holds
    # a transient of ~50 periods: no steady cycle to fold)
    synthesize_dataset(OSC, tmp_path / "s", [{"A": 1.0, "w": 1.0}], duration=80.0, seed=2, settle="steady")
    prep = prepare_run(read_dataset(tmp_path / "s", PROBLEM)[0], PROBLEM)
    assert prep.sigma["x"] == pytest.approx(0.005, rel=0.15) and prep.sigma["v"] == pytest.approx(0.01, rel=0.15)


@pytest.mark.slow
def test_compare_at_truth_and_where_the_base_fails(tmp_path):
    folder, truth = _data(tmp_path, "cubic_stiffness", 3, conds=CONDS[:2])
    runs = read_dataset(folder, PROBLEM)
    full = load_problem(OSC, effects=["cubic_stiffness"])
    rep = compare_runs(full, runs, truth, phases=2)
    assert all(0.9 < e["E"] < 1.15 for e in rep["runs"]), [e["E"] for e in rep["runs"]]
    base = compare_runs(PROBLEM, runs, {}, phases=2)
    assert base["total"]["E"] > 3 and "impact_timing" in base["total"]["shares"]


def _check(d, effect):
    first = [r["name"] for r in d["ranked"] if r["rank"] == 1]
    print(f"TABLE impact_oscillator | {effect} | {', '.join(first)} | {d['baseline_error_fitted']:.3g} -> "
          f"{d['error_after']:.3g} | verdict {d['verdict']}")
    assert effect in first, d["ranked"]
    assert d["verdict"] in first
    assert d["error_after"] <= 1.5, (d["baseline_error_fitted"], d["error_after"], d.get("why_not_noise_floor"))


@pytest.mark.slow
@pytest.mark.parametrize("effect, seed", [
    ("cubic_stiffness", 21), ("quadratic_damping", 22), ("velocity_restitution", 23), ("forcing_lag", 24),
    ("forcing_harmonic", 25),
])
def test_hidden_effect_oscillator(tmp_path, effect, seed):
    folder, truth = _data(tmp_path, effect, seed)
    d = diagnose(OSC, read_dataset(folder, PROBLEM))
    _check(d, effect)


@pytest.mark.slow
def test_null_verdict_oscillator(tmp_path):
    folder, truth = _data(tmp_path, None, 26)
    d = diagnose(OSC, read_dataset(folder, PROBLEM))
    print(f"TABLE impact_oscillator | none | {[r['name'] for r in d['ranked'] if r['rank'] == 1]} | "
          f"{d['baseline_error_fitted']:.3g} -> {d['error_after']:.3g} | verdict {d['verdict']}")
    assert d["verdict"] is None, d["message"]


@pytest.mark.slow
def test_cli_loop_oscillator(tmp_path):
    """synth -> compare -> fit with the effect -> compare --params on the oscillator's CLI."""
    runner = CliRunner()
    out = tmp_path / "d"
    r = runner.invoke(main, ["synth", OSC, "--out", str(out), "--effect", "forcing_lag", "--set", "phi_f=0.4",
                             "--runs", "A=1,w=1;A=0.8,w=1.2", "--settle", "steady", "--quiet"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["compare", OSC, "--data", str(out), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["total"]["E"] > 3 and rep["runs"][0]["attractor"]["n_found"] >= 1
    pf = tmp_path / "fitted.toml"
    r = runner.invoke(main, ["fit", OSC, "--data", str(out), "--effect", "forcing_lag", "--out", str(pf), "--json",
                             "--quiet"])
    assert r.exit_code == 0, r.output
    steps = json.loads(r.stdout)["steps"]
    assert steps[-1]["E"] < 1.3 and steps[-1]["parameters"]["phi_f"] == pytest.approx(0.4, rel=0.05)
    r = runner.invoke(main, ["compare", OSC, "--data", str(out), "--params", str(pf), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["total"]["E"] < 1.3
