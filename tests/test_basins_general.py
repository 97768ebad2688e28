"""Basins of problems that are not affine: oscillator states of a sinusoidal forcing (the impact
oscillator), a nonlinear reset (the bouncing ball), a general field on the compiled Taylor series
(Duffing) and a field on the simulator's DOP853 fallback; labels against independent simulations."""
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hybridcont import SimulationOptions, load_problem, simulate
from hybridcont.errors import ZenoError
from hybridcont.explore.basins import (FAILED, BasinJob, BasinSettings, GridAxis, compute_basins, grid_states,
                                       infer_modes, numeric_tables)
from hybridcont.model.problem import Problem

import reference_problems as rp

ROOT = Path(__file__).resolve().parents[1]
PI = math.pi


def _job(prob, values, x, y, fixed=None, **settings):
    return BasinJob(prob, prob.parameter_values(None, values), GridAxis(x[0], np.asarray(x[1], float)),
                    GridAxis(y[0], np.asarray(y[1], float)), dict(fixed or {}), BasinSettings(**settings))


def _nearest(res, p, mask):
    """(attractor id, distance) of the attractor orbit point nearest to Poincare sample p."""
    d = [np.min(np.max(np.abs(a.points[:, mask] - p[mask]), axis=1)) for a in res.attractors]
    return res.attractors[int(np.argmin(d))].id, min(d)


# --------------------------------------------------------------------------
# Duffing: the primary-resonance hysteresis (two coexisting period-one orbits)
# --------------------------------------------------------------------------
DUFFING = dict(rp.DUFFING_DEFAULTS)


def duffing_poincare(x1, x2, periods=200, **kw):
    """Independent truth: x'' + c x' + k x + b x^3 = F cos(-pi + w t) for all the initial states
    at once (scipy DOP853, rtol 1e-11), sampled every forcing period: the last two samples."""
    p = dict(DUFFING, **kw)
    x1, x2 = np.ravel(x1), np.ravel(x2)
    n = x1.size

    def rhs(t, u):
        x, v = u[:n], u[n:]
        return np.concatenate([v, p["F"] * np.cos(-PI + p["w"] * t) - p["c"] * v - p["k"] * x - p["b"] * x ** 3])

    T = 2 * PI / p["w"]
    sol = solve_ivp(rhs, (0, periods * T), np.concatenate([x1, x2]), method="DOP853", rtol=1e-11, atol=1e-12,
                    t_eval=[(periods - 1) * T, periods * T])
    last = np.column_stack([sol.y[:n, -1], sol.y[n:, -1]])
    prev = np.column_stack([sol.y[:n, -2], sol.y[n:, -2]])
    return last, prev


@pytest.fixture(scope="module")
def duffing():
    return load_problem(ROOT / "problems" / "duffing")


@pytest.fixture(scope="module")
def duffing_grid(duffing):
    job = _job(duffing, {"F": 2.0, "w": 2.5}, ("x1", np.linspace(-4, 4, 5)), ("x2", np.linspace(-8, 8, 5)),
               {"x3": -PI})
    return job, compute_basins(job, executor="serial", progress=False)


def test_duffing_two_attractors_agree_with_scipy(duffing_grid):
    job, res = duffing_grid
    assert numeric_tables(job.problem.system, job.pvec)["compiled"]  # Taylor series, no fallback
    assert len(res.attractors) == 2 and all(a.k == 1 for a in res.attractors)
    # the resonant orbit and the small one: amplitudes far apart
    amps = sorted(float(np.max(np.abs(a.points[:, 0]))) for a in res.attractors)
    assert amps[0] < 0.6 and amps[1] > 1.5
    Z, _ = grid_states(job)
    last, prev = duffing_poincare(Z[:, 0], Z[:, 1])
    assert np.max(np.abs(last - prev)) < 1e-8  # the truth has settled
    mask = np.array([True, True, False])
    labels = res.labels.ravel()
    for i in range(len(Z)):
        aid, d = _nearest(res, np.r_[last[i], 0.0], mask)
        assert aid == labels[i] and d < 1e-6, (i, Z[i], labels[i], aid, d)
    assert set(labels) == {0, 1}  # both basins on the grid


