"""Accuracy of collocated orbits (hybridcont/orbits/accuracy.py): the estimate of the error
between the mesh points against an analytic value and against the true error of a strongly
nonlinear orbit (a DOP853 integration at tolerance 1e-13 from the orbit's start), and the
warning that continue and info give when a mesh does not resolve the orbits."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.integrate import solve_ivp

from hybridcont.cli.app import main

from hybridcont.io.hdf5 import read_branch, read_profile
from hybridcont.orbits.accuracy import MESH_TOL, interval_errors, orbit_error, suggested_ntst
from hybridcont.orbits.collocation import collocation_scheme, lagrange_matrix

ROOT = Path(__file__).resolve().parents[1]
DUFFING_W = ROOT / "problems" / "duffing" / "runs" / "continue_w.toml"
# the hardening Duffing oscillator driven hard and weakly damped: a strongly anharmonic orbit
HARD = ["F=5", "c=0.1", "start.periods=200"]


@pytest.mark.parametrize("ncol", [2, 4])
def test_estimate_is_exact_for_a_polynomial_of_degree_ncol_plus_one(ncol):
    # x(tau) = tau^(m+1) interpolated at the basis points: the m-th derivative on [a, a+h] is
    # (m+1)! (a + h/2), its jumps divided by h give x^(m+1) = (m+1)! exactly, so the estimate is
    # h^(m+1) max|prod (s - z_k)| on every interval
    mesh = np.linspace(0.0, 1.0, 9)
    sch = collocation_scheme(ncol)
    h = np.diff(mesh)
    t = np.append((mesh[:-1, None] + h[:, None] * sch.nodes[None, :-1]).ravel(), 1.0)
    e = interval_errors((t ** (ncol + 1))[:, None], mesh)
    s = np.linspace(0.0, 1.0, 100001)
    omega = np.max(np.abs(np.prod(s[:, None] - sch.z[None, :], axis=1)))
    np.testing.assert_allclose(e[:, 0], h ** (ncol + 1) * omega, rtol=1e-6)


def _evaluate(X, mesh, tau):
    X, mesh = np.asarray(X), np.asarray(mesh)
    N = mesh.size - 1
    m = (X.shape[0] - 1) // N
    nodes = collocation_scheme(m).nodes
    out = []
    for t in tau:
        j = min(int(np.searchsorted(mesh, t, side="right")) - 1, N - 1)
        L = lagrange_matrix(nodes, [(t - mesh[j]) / (mesh[j + 1] - mesh[j])])[0]
        out.append(L @ X[j * m:j * m + m + 1])
    return np.array(out)


def _run(tmp_path, ntst, *extra):
    out = tmp_path / f"w{ntst}.h5"
    args = ["continue", str(DUFFING_W), *[a for s in HARD for a in ("--set", s)], "--set", "continuation.range=0.5,0.53",
            "--set", f"settings.ntst={ntst}", "--out", str(out), "--no-plot", "--quiet", *extra]
    return CliRunner().invoke(main, args, catch_exceptions=False), out


def test_estimate_follows_the_true_error_between_the_mesh_points(tmp_path):
    est, true = [], []
    for ntst in (10, 20, 40):
        res, out = _run(tmp_path, ntst)
        assert res.exit_code == 0, res.output[-2000:]
        br = read_branch(out, "continue_w")
        prof = read_profile(out, "continue_w", min(br["profiles"]))
        P = dict(zip(json.loads(br["attrs"]["parameter_names"]), prof["parameters"]))
        X, mesh, T = np.asarray(prof["segments"][0]), prof["mesh"][0], prof["durations"][0]

        def rhs(t, y):
            return [y[1], P["F"] * math.cos(y[2]) - P["c"] * y[1] - P["k"] * y[0] - P["b"] * y[0] ** 3, P["w"]]

        tau = np.linspace(0.0, 1.0, 801)
        sol = solve_ivp(rhs, (0.0, T), X[0], method="DOP853", rtol=1e-13, atol=1e-13, t_eval=tau * T)
        C = _evaluate(X, mesh, tau)
        allx = np.vstack(prof["segments"])
        scale = np.ptp(allx, axis=0)
        true.append(float(np.max(np.abs(sol.y.T - C) / scale)))
        est.append(orbit_error(prof["segments"], prof["mesh"]))
    for e, t in zip(est, true):  # an estimate, not a bound: within a factor of a few either side
        assert 0.2 < e / t < 10.0, (est, true)
    assert est[0] > est[1] > est[2] and true[0] > true[1] > true[2]
    assert est[2] < est[0] / 50.0  # about h^(ncol+1) = 4^5 from ntst 10 to 40 (pre-asymptotic here)


def test_continue_and_info_warn_when_the_mesh_does_not_resolve_the_orbits(tmp_path):
    res, out = _run(tmp_path, 20, "--json")
    assert res.exit_code == 0, res.output[-2000:]
    acc = json.loads(res.stdout)["accuracy"]
    assert not acc["ok"] and acc["max"] > MESH_TOL and acc["ntst"] == 20 and acc["ncol"] == 4
    assert acc["suggested_ntst"] == suggested_ntst(acc["max"], 20, 4) > 20
    info = CliRunner().invoke(main, ["info", str(out)], catch_exceptions=False)
    line = next(ln for ln in info.stdout.splitlines() if "mesh error" in ln)
    assert "ABOVE" in line and f"settings.ntst={acc['suggested_ntst']}" in line
    res2, out2 = _run(tmp_path, acc["suggested_ntst"], "--json")
    acc2 = json.loads(res2.stdout)["accuracy"]
    assert acc2["max"] < acc["max"] / 5.0  # the suggested mesh resolves the orbits far better
