"""Run-file execution: both directions stored along the arclength, coverage in info and --json,
exit status 3 for a failed branch, per-branch and chained switches, campaigns.

The problem is a small switching system written as a problem folder (as a user would, from the
README): x' = -x + u(mode), switches on at the phases pa and pb of the forcing, off at the
section; its periodic orbit is the fixed point of an explicit affine map
(reference_problems.switches_x0).
Switch chains use the bouncing ball's cascade (problems/bouncing_ball).
"""
from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main
from hybridcont.io.hdf5 import read_branch, read_profile
from reference_problems import switches_x0

ROOT = Path(__file__).resolve().parents[1]
BALL = ROOT / "problems" / "bouncing_ball"

PROBLEM = '''
import math
from hybridcont import Parameter, SystemBuilder
from hybridcont.model.problem import Coordinate, Problem

U = {"n": 0.0, "a": 1.0, "b": 2.0, "ab": 3.0}


def build_problem(**options):
    b = SystemBuilder("switches")
    x, th = b.states("x th")
    pa, pb = b.parameters(Parameter("pa", 1.0), Parameter("pb", 3.0))
    for m, u in U.items():
        b.mode(m, [-x + u, 1])
    b.guard("ga", th - pa)
    b.guard("gb", th - pb)
    b.guard("period", th - 2 * math.pi)
    b.transition("ga", direction=+1, source="n", target="a", name="a_on")
    b.transition("gb", direction=+1, source="n", target="b", name="b_on")
    b.transition("gb", direction=+1, source="a", target="ab", name="b_on")
    b.transition("ga", direction=+1, source="b", target="ab", name="a_on")
    for m in U:
        b.transition("period", direction=+1, source=m, target="n", reset={"th": th - 2 * math.pi}, name="period")
    b.poincare_section("period")
    b.forcing_period(2 * math.pi)
    system = b.build()
    coords = {"x": Coordinate("x", x), "th": Coordinate("th", th)}
    return Problem(system, name="switches", coordinates=coords, initial_coordinates=("x", "th"), time_unit=1.0)
'''


@pytest.fixture(scope="module")
def switches(tmp_path_factory):
    d = tmp_path_factory.mktemp("switches")
    (d / "problem.py").write_text(PROBLEM)
    return d


def _runfile(folder, tmp_path, extra="", cont='range = [1.0, 5.0]'):
    text = textwrap.dedent(f'''
        problem = "{folder}"
        out = "{tmp_path / 'br.h5'}"
        name = "sw"
        [fixed]
        pa = 2.0
        [continuation]
        parameter = "pa"
        {cont}
        [start]
        x0 = {{x = 0.5, th = 0.0}}
        mode = "n"
        periods = 60
        [settings]
        ds = 0.1
        ds_max = 0.3
        max_steps = 60
        ntst = 10
        ncol = 4
        ''') + extra
    p = tmp_path / "run.toml"
    p.write_text(text)
    return p


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_both_directions_stored_along_the_arclength(switches, tmp_path):
    rf = _runfile(switches, tmp_path)
    res = run("continue", rf, "--json", "--quiet", "--no-plot")
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    cov = s["coverage"]
    assert cov["complete"] and not cov["failed"] and cov["fraction"] == pytest.approx(1.0)
    assert [(e["direction"], e["reason"]) for e in cov["ends"]] == [("up", "range"), ("down", "range")]
    br = read_branch(tmp_path / "br.h5")
    q = br["points"]["param"]
    assert np.all(np.diff(q) > 0) and q[0] == pytest.approx(1.0) and q[-1] == pytest.approx(5.0)
    assert list(br["points"]["index"]) == list(range(len(q)))  # renumbered along the arclength
    labels = [sp["label"] for sp in br["special"]]
    assert labels == ["EP", "GR", "EP"]  # in arclength order: the swap at pa = pb = 3 between the ends
    assert br["special"][1]["param"] == pytest.approx(3.0, abs=1e-9)
    for i in br["profiles"]:  # every stored profile is the orbit of its point
        prof = read_profile(tmp_path / "br.h5", br["name"], i)
        assert prof["param"] == pytest.approx(q[i], abs=1e-12)
        assert prof["segments"][0][0][0] == pytest.approx(switches_x0(q[i], 3.0), abs=1e-9)
    # info shows the coverage of the branch
    res = run("info", tmp_path / "br.h5")
    assert res.exit_code == 0 and "coverage: pa 1..5" in res.output and "up   end: range" in res.output
    res = run("info", tmp_path / "br.h5", "--json")
    assert json.loads(res.output)["branches"][0]["coverage"]["ends"][1]["reason"] == "range"


