"""Sweeps, basins and regions on problems other than the capsule: the impact oscillator (headline
quantities without units), and a forced linear oscillator with no declared summary keys (with and
without an orbit summary), checked against closed forms; --json output parses without NaN."""
import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont import SimulationOptions, load_problem, simulate
from hybridcont.cli.app import main
from hybridcont.errors import InputError, ProblemDefinitionError
from hybridcont.explore import quantities as hq
from hybridcont.explore.basins import BasinJob, BasinSettings, GridAxis, attractor_seed, compute_basins
from hybridcont.explore.regions import RegionJob, classifier_for, classify, compute_regions
from hybridcont.explore.sweep import SweepJob, SweepSettings, compute_sweep, plot_sweep, read_sweep
from hybridcont.model.problem import Coordinate, Problem

from reference_problems import forced_harmonic

ROOT = Path(__file__).resolve().parents[1]
IMPACT = ROOT / "problems" / "impact_oscillator"


def _strict_json(text):
    """json.loads that refuses NaN/Infinity (not JSON)."""
    def bad(c):
        raise AssertionError(f"{c} in JSON output")

    return json.loads(text, parse_constant=bad)


# --------------------------------------------------------------------------
# the impact oscillator: headline quantities impacts, x1_max_segment_ends (no units)
# --------------------------------------------------------------------------
def test_impact_oscillator_sweep_cli_against_closed_form(tmp_path):
    out, png = tmp_path / "io.h5", tmp_path / "io.png"
    r = CliRunner().invoke(main, ["sweep", "--problem", str(IMPACT), "--parameter", "A", "--range", "0.05:0.15:0.1",
                                  "--x0", "x1=0", "--option", "transient=60,max_periods=80,directions=up",
                                  "--executor", "serial", "--quiet", "--json", "--out", str(out), "--plot", str(png)])
    assert r.exit_code == 0, r.output
    js = _strict_json(r.stdout)
    assert js["quantities"] == ["impacts", "x1_max_segment_ends"] and js["monitor"] == "impacts"
    assert "Vavg" not in r.stdout and "Tc" not in r.stdout
    assert png.stat().st_size > 10000
    low, high = js["per_value"]
    assert low["value"] == pytest.approx(0.05) and high["value"] == pytest.approx(0.15)
    # below grazing (A < 0.1 at k = w = 1): one non-impacting orbit; above: one impact per period
    assert [a["quantities"]["impacts"] for a in low["attractors"]] == [0]
    assert [a["quantities"]["impacts"] for a in high["attractors"]] == [1]
    res = read_sweep(out)
    assert res.quantities == ["impacts", "x1_max_segment_ends"]
    with h5py.File(out, "r") as f:
        np.testing.assert_array_equal(f["sweep/records/quantities/impacts"][()], res.quantity("impacts"))
    prob = load_problem(IMPACT)
    for i in range(len(res.records["value"])):
        A, z = float(res.records["value"][i]), res.records["z"][i]
        if A < 0.1:
            # closed form: x1 = Re(A e^{i x3} / (k - w^2 + i c w)) = 10 A sin(x3); at the section
            # x3 = -pi: x1 = 0, x2 = -10 A (amplitude 10 A)
            assert z[0] == pytest.approx(0.0, abs=1e-7) and z[1] == pytest.approx(-10 * A, rel=1e-7)
            assert res.quantity("x1_max_segment_ends")[i] == pytest.approx(0.0, abs=1e-7)
        else:
            assert res.quantity("x1_max_segment_ends")[i] == pytest.approx(1.0, abs=1e-9)  # the stop d = 1
            # independent count: impacts in 20 periods of a plain simulation from the orbit point
            pv = prob.pvec(prob.parameter_values(None, {"A": A}))
            sim = simulate(prob.system, pv, z, periods=20, options=SimulationOptions(record=True))
            n = sum(1 for sg in sim.segments if sg.exit == "impact")
            assert n == 20 * int(res.quantity("impacts")[i])


