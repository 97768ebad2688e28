"""The problem file printed in the README ("Problem files") runs as written: a forced oscillator
with a soft one-sided spring, x'' + c x' + x + k2 (x - g)_+ = A cos(2 pi t / T).

Independent truths: below the stop the orbit is the linear oscillator's,
x = Re(A e^{i w t} / (1 - w^2 + i c w)), w = 2 pi / T, so it grazes the stop where its amplitude
is g: (1 - w^2)^2 + (c w)^2 = (A / g)^2, i.e. T_g = 4.697925445 for the README's values."""
import json
import math

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main

from conftest import readme_problem

C, A, G = 0.1, 0.4, 0.5


def free_orbit(T):
    """(x, v) of the non-impacting orbit at the drive phase 0 and its amplitude."""
    w = 2 * math.pi / T
    den = (1 - w * w) ** 2 + (C * w) ** 2
    X, Y = A * (1 - w * w) / den, A * C * w / den
    return X, w * Y, math.hypot(X, Y)


def grazing_period():
    u = (2 - C * C + math.sqrt((2 - C * C) ** 2 - 4 * (1 - (A / G) ** 2))) / 2  # w^2 of the upper root
    return 2 * math.pi / math.sqrt(u)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return readme_problem(tmp_path_factory)


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def free_run(folder):
    """The run file that continues the linear orbit from T = 3 s up in T."""
    runf = folder / "runs" / "free_T.toml"
    runf.write_text('problem = ".."\nname = "free"\nout = "free_T.h5"\n[fixed]\nT = "3 s"\n'
                    '[continuation]\nparameter = "T"\nrange = ["2.5 s", "4.8 s"]\n'
                    '[start]\nx0 = {x = "0 mm"}\nperiods = 300\n'
                    '[settings]\nds = 0.05\nds_max = 0.2\nmax_steps = 300\n')
    return runf


def test_grazing_period_formula():
    assert grazing_period() == pytest.approx(4.697925445, abs=1e-9)
    assert free_orbit(grazing_period())[2] == pytest.approx(G, rel=1e-12)


