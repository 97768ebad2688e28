"""The measurement model: declared by a problem, read by synth, compare, fit and diagnose.

A problem written from the README alone (a shaker-driven oscillator with a soft stop and a
square-wave drive, its own channels and conditions) runs the measurement loop; the checks
are against independent truths: the declared sensor noise (the noise floor compare
estimates), the hidden parameters (what fit recovers), the drive phase synth used (what the
drive channel's alignment finds), exact samples of the simulation (the dense orbit)."""
import json
import re
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main
from hybridcont.errors import InputError, ProblemDefinitionError
from hybridcont.measure.compare import compare_runs, prepare_run
from hybridcont.measure.data import read_dataset
from hybridcont.measure.synth import synthesize_dataset
from hybridcont.model.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]

SHAKER = textwrap.dedent('''
    """A mass on a spring driven by a square-wave force, with a soft stop at x = g."""
    import numpy as np
    from hybridcont import SystemBuilder, Parameter, Problem, Coordinate
    from hybridcont.model.measurement import Channel, Drive, Measurement


    def build_problem(**options):
        b = SystemBuilder("shaker")
        x, v, s = b.states("x v s")
        k, c, F, T, D, g, ks = b.parameters(
            Parameter("k", 400.0, unit="N/m", bounds=(0, None)), Parameter("c", 2.0, unit="N*s/m", bounds=(0, None)),
            Parameter("F", 2.0, unit="N", bounds=(0, None)), Parameter("T", 0.2, unit="s", display_unit="ms",
                                                                       bounds=(0, None)),
            Parameter("D", 0.5, bounds=(0, 1)), Parameter("g", 0.004, unit="m", display_unit="mm"),
            Parameter("ks", 4000.0, unit="N/m", bounds=(0, None)))
        m = 1.0
        b.factor("drive", ["ON", "OFF"])
        b.factor("stop", ["free", "hit"])

        def rhs(lv):
            f = F if lv["drive"] == "ON" else 0
            stop = ks * (x - g) if lv["stop"] == "hit" else 0
            return [v, (f - k * x - c * v - stop) / m, 1]
        b.vector_field(rhs)
        b.guard("gap", x - g)
        b.transition("gap", direction=+1, source={"stop": "free"}, target={"stop": "hit"}, name="hit")
        b.transition("gap", direction=-1, source={"stop": "hit"}, target={"stop": "free"}, name="leave")
        b.guard("off", s - D * T)
        b.guard("period", s - T)
        b.transition("off", direction=+1, source={"drive": "ON"}, target={"drive": "OFF"}, name="off")
        b.transition("period", direction=+1, source={"drive": "OFF"}, target={"drive": "ON"}, reset={"s": s - T},
                     name="on")
        b.domain({"drive": "OFF"}, s - D * T)
        b.domain({"drive": "ON"}, s)
        b.poincare_section("on")
        b.forcing_period(T)
        b.output("acc", lambda lv: ((F if lv["drive"] == "ON" else 0) - k * x - c * v
                                    - (ks * (x - g) if lv["stop"] == "hit" else 0)) / m, unit="m/s^2")
        b.output("drive", lambda lv: 1.0 if lv["drive"] == "ON" else 0.0)
        system = b.build()
        coords = {"X": Coordinate("X", x, "m", "mm"), "V": Coordinate("V", v, "m/s"), "t": Coordinate("t", s, "s")}
        meas = Measurement(
            channels=[Channel("pos", source="X", unit="m", noise=2e-5, offset=1e-3),
                      Channel("acc", source="acc", unit="m/s^2", noise=0.05, offset=0.1),
                      Channel("drv", source="drive", levels=(0, 1), in_error=False)],
            conditions=("F", "T", "D"),
            drive=Drive("drv", lambda u, p: (np.mod(u, p["T"]) < p["D"] * p["T"]) * 1.0,
                        rest=lambda u, p: {"t": u % p["T"]}),
            sampling_hz=500.0, duration=4.0,
            default_runs=[{"F": 2.0, "T": 0.2, "D": 0.5}, {"F": 2.5, "T": 0.15, "D": 0.4},
                          {"F": 1.8, "T": 0.25, "D": 0.6}],
            fit_parameters=("k", "c"), fit_bounds=0.2)
        return Problem(system, name="shaker", coordinates=coords, initial_coordinates=("X", "V", "t"),
                       time_unit=1.0, measurement=meas)
''')


