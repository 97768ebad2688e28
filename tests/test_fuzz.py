"""Property-based fuzzing (hypothesis) of every input a user gives: run files, problem parameters,
measured data files and HDF5 files, each mutated from a valid one (types, units, ranges,
missing and extra keys, truncation).

The property, for every generated input: the command exits with status 0 or 2, never 1 (an
internal error); on status 2 it prints exactly one line on stderr; and no file is left
half-written (every HDF5 file in the folder opens and its branches read, every PNG is whole,
no temporary file remains).  Readers called directly raise InputError or return a valid
object.

The fast tier runs a few derandomized examples per input kind with short simulations (a few
periods, a 3-step continuation); the slow tier runs many more.  The outcomes are tallied per
kind (``FUZZ_TALLY``) and printed at the end of the module (run with ``-s`` to see them)."""
import collections
import copy
import json
import math
import os
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hybridcont.cli.app import main
from hybridcont.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = ROOT / "problems" / "capsule"

FUZZ_TALLY = collections.defaultdict(collections.Counter)  # kind -> Counter(outcome)

FAST = dict(deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
SLOW = dict(deadline=None, database=None, suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    lines = [f"  {kind}: {sum(c.values())} inputs; " + ", ".join(f"{k}: {v}" for k, v in sorted(c.items()))
             for kind, c in sorted(FUZZ_TALLY.items())]
    if lines:
        print("\nfuzz tally (outcome: count)\n" + "\n".join(lines))


# --------------------------------------------------------------------------
# the property
# --------------------------------------------------------------------------
def _png_whole(p: Path) -> bool:
    b = p.read_bytes()
    return b.startswith(b"\x89PNG\r\n\x1a\n") and b.rstrip(b"\x00").endswith(b"IEND\xaeB`\x82")


def assert_no_half_written(folder: Path, inputs=()):
    """Every file the command wrote into ``folder`` (all but ``inputs``) is whole."""
    from hybridcont.io.hdf5 import list_branches, read_branch

    skip = {Path(i).name for i in inputs}
    for f in Path(folder).rglob("*"):
        if not f.is_file() or f.name in skip:
            continue
        assert ".tmp" not in f.name, f"temporary file left: {f}"
        if f.suffix == ".h5":
            with h5py.File(f, "r"):
                pass
            for nm in list_branches(f):
                read_branch(f, nm)
        if f.suffix == ".png":
            assert _png_whole(f), f"half a PNG: {f}"


def check_cli(kind, args, folder, inputs=()):
    res = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise res.exception
    code = res.exit_code
    FUZZ_TALLY[kind][f"exit {code}"] += 1
    assert code in (0, 2), f"exit {code}: {res.stderr.strip()[-500:]}"
    if code == 2:
        err = res.stderr.strip()
        assert len(err.splitlines()) == 1 and err.startswith("error: "), err
        if "--json" in [str(a) for a in args]:  # the error as a JSON document too
            assert json.loads(res.stdout) == {"status": 2, "error": err[len("error: "):]}
    assert "Traceback" not in res.stderr
    if code == 0 and "--json" in [str(a) for a in args]:  # strict JSON: no NaN, no Infinity
        json.loads(res.stdout, parse_constant=lambda c: pytest.fail(f"{c} in the --json output"))
    assert_no_half_written(folder, inputs)
    return res


def check_reader(kind, fn, *args, **kw):
    try:
        out = fn(*args, **kw)
    except InputError as exc:
        FUZZ_TALLY[kind]["InputError"] += 1
        assert len(str(exc).splitlines()) == 1
        return None
    FUZZ_TALLY[kind]["read"] += 1
    return out


# --------------------------------------------------------------------------
# mutations of a nested dict (a TOML document)
# --------------------------------------------------------------------------
UNITS = ["", " ms", " s", " Hz", " mm", " mN", " kg", " mm/s", " m/s^2", " N/m", " xyz", "%", " ms ms"]
ODD_NUMBERS = [0, -1, 1, 2, 3, 0.5, -0.5, 1e-12, 1e30, -1e30, math.nan, math.inf, True, False]
ODD_VALUES = ODD_NUMBERS + ["", "x", "70", "70 ms", "1e30 s", "nan", "-5 mN", "0.5", [], [1], ["a", "b"],
                            {}, {"a": 1}, [0.5, 0.6], ["70 ms", "70 ms"], ["71 ms", "69 ms"]]
KEY_NAMES = ["direcion", "perods", "yy", "bogus", "T", "Xr", "ds", "range", "file", "x0", "name", "Vavgg", ""]


def _paths(doc, prefix=()):
    """Every (path, value) of a nested dict/list document."""
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append((prefix + (k,), v))
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append((prefix + (i,), v))
            out += _paths(v, prefix + (i,))
    return out


def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


def _with_unit(v, unit):
    if isinstance(v, str):
        num = v.strip().split(" ")[0]
        return num + unit
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return f"{v}{unit}"
    return v


@st.composite
def mutated(draw, base: dict, n_max=3, n_min=1):
    """``base`` with n_min..n_max mutations: delete, add an unknown key, change a value's type or
    unit, put an odd value (out of range, NaN, huge), swap a table for a scalar."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(n_min, n_max))):
        paths = _paths(doc)
        op = draw(st.sampled_from(["delete", "add", "value", "unit", "scale"]))
        if not paths:
            op = "add"
        if op == "add":
            tables = [p for p, v in paths if isinstance(v, dict)] + [()]
            where = draw(st.sampled_from(tables))
            _get(doc, where)[draw(st.sampled_from(KEY_NAMES))] = draw(st.sampled_from(ODD_VALUES))
            continue
        path, val = draw(st.sampled_from(paths))
        parent = _get(doc, path[:-1])
        if op == "delete":
            if isinstance(parent, list):
                parent.pop(path[-1])
            else:
                del parent[path[-1]]
        elif op == "value":
            parent[path[-1]] = copy.deepcopy(draw(st.sampled_from(ODD_VALUES)))
        elif op == "unit":
            parent[path[-1]] = _with_unit(val, draw(st.sampled_from(UNITS)))
        elif op == "scale" and isinstance(val, (int, float)) and not isinstance(val, bool):
            parent[path[-1]] = val * draw(st.sampled_from([-1, 0, 0.5, 2, 10, 1e6]))
    return doc


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def to_toml(doc: dict) -> str:
    """A TOML text of ``doc`` (tables of scalars as sections, the rest inline)."""
    lines = [f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{json.dumps(str(k))}]")
            lines += [f"{json.dumps(str(kk))} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------
# run files
# --------------------------------------------------------------------------
RUN = {
    "problem": str(CAPSULE), "surface": "aluminium", "out": "br.h5", "name": "fz",
    "fixed": {"Pd": "172.4 mN", "D": 0.5, "T": "70 ms"},
    "continuation": {"parameter": "T", "range": ["69.9 ms", "70.3 ms"], "direction": "up"},
    "start": {"x0": {"Xr": "1.57 mm", "Vr": "-108.6 mm/s"}, "periods": 60},
    "monitors": {"events": [{"monitor": "Vavg", "value": 0.0, "label": "V0"}]},
    "settings": {"ds": 0.05, "ds_max": 0.2, "max_steps": 3, "ntst": 6, "ncol": 3},
    "plot": {"y": ["Tc", "Vavg"]},
}


RUN_BRANCHES = {**RUN, "branches": [{"name": "a", "continuation": {"direction": "down"}},
                                    {"name": "b", "start": {"periods": 50}}],
                "switch": {"at": "PD", "occurrence": 1, "name": "p2", "direction": "down"},
                "plot": {"y": ["Vavg"], "numbering": "ascending", "names": {"SN": "F"}, "named": ["PD", "SN"]}}


def _continue_case(doc, truncate=None, plot=False):
    with tempfile.TemporaryDirectory(prefix="hc-fuzz-") as d:
        d = Path(d)
        text = to_toml(doc)
        if truncate is not None:
            text = text[: int(truncate * len(text))]
        (d / "run.toml").write_text(text)
        args = ["continue", d / "run.toml", "--quiet"] + ([] if plot else ["--no-plot"])
        cwd = os.getcwd()
        os.chdir(d)  # the run's out is relative to the run file; keep every file in d
        try:
            check_cli("run file (continue)", args, d)
        finally:
            os.chdir(cwd)


@settings(max_examples=10, **FAST)
@given(mutated(RUN))
def test_fuzz_run_files(doc):
    _continue_case(doc)


@settings(max_examples=4, **FAST)
@given(st.floats(0.05, 0.98))
def test_fuzz_truncated_run_files(frac):
    _continue_case(RUN, truncate=frac)


@pytest.mark.slow
@settings(max_examples=200, **SLOW)
@given(st.sampled_from([RUN, RUN_BRANCHES]), st.data(), st.none() | st.floats(0.02, 0.99), st.booleans())
def test_fuzz_run_files_slow(base, data, truncate, plot):
    doc = data.draw(mutated(base, n_max=4))
    _continue_case(doc, truncate=truncate if truncate is not None and truncate < 0.3 else None, plot=plot)


BASINS = {
    "problem": str(CAPSULE), "surface": "aluminium",
    "parameters": {"Pd": "172.4 mN", "T": "72.2 ms", "D": 0.5},
    "grid": {"x": {"name": "Xr", "min": "-1 mm", "max": "5 mm", "n": 3},
             "y": {"name": "Vr", "min": "-150 mm/s", "max": "150 mm/s", "n": 3}},
    "fixed": {"Vc": "0 mm/s", "t": "0 ms"},
    "settings": {"max_periods": 30, "tol": 1e-3, "settle": 2},
    "output": {"out": "b.h5"},
}
SWEEP = {
    "problem": str(CAPSULE), "surface": "aluminium", "parameters": {"Pd": "183.3 mN", "D": 0.5},
    "sweep": {"parameter": "T", "min": "50 ms", "max": "60 ms", "step": "5 ms"},
    "initial": [{"Xr": "1 mm"}], "settings": {"transient": 5, "max_periods": 20},
    "output": {"out": "s.h5"},
}


def _explore_case(kind, doc):
    from hybridcont.explore.basins import load_basin_run
    from hybridcont.explore.sweep import load_sweep_run

    with tempfile.TemporaryDirectory(prefix="hc-fuzz-") as d:
        p = Path(d) / "run.toml"
        p.write_text(to_toml(doc))
        check_reader(f"run file ({kind}, reader)", load_basin_run if kind == "basins" else load_sweep_run, p)


@settings(max_examples=10, **FAST)
@given(mutated(BASINS))
def test_fuzz_basin_run_files(doc):
    _explore_case("basins", doc)


@settings(max_examples=10, **FAST)
@given(mutated(SWEEP))
def test_fuzz_sweep_run_files(doc):
    _explore_case("sweep", doc)


@pytest.mark.slow
@settings(max_examples=150, **SLOW)
@given(st.sampled_from(["basins", "sweep"]), st.data())
def test_fuzz_explore_run_files_slow(kind, data):
    _explore_case(kind, data.draw(mutated(BASINS if kind == "basins" else SWEEP, n_max=4)))


@pytest.mark.slow
@settings(max_examples=40, **SLOW)
@given(st.sampled_from(["basins", "sweep"]), st.data())
def test_fuzz_explore_commands_slow(kind, data):
    doc = data.draw(mutated(BASINS if kind == "basins" else SWEEP, n_max=2))
    with tempfile.TemporaryDirectory(prefix="hc-fuzz-") as d:
        d = Path(d)
        doc = {**doc, "output": {"out": str(d / "o.h5"), "plot": str(d / "o.png")}}
        (d / "run.toml").write_text(to_toml(doc))
        check_cli(f"run file ({kind} command)", [kind, d / "run.toml", "--quiet", "--executor", "serial"], d)


# --------------------------------------------------------------------------
# problem parameters on the command line
# --------------------------------------------------------------------------
PARAMS = ["Pd", "T", "f", "D", "mu", "k1", "c", "G2", "Mc", "nonsense", "t"]
VALUES = st.one_of(
    st.sampled_from(["172.4mN", "72ms", "18Hz", "0.5", "0", "-1", "nan", "inf", "1e30", "", "x", "3kg", "0.5 ms",
                     "72.2mss", "1/0", "2*3", "1e-300", "0.04 kN/m", "1 mm"]),
    st.floats(-10, 10, allow_nan=False).map(lambda v: f"{v:.3g}"),
    st.tuples(st.floats(0.01, 500), st.sampled_from(UNITS)).map(lambda t: f"{t[0]:.4g}{t[1]}"),
)


@st.composite
def parameter_args(draw):
    args = []
    for _ in range(draw(st.integers(1, 3))):
        name = draw(st.sampled_from(PARAMS))
        args += [f"--{name}", draw(VALUES)] if draw(st.booleans()) else [f"--{name}={draw(VALUES)}"]
    if draw(st.booleans()):
        args += ["--x0", draw(st.sampled_from(["Xr=1mm", "Xr=1kg", "Q=1", "Xr", "Xr=1mm,Vr=-100mm/s", "Vr=1e30"]))]
    return args


def _simulate_case(args):
    with tempfile.TemporaryDirectory(prefix="hc-fuzz-") as d:
        d = Path(d)
        check_cli("problem parameters (simulate)",
                  ["simulate", CAPSULE, "--periods", "3", "--quiet", "--json", "--out", d / "s.h5", *args], d)


@settings(max_examples=12, **FAST)
@given(parameter_args())
def test_fuzz_problem_parameters(args):
    _simulate_case(args)


@pytest.mark.slow
@settings(max_examples=200, **SLOW)
@given(parameter_args())
def test_fuzz_problem_parameters_slow(args):
    _simulate_case(args)


# --------------------------------------------------------------------------
# measured data files (runs: CSV + JSON sidecar; sweeps)
# --------------------------------------------------------------------------
META = {"surface": "aluminium", "Pd": 0.18, "T": 0.05, "D": 0.5, "sampling_hz": 1000.0}


def _csv_text(n=120):
    t = np.arange(n) / 1000.0
    fe = ((t % 0.05) < 0.025).astype(int)
    rows = ["t,xc,am,fe"] + [f"{a:.6f},{1e-3 * math.sin(a):.9e},{math.cos(a):.6e},{b}" for a, b in zip(t, fe)]
    return "\n".join(rows) + "\n"


@st.composite
def mutated_csv(draw, text):
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["cell", "drop_line", "truncate", "header", "dup_line", "none"]))
        i = draw(st.integers(0, len(lines) - 1)) if lines else 0
        if op == "cell" and lines:
            cells = lines[i].split(",")
            j = draw(st.integers(0, len(cells) - 1))
            cells[j] = draw(st.sampled_from(["", "x", "nan", "inf", "-1", "1e308", "0", "1,2", "2.5"]))
            lines[i] = ",".join(cells)
        elif op == "drop_line" and lines:
            lines.pop(i)
        elif op == "truncate":
            cut = "\n".join(lines)
            cut = cut[: draw(st.integers(0, len(cut)))]
            lines = cut.splitlines()
        elif op == "header" and lines:
            lines[0] = draw(st.sampled_from(["t,xc,am", "t,xc,am,fe,extra", "time,xc,am,fe", "t;xc;am;fe", ""]))
        elif op == "dup_line" and lines:
            lines.insert(i, lines[i])
    return "\n".join(lines) + "\n"


_PROBLEM = []


def _capsule():
    if not _PROBLEM:
        from hybridcont.model.problem import load_problem

        _PROBLEM.append(load_problem(CAPSULE))
    return _PROBLEM[0]


def _data_case(csv, meta, kind="run", branches=None):
    from hybridcont.measure.data import read_dataset, read_sweep

    with tempfile.TemporaryDirectory(prefix="hc-fuzz-") as d:
        d = Path(d)
        (d / "r1.csv").write_text(csv)
        if meta is not None:
            (d / "r1.json").write_text(meta if isinstance(meta, str) else json.dumps(meta))
        if kind == "run":
            runs = check_reader("data files (runs)", read_dataset, d, _capsule())
            for r in runs or ():
                assert all(len(v) == len(r.t) for v in r.channels.values()) and len(r.t) > 0
                assert np.all(np.isfinite(r.t)) and np.all(np.diff(r.t) > 0)
        else:
            check_reader("data files (sweeps)", read_sweep, d / "r1.csv", _capsule())
            check_cli("data files (compare-sweep)", ["compare-sweep", "--sweep", d / "r1.csv", "--branches",
                                                     branches, "--problem", CAPSULE], d, inputs=["r1.csv", "r1.json"])


@st.composite
def mutated_meta(draw):
    if draw(st.integers(0, 9)) == 0:
        return draw(st.sampled_from(["", "{", "[]", "null", '{"surface": }']))
    doc = draw(mutated(META, n_max=2, n_min=0))
    if draw(st.booleans()):
        doc["units"] = {draw(st.sampled_from(["t", "xc", "am", "fe", "vavg", "T", "zz"])):
                        draw(st.sampled_from(["mm", "s", "ms", "kg", "mm/s^2", "", "xyz", "g", "um"]))}
    return doc


@settings(max_examples=15, **FAST)
@given(mutated_csv(_csv_text()), mutated_meta())
def test_fuzz_data_files(csv, meta):
    _data_case(csv, meta)


SWEEP_CSV = "T,vavg\n0.06,0.001\n0.07,0.0015\n0.08,0.002\n"
SWEEP_META = {"surface": "aluminium", "Pd": 0.1833, "D": 0.5}


@settings(max_examples=8, **FAST)
@given(mutated_csv(SWEEP_CSV), mutated(SWEEP_META, n_max=2, n_min=0))
def test_fuzz_sweep_data_files(branch_file, csv, meta):
    _data_case(csv, meta, kind="sweep", branches=branch_file)


@pytest.mark.slow
@settings(max_examples=300, **SLOW)
@given(mutated_csv(_csv_text()), mutated_meta(), st.booleans())
def test_fuzz_data_files_slow(branch_file, csv, meta, sweep):
    if sweep:
        _data_case(SWEEP_CSV if csv.startswith("t,") else csv, meta, kind="sweep", branches=branch_file)
    else:
        _data_case(csv, meta)


# --------------------------------------------------------------------------
# HDF5 inputs (continuation files read by info, plot and [start] file)
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def branch_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz-branch")
    doc = {**RUN, "out": str(d / "br.h5"), "settings": {**RUN["settings"], "max_steps": 4, "profile_every": 1}}
    (d / "run.toml").write_text(to_toml(doc))
    res = CliRunner().invoke(main, ["continue", str(d / "run.toml"), "--quiet", "--no-plot"])
    assert res.exit_code == 0, res.stderr
    return str(d / "br.h5")  # a path: hypothesis prints the arguments of a failing case


def _h5_objects(f):
    names = []
    f.visit(names.append)
    return names


@st.composite
def h5_mutation(draw, n_objects):
    ops = []
    for _ in range(draw(st.integers(1, 3))):
        ops.append((draw(st.sampled_from(["delete", "resize", "retype", "attr", "truncate_bytes", "junk_bytes"])),
                    draw(st.integers(0, max(0, n_objects - 1))), draw(st.floats(0.0, 1.0))))
    return ops


def _apply_h5(path, ops, focus=None):
    """Apply the mutations; ``focus``: mutate only objects whose name contains it (when any does)."""
    for op, i, frac in ops:
        if op in ("truncate_bytes", "junk_bytes"):
            b = bytearray(path.read_bytes())
            k = int(frac * len(b))
            path.write_bytes(bytes(b[:k]) if op == "truncate_bytes" else bytes(b[:k]) + b"\x00junk" * 8 + bytes(b[k + 40:]))
            continue
        try:
            with h5py.File(path, "a") as f:
                objs = _h5_objects(f)
                if focus and any(focus in o for o in objs):
                    objs = [o for o in objs if focus in o]
                if not objs:
                    continue
                name = objs[i % len(objs)]
                obj = f[name]
                if op == "delete":
                    del f[name]
                elif op == "resize" and isinstance(obj, h5py.Dataset) and obj.maxshape and obj.maxshape[0] is None:
                    obj.resize(int(frac * obj.shape[0]), axis=0)
                elif op == "retype" and isinstance(obj, h5py.Dataset):
                    del f[name]
                    f[name] = np.array([b"x"] * max(1, obj.shape[0] if obj.ndim else 1))
                elif op == "attr":
                    obj.attrs[["status", "message", "parameter", "modes", "durations", "unit"][i % 6]] = \
                        ["x", -5, "{", np.arange(3)][int(frac * 3.99)]
        except (OSError, RuntimeError, KeyError, ValueError, TypeError):  # already unreadable: a case too
            pass


def _h5_case(source, ops, command):
    with tempfile.TemporaryDirectory(prefix="hc-fuzz-") as d:
        d = Path(d)
        p = d / "in.h5"
        p.write_bytes(Path(source).read_bytes())
        _apply_h5(p, ops, focus="profiles" if command == "start" and ops[0][2] < 0.6 else None)
        if command == "info":
            check_cli("HDF5 inputs (info)", ["info", p, "--json"], d, inputs=[p])
        elif command == "plot":
            check_cli("HDF5 inputs (plot)", ["plot", p, "--out", d / "p.png", "--y", "Xr_max"], d, inputs=[p])
        else:
            doc = {**RUN, "out": str(d / "out.h5"), "start": {"file": str(p), "label": "EP"},
                   "settings": {**RUN["settings"], "max_steps": 2}}
            (d / "run.toml").write_text(to_toml(doc))
            check_cli("HDF5 inputs (continue from file)", ["continue", d / "run.toml", "--quiet", "--no-plot"], d,
                      inputs=[p])


@settings(max_examples=10, **FAST)
@given(h5_mutation(60), st.sampled_from(["info", "info", "start"]))
def test_fuzz_hdf5_inputs(branch_file, ops, command):
    _h5_case(branch_file, ops, command)


@pytest.mark.slow
@settings(max_examples=150, **SLOW)
@given(h5_mutation(60), st.sampled_from(["info", "plot", "start"]))
def test_fuzz_hdf5_inputs_slow(branch_file, ops, command):
    _h5_case(branch_file, ops, command)
