"""Basins of attraction: attractors against direct simulations, merging, budget, HDF5 resume, run files."""
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hybridcont import SimulationOptions, load_problem, simulate
from hybridcont.explore.basins import (FAILED, UNRESOLVED, BasinJob, BasinSettings, GridAxis, attractor_seed, compute_basins,
                               grid_states, infer_modes, load_basin_run, read_basins)
from hybridcont.errors import InputError
from hybridcont.explore.parallel import SerialExecutor

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = ROOT / "problems" / "capsule"
RUNS = CAPSULE / "runs"

# the three coexisting attractors at T = 72.2 ms (from the foundation's direct simulations)
P1 = (1.358, 6.165, "front and back contacts, forward progression")
P2 = (0.2429, 2.538, "front contacts only, forward progression")
P3 = (0.0, 0.0, "no contact, capsule stationary")


@pytest.fixture(scope="module")
def prob():
    return load_problem(CAPSULE)


def _job(prob, T="72.2ms", xs=None, ys=None, **settings):
    vals = prob.parameter_values("aluminium", {"Pd": "172.4mN", "T": T, "D": 0.5})
    # grids through the known initial conditions (Xr = 1, 1.5, 3 mm; Vr = 0, -100, -112 mm/s)
    xs = np.linspace(-1, 5, 13) if xs is None else xs
    ys = np.array([-150, -125, -112, -100, -50, 0, 50, 100, 150.0]) if ys is None else ys
    return BasinJob(prob, vals, GridAxis("Xr", np.asarray(xs) * 1e-3, "m", "mm"),
                    GridAxis("Vr", np.asarray(ys) * 1e-3, "m/s", "mm/s"), {}, BasinSettings(**settings))


@pytest.fixture(scope="module")
def small(prob):
    job = _job(prob)
    return job, compute_basins(job, executor="serial", progress=False)


def _label_at(job, res, xr_mm, vr_mm):
    ix = int(np.argmin(np.abs(job.x.values - xr_mm * 1e-3)))
    iy = int(np.argmin(np.abs(job.y.values - vr_mm * 1e-3)))
    return res.labels[iy, ix]


def test_three_attractors_with_paper_values(small):
    job, res = small
    assert len(res.attractors) == 3
    got = sorted((a.quantity("Vavg"), a.quantity("Tc"), a.description) for a in res.attractors)
    for (v, tc, d), (gv, gtc, gd) in zip(sorted([P1, P2, P3]), got):
        assert gv == pytest.approx(v, abs=2e-3) and gtc == pytest.approx(tc, abs=2e-3) and gd == d
    byname = {a.description: a.id for a in res.attractors}
    assert _label_at(job, res, 1.0, 0.0) == byname[P1[2]]
    assert _label_at(job, res, 3.0, -100.0) == byname[P2[2]]
    assert _label_at(job, res, 1.5, -112.0) == byname[P3[2]]
    sh = res.shares()
    assert sh["unresolved"] == 0 and abs(sum(sh[a.id] for a in res.attractors) + sh["failed"] - 1) < 1e-12


def test_every_label_agrees_with_a_long_direct_simulation(prob, small):
    """Independent truth: each grid point simulated 400 periods by ``simulate`` (no early stop on
    known attractors) ends on the orbit of the attractor it was assigned."""
    job, res = small
    Z, Q = grid_states(job)
    mask = prob.system.periodic_mask
    names = prob.system.mode_names
    labels = res.labels.ravel()
    for i in range(len(Z)):
        r = simulate(prob.system, job.pvec, Z[i], periods=400, mode0=names[Q[i]],
                     options=SimulationOptions(record=False, stop_at_steady=True, steady_tol=1e-11, min_periods=30))
        assert r.steady is not None
        p = r.poincare_z[-1][mask]
        d = [np.min(np.max(np.abs(a.points[:, mask] - p), axis=1)) for a in res.attractors]
        assert int(np.argmin(d)) == labels[i] and min(d) < 1e-6, (i, d, labels[i])


def test_merging_is_invariant_to_grid_order(prob, small):
    job, res = small
    rev = _job(prob, xs=np.linspace(-1, 5, 13)[::-1], ys=np.array([-150, -125, -112, -100, -50, 0, 50, 100, 150.0])[::-1],
               chunk=7, seed_points=0)
    res2 = compute_basins(rev, executor="serial", progress=False)
    assert [(a.k, round(a.quantity("Vavg"), 6), a.description) for a in res2.attractors] == \
           [(a.k, round(a.quantity("Vavg"), 6), a.description) for a in res.attractors]
    np.testing.assert_array_equal(res2.labels[::-1, ::-1], res.labels)


