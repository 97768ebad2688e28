"""Plots and summaries come from the problem's declarations (plot_spec, summary_keys), for any
problem: with or without outputs, any coordinates, any time unit; diagram naming and zooms."""
import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont import ProblemDefinitionError, load_problem
from hybridcont.cli.app import main
from hybridcont.model.problem import Problem
from hybridcont.plot.figures import _crowded_windows, default_monitors, point_names
import reference_problems as rp

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def _png_ok(path):
    data = Path(path).read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


@pytest.mark.parametrize("name", ["impact_oscillator", "duffing"])
def test_simulate_plot_and_out_for_problems_without_outputs(tmp_path, name):
    """Neither problem declares outputs or units: the plot and the HDF5 file are still written,
    and the JSON summary carries only what the problem's orbit summary gives."""
    png, h5 = tmp_path / "x.png", tmp_path / "x.h5"
    res = run("simulate", PROBLEMS / name, "--periods", "40", "--plot", png, "--out", h5, "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["k"] == 1
    assert "Vavg" not in summary and "Tc" not in summary
    assert _png_ok(png)
    with h5py.File(h5, "r") as f:
        assert f["simulation"].attrs["status"] == 0
        assert "x1" in f["simulation/history"]


def test_simulate_summary_keys_are_the_problems():
    """The capsule declares Vavg and Tc as its headline: they are in the JSON and equal the
    steady state's own summary values."""
    res = run("simulate", PROBLEMS / "capsule", "--T", "72.2ms", "--x0", "Xr=1mm", "--periods", "60", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["Vavg"] == s["steady_state"]["Vavg"] and s["Tc"] == s["steady_state"]["Tc"]
    assert s["Vavg"] == pytest.approx(1.35845, rel=1e-5)  # README: front and back contacts, forward


def test_time_axis_and_drift_coordinates():
    cap = load_problem(PROBLEMS / "capsule")
    pv = cap.pvec(cap.parameter_values())
    vals = cap.system.param_dict(pv)
    factor, unit = cap.time_axis(pv)
    assert unit == "ms"
    assert factor == pytest.approx(1e3 / math.sqrt(vals["k1"] / vals["Mm"]), rel=1e-12)  # model time is 1/Omega0
    assert set(cap.relative_coordinates()) == {"Xc", "Xm"}  # the coordinates that contain the drift state xc
    io = load_problem(PROBLEMS / "impact_oscillator")
    assert io.time_axis(io.pvec(io.parameter_values())) == (1.0, "")  # nondimensional: model time
    assert io.relative_coordinates() == [] and io.phase_coordinates() == ["x1", "x2"]


def test_plot_spec_is_validated():
    system = rp.piecewise_linear_oscillator()
    with pytest.raises(ProblemDefinitionError, match="unknown plot_spec key"):
        Problem(system, plot_spec={"phases": ("x", "v")})
    with pytest.raises(ProblemDefinitionError, match="neither a coordinate"):
        Problem(system, plot_spec={"panels": [("output", "nothing")]})


def _branch(params, labels, run_text=""):
    n = len(params)
    pts = {"index": np.arange(n), "param": np.asarray(params, float), "stable": np.ones(n, np.int8),
           "Vavg": np.linspace(0.0, 1.0, n), "period": np.full(n, 2.0)}
    special = [{"index": i, "label": lab, "param": params[i]} for i, lab in labels]
    return {"name": "b", "attrs": {"parameter": "D", "run": run_text}, "points": pts, "special": special}


def test_point_names_numbering_and_names():
    br = _branch([0.5, 0.4734, 0.47, 0.4647, 0.3], [(1, "PD"), (2, "V0"), (3, "PD"), (4, "EP")])
    assert [nm for _, _, nm in point_names(br)] == ["PD1", "V0_1", "PD2"]  # along the branch, EP left out
    asc = {j: nm for j, _, nm in point_names(br, numbering="ascending")}
    assert asc[1] == "PD2" and asc[3] == "PD1"  # the paper's Fig. 9: PD1 at the lower D
    named = point_names(br, names={"PD": ["first", "second"]}, named=["PD"])
    assert [nm for _, _, nm in named] == ["first", None, "second"]
    # the stored run file's [plot] table gives the defaults
    br2 = _branch(br["points"]["param"], [(1, "PD"), (3, "PD")], '[plot]\nnumbering = "descending"\n'
                  'names = {PD = "P"}\n')
    assert [nm for _, _, nm in point_names(br2)] == ["P1", "P2"]
    assert default_monitors(br2) == ["Vavg"]  # the first monitor that varies (period is constant)
    br3 = _branch(br["points"]["param"], [], '[plot]\ny = ["period"]\n')
    assert default_monitors(br3) == ["period"]


def test_crowded_windows_pick_the_pile_up():
    # fig5-like: a pile of names in 72.1-72.8 of a 57-90 axis, isolated points elsewhere
    pts = [(57.26, 5.9), (66.4, 6.2), (72.12, 2.4), (72.15, 2.1), (72.18, 2.15), (72.277, 0.0), (72.283, 0.85),
           (72.7519, 2.65), (72.7519, 2.65), (84.0, 6.2)]
    w = _crowded_windows(pts, 33.0, 6.2)
    assert w[0] == (72.12, 72.7519)
    assert _crowded_windows([(0.0, 0.0), (10.0, 1.0)], 10.0, 1.0) == []


def test_profiles_and_phase_portraits_of_an_impact_branch(tmp_path):
    """A short impact-oscillator branch: its diagram, the phase portraits and the profiles of
    its stored points are drawn from the problem's declarations (no capsule coordinates)."""
    out = tmp_path / "a.h5"
    res = run("continue", PROBLEMS / "impact_oscillator" / "runs" / "continue_A.toml", "--out", out, "--no-plot",
              "--set", "continuation.range=0.5,1.0", "--set", "settings.detect_pd=false",
              "--set", "settings.detect_ns=false", "--set", "settings.profile_every=2", "--quiet")
    assert res.exit_code == 0, res.output
    png = tmp_path / "d.png"
    res = run("plot", out, "--out", png, "--phase", "EP", "--profile", "#2")
    assert res.exit_code == 0, res.output
    for p in (png, tmp_path / "d_phase.png", tmp_path / "d_profile.png"):
        assert _png_ok(p), p
    with h5py.File(out, "r") as f:
        units = json.loads(f["branches"]["continue_A"].attrs["monitor_units"])
    assert "v_post" in units  # every monitor's unit is recorded, not only the parameters'


def test_problem_without_coordinates_reads_its_states(tmp_path):
    """A Problem that declares no coordinates has its states as coordinates (name, value, no unit):
    simulate's initial/final states, phase portraits and histories all work on them."""
    from hybridcont.cli.app import display_state
    from hybridcont.plot.figures import plot_time_history
    from hybridcont.simulation.simulator import simulate

    P = Problem(rp.forced_harmonic(), time_unit=1.0)
    assert list(P.coordinates) == ["x", "v", "s"] and P.phase_coordinates() == ["x", "v"]
    pv = P.pvec(P.parameter_values())
    Z = np.random.default_rng(1).normal(size=(5, 3))
    vals = P.coordinate_values(Z, pv)
    for i, n in enumerate(("x", "v", "s")):
        assert np.array_equal(vals[n], Z[:, i])
    z0 = P.initial_state({"x": 0.3, "v": -0.1}, pv)
    assert np.array_equal(z0, [0.3, -0.1, 0.0])
    res = simulate(P.system, pv, z0, t_end=20.0)
    shown = display_state(P, res.z_final, pv)
    assert [shown[n]["value"] for n in ("x", "v", "s")] == pytest.approx(list(res.z_final), abs=0)
    x_exact, v_exact = rp.forced_harmonic_exact(20.0, z0)  # s is reset every period; x, v are smooth
    assert shown["x"]["value"] == pytest.approx(float(x_exact), abs=1e-9)
    plot_time_history(res, P, tmp_path / "s.png")
    assert _png_ok(tmp_path / "s.png")
