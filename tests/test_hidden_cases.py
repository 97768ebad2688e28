"""Counterexamples found by running the continuation on problems and values it was not tuned on
(explore2, BOARD LOG 2026-12-15): each test states what a correct run does, against an independent
truth (a closed form, a simulation, a fixed point of the simulated period map found by scipy).

They are in the slow tier; those still open are marked ``xfail(strict=True)``: when a fix makes one
pass, pytest reports it (XPASS counts as a failure) and its marker should be removed.  Fixed by
95e7301 (robust7): the vanishing soft contacts, the README problem at k2 = 30, the BP at grazing.
Run them with ``python -m pytest -m slow tests/test_hidden_cases.py``."""
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.optimize import fsolve

import hybridcont as hc
from hybridcont.cli.app import main

from conftest import readme_problem

ROOT = Path(__file__).resolve().parents[1]
CLEARANCE = ROOT / "problems" / "clearance"
IMPACT = ROOT / "problems" / "impact_oscillator"

pytestmark = pytest.mark.slow


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def cont(runfile, tmp_path, *sets, name="b.h5"):
    out = tmp_path / name
    args = ["continue", runfile, "--out", out, "--no-plot", "--quiet", "--json"]
    for s in sets:
        args += ["--set", s]
    res = run(*args)
    return res, json.loads(res.stdout), out


def no_retrace(br, keys):
    """No two points three or more apart along the branch are the same orbit."""
    X = np.column_stack([br.param] + [br[k] for k in keys])
    for i in range(len(X)):
        assert not np.all(np.abs(X[i + 3:] - X[i]) < 1e-7, axis=1).any(), f"point {i} re-traced (T = {br.param[i]})"


def map_fixed_point(T, guess, **values):
    """A fixed point of the simulated one-period map of the clearance oscillator (at s = 0)."""
    prob = hc.load_problem(CLEARANCE)
    pv = prob.pvec(prob.parameter_values(None, dict(values, T=T)))

    def f(z):
        sim = hc.simulate(prob.system, pv, np.array([z[0], z[1], 0.0]), periods=1, mode0="free")
        return np.asarray(sim.poincare_z[-1][:2]) - z

    z = fsolve(f, guess, xtol=1e-13)
    sim = hc.simulate(prob.system, pv, np.array([z[0], z[1], 0.0]), periods=1, mode0="free")
    return z, [s.mode for s in sim.segments if s.t1 - s.t0 > 1e-9]


@pytest.mark.parametrize("sets, t_graze", [(("d=0.05",), 5.48381062), (("d=0.1", "A=0.15"), 5.7412827)])
def test_clearance_unstable_branch_passes_the_vanishing_contact(tmp_path, sets, t_graze):
    """The simulated map's fixed point is monotone in T through the grazing: two contacts below,
    left contact only above (d = 0.05: T = 5.4835 five segments, 5.4839..5.52 three)."""
    res, s, out = cont(CLEARANCE / "runs" / "continue_T.toml", tmp_path, *sets)
    assert not [p for p in s["special_points"] if p["label"] == "SN" and abs(p["param"] - t_graze) < 1e-5]
    assert res.exit_code == 0 and s["coverage"]["fraction"] == pytest.approx(1.0)


def test_clearance_fixed_points_through_the_vanishing_contact():
    """The truth the test above relies on (passes today)."""
    z1, m1 = map_fixed_point(5.4835, [-0.9319, 0.5158], d=0.05)
    z2, m2 = map_fixed_point(5.4839, z1, d=0.05)
    assert m1 == ["free", "right", "free", "left", "free"] and m2 == ["free", "left", "free"]
    assert np.max(np.abs(z2 - z1)) < 1e-3  # one family, continuous in T


def test_clearance_period_two_start_ends_at_both_merges(tmp_path):
    """d = 0.1, A = 0.5: the start simulation lands on a period-2 orbit, which exists between two
    PDs of period 1 (simulated sweep: period 1 at T = 7.8 and 9.3, period 2 at 7.9..9.2)."""
    res, s, out = cont(CLEARANCE / "runs" / "continue_T.toml", tmp_path, "d=0.1", "A=0.5")
    assert [e["reason"] for e in s["coverage"]["ends"]] == ["merge", "merge"]
    assert not [p for p in s["special_points"] if p["label"] == "SN"]
    no_retrace(hc.load_branches(out)[0], ("x_max", "x_min"))