def test_duffing_basin_boundary_on_a_line(duffing):
    """Along x2 = 0 the labels agree with the scipy truth at every point, and in the cell where
    the resonant orbit's basin begins a 21-point basin grid puts the boundary in the same
    twentieth of the cell as the truth on those points."""
    xs = np.linspace(-3.5, 3.5, 15)
    job = _job(duffing, {"F": 2.0, "w": 2.5}, ("x1", xs), ("x2", [0.0]), {"x3": -PI})
    res = compute_basins(job, executor="serial", progress=False)
    lab = res.labels[0]
    big_id = [a.id for a in res.attractors if np.max(np.abs(a.points[:, 0])) > 1.5][0]
    big_pts = res.attractors[big_id].points[:, :2]

    def big(x):  # truth: the state after 200 periods lies on the resonant orbit
        last, _ = duffing_poincare(x, np.zeros_like(x))
        return np.min(np.max(np.abs(last[:, None, :] - big_pts[None]), axis=2), axis=1) < 1e-5

    assert np.array_equal(big(xs), lab == big_id)
    cells = np.nonzero(np.diff(lab) != 0)[0]
    assert len(cells) >= 2  # the small orbit's basin around the origin, the resonant one outside
    i = cells[-1]
    fine = np.linspace(xs[i], xs[i + 1], 21)
    res2 = compute_basins(_job(duffing, {"F": 2.0, "w": 2.5}, ("x1", fine), ("x2", [0.0]), {"x3": -PI}),
                          executor="serial", progress=False)
    b2 = [a.id for a in res2.attractors if np.max(np.abs(a.points[:, 0])) > 1.5][0]
    l2 = res2.labels[0] == b2
    assert np.count_nonzero(np.diff(l2)) == 1  # one boundary inside the cell
    assert np.array_equal(big(fine), l2)


# --------------------------------------------------------------------------
# impact oscillator (oscillator states of cos x3): impacting and non-impacting orbits coexist
# --------------------------------------------------------------------------
def test_impact_oscillator_coexisting_orbits_agree_with_simulation():
    prob = load_problem(ROOT / "problems" / "impact_oscillator")
    job = _job(prob, {"A": 0.18, "w": 1.1}, ("x1", np.linspace(-2.5, 0.9, 4)), ("x2", np.linspace(-2.5, 2.5, 4)),
               {"x3": -PI})
    tab = numeric_tables(prob.system, job.pvec)
    assert tab["compiled"] and tab["n_ext"] == 5  # x1, x2, x3 + (cos x3, sin x3)
    res = compute_basins(job, executor="serial", progress=False)
    kinds = sorted(a.quantity("impacts") for a in res.attractors)
    assert kinds == [0.0, 1.0]  # a non-impacting and a one-impact orbit
    Z, Q = grid_states(job)
    mask = np.asarray(prob.system.periodic_mask)
    labels = res.labels.ravel()
    for i in range(len(Z)):
        r = simulate(prob.system, job.pvec, Z[i], periods=600, options=SimulationOptions(
            record=True, stop_at_steady=True, steady_tol=1e-11, min_periods=40))
        assert r.steady is not None and r.steady.k == 1
        impacts = sum(1 for sg in r.steady.segments if sg.exit == "impact")
        aid, d = _nearest(res, r.poincare_z[-1], mask)
        a = res.attractors[aid]
        assert aid == labels[i] and d < 1e-6 and impacts == a.quantity("impacts"), (i, Z[i], labels[i], aid, d)
    assert set(labels) == {0, 1}


