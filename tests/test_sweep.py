"""Brute-force sweeps: multistability at small T (Pd = 183.3 mN), chains, HDF5 resume, overlay, run files."""
from pathlib import Path

import numpy as np
import pytest

from hybridcont import SimulationOptions, load_problem, simulate
from hybridcont.errors import InputError
from hybridcont.explore.parallel import SerialExecutor
from hybridcont.explore.sweep import (ST_PERIODIC, SweepJob, SweepSettings, compute_sweep, load_sweep_run, match_branches,
                              plot_overlay, plot_sweep, read_sweep)

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = ROOT / "problems" / "capsule"
RUN = CAPSULE / "runs" / "sweep_183mN.toml"
ICS = [{"Xr": "1mm"}, {"Xr": "3mm", "Vr": "-100mm/s"}]


@pytest.fixture(scope="module")
def prob():
    return load_problem(CAPSULE)


def _job(prob, Ts=(52, 60, 64, 76), **kw):
    vals = prob.parameter_values("aluminium", {"Pd": "183.3mN", "D": 0.5})
    return SweepJob(prob, vals, "T", np.array(Ts) * 1e-3, ICS, SweepSettings(block=2, **kw))


@pytest.fixture(scope="module")
def small(prob):
    return compute_sweep(_job(prob), executor="serial", progress=False)


def _direct_vavg(prob, T_ms, ic):
    """Independent truth: one long simulate() from a fresh initial condition."""
    vals = prob.parameter_values("aluminium", {"Pd": "183.3mN", "D": 0.5, "T": f"{T_ms}ms"})
    pv = prob.pvec(vals)
    r = simulate(prob.system, pv, prob.initial_state(ic, pv), periods=600,
                 options=SimulationOptions(record=False))
    r2 = simulate(prob.system, pv, r.z_final, periods=30, options=SimulationOptions(stop_at_steady=True))
    return prob.summarize(r2.steady, pv)["Vavg"]


def test_records_match_direct_simulations(prob, small):
    r = small.records
    vavg = small.quantity("Vavg")
    for i in np.nonzero(np.char.startswith(r["source"].astype(str), "ic"))[0]:
        T_ms = r["value"][i] * 1e3
        ic = ICS[int(r["source"][i][2:])]
        assert r["status"][i] == ST_PERIODIC
        assert vavg[i] == pytest.approx(_direct_vavg(prob, round(T_ms, 6), ic), abs=1e-6)


def test_up_and_down_chains_find_the_multistable_window(small):
    r = small.records
    src = r["source"].astype(str)

    def at(T, s):
        i = np.nonzero(np.isclose(r["value"], T * 1e-3) & (src == s))[0]
        return small.quantity("Vavg")[i[0]], r["description"][i[0]]

    # coming from small T the capsule stays stationary; from large T it keeps impacting
    for T in (60, 64):
        assert at(T, "up")[0] == 0.0 and at(T, "up")[1] == "no contact, capsule stationary"
        assert at(T, "down")[0] > 1.5 and at(T, "down")[1].startswith("front and back contacts")
    assert at(52, "up")[0] == at(52, "down")[0] == 0.0
    assert at(76, "up")[0] == pytest.approx(at(76, "down")[0], abs=1e-6)
    assert at(76, "up")[0] > 1.5
    ms = small.multistable() * 1e3
    np.testing.assert_allclose(ms, [60, 64])
    assert small.summary()["multistable_range"] == [pytest.approx(60), pytest.approx(64)]


def test_attractor_numbers_per_value(small):
    r = small.records
    for T in (52, 60, 64, 76):
        sel = np.isclose(r["value"], T * 1e-3)
        vs = small.quantity("Vavg")[sel]
        labs = r["attractor"][sel]
        # records share a number exactly when they reached the same orbit
        for a in range(len(vs)):
            for b in range(len(vs)):
                assert (labs[a] == labs[b]) == (abs(vs[a] - vs[b]) < 1e-6)