@pytest.fixture(scope="module")
def shaker(tmp_path_factory):
    d = tmp_path_factory.mktemp("shaker")
    (d / "problem.py").write_text(SHAKER)
    return d


@pytest.fixture(scope="module")
def shaker_data(shaker, tmp_path_factory):
    out = tmp_path_factory.mktemp("shaker_data")
    truth = {"k": 420.0, "c": 2.1}
    synthesize_dataset(shaker, out, None, parameters=truth, seed=5, settle="steady")
    return out, truth


def test_records_follow_the_declaration(shaker, shaker_data):
    out, truth = shaker_data
    prob = load_problem(shaker)
    runs = read_dataset(out, prob)
    assert [r.name for r in runs] == ["run01", "run02", "run03"]
    assert set(runs[0].channels) == {"pos", "acc", "drv"} and runs[0].conditions == {"F": 2.0, "T": 0.2, "D": 0.5}
    header = (out / "run01.csv").read_text().splitlines()[0]
    assert header == "t,pos,acc,drv"
    meta = json.loads((out / "run01.json").read_text())
    assert meta["F"] == 2.0 and meta["sampling_hz"] == 500.0
    # the noise floor compare estimates is the sensor noise synth declared (within 10 %)
    for r in runs:
        prep = prepare_run(r, prob)
        assert prep.sigma["pos"] == pytest.approx(2e-5, rel=0.1) and prep.sigma["acc"] == pytest.approx(0.05, rel=0.1)


def test_compare_at_truth_and_off_it(shaker, shaker_data):
    out, truth = shaker_data
    prob = load_problem(shaker)
    runs = read_dataset(out, prob)
    rep = compare_runs(prob, runs, truth, phases=2)
    assert all(0.9 < e["E"] < 1.12 for e in rep["runs"]), [e["E"] for e in rep["runs"]]
    assert all(e["attractor"]["matched"] == e["attractor"]["from_record_start"] for e in rep["runs"])
    off = compare_runs(prob, runs, {"k": 400.0, "c": 2.1}, phases=0)
    assert off["total"]["E"] > 3.0


def test_fit_recovers_the_hidden_parameters(shaker, shaker_data):
    from hybridcont.measure.fitting import Problems, fit_model, prepare

    out, truth = shaker_data
    problems = Problems(shaker)
    preps = prepare(read_dataset(out, problems.base), problems.base, 0.4)
    f = fit_model(problems, preps, (), max_nfev=10)
    assert f.E < 1.1
    assert f.values["k"] == pytest.approx(truth["k"], rel=2e-3) and f.values["c"] == pytest.approx(truth["c"], rel=0.05)


def test_drive_phase_from_the_edges(shaker, tmp_path):
    """The record starts at rest at a random drive phase; the drive channel's edges give it back
    to within the sampling interval, and the model started there matches the record."""
    prob = load_problem(shaker)
    synthesize_dataset(shaker, tmp_path, [{"F": 2.0, "T": 0.2, "D": 0.5}], seed=8)
    truth = json.loads((tmp_path / "truth.json").read_text())
    run = read_dataset(tmp_path, prob)[0]
    prep = prepare_run(run, prob)
    u_true = truth["start_phase_s"]["run01"]
    assert abs((prep.u0 - u_true + 0.1) % 0.2 - 0.1) <= prep.half + 1e-12 and prep.half <= 1e-3
    rep = compare_runs(prob, [run], {}, phases=0)
    assert rep["runs"][0]["E"] < 1.15


def test_dense_orbit_against_exact_samples():
    from hybridcont.measure.attractors import steady_orbit
    from hybridcont.measure.readout import DenseOrbit

    for effects, extra in (((), {}), (("actuator_lag",), {"tau_a": 1e-4})):
        p = load_problem(ROOT / "problems" / "capsule", effects=effects)
        pv = p.pvec(p.parameter_values("aluminium", {"Pd": 0.1833, "T": 0.09, "D": 0.5, **extra}))
        o = steady_orbit(p, pv, p.initial_state({}, pv))
        d = DenseOrbit(p, pv, o.sub, o.steady.segments, 0.25e-3 / o.sec)
        t = o.t_start + np.random.default_rng(0).uniform(0, o.period_model, 5000)
        Ze, me = o.sub.sample(t)
        Zd, md = d.states(t)
        assert np.all(me == md)
        assert np.max(np.abs(Ze - Zd)) < 2e-5 * (1 + np.max(np.abs(Ze)))


