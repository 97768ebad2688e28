"""CLI: `hybridcont simulate` end to end, bad inputs give one-line errors and exit code 2."""
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = str(ROOT / "problems" / "capsule")


def run(*args):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


@pytest.mark.parametrize("args, needle", [
    (["--surface", "glass"], "unknown surface 'glass'"),
    (["--D", "1.2"], "parameter D"),
    (["--D", "0"], "parameter D"),
    (["--T", "-5ms"], "parameter T"),
    (["--T", "72.2mss"], "cannot read '72.2mss'"),
    (["--Pd", "3kg"], "is a mass but a force is expected"),
    (["--x0", "Q=1mm"], "unknown initial coordinate 'Q'"),
    (["--x0", "Xr"], "is not NAME=VALUE"),
    (["--x0", "Xr=1kg"], "Xr"),
    (["--nonsense", "1"], "unknown parameter 'nonsense'"),
    (["--f", "0Hz"], "f"),
    (["--periods", "0"], "--periods"),
    (["--D", "0.4:0.5:3"], "the character(s) : have no place in a quantity"),  # pint read it as 0.4*0.5*3
    (["--T", "72,2ms"], "the character(s) , have no place"),
    (["--vary", "D=0.4:0.5:x"], "N must be an integer"),
])
def test_bad_input_one_line_exit_2(args, needle):
    res = run("simulate", CAPSULE, "--periods", "2", *args) if args[0] != "--periods" else run("simulate", CAPSULE, *args)
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert err.startswith("error: ") and needle in err, err
    assert len(err.splitlines()) == 1
    assert "Traceback" not in res.output + res.stderr


def test_missing_problem_folder(tmp_path):
    res = run("simulate", str(tmp_path / "nope"))
    assert res.exit_code == 2 and "no problem file" in res.stderr


def test_malformed_problem_file(tmp_path):
    (tmp_path / "problem.py").write_text("def build_problem(:\n")
    res = run("simulate", str(tmp_path))
    assert res.exit_code == 2 and "cannot load the problem file" in res.stderr and "line 1" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_simulate_json_h5_png(tmp_path):
    out, png = tmp_path / "run.h5", tmp_path / "run.png"
    res = run("simulate", CAPSULE, "--surface", "aluminium", "--Pd", "172.4mN", "--T", "72.2ms", "--D", "0.5",
              "--x0", "Xr=3mm,Vr=-100mm/s", "--periods", "200", "--out", str(out), "--plot", str(png), "--json")
    assert res.exit_code == 0, res.stderr
    s = json.loads(res.output)
    assert s["k"] == 1
    assert s["mode_sequence"] and all(isinstance(m, str) for m in s["mode_sequence"])
    assert set(s["final_state"]) >= {"Xr", "Vr", "Vc", "Xc"}
    assert s["units"]["Vavg"] == "mm/s" and s["units"]["Tc"] == "ms"
    assert png.stat().st_size > 10_000
    # independent check of Vavg and Tc from the stored sampled history (SI units)
    with h5py.File(out, "r") as f:
        assert f.attrs["hybridcont_version"]
        h = f["simulation/history"]
        t, xc, xr = h["time"][()], h["Xc"][()], h["Xr"][()]
        T = 0.0722
        t1 = t[-1]
        t0 = t1 - T
        sel = t >= t0 - 1e-12
        vavg = (xc[-1] - np.interp(t0, t, xc)) / T
        assert vavg * 1e3 == pytest.approx(s["Vavg"], rel=1e-4)
        dt = np.diff(t[sel])
        in_contact = (xr[sel][:-1] >= 3.4e-3) | (xr[sel][:-1] <= 0.0)
        tc = float(np.sum(dt[in_contact]))
        assert tc * 1e3 == pytest.approx(s["Tc"], abs=2 * float(np.max(dt)) * 1e3)


def test_frequency_alias_and_parameter_file(tmp_path):
    pfile = tmp_path / "p.toml"
    pfile.write_text('[parameters]\nmu = 0.25\nk1 = "0.05 kN/m"\n')
    res = run("simulate", CAPSULE, "--surface", "intestine", "--params", str(pfile), "--f", "18.5Hz", "--Pd", "275.8mN",
              "--periods", "3", "--json")
    assert res.exit_code == 0, res.stderr
    s = json.loads(res.output)
    assert s["parameters"]["T"]["value"] == pytest.approx(1000 / 18.5)
    assert s["parameters"]["mu"]["value"] == 0.25
    assert s["parameters"]["k1"]["value"] == pytest.approx(0.05)
    bad = tmp_path / "bad.toml"
    bad.write_text("[parameters]\nmu = \n")
    res = run("simulate", CAPSULE, "--params", str(bad), "--periods", "2")
    assert res.exit_code == 2 and "not valid TOML" in res.stderr


def test_vary_evenly_spaced_values():
    """simulate --vary NAME=LO:HI:N runs N evenly spaced values (as campaign --vary does), each
    the same as a single run at that value."""
    res = run("simulate", CAPSULE, "--periods", "30", "--vary", "D=0.46:0.5:3", "--quiet", "--json")
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)["runs"]
    assert [float(r["value"]) for r in rows] == pytest.approx([0.46, 0.48, 0.5])
    one = json.loads(run("simulate", CAPSULE, "--periods", "30", "--D", "0.48", "--quiet", "--json").stdout)
    assert rows[1]["k"] == one["k"]
    assert rows[1]["Vavg"] == pytest.approx(one["Vavg"], rel=1e-9, abs=1e-12)


def test_set_assignment_is_a_parameter_override_and_errors_are_json_too():
    """``simulate --set NAME=VALUE`` sets a parameter as ``continue --set`` does (it was read as a
    parameter-set name); ``--set NAME`` still picks a set.  A failing command with ``--json``
    prints its error as a JSON document as well as the one stderr line."""
    a = json.loads(run("simulate", CAPSULE, "--periods", "3", "--quiet", "--json", "--set", "Pd=0.2N",
                       "--set", "aluminium").output)
    b = json.loads(run("simulate", CAPSULE, "--periods", "3", "--quiet", "--json", "--Pd", "200mN",
                       "--surface", "aluminium").output)
    assert a["parameters"]["Pd"]["value"] == pytest.approx(200.0) and a == b
    res = run("simulate", CAPSULE, "--periods", "3", "--json", "--set", "Pd=-3mN")
    assert res.exit_code == 2
    err = res.stderr.strip()
    assert err.startswith("error: parameter Pd") and len(err.splitlines()) == 1
    assert json.loads(res.stdout) == {"status": 2, "error": err[len("error: "):]}
