"""Readers and validators of runs, datasets (folder, HDF5) and sweeps; synth output round trip."""
import json
from pathlib import Path

import numpy as np
import pytest

from hybridcont.measure.data import read_dataset, read_run, read_sweep, write_dataset_h5, write_run, Run
from hybridcont.errors import InputError
from hybridcont.model.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
SURF = load_problem(ROOT / "problems" / "capsule")  # the capsule's record format (its measurement model)


def _run(tmp_path, name="r1", n=600, fs=1000.0, **meta):
    t = np.arange(n) / fs
    fe = ((t % 0.05) < 0.025).astype(float)
    r = Run(name, t, {"xc": 1e-3 * np.sin(t), "am": np.cos(t), "fe": fe}, {"Pd": 0.18, "T": 0.05, "D": 0.5},
            "aluminium", fs, set_key="surface")
    write_run(tmp_path, r)
    if meta:
        p = tmp_path / f"{name}.json"
        m = json.loads(p.read_text())
        m.update(meta)
        m = {k: v for k, v in m.items() if v is not None}
        p.write_text(json.dumps(m))
    return tmp_path / f"{name}.csv"


def _edit_line(path, line, text):
    lines = path.read_text().splitlines()
    lines[line - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_roundtrip_and_units(tmp_path):
    p = _run(tmp_path)
    r = read_run(p, SURF)
    assert r.T == 0.05 and r.Pd == 0.18 and len(r.t) == 600
    # f instead of T, xc in mm
    m = json.loads((tmp_path / "r1.json").read_text())
    del m["T"]
    m["f"] = 20.0
    m["units"] = {"xc": "mm"}
    (tmp_path / "r1.json").write_text(json.dumps(m))
    r2 = read_run(p, SURF)
    assert abs(r2.T - 0.05) < 1e-12
    assert np.allclose(r2.xc, r.xc * 1e-3)


def test_dataset_folder_and_h5(tmp_path):
    _run(tmp_path, "a")
    _run(tmp_path, "b")
    runs = read_dataset(tmp_path, SURF)
    assert [r.name for r in runs] == ["a", "b"]
    h5 = write_dataset_h5(tmp_path / "d.h5", runs)
    runs2 = read_dataset(h5, SURF)
    assert [r.name for r in runs2] == ["a", "b"] and np.allclose(runs2[0].am, runs[0].am)


@pytest.mark.parametrize("edit, needle", [
    (lambda p: _edit_line(p, 1, "t,xc,fe"), "line 1: missing column 'am'"),
    (lambda p: _edit_line(p, 7, "0.005,nan,0.1,1"), "line 7: column 'xc' is nan"),
    (lambda p: _edit_line(p, 9, "0.001,0,0,1"), "line 9: time is not increasing"),
    (lambda p: _edit_line(p, 5, "0.003,0,0,0.5"), "line 5: column 'fe' is 0.5; it must be one of 0, 1"),
    (lambda p: _edit_line(p, 5, "0.003,abc,0,1"), "line 5: column 'xc' value 'abc' is not a number"),
])
def test_bad_csv(tmp_path, edit, needle):
    p = _run(tmp_path)
    edit(p)
    with pytest.raises(InputError) as ei:
        read_run(p, SURF)
    assert needle in str(ei.value) and str(p) in str(ei.value)


@pytest.mark.parametrize("meta, needle", [
    ({"sampling_hz": 500}, "sampling_hz = 500"),
    ({"surface": "glass"}, "unknown surface 'glass'"),
    ({"D": 1.5}, "\"D\": parameter D = 1.5 is out of range (0, 1)"),
    ({"Pd": None}, "missing \"Pd\""),
    ({"f": 20.0}, "either \"T\" or \"f\""),
])
def test_bad_sidecar(tmp_path, meta, needle):
    p = _run(tmp_path, **meta)
    with pytest.raises(InputError) as ei:
        read_run(p, SURF)
    assert needle in str(ei.value) and "r1.json" in str(ei.value)


def test_nothing_half_loaded(tmp_path):
    _run(tmp_path, "a")
    p = _run(tmp_path, "b")
    _edit_line(p, 3, "0.001,nan,0,1")
    with pytest.raises(InputError, match="b.csv, line 3"):
        read_dataset(tmp_path, SURF)
    (tmp_path / "a.json").unlink()
    with pytest.raises(InputError, match="sidecar"):
        read_run(tmp_path / "a.csv", SURF)


def test_sweep(tmp_path):
    (tmp_path / "s.csv").write_text("f,vavg\n10,0.001\n12,0.002\n")
    (tmp_path / "s.json").write_text(json.dumps({"surface": "intestine", "Pd": 0.2758, "D": 0.5}))
    s = read_sweep(tmp_path / "s.csv", SURF)
    assert s.parameter == "T" and np.allclose(s.values, [0.1, 1 / 12])
    (tmp_path / "s.csv").write_text("f,D,vavg\n10,0.5,0.001\n11,0.5,0.001\n")
    with pytest.raises(InputError, match="exactly one parameter column"):
        read_sweep(tmp_path / "s.csv", SURF)
    # a folder with a sweep and runs: the dataset reader skips the sweep
    (tmp_path / "s.csv").write_text("T,vavg\n0.1,0.001\n0.2,0.002\n")
    _run(tmp_path, "a")
    assert [r.name for r in read_dataset(tmp_path, SURF)] == ["a"]


def _branch_file(path, T_ms, vavg_mm_s, stable, label_at=None):
    import h5py

    with h5py.File(path, "w") as f:
        g = f.create_group("branches").create_group("b1")
        g.attrs["parameter"] = "T"
        g.attrs["unit"] = "ms"
        p = g.create_group("points")
        p["param"] = np.asarray(T_ms, float)
        p["Vavg"] = np.asarray(vavg_mm_s, float)
        p["stable"] = np.asarray(stable, np.int8)
        if label_at is not None:
            s = g.create_group("special")
            s["index"] = np.array([label_at])
            s["label"] = np.array([b"PD"])
            s["info"] = np.array([b"period doubling"])
            s["param"] = np.array([T_ms[label_at]])
            s["Vavg"] = np.array([vavg_mm_s[label_at]])
    return path


def test_sweep_against_branches(tmp_path):
    """compare-sweep: discrepancy per measured point to the nearest stable branch value."""
    from click.testing import CliRunner

    from hybridcont.cli.app import main
    from hybridcont.measure.sweeps import sweep_discrepancy
    from hybridcont.io.hdf5 import read_branch

    (tmp_path / "sw.csv").write_text("T,vavg\n0.06,0.0100\n0.08,0.0120\n0.105,0.0150\n0.13,0.0100\n")
    (tmp_path / "sw.json").write_text(json.dumps({"surface": "aluminium", "Pd": 0.1833, "D": 0.5}))
    T = [50, 70, 90, 110, 120]
    model = _branch_file(tmp_path / "model.h5", T, [8, 10, 12, 14, 16], [1, 1, 1, 0, 0], label_at=3)
    refit = _branch_file(tmp_path / "refit.h5", T, [9.5, 10.5, 12.5, 14.5, 15], [1, 1, 1, 1, 1])
    sw = read_sweep(tmp_path / "sw.csv", SURF)
    rep = sweep_discrepancy(sw, {"model": [read_branch(model)], "refit": [read_branch(refit)]}, SURF)
    p0, p2, p3 = rep["points"][0], rep["points"][2], rep["points"][3]
    assert p0["model"]["model"] == pytest.approx(9e-3) and p0["model"]["discrepancy"] == pytest.approx(1e-3)
    assert p2["model"]["stable"] is False  # 105 ms: only the unstable part of the model branch
    assert p2["refit"]["stable"] and p2["refit"]["discrepancy"] == pytest.approx(1e-3)
    assert p3["model"]["model"] is None  # 130 ms: outside every branch
    assert rep["totals"]["model"]["covered"] == 2 and rep["totals"]["refit"]["covered"] == 3
    assert rep["totals"]["refit"]["rms"] < rep["totals"]["model"]["rms"]
    capsule = str(ROOT / "problems" / "capsule")
    r = CliRunner().invoke(main, ["compare-sweep", "--sweep", str(tmp_path / "sw.csv"), "--branches", str(model),
                                  "--branches", str(refit), "--plot", str(tmp_path / "sw.png"), "--json",
                                  "--problem", capsule])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["totals"]["refit"]["covered"] == 3
    assert (tmp_path / "sw.png").is_file()
    r = CliRunner().invoke(main, ["compare-sweep", "--sweep", str(tmp_path / "sw.csv"), "--branches", str(model),
                                  "--problem", capsule])
    assert r.exit_code == 0 and "rms discrepancy" in r.output, r.output
    r = CliRunner().invoke(main, ["compare-sweep", "--sweep", str(tmp_path / "sw.csv"), "--branches", str(model)])
    assert r.exit_code == 2 and "--problem" in r.stderr, r.output  # the hand-made file records no problem
    r = CliRunner().invoke(main, ["compare-sweep", "--sweep", str(tmp_path / "sw.csv"), "--branches",
                                  str(tmp_path / "none.h5"), "--problem", capsule])
    assert r.exit_code == 2 and "does not exist" in r.stderr


def test_sweep_against_real_continuation(tmp_path):
    """compare-sweep on a branch written by `hybridcont continue` (capsule, T from 90 to 94 ms) and a
    measured sweep made of simulated Vavg plus known offsets: the per-point discrepancy is the
    offset (the model value at each T from an independent steady-state simulation)."""
    from click.testing import CliRunner

    from hybridcont.cli.app import main
    from hybridcont.model.problem import load_problem
    from hybridcont.simulation.simulator import SimulationOptions, simulate

    capsule = Path(__file__).resolve().parents[1] / "problems" / "capsule"
    rf = tmp_path / "run.toml"
    rf.write_text(f'''problem = "{capsule}"
surface = "aluminium"
out = "{tmp_path / 'br.h5'}"
name = "T90"
[fixed]
Pd = "183.3 mN"
D = 0.5
T = "90 ms"
[continuation]
parameter = "T"
range = ["88 ms", "94 ms"]
direction = "up"
[start]
x0 = {{Xr = "0 mm", Vr = "0 mm/s"}}
periods = 200
[settings]
ds = 0.5
ds_max = 1.0
max_steps = 14
''')
    runner = CliRunner()
    r = runner.invoke(main, ["continue", str(rf), "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    prob = load_problem(capsule)
    Ts = [0.0905, 0.0915, 0.0925, 0.0935]
    offsets = [1e-4, -2e-4, 0.0, 3e-4]
    model = []
    for T in Ts:
        pv = prob.pvec(prob.parameter_values("aluminium", {"Pd": 0.1833, "T": T, "D": 0.5}))
        res = simulate(prob.system, pv, prob.initial_state({}, pv), periods=400,
                       options=SimulationOptions(stop_at_steady=True, steady_tol=1e-10, rtol=1e-10, atol=1e-12))
        model.append(float(prob.summarize(res.steady, pv)["Vavg"]) * 1e-3)
    (tmp_path / "sw.csv").write_text("T,vavg\n" + "".join(f"{T},{v + o!r}\n" for T, v, o in zip(Ts, model, offsets)))
    (tmp_path / "sw.json").write_text(json.dumps({"surface": "aluminium", "Pd": 0.1833, "D": 0.5}))
    r = runner.invoke(main, ["compare-sweep", "--sweep", str(tmp_path / "sw.csv"), "--branches", str(tmp_path / "br.h5"),
                             "--plot", str(tmp_path / "sw.png"), "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    for p, T, v, o in zip(rep["points"], Ts, model, offsets):
        assert p["T"] == pytest.approx(T)
        assert p["model"]["stable"] is True
        assert p["model"]["model"] == pytest.approx(v, abs=2e-6)
        assert p["model"]["discrepancy"] == pytest.approx(o, abs=2e-6)
    tot = rep["totals"]["model"]
    assert tot["covered"] == 4 and tot["rms"] == pytest.approx(np.sqrt(np.mean(np.square(offsets))), abs=2e-6)
    assert tot["max_abs"] == pytest.approx(3e-4, abs=2e-6)
    assert (tmp_path / "sw.png").is_file()