# --------------------------------------------------------------------------
# bouncing ball (nonlinear reset): the period-one orbit and the balls that end chattering
# --------------------------------------------------------------------------
def test_bouncing_ball_labels_and_failures_agree_with_simulation():
    prob = load_problem(ROOT / "problems" / "bouncing_ball")
    job = _job(prob, {}, ("y", np.linspace(2.0, 7.5, 4)), ("v", np.linspace(-2.5, 1.0, 4)), {"theta": -PI})
    assert not np.all(numeric_tables(prob.system, job.pvec)["SR"][3] < 0)  # a compiled reset program
    res = compute_basins(job, executor="serial", progress=False)
    assert len(res.attractors) == 1 and res.attractors[0].k == 1
    Z, _ = grid_states(job)
    labels = res.labels.ravel()
    mask = np.asarray(prob.system.periodic_mask)
    for i in range(len(Z)):
        try:
            r = simulate(prob.system, job.pvec, Z[i], periods=300, options=SimulationOptions(
                record=False, stop_at_steady=True, steady_tol=1e-11, min_periods=20))
        except ZenoError:
            assert labels[i] == FAILED, (i, Z[i])
            continue
        assert r.steady is not None
        aid, d = _nearest(res, r.poincare_z[-1], mask)
        assert labels[i] == aid and d < 1e-6, (i, Z[i], labels[i], d)
    assert FAILED in labels and 0 in labels


# --------------------------------------------------------------------------
# compiled guards of every kind against the system's own CasADi guards
# --------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["impact_oscillator", "bouncing_ball", "duffing", "moving_stop"])
def test_infer_modes_matches_infer_mode_on_general_problems(which):
    if which == "moving_stop":  # a curved guard (a sinusoidally moving stop)
        system = rp.moving_stop_oscillator()
        pv = system.param_vector()
    else:
        prob = load_problem(ROOT / "problems" / which)
        system = prob.system
        pv = prob.pvec(prob.parameter_values(None, {}))
    rng = np.random.default_rng(3)
    Z = rng.uniform(-3, 3, (200, 3))
    Z[:, 2] = rng.uniform(-PI, PI, 200)
    if which == "bouncing_ball":
        Z[:, 0] = np.abs(Z[:, 0])
        Z[:40, 0] = 0.0  # on the table: falling balls fire at once, rising ones do not
    ok = []
    for z in Z:
        try:
            ok.append(system.infer_mode(z, pv))
        except Exception:
            ok.append(None)
    keep = [i for i, m in enumerate(ok) if m is not None]
    assert 20 < len(keep) < 200 or which == "duffing"  # both sides seen where an exit can fire
    Q = infer_modes(system, Z[keep], pv)
    assert [system.mode_names[q] for q in Q] == [ok[i] for i in keep]
    tab = numeric_tables(system, pv)
    out = np.empty((1, len(Z)), dtype=bool)
    from hybridcont.explore.basins import _no_exit_fires

    _no_exit_fires(np.ascontiguousarray(Z), tab["EX"], tab["SR"], tab["n_ext"], 1e-12, out)
    assert list(out[0]) == [m is not None for m in ok]


# --------------------------------------------------------------------------
# a field the compiled kernels cannot take (erfinv: no Taylor rule): the DOP853 fallback
# --------------------------------------------------------------------------
def duffing_erfinv():
    return Problem(rp.duffing_erfinv(**DUFFING), name="duffing_erfinv", initial_defaults={"x3": -PI})


@pytest.mark.slow
def test_dop853_fallback_problem_gets_the_basins_of_the_compiled_one(duffing):
    prob = duffing_erfinv()
    vals = {k: float(v) for k, v in DUFFING.items()}
    axes = (GridAxis("x1", np.linspace(-3, 3, 3)), GridAxis("x2", np.linspace(-6, 6, 3)))
    fall = BasinJob(prob, vals, *axes, {"x3": -PI}, BasinSettings())
    assert not numeric_tables(prob.system, fall.pvec)["compiled"]
    res = compute_basins(fall, executor="serial", progress=False)
    ref = compute_basins(BasinJob(duffing, vals, *axes, {"x3": -PI}, BasinSettings()), executor="serial",
                         progress=False)
    assert len(res.attractors) == 2
    np.testing.assert_array_equal(res.labels, ref.labels)
    for a, b in zip(res.attractors, ref.attractors):
        assert np.max(np.abs(a.points - b.points)) < 1e-7


