"""Regions of a two-parameter plane classified by simulation (hybridcont.explore.regions, plot --regions),
and displacement histories of period-2 orbits (simulate --vary, plot --profile)."""
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont import load_problem, simulate
from hybridcont.cli.app import main
from hybridcont.explore.regions import RegionJob, classify, compute_regions, read_regions, regions_for_file

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = ROOT / "problems" / "capsule"
# the three coexisting attractors at T = 72.2 ms (README, basins): front and back contacts,
# front contacts only, no contact
ICS_72P2 = [{"Xr": "1mm"}, {"Xr": "3mm", "Vr": "-100mm/s"}, {"Xr": "1.5mm", "Vr": "-112mm/s"}]


def _cli(*args, code=0):
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert r.exit_code == code, r.stderr
    return r


@pytest.fixture(scope="module")
def capsule():
    return load_problem(CAPSULE)


def _steady_vavg(P, values, ic):
    pv = P.pvec(values)
    r = simulate(P.system, pv, P.initial_state(ic, pv), periods=500)
    assert r.steady is not None
    return P.summarize(r.steady, pv)["Vavg"]


def test_classification_matches_direct_simulation(capsule):
    P = capsule
    vals = P.parameter_values("aluminium", {"Pd": "172.4mN", "D": 0.5, "T": "72.2ms"})
    job = RegionJob(P, vals, "D", "T", [0.5, 0.505], [0.0722, 0.080], initial=ICS_72P2)
    res = compute_regions(job, executor="serial", progress=False)
    # independent truth: plain simulations from the three initial conditions, 500 periods each
    truth = {}
    for iy, T in enumerate(("72.2ms", "80ms")):
        v = sorted(round(_steady_vavg(P, {**vals, "T": P.parse_parameter("T", T)[1]}, ic), 5) for ic in ICS_72P2)
        truth[iy] = sorted(set(v))
    assert len(truth[0]) == 3 and len(truth[1]) == 1
    got = sorted(round(a["quantities"]["Vavg"], 5) for a in res.attractors[0][0])
    assert got == truth[0]
    assert res.n_attractors[0, 0] == 3 and res.n_attractors[1, 0] == 1 and res.n_attractors[1, 1] == 1
    codes, names = classify(res, "multistability")
    assert names[codes[0, 0]] == "multistable" and names[codes[1, 0]] == "monostable"
    codes, names = classify(res, "progression")
    assert names[codes[0, 0]] == "forward or none" and names[codes[1, 0]] == "forward"
    assert names[codes[1, 1]] == "forward"


# fold curves of fig7b as computed by `hybridcont continue fig7b.toml` (T in ms against D)
_F1 = ([0.47, 0.48, 0.49, 0.50, 0.51], [75.529, 74.43, 73.35, 72.283, 71.200])
_F2 = ([0.47, 0.48, 0.49, 0.50, 0.51], [57.292, 57.10, 57.09, 57.260, 57.605])


def _fake_fold_file(path, P):
    """A continuation file holding two curves in (D, T) in the layout of hybridcont.io.hdf5."""
    vals = P.parameter_values("aluminium", {"Pd": "172.4mN", "D": 0.5, "T": "72.2ms"})
    with h5py.File(path, "w") as f:
        for name, (D, T) in (("F1", _F1), ("F2", _F2)):
            g = f.create_group(f"branches/{name}")
            g.attrs.update(parameter="D", unit="", parameters=json.dumps(vals), problem_path=str(CAPSULE),
                           extra_parameters=json.dumps(["T"]), status=1, message="test curve")
            pts = g.create_group("points")
            pts["index"] = np.arange(len(D))
            pts["param"] = np.array(D, float)
            pts["T"] = np.array(T, float)
            pts["stable"] = np.ones(len(D), np.int8)


def test_region_labels_land_between_the_fold_curves(tmp_path, capsule):
    h5 = tmp_path / "folds.h5"
    _fake_fold_file(h5, capsule)
    png = tmp_path / "regions.png"
    summ = regions_for_file(h5, ["multistability", "progression"], png, grid=(5, 7), yrange=("52ms", "80ms"),
                            executor="process", progress=False)
    assert png.is_file() and summ["recomputed"]
    res = read_regions(h5, "D", "T")
    assert res is not None and res.n_attractors.shape == (7, 5)
    codes, names = classify(res, "multistability")
    D, T = res.display("x"), res.display("y")
    for iy, t in enumerate(T):
        for ix, d in enumerate(D):
            t1, t2 = np.interp(d, *_F1), np.interp(d, *_F2)
            if min(abs(t - t1), abs(t - t2)) < 0.5:
                continue
            want = "bistable" if t2 < t < t1 else "monostable"
            assert names[codes[iy, ix]] == want, (d, t)
    regs = summ["classifiers"]["multistability"]["regions"]
    inside = [r for r in regs if r["class"] == "bistable"]
    assert len(inside) == 1
    d, t = inside[0]["label_at"]
    assert np.interp(d, *_F2) < t < np.interp(d, *_F1)
    outside = [r for r in regs if r["class"] == "monostable"]
    assert len(outside) == 2
    for r in outside:
        d, t = r["label_at"]
        assert t > np.interp(d, *_F1) or t < np.interp(d, *_F2)
    with h5py.File(h5, "r") as f:
        assert "regions/D_T/classes/multistability" in f and "regions/D_T/records/quantities/Vavg" in f
    # a re-plot reads the stored sampling
    again = regions_for_file(h5, ["progression"], tmp_path / "again.png", grid=(5, 7), yrange=("52ms", "80ms"),
                             executor="serial", progress=False)
    assert not again["recomputed"]
    assert again["classifiers"]["progression"]["shares"] == summ["classifiers"]["progression"]["shares"]


