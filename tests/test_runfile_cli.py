"""Run files and the continue/info/plot commands: overrides, starts (simulation, stored point,
basin attractor), HDF5 written point by point and readable, bad input -> one-line errors."""
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main
from hybridcont.io.hdf5 import read_branch, read_profile
from hybridcont.status import Status
from short_runs import capsule_run

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = ROOT / "problems" / "capsule"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def _runfile(tmp_path, extra=""):
    text = capsule_run(tmp_path / "br.h5", extra=extra)
    p = tmp_path / "run.toml"
    p.write_text(text)
    return p


def test_continue_writes_branch_and_info(tmp_path):
    rf = _runfile(tmp_path)
    res = run("continue", rf, "--json", "--quiet")
    assert res.exit_code == 0, res.stderr
    s = json.loads(res.output)
    assert s["points"] >= 3 and s["special_points"][-1]["label"] == "EP"
    assert abs(s["special_points"][-1]["param"] - 70.5) < 1e-9
    br = read_branch(tmp_path / "br.h5")
    assert br["attrs"]["status"] == 1 and br["attrs"]["parameter"] == "T"
    T = br["points"]["param"]
    assert np.all(np.diff(T) > 0) and T[0] == pytest.approx(70.0)
    # the non-impacting orbit: the capsule never moves, no contact
    assert np.all(br["points"]["Vavg"] == 0) and np.all(br["points"]["Tc"] == 0)
    assert np.all(br["points"]["stable"] == 1)
    with h5py.File(tmp_path / "br.h5", "r") as f:
        assert f.attrs["hybridcont_version"] and "continue" in f.attrs["command"]
    res = run("info", tmp_path / "br.h5", "--json")
    assert res.exit_code == 0
    info = json.loads(res.output)
    assert info["branches"][0]["points"] == len(T)
    res = run("plot", tmp_path / "br.h5", "--y", "Xr_max", "--out", tmp_path / "d.png")
    assert res.exit_code == 0 and (tmp_path / "d.png").stat().st_size > 5000
    # restart from the stored end point: same orbit
    prof = read_profile(tmp_path / "br.h5", "short", br["special"][-1]["index"])
    assert prof["modes"] == ["NC-Vc0-ON", "NC-Vc0-OFF"]


def test_overrides_and_start_from_file(tmp_path):
    rf = _runfile(tmp_path)
    assert run("continue", rf, "--quiet", "--no-plot").exit_code == 0
    rf2 = tmp_path / "run2.toml"
    rf2.write_text(rf.read_text().replace('x0 = {Xr = "1.57 mm", Vr = "-108.6 mm/s"}',
                                          f'file = "{tmp_path / "br.h5"}"\nlabel = "EP"')
                   .replace('range = ["69.9 ms", "70.5 ms"]', 'range = ["69.0 ms", "70.6 ms"]'))
    res = run("continue", rf2, "--set", "continuation.direction=-1", "--set", "settings.max_steps=3",
              "--out", tmp_path / "br2.h5", "--quiet", "--no-plot", "--json")
    assert res.exit_code == 0, res.stderr
    br = read_branch(tmp_path / "br2.h5")
    T = br["points"]["param"]
    assert T[0] == pytest.approx(70.5, abs=1e-9) and np.all(np.diff(T) < 0)


@pytest.mark.parametrize("args, needle", [
    (["--set", "Pd=3kg"], "Pd"),
    (["--set", "settings.bogus=1"], "unknown key 'bogus' in [settings]"),
    (["--set", "T=80ms"], "outside the range"),
    (["--set", "nonsense"], "KEY=VALUE"),
])
def test_bad_runs_give_one_line_errors(tmp_path, args, needle):
    rf = _runfile(tmp_path)
    res = run("continue", rf, *args, "--quiet")
    assert res.exit_code == 2, res.output
    assert needle in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_malformed_run_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("problem = \n")
    res = run("continue", p)
    assert res.exit_code == 2 and "not valid TOML" in res.stderr
    p.write_text('problem = "x"\nbogus = 1\n')
    res = run("continue", p)
    assert res.exit_code == 2 and "unknown key" in res.stderr


def test_start_from_basin_attractor_and_overlay(tmp_path):
    from hybridcont.explore.basins import BasinJob, BasinSettings, GridAxis, compute_basins
    from hybridcont import load_problem
    from hybridcont.explore.sweep import branches_from_file

    P = load_problem(CAPSULE)
    vals = P.parameter_values("aluminium", {"T": "70ms"})
    job = BasinJob(P, vals, GridAxis.linspace(P, "Xr", "1.5mm", "1.6mm", 2),
                   GridAxis.linspace(P, "Vr", "-110mm/s", "-108mm/s", 2), settings=BasinSettings())
    compute_basins(job, executor="serial", out=tmp_path / "b.h5", progress=False)
    rf = _runfile(tmp_path)
    rf.write_text(rf.read_text().replace('x0 = {Xr = "1.57 mm", Vr = "-108.6 mm/s"}',
                                         f'file = "{tmp_path / "b.h5"}"\nattractor = 0'))
    res = run("continue", rf, "--quiet", "--no-plot", "--json", "--set", "settings.max_steps=2")
    assert res.exit_code == 0, res.stderr
    brs = branches_from_file(tmp_path / "br.h5", parameter="T")
    assert brs[0]["parameter"][0] == pytest.approx(0.070) and brs[0]["stable"].all()


def test_interrupted_run_leaves_valid_file(tmp_path, monkeypatch):
    """A run that fails after a few points keeps them in a valid file, with the reason."""
    import hybridcont.orbits.driver as orbits
    from hybridcont.runs.runfile import execute_run, load_run, prepare_run

    rf = _runfile(tmp_path)
    cr = prepare_run(load_run(rf))
    orig = orbits._Tracer._record
    calls = {"n": 0}

    def failing(*a, **k):
        calls["n"] += 1
        if calls["n"] > 3:
            raise RuntimeError("simulated crash")
        return orig(*a, **k)

    monkeypatch.setattr(orbits._Tracer, "_record", failing)
    with pytest.raises(RuntimeError):
        execute_run(cr)
    br = read_branch(tmp_path / "br.h5")
    assert len(br["points"]["param"]) == 3
    assert br["attrs"]["status"] == Status.FAILED and "simulated crash" in br["attrs"]["message"]
    # the CLI reports an interruption in one line and keeps the file
    res = run("info", tmp_path / "br.h5", "--json")
    assert res.exit_code == 0 and json.loads(res.output)["branches"][0]["points"] == 3


def test_phase_portraits(tmp_path):
    rf = _runfile(tmp_path)
    assert run("continue", rf, "--quiet", "--no-plot").exit_code == 0
    res = run("plot", tmp_path / "br.h5", "--phase", "EP", "--out", tmp_path / "p.png")
    assert res.exit_code == 0, res.stderr
    assert (tmp_path / "p_phase.png").stat().st_size > 5000
    res = run("plot", tmp_path / "br.h5", "--phase", "PD")
    assert res.exit_code == 2 and "no stored profiles" in res.stderr
