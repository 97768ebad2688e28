"""compare / diagnose / fit / synth on synthetic data with a hidden effect.

Each dataset: runs at several (T, D) from the capsule model plus one hidden effect whose
parameters are drawn (seeded) within the physical ranges of the effects library (between a
quarter of the range and its end, either sign for two-sided ranges: weaker effects are below
what the runs resolve), with the uncertain base parameters (mu, k1, k2, k3, c: those the fit
frees) drawn up to 10 % away from Table 1.  The runs are recorded once the response is steady
(``settle="steady"``: near a period doubling the transient outlasts a record); a truth that
leaves one run's response non-periodic (chaos) is redrawn.  diagnose must
rank the true effect first (or in the first group of equivalent candidates) and the error must
fall to the noise floor (E <= 1.5); without a hidden effect the verdict is null.
Data lives in tmp_path (never in git)."""
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main
from hybridcont.measure.data import read_dataset
from hybridcont.measure.diagnose import diagnose
from hybridcont.measure.synth import synthesize_dataset
from hybridcont.model.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = str(ROOT / "problems" / "capsule")
PROBLEM = load_problem(CAPSULE)
BASE_FIT_PARAMETERS = PROBLEM.measurement.fit_parameters
CONDS = [{"Pd": 0.1833, "T": T, "D": D} for T, D in ((0.06, 0.5), (0.09, 0.5), (0.12, 0.5), (0.08, 0.4),
                                                       (0.10, 0.3), (0.07, 0.6))]
CANDIDATES = ["speed_friction", "viscous_drag", "friction_asymmetry", "contact_damping", "actuator_lag",
              "solenoid_position", "spring_preload"]


def _truth(effect, seed, spread=0.10, draw=0):
    """Hidden truth: the effect's parameters drawn within its physical range, base parameters
    up to ``spread`` off Table 1 (all seeded; ``draw`` > 0: the seed's next draws)."""
    prob = PROBLEM
    nominal = prob.parameter_values("aluminium", {})
    rng = np.random.default_rng(seed if draw == 0 else [seed, draw])
    p = {}
    if effect:
        eff = prob.measurement.effects[effect]
        for q in eff.parameter_names:
            a, b = eff.range_of(q)
            if a < 0 < b:
                p[q] = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.25, 1.0) * max(-a, b))
            else:
                p[q] = float(a + rng.uniform(0.25, 1.0) * (b - a))
    for k in BASE_FIT_PARAMETERS:
        p[k] = nominal[k] * float(rng.uniform(1 - spread, 1 + spread))
    return p


# a truth whose response at one of the runs' conditions never becomes periodic (synth's settle
# cap: 2000 forcing periods) is redrawn: such a record (chaos) is no steady state the model can
# be compared with sample by sample.  (Seed 33 of solenoid_position: beta_x = +101 1/m puts the
# run at T = 70 ms, D = 0.6 in chaos (its Poincare points repeat at no period up to 12 after
# 2400 periods): the truth itself gives E = 22 there and the fit on all runs, pulled by it,
# stopped at E = 8.1.)
MAX_DRAWS = 4


def _data(tmp_path, effect, seed, duration=2.5, conds=CONDS, spread=0.10):
    folder = tmp_path / (effect or "null")
    for draw in range(MAX_DRAWS):
        runs = synthesize_dataset(CAPSULE, folder, conds, effects=[effect] if effect else [],
                                  parameters=_truth(effect, seed, spread, draw),
                                  duration=duration, seed=seed, settle="steady")
        if all(r.meta.get("steady_reached", True) for r in runs):
            return folder
    pytest.fail(f"{MAX_DRAWS} draws of seed {seed} gave a record that never becomes periodic")


def _check(d, effect):
    print(f"TABLE capsule | {effect} | {', '.join(r['name'] for r in d['ranked'] if r['rank'] == 1)} | "
          f"{d['baseline_error_fitted']:.3g} -> {d['error_after']:.3g} | verdict {d['verdict']} | "
          f"fitted {d.get('final_fit', {}).get('parameters')}")
    first = [r for r in d["ranked"] if r["rank"] == 1]
    names = [r["name"] for r in first]
    assert effect in names, d["ranked"]
    assert d["verdict"] in names
    E0, E1 = d["baseline_error_fitted"], d["error_after"]
    assert E1 <= 1.5, (E0, E1, d.get("why_not_noise_floor"))  # at the noise floor