def test_clearance_switched_period_two_merges_at_the_subcritical_pd(tmp_path):
    """d = 0.1, k2 = 50: period 1 doubles at T = 5.36667023 (subcritical) and 5.88653237; the
    period-2 branch from the second folds at 5.3503 and merges at the first."""
    res, s, out = cont(CLEARANCE / "runs" / "pd_T.toml", tmp_path, "d=0.1", "k2=50", "T=5.3s",
                       "continuation.range=5.3s,6s", "start.x0={x=1.0129,v=0.5411,s=0}", "switch.occurrence=2")
    p2 = s["branches"][1]
    assert p2["coverage"]["ends"][0]["reason"] == "merge"
    assert p2["coverage"]["ends"][0]["param"] == pytest.approx(5.36667023, abs=1e-6)
    no_retrace([b for b in hc.load_branches(out) if b.name == "period2"][0], ("x_max", "x_min"))


def test_readme_problem_stiffer_stop_no_retrace_and_valid_orbits(tmp_path_factory, tmp_path):
    """The README's problem with k2 = 30: no point computed twice, and every stored orbit's free
    segments stay below the stop (g = 0.5)."""
    folder = readme_problem(tmp_path_factory)
    runf = folder / "runs" / "cont_T.toml"
    runf.write_text('problem = ".."\nname = "T"\nout = "cont_T.h5"\n[fixed]\nT = "6 s"\n'
                    '[continuation]\nparameter = "T"\nrange = ["2 s", "12 s"]\n'
                    '[start]\nx0 = {x = "100 mm"}\nperiods = 300\n'
                    '[settings]\nds = 0.05\nds_max = 0.3\nmax_steps = 400\n')
    res, s, out = cont(runf, tmp_path, "k2=30")
    assert res.exit_code == 0
    br = hc.load_branches(out)[0]
    for idx in br.profiles:
        prof = br.profile(int(idx))
        for mode, seg in zip(prof["modes"], prof["segments"]):
            if str(mode) == "free":
                assert np.asarray(seg)[1:-1, 0].max() < 0.5 + 1e-6, (br.param[int(idx)], mode)
    no_retrace(br, ("x_max", "x_min"))


def test_impact_oscillator_no_branch_point_at_grazing(tmp_path):
    """w = 0.9: the impacting orbit's largest multiplier goes -2.5e10 -> +6.5e13 at the grazing
    A = sqrt((1 - w^2)^2 + (c w)^2) (square-root singularity), not through +1: no BP."""
    res, s, out = cont(IMPACT / "runs" / "continue_A.toml", tmp_path, "w=0.9", "settings.detect_ns=false")
    gr = [p["param"] for p in s["special_points"] if p["label"] == "GR"]
    assert gr and gr[0] == pytest.approx(np.hypot(1 - 0.81, 0.09), abs=1e-8)
    assert not [p for p in s["special_points"] if p["label"] == "BP"]


@pytest.mark.xfail(strict=True, reason="spurious cusp on a fold curve where a soft contact vanishes")
def test_clearance_fold_curve_has_no_cusp_above_a_bistable_amplitude(tmp_path):
    """The fold curve in (T, A) from the lower fold at A = 0.3 (d = 0.1): simulated sweeps at
    A = 0.11 still show two attractors at T = 6.0 (the fold pair exists there), so the curve has no
    cusp at A > 0.11 and must not end at the grazing of the right stop."""
    res, s, start = cont(CLEARANCE / "runs" / "continue_T.toml", tmp_path, "d=0.1", name="start.h5")
    sn = min((p["param"] for p in s["special_points"] if p["label"] == "SN"), key=lambda t: abs(t - 4.0))
    runf = tmp_path / "fold.toml"
    runf.write_text(f'problem = "{CLEARANCE}"\nname = "fold"\n[fixed]\nd = 0.1\n'
                    '[continuation]\nparameter = "T"\nrange = ["3 s", "8 s"]\nextra_parameters = ["A"]\n'
                    'active = {fold = 0.0}\n'
                    f'[start]\nfile = "{start}"\nlabel = "SN"\nparam = "{sn} s"\n'
                    '[settings]\nds = 0.05\nds_max = 0.1\nmax_steps = 300\n')
    res, s, out = cont(runf, tmp_path, name="fold.h5")
    br = hc.load_branches(out)[0]
    cusps = [br["A"][p.index] for p in br.special_points("CP")]
    assert all(a < 0.11 for a in cusps), cusps
    assert res.exit_code == 0