def test_one_direction_when_asked(switches, tmp_path):
    rf = _runfile(switches, tmp_path, cont='range = [1.0, 5.0]\ndirection = "down"')
    s = json.loads(run("continue", rf, "--json", "--quiet", "--no-plot").output)
    assert [e["direction"] for e in s["coverage"]["ends"]] == ["down"]
    assert s["coverage"]["covered"] == pytest.approx([1.0, 2.0])


def test_failed_branch_exits_with_status_3_and_says_why(switches, tmp_path, monkeypatch):
    import hybridcont.orbits.driver as driver
    from hybridcont.orbits.restarts import Refusal

    monkeypatch.setattr(driver, "restart", lambda lc, memory, log=None: Refusal(
        f"no valid continuation at {lc.sp.param} = {lc.param:.9g}; tried: nothing", []))
    rf = _runfile(switches, tmp_path)
    res = run("continue", rf, "--json", "--quiet", "--no-plot")
    assert res.exit_code == 3
    s = json.loads(res.stdout)
    up = s["coverage"]["ends"][0]
    assert up["reason"] == "failure" and up["failed"] and "pa = 3" in up["message"]
    assert s["coverage"]["ends"][1]["reason"] == "range"
    br = read_branch(tmp_path / "br.h5")  # everything computed is stored
    assert br["points"]["param"].max() == pytest.approx(3.0, abs=1e-9)


def test_switches_per_branch_and_chained(tmp_path):
    """[[branches]] with their own switch chains: two restitution coefficients, each followed by its
    period-2 and period-4 branches (each switched branch twice the period of the one before)."""
    base = (BALL / "runs" / "cascade.toml").read_text()
    head = base[:base.index("[[switch]]")].replace('out = "../../../out/bouncing_ball_cascade.h5"',
                                                    f'out = "{tmp_path / "c.h5"}"')
    head = head.replace('problem = ".."', f'problem = "{BALL}"')
    text = head + textwrap.dedent('''
        [[branches]]
        name = "e05"
        switch = [{name = "e05_p2"}, {name = "e05_p4"}]

        [[branches]]
        name = "e055"
        fixed = {e = 0.55}
        switch = [{name = "e055_p2"}]
        ''')
    rf = tmp_path / "cascade2.toml"
    rf.write_text(text)
    res = run("continue", rf, "--json", "--quiet", "--no-plot")
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    names = [b["name"] for b in s["branches"]]
    assert names == ["e05", "e05_p2", "e05_p4", "e055", "e055_p2"]
    by = {b["name"]: b for b in s["branches"]}
    for parent, child in (("e05", "e05_p2"), ("e05_p2", "e05_p4"), ("e055", "e055_p2")):
        first = by[child]["special_points"][0]
        assert first["label"] == "BP"
        pd = [p for p in by[parent]["special_points"] if p["label"] == "PD"][0]
        assert first["param"] == pytest.approx(pd["param"], abs=1e-9)
        assert first["monitors"]["period"] == pytest.approx(2 * by[parent]["special_points"][0]["monitors"]["period"],
                                                            rel=1e-9)
    # the first PD of the period-1 orbit moves with e as the closed form says
    for name, e in (("e05", 0.5), ("e055", 0.55)):
        pd = [p for p in by[name]["special_points"] if p["label"] == "PD"][0]
        closed = math.sqrt((2 * math.pi * (1 - e)) ** 2 + 4 * (1 + e) ** 2) / (2 * (1 + e))
        assert pd["param"] == pytest.approx(closed, abs=1e-9)


def test_campaign_writes_a_branch_group_per_run(switches, tmp_path):
    rf = _runfile(switches, tmp_path, cont='range = [1.0, 5.0]\ndirection = "up"')
    out = tmp_path / "camp.h5"
    res = run("campaign", rf, "--vary", "pb=2.5,3.5", "--set", "settings.ntst=6", "--out", out, "--executor",
              "serial", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    assert [r["label"] for r in s["runs"]] == ["pb=2.5", "pb=3.5"] and not s["failed"]
    with h5py.File(out, "r") as f:
        assert sorted(f["branches"]) == ["sw[pb=2.5]", "sw[pb=3.5]"]
        assert f["campaign"].attrs["complete"] == 1
    for pb in (2.5, 3.5):  # each run at its own value: the swap where pa = pb
        br = read_branch(out, f"sw[pb={pb:g}]")
        gr = [sp for sp in br["special"] if sp["label"] == "GR"]
        assert len(gr) == 1 and gr[0]["param"] == pytest.approx(pb, abs=1e-9)
    # bad input: one line, status 2, before any work
    res = run("campaign", rf, "--vary", "pb", "--out", tmp_path / "x.h5", "--executor", "serial")
    assert res.exit_code == 2 and "NAME=V1,V2" in res.output
    res = run("campaign", rf, "--vary", "nope=1,2", "--out", tmp_path / "x.h5", "--executor", "serial")
    assert res.exit_code == 2