# --------------------------------------------------------------------------
# a forced linear oscillator (exact flow) without summary keys
# --------------------------------------------------------------------------
def _section_state(omega, zeta, amp):
    """Closed form: the periodic orbit at the section s = 0, (x, v) = (X, omega Y)."""
    den = (1 - omega ** 2) ** 2 + (2 * zeta * omega) ** 2
    return amp * (1 - omega ** 2) / den, omega * amp * 2 * zeta * omega / den


def _section_summary(problem, steady, pvec):
    return {"x_section": float(steady.z_start[0]), "v_section": float(steady.z_start[1]),
            "samples": [1, 2], "description": "periodic, harmonic", "units": {"x_section": "m"}}


def _linear(summary=None):
    sys_ = forced_harmonic(omega=1.7, zeta=0.2, amp=0.8, affine=True)
    coords = {n: Coordinate(n, sys_.z[i], unit="m" if n == "x" else "") for i, n in enumerate(sys_.state_names)}
    return Problem(sys_, name="linear", coordinates=coords, initial_coordinates=tuple(sys_.state_names),
                   initial_defaults={"u": 1.0}, orbit_summary=summary)


def test_sweep_of_a_problem_without_headline_quantities():
    prob = _linear()
    vals = prob.parameter_values()
    job = SweepJob(prob, vals, "omega", [0.7, 1.7], [{"x": 0.3}], SweepSettings(transient=100, block=1))
    res = compute_sweep(job, executor="serial", progress=False)
    assert res.quantities == [] and res.default_monitor() == "k"
    s = res.summary()
    _strict_json(json.dumps(s))
    assert s["quantities"] == [] and all(a["quantities"] == {} for v in s["per_value"] for a in v["attractors"])
    for i in range(len(res.records["value"])):
        X, V = _section_state(float(res.records["value"][i]), 0.2, 0.8)
        assert res.records["z"][i][:2] == pytest.approx([X, V], abs=1e-8)
    assert len(res.multistable()) == 0


def test_headline_quantities_discovered_from_the_summary(tmp_path):
    """No summary_keys: every number of the orbit summary is a headline quantity, units as reported."""
    prob = _linear(_section_summary)
    assert not prob.summary_keys
    vals = prob.parameter_values()
    job = SweepJob(prob, vals, "omega", [0.7, 1.7], [{}], SweepSettings(transient=100, block=1, directions=("up",)))
    out = tmp_path / "lin.h5"
    res = compute_sweep(job, executor="serial", progress=False, out=out)
    assert res.quantities == ["x_section", "v_section"] and res.units == {"x_section": "m", "v_section": ""}
    for i, om in enumerate(res.records["value"]):
        X, V = _section_state(float(om), 0.2, 0.8)
        assert res.quantity("x_section")[i] == pytest.approx(X, abs=1e-8)
        assert res.quantity("v_section")[i] == pytest.approx(V, abs=1e-8)
    back = read_sweep(out)
    assert back.quantities == res.quantities and back.units == res.units
    with h5py.File(out, "r") as f:
        assert f["sweep/records/quantities/x_section"].attrs["unit"] == "m"
    assert plot_sweep(res, tmp_path / "lin.png").stat().st_size > 10000  # default monitor x_section [m]


def test_regions_sign_classifier_of_any_quantity():
    """sign:x_section on the plane (omega, amp): x_section = amp (1 - omega^2) / den changes sign at
    omega = 1 (closed form), whatever amp > 0."""
    prob = _linear(_section_summary)
    vals = prob.parameter_values()
    job = RegionJob(prob, vals, "omega", "amp", [0.7, 1.5], [0.5, 0.8], chains=(),
                    settings=SweepSettings(transient=100))
    res = compute_regions(job, executor="serial", progress=False)
    assert res.quantities == ["x_section", "v_section"]
    codes, names = classify(res, "sign:x_section")
    assert [names[c] for c in codes[:, 0]] == ["x_section > 0"] * 2
    assert [names[c] for c in codes[:, 1]] == ["x_section < 0"] * 2
    codes, names = classify(res, "sign:v_section")  # v_section > 0 for every omega (damping)
    assert {names[c] for c in codes.ravel()} == {"v_section > 0"}
    # a tolerance above |x_section| everywhere makes it zero
    big = max(abs(a["quantities"]["x_section"]) for row in res.attractors for lst in row for a in lst)
    codes, names = classify(res, "sign:x_section", tol=1.01 * big)
    assert {names[c] for c in codes.ravel()} == {"x_section = 0"}
    with pytest.raises(InputError, match="'Vavg' is not a headline quantity; known: x_section, v_section"):
        classify(res, "sign:Vavg")
    with pytest.raises(InputError, match="unknown region classifier 'progression'"):
        classify(res, "progression")