def test_fallback_driver_classifies_like_the_batch_kernel():
    """The point-by-point driver of the DOP853 fallback (simulate, one period per call), run on
    compiled flows, gives the batch kernel's status, label, periods and final sample exactly:
    with no known attractor (both find the period-1 orbits) and against known ones."""
    from hybridcont.explore.basins import classify_points

    prob = load_problem(ROOT / "problems" / "impact_oscillator")
    job = _job(prob, {"A": 0.18, "w": 1.1}, ("x1", np.linspace(-2.5, 0.9, 3)), ("x2", np.linspace(-2.5, 2.5, 3)),
               {"x3": -PI})
    tab = numeric_tables(prob.system, job.pvec)
    Z, Q = grid_states(job, tab)
    s = job.settings
    res = compute_basins(job, executor="serial", progress=False)
    for known in ([], [(a.id, a.points) for a in res.attractors]):
        a = classify_points(tab, Z, Q, known, s)
        b = classify_points(dict(tab, compiled=False), Z, Q, known, s, problem=prob)
        for key in ("status", "label", "periods", "k", "q_final"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        np.testing.assert_allclose(a["p_last"], b["p_last"], rtol=0, atol=1e-12)
    assert set(a["label"]) == {0, 1}


_CALLS = []


def _interrupt_on_first(arg):
    _CALLS.append(arg)
    if len(_CALLS) == 1:
        raise KeyboardInterrupt
    return arg


def test_serial_run_stops_at_the_interrupted_task():
    """A Ctrl-C inside a task of the serial executor propagates at once: the tasks already drawn
    (run_streaming keeps two in flight) are not run after it (they were, for a whole chunk of
    slow DOP853 points, before the CLI's 10 s grace ended the process)."""
    from hybridcont.explore.parallel import SerialExecutor, run_streaming

    _CALLS.clear()
    got = []
    with pytest.raises(KeyboardInterrupt):
        run_streaming(SerialExecutor(), _interrupt_on_first, iter(range(5)), got.append, progress=False)
    assert _CALLS == [0] and got == []


@pytest.mark.parametrize("run, x, y, kinds", [
    ("impact_oscillator/runs/basins_w1p1.toml", "x1:-2.5:0.9:4", "x2:-2.5:2.5:4", {0.0, 1.0}),
    ("duffing/runs/basins_w2p5.toml", "x1:-4:4:5", "x2:-8:8:5", None),
    ("bouncing_ball/runs/basins.toml", "y:2:7.5:4", "v:-2.5:1:4", {1.0}),
])
def test_cli_basins_on_the_non_affine_run_files(tmp_path, run, x, y, kinds):
    """The shipped run files (grids shrunk by --x/--y): exit 0, HDF5 and PNG written, --json
    summary; the impacts of the attractors as the run files' comments say (Duffing: two)."""
    import json

    from click.testing import CliRunner

    from hybridcont.cli.app import main
    from hybridcont.explore.basins import read_basins

    out, png = tmp_path / "b.h5", tmp_path / "b.png"
    r = CliRunner().invoke(main, ["basins", str(ROOT / "problems" / run), "--x", x, "--y", y, "--executor", "serial",
                                  "--json", "--quiet", "--out", str(out), "--plot", str(png)])
    assert r.exit_code == 0, r.output
    js = json.loads(r.stdout)
    assert png.stat().st_size > 10000 and read_basins(out).labels.shape == (int(y.split(":")[3]), int(x.split(":")[3]))
    assert abs(sum(a["share"] for a in js["attractors"]) + js["unresolved_share"] + js["failed_share"] - 1) < 1e-12
    if kinds is None:
        assert len(js["attractors"]) == 2
    else:
        assert {a["quantities"]["impacts"] for a in js["attractors"]} == kinds