@pytest.mark.parametrize("change, needle", [
    ("Channel(\"pos\", source=\"X\"", "Channel(\"pos\", source=\"Q\""),
    ("conditions=(\"F\", \"T\", \"D\")", "conditions=(\"F\", \"T\", \"omega\")"),
    ("Drive(\"drv\"", "Drive(\"drive_v\""),
    ("fit_parameters=(\"k\", \"c\")", "fit_parameters=(\"k\", \"mass\")"),
])
def test_declaration_errors_name_the_item(tmp_path, change, needle):
    (tmp_path / "problem.py").write_text(SHAKER.replace(change, needle))
    with pytest.raises(ProblemDefinitionError) as ei:
        load_problem(tmp_path)
    word = re.findall(r'"([^"]+)"', needle)[-1]
    assert word in str(ei.value) and "measurement" in str(ei.value)


def test_reader_errors_name_the_problem_fields(shaker, shaker_data, tmp_path):
    out, _ = shaker_data
    prob = load_problem(shaker)
    for f in ("run01.csv", "run01.json"):
        (tmp_path / f).write_text((out / f).read_text())
    meta = json.loads((tmp_path / "run01.json").read_text())
    del meta["D"]
    (tmp_path / "run01.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match='missing "D"'):
        read_dataset(tmp_path, prob)
    (tmp_path / "run01.json").write_text((out / "run01.json").read_text())
    lines = (tmp_path / "run01.csv").read_text().splitlines()
    lines[0] = "t,pos,acc"
    (tmp_path / "run01.csv").write_text("\n".join(lines))
    with pytest.raises(InputError, match="missing column 'drv'"):
        read_dataset(tmp_path, prob)


def test_cli_on_a_new_problem(shaker, tmp_path):
    runner = CliRunner()
    r = runner.invoke(main, ["synth", str(shaker), "--out", str(tmp_path / "d"), "--runs", "F=2N,T=200ms,D=0.5",
                             "--duration", "2", "--noise", "pos=5e-5", "--settle", "steady", "--json", "--quiet"])
    assert r.exit_code == 0, r.output
    run = read_dataset(tmp_path / "d", load_problem(shaker))[0]
    assert prepare_run(run, load_problem(shaker)).sigma["pos"] == pytest.approx(5e-5, rel=0.15)
    r = runner.invoke(main, ["compare", str(shaker), "--data", str(tmp_path / "d"), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "sigma_pos" in r.output and "total: E =" in r.output
    r = runner.invoke(main, ["synth", str(shaker), "--out", str(tmp_path / "e"), "--noise", "nope=1"])
    assert r.exit_code == 2 and "unknown channel 'nope'" in r.stderr
    r = runner.invoke(main, ["diagnose", str(shaker), "--data", str(tmp_path / "d")])
    assert r.exit_code == 2 and "effects library" in r.stderr


GENERIC = ["data.py", "synth.py", "compare.py", "fitting.py", "diagnose.py", "readout.py", "attractors.py",
           "sweeps.py"]
CAPSULE_WORDS = ["xc", "am", "fe", "Pd", "surface", "mu", "k1", "k2", "k3", "Vavg", "Vc", "Xc", "Xr", "LVDT",
                 "aluminium", "capsule", "Ck2", "Ck3", "Vc0", "alpha_v", "tau_a", "solenoid", "stick"]


def test_no_capsule_names_in_the_generic_measure_code():
    """#13: nothing rig-specific in hybridcont/measure (the capsule's channels, conditions, modes)."""
    found = []
    for f in GENERIC + ["../cli/measure.py", "../model/measurement.py"]:
        text = (ROOT / "hybridcont" / "measure" / f).read_text()
        for w in CAPSULE_WORDS:
            if re.search(rf"\b{re.escape(w)}\b", text):
                found.append((f, w))
    assert not found, found



# string literals of the generic package that may equal a capsule name, and why
GENERIC_LITERALS_ALLOWED = {("orbits/signature.py", "mu")}  # the Floquet multipliers' cache key


def _string_literals(tree):
    """String constants of a module that are not docstrings (keys, defaults, column names)."""
    import ast

    docs = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docs.add(id(first.value))
    return [n.value for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs]


def test_no_capsule_names_as_literals_in_the_generic_package():
    """#13: no key, default or column of the generic package (hybridcont/, problems/ excluded) is a
    capsule name; the names come from the capsule's own declaration (parameters, states, outputs,
    channels, conditions, effects and their parameters, summary keys, parameter-set word and sets)."""
    import ast

    prob = load_problem(ROOT / "problems" / "capsule")
    sys_, m = prob.system, prob.measurement
    names = {q.name for q in sys_.parameters} | set(sys_.state_names) | set(sys_.output_names)
    names |= {c.name for c in m.channels} | set(m.conditions) | set(prob.summary_keys)
    names |= {prob.set_label} | set(prob.parameter_sets) | {"LVDT"}
    for nm, eff in m.effects.items():
        names |= {nm, *eff.parameter_names}
    names = {n for n in names if len(n) >= 2}  # one-letter names (T, D, c, s) are everyone's
    assert {"xc", "am", "fe", "Pd", "Vavg", "Tc", "surface", "mu", "k1", "tau_a"} <= names
    found = []
    for f in sorted((ROOT / "hybridcont").rglob("*.py")):
        rel = f.relative_to(ROOT / "hybridcont").as_posix()
        for lit in _string_literals(ast.parse(f.read_text())):
            if lit in names and (rel, lit) not in GENERIC_LITERALS_ALLOWED:
                found.append((rel, lit))
    assert not found, found


CAPSULE = ROOT / "problems" / "capsule"
BISTABLE = {"Pd": 0.1833, "T": 0.06, "D": 0.5}  # from the drive's switch-on the capsule progresses at
# 1.99 mm/s; from rest a sixth of a period later it stays put (0 mm/s): two attractors


def _synth_run(tmp_path, name, start_phase, settle):
    from hybridcont.measure.data import write_run
    from hybridcont.measure.synth import synthesize_run

    prob = load_problem(CAPSULE)
    vals = prob.parameter_values("aluminium", BISTABLE)
    r = synthesize_run(prob, vals, name=name, set_name="aluminium", duration=2.0, rng=3, start_phase=start_phase,
                       settle=settle)
    write_run(tmp_path, r)
    return r


def test_compare_finds_the_attractor_the_record_is_on(tmp_path):
    """A record that starts at rest a sixth of a period after switch-on sits on the stationary
    attractor; the model's default start reaches the progressing one (E far above 1 against the
    record), the record's own start reaches the record's attractor (E = 1)."""
    prob = load_problem(CAPSULE)
    _synth_run(tmp_path, "rest", 1 / 6, 0)
    rep = compare_runs(prob, read_dataset(tmp_path, prob), {}, phases=0)
    e = rep["runs"][0]
    info = e["attractor"]
    atts = info["attractors"]
    dflt = next(a for a in atts if "default start" in a["reached_from"])
    assert e["E"] < 1.15 and dflt["E"] > 5, (e["E"], atts)
    assert abs(e["rates"]["Vavg"]["data"]) < 2e-5 and abs(dflt["rates"]["Vavg"] - 1.99e-3) < 2e-5
    assert "from the record's start" in info["note"] or "not yet steady" in info["note"]


def test_compare_says_when_the_start_reaches_another_attractor(tmp_path):
    """The rig started at switch-on (progressing attractor) and the record began later: from rest at
    the record's first drive phase the model reaches the stationary attractor instead.  compare
    matches the progressing one (E = 1, reached from the default start) and says the model reaches
    another from the record's start."""
    prob = load_problem(CAPSULE)
    for k in range(30):  # the first record (deterministic) whose start phase leads to the other attractor
        d = tmp_path / f"r{k}"
        r = _synth_run(d, "late", 0.0, 0.3 + 0.013 * k)
        rep = compare_runs(prob, [read_dataset(d, prob)[0]], {}, phases=0)
        info = rep["runs"][0]["attractor"]
        if info["matched"] != info["from_record_start"]:
            break
    else:
        pytest.fail("no record start phase reaches the other attractor")
    atts = info["attractors"]
    assert rep["runs"][0]["E"] < 1.15 and atts[info["from_record_start"]]["E"] > 5
    assert "but reaches another from the record's start" in info["note"], info["note"]
    assert r.meta["settle_s"] > 0