def test_simulate_reaches_the_linear_orbit_below_the_stop(folder):
    res = run("simulate", folder, "--T", "3", "--x0", "x=0mm", "--periods", "300", "--quiet", "--json")
    assert res.exit_code == 0, res.stderr
    s = json.loads(res.stdout)
    X, V, amp = free_orbit(3.0)
    assert amp < G and s["mode_sequence"] == ["free"]
    assert s["final_state"]["x"]["value"] == pytest.approx(X * 1e3, abs=1e-6)  # mm
    assert s["final_state"]["v"]["value"] == pytest.approx(V, abs=1e-9)
    res = run("simulate", folder, "--set", "stiff", "--x0", "x=100mm", "--periods", "5", "--quiet", "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["parameters"]["k2"]["value"] == 100.0


def test_continuation_from_the_linear_orbit_finds_the_grazing_and_the_folds(folder, tmp_path):
    runf = free_run(folder)
    out = tmp_path / "free.h5"
    res = run("continue", runf, "--out", out, "--no-plot", "--quiet", "--json")
    assert res.exit_code == 0, res.stderr
    s = json.loads(res.stdout)
    assert s["coverage"]["fraction"] == pytest.approx(1.0)
    gr = [p["param"] for p in s["special_points"] if p["label"] == "GR"]
    sn = sorted(p["param"] for p in s["special_points"] if p["label"] == "SN")
    assert min(abs(t - grazing_period()) for t in gr) < 1e-6  # the linear orbit touches the stop
    # the impacting branch born there folds twice (hardening soft stop): just above T_g, then
    # back below it, where it turns into the stable large-contact orbit
    assert len(sn) == 2 and sn[0] < grazing_period() < sn[1] < grazing_period() + 0.01
    with h5py.File(out, "r") as f:
        pts = f["branches/free/points"]
        T, stable, xmax = pts["param"][:], pts["stable"][:], pts["x_max"][:]
    below = T < grazing_period() - 1e-3
    assert stable[below & (T < sn[0])].all()  # the linear orbit is stable below the stop
    # without monitors.py the problem's coordinates give the monitors (max/min over the orbit at
    # the collocation basis points, display unit mm): on the linear orbit x_max is its amplitude
    lin = T < sn[0]
    amp = 1e3 * np.array([free_orbit(t)[2] for t in T[lin]])
    assert np.all(xmax[lin] <= amp * (1 + 1e-6)) and np.all(xmax[lin] >= amp * (1 - 1e-4))  # sampled at 32 points per mesh interval
    from hybridcont.io.hdf5 import read_branch
    from hybridcont.plot.figures import default_monitors

    assert default_monitors(read_branch(out, "free")) == ["x_max"]  # not the period (= T) or the clock


def test_basins_find_both_orbits_and_tell_them_apart(folder, tmp_path):
    """At T = 4.5 the linear orbit (below the stop, analytic) and a large impacting orbit coexist;
    without an orbit summary the legend names them by mode sequence, the title by parameters."""
    png = tmp_path / "b.png"
    res = run("basins", "--problem", folder, "--T", "4.5", "--x", "x:-1000mm:1000mm:12", "--y", "v:-2:2:12",
              "--out", tmp_path / "b.h5", "--plot", png, "--quiet", "--json")
    assert res.exit_code == 0, res.stderr
    atts = json.loads(res.stdout)["attractors"]
    assert sorted(a["description"] for a in atts) == ["period-1 orbit (free > contact > free)",
                                                      "period-1 orbit (free)"]
    with h5py.File(tmp_path / "b.h5", "r") as f:
        seqs = [json.loads(s) if isinstance(s, str) else s for s in f["basins/attractors/mode_sequence"].asstr()[:]]
        z = f["basins/attractors/z_seed"][:]
    lin = [i for i, s in enumerate(seqs) if "contact" not in str(s)]
    X, V, _ = free_orbit(4.5)
    assert len(lin) == 1 and z[lin[0], :2] == pytest.approx([X, V], abs=1e-6)


def test_continuation_from_the_impacting_orbit_runs_through_both_folds_onto_the_linear_orbit(folder, tmp_path):
    """From the impacting orbit at T = 6 s, both directions: going down, the impacting branch folds
    at the same two folds as the branch traced up from the linear orbit (the previous test),
    grazes at T_g and goes on as the linear orbit (analytic amplitude) down to 2 s; no other
    grazing on the way (a known zero of the stop's guard read at a corner and kept after it had
    left zero once reported a grazing at 4.551 s and jumped there onto the linear orbit).  Going
    up, a second contact per period appears and vanishes again (two grazings; simulation between
    and beyond them), and the branch goes on up to 12 s (it used to turn back where the second
    contact vanishes, the located tangent's T component being -3e-9 there)."""
    runf = folder / "runs" / "cont_T.toml"
    runf.write_text('problem = ".."\nname = "T"\nout = "cont_T.h5"\n[fixed]\nT = "6 s"\n'
                    '[continuation]\nparameter = "T"\nrange = ["2 s", "12 s"]\n'
                    '[start]\nx0 = {x = "100 mm"}\nperiods = 300\n'
                    '[settings]\nds = 0.05\nds_max = 0.3\nmax_steps = 400\n')
    out = tmp_path / "cont.h5"
    res = run("continue", runf, "--out", out, "--no-plot", "--quiet", "--json")
    assert res.exit_code == 0, res.stderr
    s = json.loads(res.stdout)
    assert s["coverage"]["fraction"] == pytest.approx(1.0)
    below = [(p["label"], p["param"]) for p in s["special_points"] if p["label"] in ("GR", "SN") and p["param"] < 6]
    gr = [q for lab, q in below if lab == "GR"]
    sn = sorted(q for lab, q in below if lab == "SN")
    assert min(abs(t - grazing_period()) for t in gr) < 1e-6
    assert len(sn) == 2 and sn[0] < grazing_period() < sn[1] < grazing_period() + 0.01
    # the other change below 6 s: the impact crossing the Poincare section (phase 0), above T_g,
    # reported MS (it moves across the section; nothing grazes)
    across = [p["param"] for p in s["special_points"] if p["label"] == "MS" and "Poincare section" in p["info"]
              and p["param"] < 6]
    assert len(gr) == 1 and len(across) == 1 and grazing_period() < across[0] < 6, (gr, across)
    res = run("continue", free_run(folder), "--out", tmp_path / "free.h5", "--no-plot", "--quiet", "--json")
    assert res.exit_code == 0, res.stderr  # the same folds, reached from the linear orbit's side
    assert sorted(p["param"] for p in json.loads(res.stdout)["special_points"] if p["label"] == "SN") \
        == pytest.approx(sn, abs=1e-6)
    from hybridcont.io.hdf5 import read_profile

    with h5py.File(out, "r") as f:
        T = f["branches/T/points/param"][:]
    turns = np.flatnonzero(np.diff(np.sign(np.diff(T[T < 6]))) != 0)
    assert len(turns) == 2  # the two folds, and no other turn on the way down
    assert T[0] == pytest.approx(2.0)
    prof = read_profile(out, "T", 0)
    assert prof["modes"] == ["free"]
    assert float(np.max(prof["segments"][0][:, 0])) == pytest.approx(free_orbit(2.0)[2], rel=1e-3)
    up = sorted(p["param"] for p in s["special_points"] if p["label"] == "GR" and p["param"] > 6)
    across = [p["param"] for p in s["special_points"] if p["label"] == "MS" and "Poincare section" in p["info"]
              and p["param"] > 6]  # an impact moving across the section on the way (no grazing)
    assert len(up) == 2 and len(across) == 1 and T[-1] == pytest.approx(12.0) and np.all(np.diff(T[T > 6]) > 0)
    for T_sim, n_seg in ((0.5 * (up[0] + up[1]), 5), (up[1] + 0.1, 3)):  # two contacts between, one beyond
        res = run("simulate", folder, "--T", f"{T_sim}s", "--x0", "x=100mm", "--periods", "400", "--quiet", "--json")
        assert res.exit_code == 0 and len(json.loads(res.stdout)["mode_sequence"]) == n_seg