def test_basins_of_a_problem_without_summary_keys(tmp_path):
    """A linear oscillator has one attractor: the closed-form orbit, from every grid point."""
    prob = _linear(_section_summary)
    vals = prob.parameter_values()
    job = BasinJob(prob, vals, GridAxis("x", np.linspace(-1, 1, 3), "m", "m"), GridAxis("v", np.linspace(-1, 1, 3)),
                   {"u": 1.0}, BasinSettings(seed_points=0))
    out = tmp_path / "b.h5"
    res = compute_basins(job, executor="serial", progress=False, out=out)
    assert len(res.attractors) == 1 and np.all(res.labels == 0)
    a = res.attractors[0]
    X, V = _section_state(1.7, 0.2, 0.8)
    assert a.quantity("x_section") == pytest.approx(X, abs=1e-8)
    assert a.units == {"x_section": "m", "v_section": ""}
    assert "x_section = " in a.label() and " m," in a.label()
    s = res.summary()
    _strict_json(json.dumps(s))
    assert s["quantities"] == ["x_section", "v_section"]
    with h5py.File(out, "r") as f:
        assert f["basins/attractors/quantities/x_section"].attrs["unit"] == "m"
    seed = attractor_seed(out, 0, problem=prob)  # the continuation start of [start] file/attractor
    assert seed.steady.z_start[:2] == pytest.approx([X, V], abs=1e-8)


# --------------------------------------------------------------------------
# helpers and declarations
# --------------------------------------------------------------------------
def test_json_safe_and_same_quantities():
    d = hq.json_safe({"a": math.nan, "b": [np.float64(1.5), np.inf], "c": np.int64(2), "d": (1, None)})
    assert d == {"a": None, "b": [1.5, None], "c": 2, "d": [1, None]}
    assert hq.same_quantities({"q": 1.0, "r": math.nan}, {"q": 1.0 + 1e-9, "r": math.nan}, 1e-6)
    assert not hq.same_quantities({"q": 1.0}, {"q": 1.1}, 1e-6)
    assert not hq.same_quantities({"q": 1.0}, {"q": math.nan}, 1e-6)
    # canonical order: first quantity descending, then k, then the others ascending
    heads = [({"V": 1.0, "T": 2.0}, 1), ({"V": 3.0, "T": 1.0}, 2), ({"V": 1.0, "T": 1.0}, 1)]
    sc = hq.scales_of([h for h, _ in heads], ["V", "T"])
    order = sorted(range(3), key=lambda i: hq.canonical_key(heads[i][0], heads[i][1], ["V", "T"], sc))
    assert order == [1, 2, 0]


def test_declared_region_classifiers(tmp_path):
    capsule = load_problem(ROOT / "problems" / "capsule")
    fn = classifier_for("progression", capsule)
    assert fn.names == ("forward", "backward", "none", "both", "forward or none", "backward or none")
    assert fn.quantity == "Vavg" and fn.tol == 1e-3
    assert classifier_for("sign:Tc", capsule).names[0] == "Tc > 0"
    with pytest.raises(InputError, match="known: multistability, progression, sign:Vavg, sign:Tc"):
        classifier_for("colour", capsule)
    sys_ = forced_harmonic(affine=True)
    for spec, needle in [({"p": {"quantity": "x", "colour": 1}}, "unknown key"),
                         ({"p": {"positive": "up"}}, "at least 'quantity'"),
                         ({"sign:x": {"quantity": "x"}}, "not a valid classifier name"),
                         ({"p": {"quantity": "x", "tol": -1}}, "tol must be a non-negative number")]:
        with pytest.raises(ProblemDefinitionError, match=needle):
            Problem(sys_, plot_spec={"regions": spec})
    with pytest.raises(ProblemDefinitionError, match="not one of summary_keys"):
        Problem(sys_, plot_spec={"regions": {"p": {"quantity": "x"}}}, summary_keys=("y",))