class _Interrupting(SerialExecutor):
    def __init__(self, after):
        self.after, self.n = after, 0

    def submit(self, fn, arg):
        self.n += 1
        if self.n > self.after:
            raise KeyboardInterrupt
        return super().submit(fn, arg)


def test_hdf5_resume_after_interruption_equals_one_run(prob, small, tmp_path):
    out = tmp_path / "s.h5"
    with pytest.raises(KeyboardInterrupt):
        compute_sweep(_job(prob), executor=_Interrupting(3), out=out, progress=False)
    with pytest.raises(InputError, match="not complete"):
        read_sweep(out)
    res = compute_sweep(_job(prob), executor="serial", out=out, resume=True, progress=False)
    back = read_sweep(out)
    for rr in (res.records, back.records):
        np.testing.assert_array_equal(rr["source"].astype(str), small.records["source"].astype(str))
        np.testing.assert_allclose(rr["value"], small.records["value"])
        np.testing.assert_array_equal(rr["attractor"], small.records["attractor"])
    for q in ("Vavg", "Tc"):
        np.testing.assert_allclose(res.quantity(q), small.quantity(q), atol=1e-9)
        np.testing.assert_allclose(back.quantity(q), small.quantity(q), atol=1e-9)
    assert back.quantities == ["Vavg", "Tc"] and back.units == {"Vavg": "mm/s", "Tc": "ms"}
    import h5py

    with h5py.File(out, "r") as f:  # the documented layout: float columns with their units
        ds = f["sweep/records/quantities/Vavg"]
        assert ds.attrs["unit"] == "mm/s" and f["sweep/records/quantities/Tc"].attrs["unit"] == "ms"
        np.testing.assert_allclose(ds[()], small.quantity("Vavg"), atol=1e-9)
    with pytest.raises(InputError, match="different sweep"):
        compute_sweep(_job(prob, transient=50), executor="serial", out=out, resume=True, progress=False)


def test_overlay_matches_branches_and_plots(small, tmp_path):
    T = np.linspace(0.05, 0.08, 31)
    branches = [
        {"parameter": T, "monitor": np.zeros_like(T), "stable": T < 0.0723, "label": "non-impacting"},
        {"parameter": np.array([0.056, 0.064, 0.07, 0.08]), "monitor": np.array([2.336, 1.8066, 1.7112, 1.7516]),
         "stable": np.array([True, True, True, True]), "label": "impacting"},
    ]
    m = match_branches(small, branches)
    r = small.records
    vavg = small.quantity("Vavg")
    for i in range(len(r["value"])):
        want = 0 if vavg[i] == 0 else (1 if r["value"][i] >= 0.056 else -1)
        if want == 1 and not np.isclose(r["value"][i], [0.064, 0.08]).any():
            continue  # between branch points the interpolated branch is only approximate
        assert m[i, 0] == want, (r["value"][i], vavg[i], m[i])
    assert np.all(m[m[:, 0] == 0, 1] == 1)
    png, _ = plot_overlay(small, branches, tmp_path / "o.png")
    assert png.stat().st_size > 10000
    assert plot_sweep(small, tmp_path / "s.png").stat().st_size > 10000
    with pytest.raises(InputError, match="branch 0"):
        match_branches(small, [{"parameter": [1, 2], "monitor": [1]}])