def test_clearance_two_attractors_at_a_below_the_reported_cusp():
    """The truth of the test above (passes today): at A = 0.11, T = 6.0 the linear orbit and a
    contact orbit coexist (chained sweeps from either side end on different attractors)."""
    prob = hc.load_problem(CLEARANCE)
    ends = []
    for Ts in (np.linspace(6.6, 6.0, 7), np.linspace(5.4, 6.0, 7)):
        z, mode = None, None
        for T in Ts:
            pv = prob.pvec(prob.parameter_values(None, {"T": T, "d": 0.1, "A": 0.11}))
            z = prob.initial_state({"x": 0.0}, pv) if z is None else z
            sim = hc.simulate(prob.system, pv, z, periods=400, mode0=mode)
            z, mode = np.asarray(sim.z_final, float), sim.mode_final
        ends.append(np.asarray(sim.poincare_z[-1][:2]))
    w = 2 * np.pi / 6.0
    linear = 0.11 * (1 - w * w) / ((1 - w * w) ** 2 + (0.1 * w) ** 2)  # x of the linear orbit at s = 0
    assert ends[1][0] == pytest.approx(linear, abs=1e-6)
    assert abs(ends[0][0] - linear) > 0.1


def test_readme_problem_pd_after_grazing_is_supercritical(tmp_path_factory, tmp_path):
    """The README's problem continued in A at T = 8 s: the PD at A = 0.196604 just after the grazing
    (A_g = 0.5 sqrt((1 - w^2)^2 + (c w)^2)) is supercritical: chained simulated sweeps, up and
    down alike, give period 1 at A = 0.1965 and period 2 at A = 0.1975."""
    folder = readme_problem(tmp_path_factory)
    runf = folder / "runs" / "cont_A.toml"
    runf.write_text('problem = ".."\nname = "A"\n[fixed]\nT = "8 s"\nA = "0.4 N"\n'
                    '[continuation]\nparameter = "A"\nrange = ["0.02 N", "1.5 N"]\n'
                    '[start]\nx0 = {x = "100 mm"}\nperiods = 300\n'
                    '[settings]\nds = 0.05\nds_max = 0.3\nmax_steps = 400\n')
    res, s, out = cont(runf, tmp_path)
    w = 2 * np.pi / 8
    gr = [p["param"] for p in s["special_points"] if p["label"] == "GR"]
    assert min(abs(a - 0.5 * np.hypot(1 - w * w, 0.1 * w)) for a in gr) < 1e-8
    pd = [p for p in s["special_points"] if p["label"] == "PD" and abs(p["param"] - 0.196604) < 1e-5]
    assert pd and "supercritical" in pd[0]["info"] and "towards A >" in pd[0]["info"]


def test_readme_problem_period_two_onset_by_simulation(tmp_path_factory):
    """The truth of the test above (passes today): period 1 at A = 0.1965, period 2 at 0.1975."""
    prob = hc.load_problem(readme_problem(tmp_path_factory))
    per = prob.system.periodic_mask
    for A, k in ((0.1965, 1), (0.1975, 2)):
        sim = hc.simulate_problem(prob, T=8.0, A=A, x0={"x": 0.47, "v": 0.077}, periods=1500)
        P = np.asarray(sim.poincare_z)[:, per]
        assert np.max(np.abs(P[-1] - P[-1 - k])) < 1e-7 and np.max(np.abs(P[-1] - P[-2])) > (1e-5 if k == 2 else -1)