def test_unresolved_points_when_the_budget_is_too_small(prob):
    job = _job(prob, xs=np.linspace(0, 4, 4), ys=np.array([-100.0, 0.0, 100.0]), max_periods=4, min_periods=10)
    res = compute_basins(job, executor="serial", progress=False)
    assert np.all(res.labels == UNRESOLVED) and res.attractors == []
    assert res.shares()["unresolved"] == 1.0
    assert np.all(res.periods == 4)


def test_infer_modes_matches_infer_mode(prob):
    pv = prob.pvec(prob.parameter_values("aluminium", {"T": "72.2ms"}))
    rng = np.random.default_rng(1)
    Z = np.column_stack([rng.uniform(-1, 1, 300), rng.uniform(-0.3, 0.8, 300), rng.uniform(-1, 1, 300),
                         rng.uniform(0, 3.7, 300), np.zeros(300)])
    Z[::2, 0] = Z[::2, 2]  # capsule at rest for half of them
    Q = infer_modes(prob.system, Z, pv)
    names = prob.system.mode_names
    assert [names[q] for q in Q] == [prob.system.infer_mode(z, pv) for z in Z]


class _Interrupting(SerialExecutor):
    def __init__(self, after):
        self.after = after
        self.n = 0

    def submit(self, fn, arg):
        self.n += 1
        if self.n > self.after:
            raise KeyboardInterrupt
        return super().submit(fn, arg)


def test_hdf5_resume_after_interruption_equals_one_run(prob, small, tmp_path):
    job, res = small
    job = _job(prob, chunk=10, seed_points=0)
    out = tmp_path / "b.h5"
    with pytest.raises(KeyboardInterrupt):
        compute_basins(job, executor=_Interrupting(4), out=out, progress=False)
    import h5py

    with h5py.File(out, "r") as f:
        assert f["basins/progress/index"].shape[0] == 40 and not f["basins"].attrs["complete"]
    with pytest.raises(InputError, match="not complete"):
        read_basins(out)
    res2 = compute_basins(job, executor="serial", out=out, resume=True, progress=False)
    np.testing.assert_array_equal(res2.labels, res.labels)
    back = read_basins(out)
    np.testing.assert_array_equal(back.labels, res.labels)
    assert [a.description for a in back.attractors] == [a.description for a in res.attractors]
    with h5py.File(out, "r") as f:
        assert f["basins/progress/index"].shape[0] == job.n_points  # nothing simulated twice
    # a different job refuses to resume into this file
    other = _job(prob, T="72.6ms", chunk=10)
    with pytest.raises(InputError, match="different job"):
        compute_basins(other, executor="serial", out=out, resume=True, progress=False)


def test_attractor_seed_for_continuation(prob, small, tmp_path):
    job, res = small
    out = tmp_path / "seed.h5"
    compute_basins(job, executor="serial", out=out, progress=False)
    for a in res.attractors:
        seed = attractor_seed(out, a.id, problem=prob)
        assert seed.steady.k == a.k and seed.mode0 in prob.system.mode_names
        st = prob.summarize(seed.steady, seed.pvec)
        assert st["Vavg"] == pytest.approx(a.quantity("Vavg"), abs=1e-6) and st["description"] == a.description
        assert prob.system.infer_mode(seed.z0, seed.pvec) == seed.steady.segments[0].mode
    with pytest.raises(InputError, match="no attractor 7"):
        attractor_seed(out, 7, problem=prob)