# fast tier (a smoke test; the slow tier below is the acceptance test): 4 short runs (3 training,
# 1 held out), few candidates, base parameters up to 3 % off Table 1.  With three runs of 1.5 s a
# 10 % error of mu is nearly degenerate with speed_friction's alpha_v (seed 3: the base fit alone
# reaches E = 1.6 on the training runs, 3.0 held out, and the candidate fits do not separate them).
FAST_CONDS = [CONDS[i] for i in (0, 1, 4, 3)]
FAST_SPREAD = 0.03


def test_null_verdict(tmp_path):
    folder = _data(tmp_path, None, 11, duration=1.5, conds=FAST_CONDS, spread=FAST_SPREAD)
    d = diagnose(CAPSULE, read_dataset(folder, PROBLEM), candidates=["speed_friction", "friction_asymmetry"])
    assert d["verdict"] is None, d["message"]


@pytest.mark.parametrize("effect, seed, cands", [
    ("speed_friction", 3, ["speed_friction", "viscous_drag", "friction_asymmetry"]),
])
def test_hidden_effect_fast(tmp_path, effect, seed, cands):
    folder = _data(tmp_path, effect, seed, duration=1.5, conds=FAST_CONDS, spread=FAST_SPREAD)
    d = diagnose(CAPSULE, read_dataset(folder, PROBLEM), candidates=cands)
    _check(d, effect)
    if effect == "speed_friction":  # one group: either may represent it
        assert {d["verdict"], *d["equivalent"]} >= {"speed_friction", "viscous_drag"}


@pytest.mark.slow
@pytest.mark.parametrize("effect, seed", [
    ("speed_friction", 5), ("friction_asymmetry", 6), ("actuator_lag", 7), ("contact_damping", 8),
    ("solenoid_position", 9), ("spring_preload", 10),
])
def test_hidden_effect_library(tmp_path, effect, seed):
    folder = _data(tmp_path, effect, seed)
    d = diagnose(CAPSULE, read_dataset(folder, PROBLEM), candidates=CANDIDATES)
    _check(d, effect)


@pytest.mark.slow
def test_null_verdict_library(tmp_path):
    folder = _data(tmp_path, None, 12)
    d = diagnose(CAPSULE, read_dataset(folder, PROBLEM), candidates=CANDIDATES)
    print(f"TABLE capsule | none | {', '.join(r['name'] for r in d['ranked'] if r['rank'] == 1)} | "
          f"{d['baseline_error_fitted']:.3g} -> {d['error_after']:.3g} | verdict {d['verdict']} | {d['message']}")
    assert d["verdict"] is None, d["message"]


