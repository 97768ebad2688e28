"""The smooth benchmark problem: the forced Duffing oscillator x'' + 0.2 x' + x + x^3 = F cos(w t).

``problems/duffing`` (one mode, the forcing phase reset at the Poincare section).  Its orbit
at F = 2.5 continued in w from 0.5 to 4 has the two folds of the hardening resonance curve
(w = 3.3787224302 and 2.0332952689 by AUTO-07p); the fold curve of the lower one continued
in (w, F) runs into a cusp near (1.1873, 0.1647), labelled CP, and on along the fold curve
of the upper one back to F = 2.5.

Independent truths used here:

* shooting with scipy ``solve_ivp`` (DOP853, rtol = atol = 1e-13): a fold is a fixed point x
  of the period map P with det(DP(x) - I) = 0, solved for (x, w) at fixed F; the cusp is where
  the fold curve, parametrised by the orbit's position x1 at the section, has its smallest F;
* AUTO-07p's published values (folds to 1e-6, the cusp to its 4 digits).

The fast tier (the three continuations from the trivial orbit at F = 0 and the shooting
solves) takes about 20 s; the run files (with their start simulation) and the benchmark
are ``slow``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar, root

from hybridcont.core.continuation import ContinuationSettings
from hybridcont.orbits.driver import OrbitSettings, continue_orbits
from hybridcont.orbits.bvp import HybridOrbitBVP, SegmentSpec, Signature
from hybridcont.model.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "problems" / "duffing"
C = 0.2
AUTO_FOLDS = (3.3787224302, 2.0332952689)
AUTO_CUSP = (1.1873, 0.1647)  # (w, F)
OS = OrbitSettings(ntst=20, ncol=4, detect_pd=False, detect_ns=False)


# --------------------------------------------------------------------------
# shooting (independent of the collocation BVP)
# --------------------------------------------------------------------------
def period_map(x0, w, F):
    """P(x0) and DP(x0) over one forcing period, starting at forcing phase x3 = -pi."""

    def f(t, y):
        x1, x2 = y[0], y[1]
        Phi = y[2:].reshape(2, 2)
        A = np.array([[0.0, 1.0], [-1.0 - 3.0 * x1 * x1, -C]])
        return np.concatenate([[x2, F * math.cos(-math.pi + w * t) - C * x2 - x1 - x1 ** 3], (A @ Phi).ravel()])

    s = solve_ivp(f, (0.0, 2 * math.pi / w), np.concatenate([x0, np.eye(2).ravel()]), method="DOP853",
                  rtol=1e-13, atol=1e-13)
    return s.y[:2, -1], s.y[2:, -1].reshape(2, 2)


def shooting_fold(x0, w0, F):
    """(x, w) of the fold near (x0, w0) at forcing amplitude F."""

    def G(z):
        P, M = period_map(z[:2], z[2], F)
        return np.concatenate([P - z[:2], [np.linalg.det(M - np.eye(2))]])

    r = root(G, np.concatenate([x0, [w0]]), method="hybr", options={"xtol": 1e-13})
    assert np.max(np.abs(G(r.x))) < 1e-11
    return r.x[:2], float(r.x[2])


def shooting_fold_at_x1(x1, guess):
    """(x2, w, F) of the fold curve at section position x1 (the curve is a graph over x1 near the cusp)."""

    def G(z):
        x2, w, F = z
        P, M = period_map(np.array([x1, x2]), w, F)
        return np.concatenate([P - [x1, x2], [np.linalg.det(M - np.eye(2))]])

    r = root(G, guess, method="hybr", options={"xtol": 1e-13})
    assert np.max(np.abs(G(r.x))) < 1e-10
    return r.x


# --------------------------------------------------------------------------
# the three continuations, from the trivial orbit x = 0 at F = 0 (no simulation)
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def problem():
    return load_problem(PROBLEM)


@pytest.fixture(scope="module")
def runs(problem):
    P = problem
    pv = P.pvec(P.parameter_values("benchmark", {"w": 0.5, "F": 0.0}))
    bvp = HybridOrbitBVP(P.system, Signature([SegmentSpec("free", "phase")]), ntst=OS.ntst, ncol=OS.ncol,
                         monitors=P.orbit_monitors)
    tau = bvp.colls[0].basis_times()
    Z = np.zeros((len(tau), 3))
    Z[:, 2] = -math.pi + 2 * math.pi * tau
    U0 = bvp.pack([(Z, 4 * math.pi)])
    b1 = continue_orbits(P, pv, (bvp, U0), parameter="F", orbit_settings=OS, bounds=(0.0, 2.5),
                         settings=ContinuationSettings(ds=0.1, ds_max=0.5, max_steps=100))
    ep = b1.special[-1]
    assert ep.label == "EP" and ep.param == pytest.approx(2.5, abs=1e-12)
    b2 = continue_orbits(P, ep.pvec, (b1.bvps[ep.signature_id], ep.U), parameter="w", orbit_settings=OS,
                         bounds=(0.5, 4.0), settings=ContinuationSettings(ds=0.05, ds_max=0.2, max_steps=300))
    sn = [s for s in b2.special if s.label == "SN" and 1.5 < s.param < 3.0][0]
    curve = continue_orbits(P, sn.pvec, (b2.bvps[sn.signature_id], sn.U), parameter="F", extra_parameters=["w"],
                            active={"fold": 0.0}, orbit_settings=OS, bounds=(0.05, 2.5),
                            settings=ContinuationSettings(ds=0.02, ds_min=1e-9, ds_max=0.1, max_steps=300,
                                                          direction=-1))
    return b2, curve


def test_folds_in_w_against_shooting_and_auto(runs):
    branch, _ = runs
    assert branch.status == 1 and branch.params[-1] == pytest.approx(4.0)
    sns = [s for s in branch.special if s.label == "SN"]
    # two small folds of the 3:1 superharmonic resonance, then the primary resonance's two
    assert len(sns) == 4
    assert all(0.59 < s.param < 0.6 for s in sns[:2])
    for s, w_auto in zip(sns[2:], AUTO_FOLDS):
        x0 = np.array([s.monitors["x1_start"], s.monitors["x2_start"]])
        x_true, w_true = shooting_fold(x0, s.param, 2.5)
        assert abs(s.param - w_true) < 1e-8, (s.param, w_true)
        assert abs(s.param - w_auto) < 1e-6, (s.param, w_auto)
        assert np.max(np.abs(x0 - x_true)) < 1e-7
        # a fold: a Floquet multiplier at 1
        assert np.min(np.abs(np.asarray(s.multipliers) - 1.0)) < 1e-6
    # three orbits between the folds: stable large, unstable middle, stable small
    w = branch.params
    k_hi = sns[2].index
    k_lo = sns[3].index
    assert np.all(branch.stable[k_hi - 5:k_hi - 1]) and not np.any(branch.stable[k_hi + 1:k_lo])
    assert np.all(branch.stable[k_lo + 1:k_lo + 5])
    assert w[k_hi] > w[k_lo]


def test_multipliers_along_the_branch_against_shooting(runs):
    """The Floquet multipliers of a smooth (non-affine) segment come from the collocation
    blocks, condensed interval by interval: they are the eigenvalues of the period map's
    Jacobian DP by shooting (to the collocation error), on stable and unstable orbits, and the
    condensed monodromy is the one of the whole sparse collocation block to rounding (a wrong
    interval block or order would be off by O(1))."""
    from hybridcont.orbits import floquet

    branch, _ = runs
    bvp = branch.bvps[0]
    checked, err = 0, 0.0
    for op in branch.points:
        if op.U is None or len(op.multipliers) != 2 or op.param < 0.9:
            continue  # (below: the 3:1 superharmonic, where the mesh of 20 intervals resolves ~1e-5)
        x0 = np.array([op.monitors["x1_start"], op.monitors["x2_start"]])
        _, DP = period_map(x0, op.param, 2.5)
        truth = np.linalg.eigvals(DP)
        for mu in op.multipliers:
            err = max(err, float(np.min(np.abs(truth - mu))) / (1.0 + abs(mu)))
        data = bvp._full(op.U, op.pvec)
        M = floquet.monodromy(bvp, op.U, op.pvec, data)
        J0, JR = bvp.compiled.collocation_jacobian(data["jnz"], 0)
        Phi = np.linalg.solve(JR.toarray(), -J0.toarray())[-3:, :]
        S = floquet._saltation(*bvp.compiled.floquet_parts(data["floquet"], 0))
        assert np.max(np.abs(M - S @ Phi)) < 1e-10 * np.max(np.abs(M))
        checked += 1
    print(f"{checked} orbits: multipliers within {err:.2e} of shooting's")
    assert checked >= 5 and err < 2e-6  # the collocation error at ntst = 20
    assert any(np.max(np.abs(op.multipliers)) > 1.5 for op in branch.points if op.U is not None and op.param > 0.9)


def test_fold_curve_passes_the_cusp(runs):
    branch, curve = runs
    assert curve.status == 1, curve.message
    labels = [s.label for s in curve.special]
    assert labels == ["CP", "EP"]  # no SN on a fold curve: its turning point in F is the cusp
    cp, ep = curve.special
    F = curve.params
    w = curve.monitor("w")
    # the cusp is where F is smallest, and both parameters turn there (two fold curves meet)
    k = int(np.argmin(F))
    assert abs(cp.param - F[k]) < 1e-12 and abs(cp.monitors["w"] - w[k]) < 1e-9
    assert np.all(np.diff(F[:k]) < 0) and np.all(np.diff(F[k + 1:]) > 0)
    assert cp.monitors["w"] == pytest.approx(AUTO_CUSP[0], abs=1e-4)
    assert cp.param == pytest.approx(AUTO_CUSP[1], abs=1e-4)
    # beyond the cusp the curve is the other fold curve: at F = 2.5 it is the fold w = 3.3787
    hi = [s for s in branch.special if s.label == "SN" and s.param > 3.0][0]
    assert ep.param == pytest.approx(2.5, abs=1e-12)
    assert abs(ep.monitors["w"] - hi.param) < 1e-8
    # a multiplier stays at 1 along the whole curve
    for p in curve.points:
        assert np.min(np.abs(np.asarray(p.multipliers) - 1.0)) < 1e-5
        assert abs(p.monitors["fold"]) < 1e-8


def test_cusp_against_shooting(runs):
    """The cusp by shooting: the smallest F of the fold curve, parametrised by x1 at the section."""
    _, curve = runs
    cp = curve.special[0]
    x1c, x2c = cp.monitors["x1_start"], cp.monitors["x2_start"]
    state = {"z": np.array([x2c, cp.monitors["w"], cp.param])}

    def F_of(x1):
        state["z"] = shooting_fold_at_x1(x1, state["z"])
        return state["z"][2]

    r = minimize_scalar(F_of, bracket=(x1c - 0.02, x1c, x1c + 0.02), tol=1e-6)
    z = shooting_fold_at_x1(r.x, state["z"])
    print(f"cusp by shooting: w = {z[1]:.10f}, F = {z[2]:.10f}; CP: w = {cp.monitors['w']:.10f}, F = {cp.param:.10f}")
    assert abs(cp.param - z[2]) < 1e-8, (cp.param, z[2])
    assert abs(cp.monitors["w"] - z[1]) < 1e-6, (cp.monitors["w"], z[1])


@pytest.mark.slow
def test_run_files(tmp_path):
    from hybridcont.runs.runfile import execute_run, load_run, prepare_run

    run = load_run(PROBLEM / "runs" / "continue_w.toml")
    out = tmp_path / "w.h5"
    b = execute_run(prepare_run(run, out=str(out)))
    sn = [s.param for s in b.special if s.label == "SN"]
    assert len(sn) == 4
    assert abs(sn[2] - AUTO_FOLDS[0]) < 1e-6 and abs(sn[3] - AUTO_FOLDS[1]) < 1e-6
    run = load_run(PROBLEM / "runs" / "fold_wF.toml")
    run["start"]["file"] = str(out)
    c = execute_run(prepare_run(run, out=str(tmp_path / "wF.h5")))
    assert [s.label for s in c.special] == ["CP", "EP"]
    assert c.special[0].monitors["w"] == pytest.approx(AUTO_CUSP[0], abs=1e-4)
    assert c.special[0].param == pytest.approx(AUTO_CUSP[1], abs=1e-4)


@pytest.mark.slow
def test_benchmark_without_auto(capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_duffing_auto", ROOT / "benchmarks" / "bench_duffing_auto.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--no-auto", "--ntst", "20"]) == 0
    out = capsys.readouterr().out
    assert "skipped" in out and "all values agree" in out
