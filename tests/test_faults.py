"""Bad input and faults (issue #12's table): every case is a one-line error with exit status 2,
checked before the work, and no output is lost, truncated or half-written.

Each test names the row of the table it covers.  The CLI runs in-process (click's runner)
unless the case needs a second process (locks, signals)."""
import hashlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont.cli.app import main
from short_runs import CAPSULE, capsule_run


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def one_line_error(res, code=2):
    """The result is exit ``code`` with exactly one line on stderr and no traceback."""
    assert res.exit_code == code, (res.exit_code, res.output, res.stderr)
    err = res.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert "Traceback" not in res.output + res.stderr and "internal error" not in err
    return err


def digest(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def unwritable_folder(tmp_path):
    """A folder nobody can write into: read-only for a normal user; as root (who may write
    anywhere) a path under /proc, where no file can be created."""
    d = tmp_path / "ro"
    d.mkdir(exist_ok=True)
    d.chmod(0o555)
    if os.access(d, os.W_OK):
        return Path("/proc/hybridcont-no-such-folder")
    return d


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a simulation or a continuation starts (the checks come first)."""
    import hybridcont.orbits.driver as driver
    import hybridcont.runs.runfile as runfile
    import hybridcont.simulation.simulator as simulator

    def boom(*a, **k):
        raise AssertionError("work started before the input was checked")

    monkeypatch.setattr(simulator, "simulate", boom)
    monkeypatch.setattr(driver, "continue_orbits", boom)
    monkeypatch.setattr(runfile, "prepare_run", boom)
    return boom


def runfile(tmp_path, edit=None, name="run.toml", out="br.h5"):
    text = capsule_run(tmp_path / out, extra='[plot]\ny = ["Tc", "Vavg"]\n')
    if edit:
        old, new = edit
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def branch_file(tmp_path_factory):
    """A short real continuation (6 points, EP at 70.5 ms)."""
    d = tmp_path_factory.mktemp("branch")
    rf = runfile(d)
    res = run("continue", rf, "--quiet", "--no-plot")
    assert res.exit_code == 0, res.stderr
    return d / "br.h5"


# ---------------------------------------------------------------- row: two runs, one --out
def _hold_lock(path):
    """A second process that holds the output lock of ``path`` until its stdin closes."""
    code = ("import sys; from hybridcont.io.outputs import lock_output; lock_output(sys.argv[1]); "
            "print('locked', flush=True); sys.stdin.read()")
    p = subprocess.Popen([sys.executable, "-c", code, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_second_run_on_a_locked_output_leaves_it_untouched(tmp_path, branch_file, no_work):
    out = tmp_path / "br.h5"
    out.write_bytes(branch_file.read_bytes())
    before = digest(out)
    holder = _hold_lock(out)
    try:
        err = one_line_error(run("continue", runfile(tmp_path), "--quiet"))
        assert "being written by another run" in err and f"process {holder.pid}" in err
        one_line_error(run("simulate", CAPSULE, "--periods", "2", "--out", out))
    finally:
        holder.stdin.close()
        holder.wait(10)
    assert digest(out) == before
    # the lock died with its holder: the next run may write
    from hybridcont.io.outputs import lock_output, release_output

    release_output(lock_output(out))


def test_lock_is_released_when_its_holder_is_killed(tmp_path):
    import signal

    from hybridcont.io.outputs import OutputLockedError, lock_output, release_output

    out = tmp_path / "x.h5"
    holder = _hold_lock(out)
    with pytest.raises(OutputLockedError):
        lock_output(out)
    holder.send_signal(signal.SIGKILL)
    holder.wait(10)
    release_output(lock_output(out))


# ---------------------------------------------------------------- row: [start] file = --out
def test_start_file_is_never_overwritten(tmp_path, branch_file, no_work):
    start = tmp_path / "start.h5"
    start.write_bytes(branch_file.read_bytes())
    before = digest(start)
    rf = runfile(tmp_path, ('x0 = {Xr = "1.57 mm", Vr = "-108.6 mm/s"}', f'file = "{start}"\nlabel = "EP"'),
                 out="start.h5")
    err = one_line_error(run("continue", rf, "--quiet"))
    assert "start file" in err and "start.h5" in err
    rf2 = runfile(tmp_path, ('x0 = {Xr = "1.57 mm", Vr = "-108.6 mm/s"}', f'file = "{start}"\nlabel = "EP"'),
                  name="run2.toml")
    err = one_line_error(run("continue", rf2, "--quiet", "--out", start))
    assert "start file" in err
    assert digest(start) == before


# ---------------------------------------------------------------- row: info on a branch with no points
def test_info_and_plot_on_a_branch_without_points(tmp_path):
    p = tmp_path / "empty.h5"
    with h5py.File(p, "w") as f:  # as left by an interrupted start, or written by h5py
        g = f.create_group("branches/b0")
        g.attrs["parameter"] = "T"
        g.attrs["message"] = "running (or interrupted)"
    for cmd in (("info", p), ("plot", p, "--out", tmp_path / "x.png")):
        err = one_line_error(run(*cmd))
        assert "has no points" in err
    assert not (tmp_path / "x.png").exists()


def test_malformed_branch_files_name_the_cause(tmp_path, branch_file):
    """A column of text where numbers belong, and a truncated file: one line, exit 2, and the true
    cause (a truncated file is unreadable, not "being written": its error names the "sblock")."""
    text = tmp_path / "text.h5"
    text.write_bytes(Path(branch_file).read_bytes())
    with h5py.File(text, "a") as f:
        pts = f["branches"][list(f["branches"])[0]]["points"]
        n = pts["param"].shape[0]
        del pts["param"]
        pts["param"] = np.array([b"x"] * n)
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(Path(branch_file).read_bytes()[:2000])
    for cmd in ("info", "plot"):
        err = one_line_error(run(cmd, text, *(("--out", tmp_path / "x.png") if cmd == "plot" else ())))
        assert "points/param is malformed" in err and "not numbers" in err, err
        err = one_line_error(run(cmd, trunc))
        assert "not a readable HDF5 file" in err and "being written" not in err, err
    held = tmp_path / "held.h5"
    held.write_bytes(Path(branch_file).read_bytes())
    code = "import sys, h5py; f = h5py.File(sys.argv[1], 'a'); print('open', flush=True); sys.stdin.read()"
    p = subprocess.Popen([sys.executable, "-c", code, str(held)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True)
    try:  # another process writing the file holds HDF5's own file lock: that is named
        assert p.stdout.readline().strip() == "open"
        err = one_line_error(run("info", held))
        assert "being written by a running process" in err, err
    finally:
        p.communicate("", timeout=60)


def test_interrupt_during_the_start_simulation_writes_nothing(tmp_path, monkeypatch):
    import hybridcont.simulation.simulator as simulator

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(simulator, "simulate", interrupted)
    res = run("continue", runfile(tmp_path), "--quiet")
    assert res.exit_code == 130 and "interrupted" in res.stderr
    assert not (tmp_path / "br.h5").exists() and not list(tmp_path.glob(".br.h5*"))


# ---------------------------------------------------------------- row: [fixed] D = [0.5]
@pytest.mark.parametrize("edit, needles", [
    (("D = 0.5", "D = [0.5]"), ["[fixed]", "D = [0.5]"]),
    (("D = 0.5", 'D = "0.5 kg"'), ["D"]),
    (('T = "70 ms"', 'T = "70 ms"\nf = "14 Hz"'), ["T and f"]),
    (("max_steps = 8", 'max_steps = "8"'), ["[settings]", "max_steps"]),
    (("ds = 0.05", "ds = true"), ["[settings]", "ds"]),
])
def test_wrong_types_name_the_key(tmp_path, no_work, edit, needles):
    err = one_line_error(run("continue", runfile(tmp_path, edit), "--quiet"))
    for n in needles:
        assert n in err, err


# ---------------------------------------------------------------- row: the user's build_problem raises
def test_user_problem_errors_name_the_file_and_line(tmp_path):
    d = tmp_path / "myproblem"
    d.mkdir()
    (d / "problem.py").write_text(textwrap.dedent('''\
        import math


        def helper(x):
            return math.sqrt(x)


        def build_problem(**options):
            return helper(-1.0)
        '''))
    err = one_line_error(run("simulate", d))
    assert f"{d / 'problem.py'}, line 5, in helper" in err and "ValueError: math domain error" in err
    assert "return math.sqrt(x)" in err
    (d / "problem.py").write_text("def build_problem():\n    return len(3)\n")
    err = one_line_error(run("simulate", d))
    assert "line 2" in err and "TypeError" in err and "does not accept" not in err
    # options the function does not take: that message, and only then
    (d / "problem.py").write_text("def build_problem():\n    return None\n")
    from hybridcont.errors import InputError
    from hybridcont.model.problem import load_problem

    with pytest.raises(InputError, match="does not accept these options"):
        load_problem(d, effects=("x",))


def test_errors_later_in_user_code_name_its_line(tmp_path):
    """An orbit summary (user code run after loading) that raises: exit 2 with its line."""
    src = (CAPSULE / "problem.py").read_text()
    d = tmp_path / "capsule2"
    d.mkdir()
    for f in CAPSULE.iterdir():
        if f.is_file():
            (d / f.name).write_text(f.read_text())
    assert "orbit_summary=" in src
    text = src.replace("orbit_summary=", "orbit_summary=lambda *a: 1 / 0 if True else ", 1)
    (d / "problem.py").write_text(text)
    err = one_line_error(run("simulate", d, "--periods", "300", "--stop-at-steady", "--T", "70ms"))
    assert "problem.py, line" in err and "ZeroDivisionError" in err


# ---------------------------------------------------------------- row: diagnose --max-nfev 0
def test_diagnose_max_nfev_zero_is_refused_at_once(tmp_path, monkeypatch):
    import hybridcont.measure.diagnose as diagnose

    monkeypatch.setattr(diagnose, "diagnose", lambda *a, **k: (_ for _ in ()).throw(AssertionError("fit started")))
    err = one_line_error(run("diagnose", CAPSULE, "--data", tmp_path, "--max-nfev", "0"))
    assert "--max-nfev" in err
    err = one_line_error(run("fit", CAPSULE, "--data", tmp_path, "--max-nfev", "0"))
    assert "--max-nfev" in err


# ---------------------------------------------------------------- row: outputs into bad places
def _bad_places(tmp_path):
    folder = tmp_path / "adir"
    folder.mkdir(exist_ok=True)
    afile = tmp_path / "afile"
    afile.write_text("x")
    return [unwritable_folder(tmp_path) / "x.png", folder, afile / "x.png"]


def test_plot_outputs_are_checked_before_the_work(tmp_path, branch_file, no_work):
    for bad in _bad_places(tmp_path):
        one_line_error(run("plot", branch_file, "--out", bad))
        one_line_error(run("simulate", CAPSULE, "--periods", "2", "--plot", bad))
        one_line_error(run("continue", runfile(tmp_path), "--quiet", "--plot", bad))
    # a name matplotlib would silently extend ('x' -> 'x.png'): refused, no untrue "wrote x"
    err = one_line_error(run("plot", branch_file, "--out", tmp_path / "noext"))
    assert ".png" in err


def test_synth_and_fit_outputs_are_checked_before_the_work(tmp_path, monkeypatch):
    import hybridcont.measure.fitting as fitting
    import hybridcont.measure.synth as synth

    def boom(*a, **k):
        raise AssertionError("work started before the output was checked")

    monkeypatch.setattr(synth, "synthesize_dataset", boom)
    monkeypatch.setattr(fitting, "fit_sequence", boom)
    afile = tmp_path / "afile"
    afile.write_text("x")
    for bad in (unwritable_folder(tmp_path) / "data", afile):
        one_line_error(run("synth", CAPSULE, "--out", bad, "--duration", "0.2"))
    for bad in _bad_places(tmp_path)[:2] + [tmp_path / "fit.txt"]:
        one_line_error(run("fit", CAPSULE, "--data", tmp_path, "--out", bad))


# ---------------------------------------------------------------- row: key typos
@pytest.mark.parametrize("edit, needles", [
    (('direction = "up"', 'direcion = "up"'), ["'direcion'", "[continuation]", "did you mean 'direction'"]),
    (("periods = 200", "perods = 200"), ["'perods'", "[start]"]),
    (('y = ["Tc", "Vavg"]', 'yy = ["Tc", "Vavg"]'), ["'yy'", "[plot]"]),
    (('y = ["Tc", "Vavg"]', 'y = ["Tc", "Vavgg"]'), ["'Vavgg'", "not a monitor", "did you mean 'Vavg'"]),
    (("[settings]", "[settings]\nntsst = 3"), ["'ntsst'", "[settings]"]),
    (("[plot]", '[monitors]\nevents = [{monitor = "Vavg", valeu = 0.0}]\n[plot]'), ["'valeu'", "[monitors]"]),
    (("[plot]", '[monitors]\nevents = [{monitor = "Vavx", value = 0.0}]\n[plot]'), ["'Vavx'", "not a monitor"]),
    (("[plot]", '[switch]\nat = "PD"\noccurence = 1\n[plot]'), ["'occurence'", "[switch]"]),
    (('name = "short"', 'name = "short"\n[[branches]]\nname = "a"\ndirecton = 1'), ["'directon'", "[[branches]] #1"]),
    (('name = "short"', 'name = "short"\n[[branches]]\nname = "a"\ncontinuation = {direcion = "up"}'),
     ["'direcion'", "[[branches]] #1", "[continuation]"]),
    (("x0 = {", "x0 = {Qq = 1, "), ["'Qq'"]),
    (('surface = "aluminium"', 'surfac = "aluminium"'), ["'surfac'", "did you mean 'surface'"]),
])
def test_unknown_keys_anywhere_name_key_and_section(tmp_path, no_work, edit, needles):
    err = one_line_error(run("continue", runfile(tmp_path, edit), "--quiet"))
    for n in needles:
        assert n in err, err


def test_unknown_keys_in_basins_and_sweep_run_files(tmp_path, no_work):
    base = (CAPSULE / "runs" / "basins_72p2.toml").read_text().replace('problem = ".."', f'problem = "{CAPSULE}"')
    for old, new, needle in (("[output]", "[output]\nplt = 1", "'plt' in [output]"),
                             ("merge_tol", "merge_toll", "merge_toll"),
                             ('n = 200}', 'n = 200, step = 3}', "'step'")):
        (tmp_path / "b.toml").write_text(base.replace(old, new, 1))
        err = one_line_error(run("basins", tmp_path / "b.toml", "--quiet", "--executor", "serial"))
        assert needle in err, err
    base = (CAPSULE / "runs" / "sweep_183mN.toml").read_text().replace('problem = ".."', f'problem = "{CAPSULE}"')
    for old, new, needle in (('step = "1 ms"', 'stepp = "1 ms"', "'stepp' in [sweep]"),
                             ('min = "50 ms"', 'min = "-50 ms"', "parameter T")):
        (tmp_path / "s.toml").write_text(base.replace(old, new, 1))
        err = one_line_error(run("sweep", tmp_path / "s.toml", "--quiet", "--executor", "serial"))
        assert needle in err, err


# ---------------------------------------------------------------- row: sidecar units of the wrong dimension
def _measured_run(folder, units):
    from hybridcont.measure.data import Run, write_run

    t = np.arange(600) / 1000.0
    r = Run("r1", t, {"xc": 1e-3 * np.sin(t), "am": np.cos(t), "fe": ((t % 0.05) < 0.025).astype(float)},
            {"Pd": 0.18, "T": 0.05, "D": 0.5}, "aluminium", 1000.0, set_key="surface")
    write_run(folder, r)
    m = json.loads((folder / "r1.json").read_text())
    m["units"] = units
    (folder / "r1.json").write_text(json.dumps(m))
    return folder / "r1.csv"


@pytest.mark.parametrize("units, good", [({"xc": "s"}, False), ({"am": "ms"}, False), ({"am": "mm/s^2"}, True),
                                         ({"xc": "mm"}, True), ({"t": "kg"}, False)])
def test_sidecar_units_must_have_the_right_dimension(tmp_path, units, good):
    from hybridcont.errors import InputError
    from hybridcont.measure.data import read_run

    from hybridcont.model.problem import load_problem

    prob = load_problem(CAPSULE)
    p = _measured_run(tmp_path, units)
    if good:
        r = read_run(p, prob)
        col, unit = next(iter(units.items()))
        from hybridcont.model.units import to_si

        raw = np.loadtxt(p, delimiter=",", skiprows=1)[:, ["t", "xc", "am", "fe"].index(col)]
        assert np.allclose(getattr(r, col), raw * to_si(1.0, unit))
    else:
        with pytest.raises(InputError, match="is expected"):
            read_run(p, prob)


@pytest.mark.parametrize("csv, meta, needle", [
    ("T,vavg\n0.1,0.001\n-0.2,0.002\n", {}, "line 3"),
    ("T,vavg\n100,0.001\n120,0.002\n", {"units": {"T": "kg"}}, "is expected"),
])
def test_measured_sweep_checks(tmp_path, branch_file, csv, meta, needle):
    (tmp_path / "s.csv").write_text(csv)
    (tmp_path / "s.json").write_text(json.dumps({"surface": "intestine", "Pd": 0.2758, "D": 0.5, **meta}))
    err = one_line_error(run("compare-sweep", "--sweep", tmp_path / "s.csv", "--branches", branch_file,
                             "--problem", CAPSULE))
    assert needle in err


# ---------------------------------------------------------------- row: --T and --f together
@pytest.mark.parametrize("args, needle", [
    (["--T", "72ms", "--f", "18Hz"], "--T and --f both set parameter T"),
    (["--T", "72ms", "--T", "73ms"], "--T is given twice"),
    (["--surface", "aluminium", "--set", "intestine"], "given twice"),
    (["--D", "0.5", "--vary", "D=0.4,0.5"], "both set parameter D"),
])
def test_conflicting_options(args, needle, no_work):
    err = one_line_error(run("simulate", CAPSULE, "--periods", "2", *args))
    assert needle in err


def test_conflicting_overrides_in_continue(tmp_path, no_work):
    err = one_line_error(run("continue", runfile(tmp_path), "--set", "f=14Hz", "--quiet"))
    assert "T and f" in err


# ---------------------------------------------------------------- row: plot --out DIR and odd counts
@pytest.mark.parametrize("args, needle", [
    (["--plot-periods", "0"], "--plot-periods"),
    (["--history-periods", "-2"], "--history-periods"),
    (["--x0", ""], "--x0 is empty"),
    (["--time", "inf"], "--time"),
    (["--time", "-1s"], "--time"),
    (["--max-period", "0"], "--max-period"),
])
def test_simulate_option_values(args, needle, no_work):
    err = one_line_error(run("simulate", CAPSULE, "--periods", "2", *args))
    assert needle in err


def test_history_periods_minus_one_stores_the_whole_history(tmp_path):
    """-1 is documented as 'all': the stored history starts at t = 0 and spans every period."""
    out = tmp_path / "s.h5"
    res = run("simulate", CAPSULE, "--periods", "6", "--history-periods", "-1", "--out", out, "--quiet")
    assert res.exit_code == 0, res.stderr
    with h5py.File(out, "r") as f:
        t = f["simulation/history/time"][()]
        T = json.loads(f["simulation"].attrs["parameters"])["T"]
    assert t[0] == 0.0 and t[-1] == pytest.approx(6 * T, rel=1e-9)


# ---------------------------------------------------------------- row: empty range, unwritable --out
@pytest.mark.parametrize("edit, extra, needle", [
    (('range = ["69.9 ms", "70.5 ms"]', 'range = ["70 ms", "70 ms"]'), [], "empty or reversed"),
    (('range = ["69.9 ms", "70.5 ms"]', 'range = ["71 ms", "69 ms"]'), [], "empty or reversed"),
    (('range = ["69.9 ms", "70.5 ms"]', 'range = ["69.9 ms"]'), [], "expected 2 values"),
    (('range = ["69.9 ms", "70.5 ms"]', 'range = ["69.9 mN", "70.5 ms"]'), [], "a force but a time"),
    (('T = "70 ms"', 'T = "80 ms"'), [], "outside the range"),
    (None, ["--out", "UNWRITABLE"], "cannot write"),
    (('y = ["Tc", "Vavg"]', 'y = ["Tc"]\nregions = ["multistability"]'), [], "two-parameter run"),
    (('direction = "up"', 'direction = "up"\nextra_parameters = ["D"]\nactive = {fold = 0.0}'),
     ["--set", "plot.regions=multistability", "--set", "plot.xrange=1kg,2kg"], "a mass but a time"),
    (('direction = "up"', 'direction = "up"\nextra_parameters = ["D"]'), [], "active condition"),
])
def test_run_is_validated_before_any_work(tmp_path, no_work, edit, extra, needle):
    extra = [str(unwritable_folder(tmp_path) / "x.h5") if a == "UNWRITABLE" else a for a in extra]
    err = one_line_error(run("continue", runfile(tmp_path, edit), "--quiet", *extra))
    assert needle in err
    assert not (tmp_path / "br.h5").exists()


# ---------------------------------------------------------------- atomic writes
def test_a_failed_write_leaves_the_old_file(tmp_path):
    from hybridcont.io.outputs import atomic_output, write_text_atomic

    p = tmp_path / "f.toml"
    write_text_atomic(p, "a = 1\n")
    with pytest.raises(RuntimeError):
        with atomic_output(p) as tmp:
            tmp.write_text("a = 2 and half of")
            raise RuntimeError("killed mid-write")
    assert p.read_text() == "a = 1\n" and os.listdir(tmp_path) == ["f.toml"]
    write_text_atomic(p, "a = 3\n")
    assert p.read_text() == "a = 3\n" and os.listdir(tmp_path) == ["f.toml"]


def test_stream_outputs_are_valid_from_their_creation(tmp_path):
    """open_output: the path holds a valid HDF5 file from the moment it exists; an old file is
    replaced only by a valid new one."""
    from hybridcont.io.hdf5 import open_output

    p = tmp_path / "s.h5"
    with open_output(p, problem="x") as f:
        f.create_group("first")
    with open_output(p, problem="y") as f:
        f.flush()  # already in place and readable by another process, the old content gone
        code = ("import h5py, sys; f = h5py.File(sys.argv[1], 'r', locking=False); "
                "print(f.attrs['problem'], sorted(f))")
        seen = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=60)
        assert seen.stdout.strip() == "y []", seen.stderr
        f.create_group("second")
    with h5py.File(p, "r") as g:
        assert list(g) == ["second"]
    assert sorted(os.listdir(tmp_path)) == ["s.h5"]


# ---------------------------------------------------------------- row: workers end with their parent
PARENT = textwrap.dedent('''\
    import glob, os, sys, time
    from hybridcont.explore.parallel import ProcessExecutor

    def spin(folder):
        open(os.path.join(folder, f"running.{os.getpid()}"), "w").close()
        while True:
            pass

    if __name__ == "__main__":
        with ProcessExecutor(2) as ex:
            futs = [ex.submit(spin, os.getcwd()) for i in range(2)]
            deadline = time.time() + 120  # both workers inside their task (readiness, not a sleep)
            while len(glob.glob("running.*")) < 2 and time.time() < deadline:
                time.sleep(0.05)
            print(" ".join(f.split(".")[1] for f in glob.glob("running.*")), flush=True)
            futs[0].result()
    ''')


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (reaped by nobody yet) is dead too
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _wait_dead(pids, seconds):
    deadline = time.time() + seconds
    while any(_alive(p) for p in pids) and time.time() < deadline:
        time.sleep(0.1)
    return not any(_alive(p) for p in pids)


@pytest.mark.parametrize("signame", ["SIGKILL", "SIGTERM", "SIGINT"])
def test_pool_workers_end_with_their_parent(tmp_path, signame):
    import signal

    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        pids = [int(x) for x in parent.stdout.readline().split()]  # printed once both workers run a task
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        parent.send_signal(getattr(signal, signame))
        parent.wait(60)  # bounded; the parent ends in about a second when nothing else runs
        assert _wait_dead(pids, 30), f"workers outlived their parent ({signame})"
    finally:
        if parent.poll() is None:
            parent.kill()


def _children(pid):
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


@pytest.mark.slow
@pytest.mark.parametrize("signame", ["SIGTERM", "SIGKILL"])
def test_cli_workers_end_with_the_command(tmp_path, signame):
    """A `basins` run on 2 worker processes, ended by SIGTERM (a timeout) or SIGKILL: no worker
    outlives it, and the output keeps every chunk finished."""
    import signal

    run_file = (CAPSULE / "runs" / "basins_72p2.toml").read_text().replace('problem = ".."', f'problem = "{CAPSULE}"')
    (tmp_path / "b.toml").write_text(run_file)
    p = subprocess.Popen([sys.executable, "-c", "from hybridcont.cli import main; main()", "basins",
                          str(tmp_path / "b.toml"), "--out", str(tmp_path / "b.h5"), "--workers", "2", "--quiet"],
                         cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while len(_children(p.pid)) < 2 and time.time() < deadline and p.poll() is None:
            time.sleep(0.2)
        workers = _children(p.pid)
        assert len(workers) >= 2, p.stderr.read() if p.poll() is not None else "no workers"
        time.sleep(1.0)
        p.send_signal(getattr(signal, signame))
        p.wait(60)
        assert _wait_dead(workers, 15), f"workers outlived the command ({signame})"
        if signame == "SIGTERM":
            assert p.returncode == 128 + signal.SIGTERM and "terminated" in p.stderr.read()
        with h5py.File(tmp_path / "b.h5", "r") as f:  # readable, not complete
            assert not f["basins"].attrs["complete"]
    finally:
        if p.poll() is None:
            p.kill()


# ---------------------------------------------------------------- row: --T 1e30s (bounded, interruptible)
def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-c", "from hybridcont.cli import main; main()", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("period", ["1e30s", "1e6s"])
def test_absurd_forcing_period_ends_with_exit_2(period):
    """A forcing period far beyond the model's time scales: a bounded amount of work, then one
    line and exit 2 that names the forcing period (1e30 s: refused up front, the times cannot
    be resolved; 1e6 s: the run reaches times where floating-point numbers are too coarse for
    the contacts, and the Zeno message says that the period is the likely cause), never an
    endless kernel."""
    t0 = time.time()
    p = _cli("simulate", CAPSULE, "--periods", "5", "--T", period, "--quiet")
    assert p.returncode == 2, p.stderr[-500:]
    err = p.stderr.strip()
    assert len(err.splitlines()) == 1 and "forcing period" in err, err
    assert time.time() - t0 < 280


@pytest.mark.slow
@pytest.mark.parametrize("signame, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_long_simulation_ends_on_a_signal(signame, code):
    """Ctrl-C (or SIGTERM) inside a long simulation (10^8 forcing periods): the command ends
    within seconds."""
    import signal

    import re
    import select

    p = subprocess.Popen([sys.executable, "-c", "from hybridcont.cli import main; main()", "simulate", str(CAPSULE),
                          "--periods", "100000000"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        seen, deadline = b"", time.time() + 120  # wait for readiness: the progress bar counts periods
        while not re.search(rb"\| *[1-9][0-9]*/100000000", seen) and time.time() < deadline and p.poll() is None:
            if select.select([p.stderr], [], [], 1.0)[0]:
                seen = (seen + os.read(p.stderr.fileno(), 65536))[-4096:]
        assert p.poll() is None and re.search(rb"\| *[1-9][0-9]*/100000000", seen), seen[-300:]
        t0 = time.time()
        p.send_signal(getattr(signal, signame))
        _, err = p.communicate(timeout=60)  # drains the bar: a full pipe would block the command
        took = time.time() - t0
        assert took < 20 and p.returncode == code, (p.returncode, took, err[-300:])
    finally:
        if p.poll() is None:
            p.kill()


SWALLOWER = textwrap.dedent('''\
    import sys, time
    from hybridcont.cli.app import guarded

    @guarded
    def work():
        said = False
        while True:
            try:  # every point a signal can be handled at after "running" lies inside this try
                if not said:
                    said = True
                    print("running", flush=True)
                while True:
                    time.sleep(0.02)
            except KeyboardInterrupt:  # lost, as an interruption inside a C extension can be
                pass

    work()
    ''')


@pytest.mark.parametrize("signals, grace, code", [(["SIGTERM"], 1.5, 143), (["SIGINT", "SIGINT"], 120, 130)])
def test_a_lost_interruption_still_ends_the_command(tmp_path, signals, grace, code):
    """If the interruption is swallowed, the command ends anyway: after the grace period
    (SIGTERM; not before it) or at once on a second signal (Ctrl-C twice; long before the grace)."""
    import signal

    (tmp_path / "w.py").write_text(SWALLOWER)
    p = subprocess.Popen([sys.executable, str(tmp_path / "w.py")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env={**os.environ, "HYBRIDCONT_SIGNAL_GRACE": str(grace)})
    try:
        assert p.stdout.readline().strip() == "running"  # inside the swallowing loop from now on
        t0 = time.time()
        for s in signals:
            p.send_signal(getattr(signal, s))
            time.sleep(0.3)
        p.wait(60)  # bounded: a second Ctrl-C that did nothing would wait for the 120 s grace
        took = time.time() - t0
        err = p.stderr.read()
        assert p.returncode == code and "did not end" in err, (p.returncode, err[-300:])
        if len(signals) == 1:
            assert grace - 0.2 < took < grace + 30
        else:
            assert took < 30 < grace
    finally:
        if p.poll() is None:
            p.kill()


def test_json_output_has_no_nan():
    """--json of every command: NaN and infinities are null (JSON has no NaN)."""
    from hybridcont.cli.app import json_safe

    obj = {"a": float("nan"), "b": np.array([1.0, np.inf]), "c": np.float64(2.5), "d": (1, np.int64(3)),
           "e": np.bool_(True), "f": {"g": -np.inf, 3: Path("x")}}
    text = json.dumps(json_safe(obj), allow_nan=False)
    assert json.loads(text) == {"a": None, "b": [1.0, None], "c": 2.5, "d": [1, 3], "e": True,
                                "f": {"g": None, "3": "x"}}