def test_plot_regions_cli_json(tmp_path, capsule):
    h5 = tmp_path / "folds.h5"
    _fake_fold_file(h5, capsule)
    r = _cli("plot", h5, "--regions", "multistability", "--grid", "3x3", "--chains", "y", "--json", "--quiet",
             "--workers", "1", "--out", tmp_path / "m.png")
    out = json.loads(r.stdout)
    assert out["plots"] == [str(tmp_path / "m.png")] and (tmp_path / "m.png").is_file()
    assert out["regions"]["grid"] == [3, 3] and out["regions"]["simulations"] == 3 * 2 * 3 + 9
    bad = _cli("plot", h5, "--regions", "colour", code=2)
    assert "unknown region classifier" in bad.stderr


def test_run_file_plot_regions(tmp_path, capsule):
    from hybridcont.cli.continuation import _run_file_regions

    h5 = tmp_path / "folds.h5"
    _fake_fold_file(h5, capsule)
    run = {"plot": {"y": ["T"], "regions": ["multistability"], "grid": [3, 4], "chains": ["y"],
                    "initial": [{"Xr": "1 mm"}], "options": {"transient": 100}}}
    summ = _run_file_regions(run, h5, tmp_path / "folds.png", True, None)
    assert (tmp_path / "folds_regions.png").is_file() and summ["grid"] == [3, 4]
    assert summ["simulations"] == 3 * 2 * 4 + 12
    assert _run_file_regions({"plot": {"y": ["T"]}}, h5, tmp_path / "folds.png", True, None) is None


def test_period2_histories_alternate(tmp_path):
    png = tmp_path / "fig9bcd.png"
    r = _cli("simulate", CAPSULE, "--surface", "intestine", "--Pd", "275.8mN", "--f", "18.5Hz",
             "--vary", "D=0.48,0.47", "--periods", "400", "--plot-periods", "4", "--plot", png, "--json")
    out = json.loads(r.stdout)
    assert png.is_file()
    p1, p2 = out["runs"]
    assert p1["k"] == 1 and p2["k"] == 2
    d1, d2 = np.array(p1["displacement_per_period"]), np.array(p2["displacement_per_period"])
    assert np.allclose(d1, d1[0], rtol=1e-6)  # period 1: the same step every forcing period
    assert abs(d2[0] - d2[1]) > 0.5 * max(abs(d2[0]), abs(d2[1]))  # period 2: alternating steps
    assert np.allclose(d2[:2], d2[2:], rtol=1e-6)
    assert np.mean(d2[:2]) > 0  # forward progression (Vavg > 0)


_P2_RUN = """
problem = "{problem}"
surface = "intestine"
out = "p2.h5"
name = "p2"
[fixed]
Pd = "275.8 mN"
f = "18.5 Hz"
D = 0.47
[continuation]
parameter = "D"
range = [0.465, 0.475]
direction = "down"
[start]
x0 = {{Xr = "1 mm"}}
periods = 400
period_k = 2
[settings]
ds = 0.002
ds_max = 0.002
max_steps = 1
ntst = 10
ncol = 4
profile_every = 1
detect_pd = false
detect_ns = false
"""


def test_period2_profile_plot_matches_simulation(tmp_path):
    run = tmp_path / "p2.toml"
    run.write_text(_P2_RUN.format(problem=CAPSULE))
    _cli("continue", run, "--no-plot", "--quiet")
    r = _cli("plot", tmp_path / "p2.h5", "--profile", "#0", "--json", "--out", tmp_path / "p2.png")
    out = json.loads(r.stdout)
    assert (tmp_path / "p2_profile.png").is_file()
    prof = out["profiles"][0]
    assert prof["k"] == 2
    d = np.array(prof["displacement_per_period"])
    assert len(d) == 4 and abs(d[0] - d[1]) > 0.5 * max(abs(d[0]), abs(d[1]))
    # the same two steps as the simulated steady state at D = 0.47 (up to which half comes first)
    sim = _cli("simulate", CAPSULE, "--surface", "intestine", "--Pd", "275.8mN", "--f", "18.5Hz", "--vary", "D=0.47",
               "--periods", "400", "--plot-periods", "2", "--plot", tmp_path / "s.png", "--json")
    ds = json.loads(sim.stdout)["runs"][0]["displacement_per_period"]
    assert sorted(d[:2]) == pytest.approx(sorted(ds), rel=1e-5)