@pytest.mark.slow
def test_duffing_sweep_finds_the_hysteresis_window_between_the_auto_folds(tmp_path):
    """A problem without orbit summary (no headline quantities): the up and down chains in w find
    two attractors exactly between the folds of the resonance curve, w = 2.0332952689 and
    3.3787224302 (AUTO-07p, problems/duffing); the plot falls back to the period k."""
    r = CliRunner().invoke(main, ["sweep", "--problem", str(ROOT / "problems" / "duffing"), "--parameter", "w",
                                  "--range", "1.9:3.5:0.2", "--option", "transient=100,max_periods=100",
                                  "--quiet", "--json", "--plot", str(tmp_path / "d.png")])
    assert r.exit_code == 0, r.output
    js = _strict_json(r.stdout)
    assert js["quantities"] == [] and js["monitor"] == "k"
    ms = js["multistable_values"]
    assert ms == pytest.approx([2.1, 2.3, 2.5, 2.7, 2.9, 3.1, 3.3])
    assert 2.0332952689 < min(ms) < 2.0332952689 + 0.2 and 3.3787224302 - 0.2 < max(ms) < 3.3787224302


@pytest.mark.slow
def test_impact_oscillator_regions_by_sign_of_impacts(tmp_path):
    """plot --regions sign:impacts over the closed-form grazing curve A_g(w) = sqrt((1 - w^2)^2 + (c w)^2)
    (d = 1): below it the non-impacting orbit exists (the chains in A follow it up from small A), so
    every sample well below has an attractor without impacts; above it that orbit would cross the
    stop, so no sample well above has one."""
    prob = load_problem(IMPACT)
    vals = prob.parameter_values()
    w = np.linspace(0.2, 1.41, 30)
    grazing = lambda x: np.sqrt((1 - x ** 2) ** 2 + (0.1 * x) ** 2)  # noqa: E731
    h5 = tmp_path / "graze.h5"
    with h5py.File(h5, "w") as f:  # a two-parameter branch file holding the closed-form curve
        g = f.create_group("branches/GR")
        g.attrs.update(parameter="w", unit="", parameters=json.dumps(vals), problem_path=str(IMPACT),
                       extra_parameters=json.dumps(["A"]), status=1, message="closed-form grazing curve")
        pts = g.create_group("points")
        pts["index"], pts["param"], pts["A"] = np.arange(w.size), w, grazing(w)
        pts["stable"] = np.ones(w.size, np.int8)
    r = CliRunner().invoke(main, ["plot", str(h5), "--regions", "sign:impacts", "--grid", "3x3", "--xrange", "0.6:1.2",
                                  "--yrange", "0.05:0.55", "--chains", "y", "--x0", "x1=0", "--region-option",
                                  "transient=60,max_periods=80", "--quiet", "--json", "--out", str(tmp_path / "r.png")])
    assert r.exit_code == 0, r.output
    js = _strict_json(r.stdout)["regions"]
    assert js["classifiers"]["sign:impacts"]["quantity"] == "impacts"
    from hybridcont.explore.regions import read_regions

    res = read_regions(h5, "w", "A", problem=prob)
    codes, names = classify(res, "sign:impacts")
    checked = 0
    for iy, A in enumerate(res.ys):
        for ix, om in enumerate(res.xs):
            cls = names[codes[iy, ix]] if codes[iy, ix] >= 0 else "unresolved"
            if A < 0.9 * grazing(om):
                assert cls in ("impacts = 0", "impacts > 0 or impacts = 0"), (om, A, cls)
                checked += 1
            elif A > 1.1 * grazing(om):
                assert cls in ("impacts > 0", "unresolved"), (om, A, cls)
                checked += 1
    assert checked >= 7