@pytest.mark.parametrize("patch, needle", [
    ({"bogus": 1}, "unknown key 'bogus'"),
    ({"sweep": {"min": "50ms", "max": "60ms", "step": "1ms"}}, "needs a [sweep] table"),
    ({"sweep": {"parameter": "Q", "min": "50ms", "max": "60ms", "step": "1ms"}}, "swept parameter 'Q'"),
    ({"sweep": {"parameter": "T", "min": "50ms", "max": "40ms", "step": "1ms"}}, "max must be above min"),
    ({"sweep": {"parameter": "T", "min": "50ms", "max": "60ms"}}, "needs step or n"),
    ({"sweep": {"parameter": "T", "min": "50mN", "max": "60ms", "step": "1ms"}}, "is a force but a time is expected"),
    ({"sweep": {"parameter": "T", "min": "-5ms", "max": "60ms", "step": "1ms"}}, "parameter T"),
    ({"initial": [{"Q": 1}]}, "unknown initial coordinate 'Q'"),
    ({"settings": {"directions": ["sideways"]}}, "directions"),
    ({"settings": {"transient": -1}}, "transient must be a non-negative integer"),
])
def test_bad_sweep_run_files(prob, patch, needle):
    from hybridcont.model.problem import read_toml

    data = read_toml(RUN)
    data.update(patch)
    with pytest.raises(InputError) as ei:
        load_sweep_run(RUN, data=data, problem=prob)
    assert needle in str(ei.value) and "sweep_183mN.toml" in str(ei.value)


def test_run_file_and_cli(tmp_path):
    import json

    from click.testing import CliRunner

    from hybridcont.cli.app import main

    job, out = load_sweep_run(RUN)
    assert job.grid.size == 151 and job.grid[0] == pytest.approx(0.05) and job.grid[-1] == pytest.approx(0.2)
    r = CliRunner().invoke(main, ["sweep", str(RUN), "--range", "60ms:64ms:4ms", "--x0", "Xr=1mm", "--executor",
                                  "serial", "--json", "--quiet", "--out", str(tmp_path / "c.h5"),
                                  "--plot", str(tmp_path / "c.png"), "--option", "transient=100"])
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout)
    assert js["n_values"] == 2 and js["n_records"] == 6
    r = CliRunner().invoke(main, ["sweep", str(RUN), "--range", "60ms:64ms", "--quiet"])
    assert r.exit_code == 2 and r.stderr.strip().startswith("error: --range")


@pytest.mark.slow
def test_full_sweep_183mN_multistable_window_at_small_T(tmp_path):
    job, _ = load_sweep_run(RUN)
    res = compute_sweep(job, out=tmp_path / "full.h5", progress=False)
    lo, hi = res.summary()["multistable_range"]
    assert 50 < lo < 62 and 62 < hi < 75  # at small T only
    r = res.records
    big = r["value"] > 0.1
    vavg = res.quantity("Vavg")
    assert np.all(vavg[big & (r["status"] == ST_PERIODIC)] > 0)  # forward motion at large T
    assert np.all(vavg[r["value"] < 0.053] == 0)  # stationary at the smallest T


def test_sweep_monitor_of_a_problem_without_orbit_summary_is_refused_before_the_work(tmp_path):
    # problems/clearance (written from the README) declares no orbit_summary: its sweeps carry the
    # period k alone, so --monitor x_max (a continuation monitor) and an overlay without a monitor are
    # refused at once, with exit 2 and the fix named, before any simulation runs (no output file)
    from click.testing import CliRunner

    from hybridcont.cli.app import main

    root = Path(__file__).resolve().parents[1]
    base = ["sweep", "--problem", str(root / "problems" / "clearance"), "--d", "0.1", "--parameter", "T",
            "--range", "3.8s:4.3s:0.05s", "--x0", "x=0", "--out", str(tmp_path / "s.h5"), "--quiet"]
    res = CliRunner().invoke(main, base + ["--monitor", "x_max"])
    assert res.exit_code == 2 and "has no orbit_summary" in res.output and "--monitor k" in res.output
    cont = tmp_path / "c.h5"
    cont.write_bytes(b"")  # never read: the overlay is refused before its file is opened
    res = CliRunner().invoke(main, base + ["--overlay", str(cont)])
    assert res.exit_code == 2 and "has no orbit_summary" in res.output
    assert not (tmp_path / "s.h5").exists()