@pytest.mark.parametrize("patch, needle", [
    ({"bogus": 1}, "unknown key 'bogus'"),
    ({"grid": {"x": {"name": "Xr", "min": "-1mm", "max": "5mm", "n": 4}}}, "needs a [grid] table"),
    ({"grid": {"x": {"name": "Q", "min": "-1mm", "max": "5mm", "n": 4},
               "y": {"name": "Vr", "min": "0", "max": "1mm/s", "n": 3}}}, "'Q' is not an initial coordinate"),
    ({"grid": {"x": {"name": "Xr", "min": "-1kg", "max": "5mm", "n": 4},
               "y": {"name": "Vr", "min": "0", "max": "1mm/s", "n": 3}}}, "is a mass but a length is expected"),
    ({"grid": {"x": {"name": "Xr", "min": "-1mm", "max": "5mm", "n": 0},
               "y": {"name": "Vr", "min": "0", "max": "1mm/s", "n": 3}}}, "n must be a positive integer"),
    ({"grid": {"x": {"name": "Xr", "min": "-1mm", "max": "5mm", "n": 4},
               "y": {"name": "Xr", "min": "0", "max": "1mm", "n": 3}}}, "must differ"),
    ({"settings": {"tol": -1}}, "tol must be a positive number"),
    ({"settings": {"max_periods": 0}}, "max_periods must be an integer of at least 1"),
    ({"settings": {"speed": 3}}, "unknown setting(s) speed"),
    ({"parameters": {"T": "72.2 kg"}}, "T"),
    ({"surface": "glass"}, "unknown surface 'glass'"),
    ({"fixed": {"Zz": 0}}, "fixed coordinate 'Zz'"),
])
def test_bad_run_files_raise_input_error(prob, patch, needle):
    from hybridcont.model.problem import read_toml

    data = read_toml(RUNS / "basins_72p2.toml")
    data.update(patch)
    with pytest.raises(InputError) as ei:
        load_basin_run(RUNS / "basins_72p2.toml", data=data)
    assert needle in str(ei.value) and "basins_72p2.toml" in str(ei.value)


def test_run_files_load(prob):
    for name in ("basins_72p2.toml", "basins_72p6.toml"):
        job, out = load_basin_run(RUNS / name)
        assert job.n_points == 40000 and job.x.name == "Xr" and job.y.name == "Vr"
        assert out["out"].endswith(".h5") and out["plot"].endswith(".png")
    assert load_basin_run(RUNS / "basins_72p6.toml")[0].values["T"] == pytest.approx(0.0726)


def test_cli_basins_json_and_errors(tmp_path):
    import json

    from hybridcont.cli.app import main

    r = CliRunner().invoke(main, ["basins", str(RUNS / "basins_72p2.toml"), "--x", "Xr:0mm:4mm:4", "--y",
                                  "Vr:-100mm/s:100mm/s:3", "--executor", "serial", "--json", "--quiet",
                                  "--out", str(tmp_path / "c.h5"), "--plot", str(tmp_path / "c.png")])
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout)
    assert js["n_points"] == 12 and (tmp_path / "c.png").stat().st_size > 10000
    assert abs(sum(a["share"] for a in js["attractors"]) + js["unresolved_share"] + js["failed_share"] - 1) < 1e-12
    for args, needle in ([str(tmp_path / "missing.toml")], "does not exist"), \
                        ([str(RUNS / "basins_72p2.toml"), "--x", "Xr:0:1"], "NAME:MIN:MAX:N"), \
                        ([str(RUNS / "basins_72p2.toml"), "--option", "tol=abc"], "not a valid float"), \
                        ([str(RUNS / "basins_72p2.toml"), "--T", "-3ms"], "parameter T"), \
                        (["--problem", str(CAPSULE), "--x", "Xr:0mm:1mm:2", "--y", "Vr:0:1mm/s:2", "--resume"], "--resume needs --out"), \
                        ([str(RUNS / "basins_72p2.toml"), "--executor", "dask"], "--scheduler"):
        r = CliRunner().invoke(main, ["basins", *args, "--quiet"])
        assert r.exit_code == 2, (args, r.output)
        err = r.stderr.strip()
        assert err.startswith("error: ") and needle in err and len(err.splitlines()) == 1, err


@pytest.mark.slow
def test_72p6_noncontact_basin_gone_front_contact_shrunk(prob):
    shares = {}
    for T in ("72.2ms", "72.6ms"):
        job = _job(prob, T=T, xs=np.linspace(-1, 5, 80), ys=np.linspace(-150, 150, 80))
        res = compute_basins(job, executor="serial", progress=False)
        shares[T] = {a.description: res.shares()[a.id] for a in res.attractors}
    assert set(shares["72.2ms"]) == {P1[2], P2[2], P3[2]}
    assert P3[2] not in shares["72.6ms"]
    assert 0 < shares["72.6ms"][P2[2]] < shares["72.2ms"][P2[2]]