def test_cli_synth_compare_fit(tmp_path):
    out = tmp_path / "data"
    runner = CliRunner()
    r = runner.invoke(main, ["synth", CAPSULE, "--out", str(out), "--effect", "speed_friction", "--set", "alpha_v=8",
                             "--runs", "Pd=183.3mN,T=90ms,D=0.5;Pd=183.3mN,T=70ms,D=0.6", "--duration", "2", "--quiet",
                             "--json"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["compare", CAPSULE, "--data", str(out), "--json", "--quiet", "--plot", str(tmp_path / "pl")])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["total"]["E"] > 3 and set(rep["total"]["shares"]) >= {"stick", "slide_fwd", "contact_k2", "drive_on"}
    assert (tmp_path / "pl" / "run01.png").is_file()
    pf = tmp_path / "fitted.toml"
    r = runner.invoke(main, ["fit", CAPSULE, "--data", str(out), "--effect", "speed_friction", "--out", str(pf),
                             "--json", "--quiet", "--max-nfev", "8", "--plot", str(tmp_path / "err.png")])
    assert r.exit_code == 0, r.output
    steps = json.loads(r.stdout)["steps"]
    assert steps[-1]["E"] < steps[0]["E"] / 3
    # the parameter file is accepted by simulate (base part) and by compare (with the effect)
    r = runner.invoke(main, ["simulate", CAPSULE, "--params", str(pf), "--periods", "5", "--json"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(main, ["compare", CAPSULE, "--data", str(out), "--params", str(pf), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["total"]["E"] < 2.0
    # diagnose through the CLI (default budgets); on two short runs the refitted base model already
    # reaches the noise floor, and speed_friction's fit finds the hidden alpha_v = 8
    r = runner.invoke(main, ["diagnose", CAPSULE, "--data", str(out), "--candidate", "speed_friction", "--quiet",
                             "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["ranked"][0]["name"] == "speed_friction" and abs(d["ranked"][0]["parameters"]["alpha_v"] - 8) < 1.5


@pytest.mark.parametrize("args, needle", [
    (["compare", CAPSULE, "--data", "/nonexistent"], "no such dataset"),
    (["diagnose", CAPSULE, "--data", "/nonexistent"], "no such dataset"),
    (["fit", CAPSULE, "--data", "/nonexistent", "--effect", "x"], "no such dataset"),
    (["synth", CAPSULE, "--out", "/tmp/x", "--effect", "nope"], "unknown effect 'nope'"),
])
def test_cli_errors(args, needle):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2, r.output
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_hint_logic():
    """The hint compares each group's share of the local residual with its share of time; contact
    phases point to the contact model only when they stand out clearly (impacts amplify errors
    made earlier in the cycle)."""
    from hybridcont.measure.compare import location_hint

    def _hint(shares, E):
        return location_hint(shares, E, PROBLEM.measurement)

    def shares(local, time, timing=0.0):
        out = {c: {"residual_share": local.get(c, 0.0), "local_share": local.get(c, 0.0),
                   "time_share": time.get(c, 0.0)} for c in ("stick", "slide_fwd", "slide_bwd", "contact_k2",
                                                             "contact_k3", "after_switch")}
        out["impact_timing"] = {"residual_share": timing, "time_share": 0.1, "mean_abs_shift_s": 1e-3}
        return out

    t = {"stick": 0.7, "slide_fwd": 0.1, "slide_bwd": 0.1, "contact_k2": 0.05, "contact_k3": 0.05, "after_switch": 0.1}
    assert "explains" in _hint(shares({"stick": 0.7}, t), 1.2)
    # the README's speed-friction case: contact 33 % of the residual in 3.5 % of the time, sliding 69 % in 23 %
    h = _hint(shares({"stick": 0.0, "slide_fwd": 0.4, "slide_bwd": 0.29, "contact_k2": 0.33, "after_switch": 0.05},
                     {**t, "contact_k2": 0.035, "contact_k3": 0.0, "slide_fwd": 0.14, "slide_bwd": 0.09}), 40)
    assert "not conclusive" in h and "contact model" not in h
    assert "friction" in _hint(shares({"slide_fwd": 0.5, "slide_bwd": 0.3, "contact_k2": 0.1}, t), 10)
    assert "actuator" in _hint(shares({"after_switch": 0.6, "slide_fwd": 0.1}, t), 10)
    assert "contact model" in _hint(shares({"contact_k2": 0.6, "contact_k3": 0.3, "slide_fwd": 0.05}, t), 10)
    assert "spread" in _hint(shares({"stick": 0.7, "slide_fwd": 0.1, "slide_bwd": 0.1, "contact_k2": 0.05,
                                     "contact_k3": 0.05, "after_switch": 0.1}, t), 10)
    assert "mistimed impacts" in _hint(shares({"slide_fwd": 0.8}, t, timing=0.6), 10)


HINT_CONDS = [{"Pd": 0.1833, "T": 0.09, "D": 0.5}, {"Pd": 0.1833, "T": 0.07, "D": 0.6}]


@pytest.mark.parametrize("effect, values, expect", [
    ("speed_friction", {"alpha_v": 10.0}, "friction law"),
    ("contact_damping", {"c_contact": 6.0}, "contact model"),
    ("actuator_lag", {"tau_a": 0.005}, "actuator"),
])
def test_hint_on_hidden_effect(tmp_path, effect, values, expect):
    """compare's hint on two short runs with a hidden effect (base parameters at Table 1) names the
    part of the model the effect changes (the effect scan; the location alone does not)."""
    out = tmp_path / "d"
    synthesize_dataset(CAPSULE, out, HINT_CONDS, effects=[effect], parameters=values, duration=1.5, seed=1,
                       settle="steady")
    r = CliRunner().invoke(main, ["compare", CAPSULE, "--data", str(out), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    tot = json.loads(r.stdout)["total"]
    assert tot["E"] > 3 and expect in tot["hint"], (tot["hint"], tot["effect_scan"]["families"])
