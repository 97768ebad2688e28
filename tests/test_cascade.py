"""A period-doubling cascade traced in one run file: the bouncing ball of Holmes (1982).

Source: P. J. Holmes, "The dynamics of repeated impacts with a sinusoidally vibrating table",
J. Sound Vib. 84(2) (1982) 173-189; J. Guckenheimer & P. Holmes, "Nonlinear Oscillations,
Dynamical Systems, and Bifurcations of Vector Fields" (Springer 1983), Section 2.4.  In the
high-bounce approximation (``problems/bouncing_ball``) the impact map is explicit::

    phi' = phi + V,     V' = e V + gamma cos(phi'),     gamma = 2 w^2 (1 + e) A / g

(phi the table phase at an impact, V = 2 w v / g the scaled take-off velocity).  Independent
truths used here:

* the published closed form of the first period doubling: the period-one orbit (V = 2 pi,
  cos phi = 2 pi (1 - e) / gamma) has trace 1 + e - gamma sin(phi) and determinant e, so a
  multiplier is -1 at gamma^2 = (2 pi (1 - e))^2 + 4 (1 + e)^2 (A = sqrt(pi^2 + 9) / 3 for
  e = 0.5, g = w = 1);
* the period doublings of the period-2 and period-4 orbits, computed from the explicit map
  alone: Newton on F^k(x) = x + (2 pi k, 0) together with det(DF^k + I) = 0 in (phi, V, gamma),
  started from the map's own attractor;
* the period of every switched branch (twice the one before) and its segment count (doubled).

The flight is a parabola and the phase linear in time, so the collocation is exact and the
continuation must agree with the map to Newton's tolerance.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hybridcont.runs.runfile import run_continuation

ROOT = Path(__file__).resolve().parents[1]
RUN = ROOT / "problems" / "bouncing_ball" / "runs" / "cascade.toml"
E = 0.5
GAMMA_PER_A = 2 * (1 + E)  # g = w = 1


# --------------------------------------------------------------------------
# the explicit impact map (independent of the continuation)
# --------------------------------------------------------------------------
def _F(x, gamma):
    phi2 = x[0] + x[1]
    return np.array([phi2, E * x[1] + gamma * math.cos(phi2)])


def _DF(x, gamma):
    s = math.sin(x[0] + x[1])
    return np.array([[1.0, 1.0], [-gamma * s, E - gamma * s]])


def _Fk(x, gamma, k):
    J = np.eye(2)
    for _ in range(k):
        J = _DF(x, gamma) @ J
        x = _F(x, gamma)
    return x, J


def _pd_residual(z, k):
    x, gamma = z[:2], z[2]
    y, J = _Fk(x, gamma, k)
    return np.array([y[0] - x[0] - 2 * math.pi * k, y[1] - x[1], 1.0 + np.trace(J) + np.linalg.det(J)])


def map_period_doubling(k, gamma_guess):
    """gamma of the period doubling of the period-k orbit of the map: the attractor is followed
    from the period-one orbit up to gamma_guess, then Newton on (phi, V, gamma)."""
    x = np.array([math.acos(2 * math.pi * (1 - E) / 4.0), 2 * math.pi])
    for gamma in np.linspace(4.0, gamma_guess, 200):
        for _ in range(300):
            x = _F(x, gamma)
    z = np.array([x[0] % (2 * math.pi), x[1], gamma_guess])
    for _ in range(50):
        r = _pd_residual(z, k)
        J = np.empty((3, 3))
        for j in range(3):
            dz = np.zeros(3)
            dz[j] = 1e-7
            J[:, j] = (_pd_residual(z + dz, k) - _pd_residual(z - dz, k)) / 2e-7
        step = np.linalg.solve(J, -r)
        z = z + step
        if np.max(np.abs(step)) < 1e-13:
            break
    assert np.max(np.abs(_pd_residual(z, k))) < 1e-10
    return z[2]


def test_map_reproduces_the_closed_form_period_doubling():
    closed = math.sqrt((2 * math.pi * (1 - E)) ** 2 + 4 * (1 + E) ** 2)
    assert map_period_doubling(1, 4.33) == pytest.approx(closed, abs=1e-10)


# --------------------------------------------------------------------------
# the cascade in one run file
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cascade(tmp_path_factory):
    """The whole cascade run file (about 20 s; tests using it are in the slow tier, the chained
    switches also run in the fast tier: tests/test_run_execution.py)."""
    out = tmp_path_factory.mktemp("cascade") / "cascade.h5"
    return run_continuation(RUN, out=str(out))


def _pds(branch):
    return [s for s in branch.special if s.label == "PD"]


@pytest.mark.slow
def test_four_branches_each_from_the_one_before(cascade):
    names = [rr.name for rr, _ in cascade]
    assert names == ["period1", "period2", "period4", "period8"]
    for (_, b1), (_, b2) in zip(cascade, cascade[1:]):
        # the switched branch starts at the first PD of the branch before, labelled BP (never SN)
        pd = _pds(b1)[0]
        first = b2.points[0]
        assert first.label == "BP" and first.param == pytest.approx(pd.param, abs=1e-9)
        assert not any(s.label == "SN" for s in b2.special)
        # twice the period, twice the segments
        assert first.monitors["period"] == pytest.approx(2 * b1.points[0].monitors["period"], rel=1e-9)
        assert len(b2.signatures[0]) == 2 * len(b1.signatures[0])
        assert b2.complete, b2.message


@pytest.mark.slow
def test_period_doublings_against_closed_form_and_map(cascade):
    closed = math.sqrt((2 * math.pi * (1 - E)) ** 2 + 4 * (1 + E) ** 2) / GAMMA_PER_A
    a1, a2, a4, a8 = (_pds(b)[0].param for _, b in cascade)
    assert a1 == pytest.approx(closed, abs=1e-9)
    assert a2 == pytest.approx(map_period_doubling(2, 4.62) / GAMMA_PER_A, abs=1e-8)
    assert a4 == pytest.approx(map_period_doubling(4, 4.672) / GAMMA_PER_A, abs=1e-8)
    assert a8 == pytest.approx(map_period_doubling(8, 4.6815) / GAMMA_PER_A, abs=1e-8)  # the period-8 branch's PD
    # Feigenbaum-like shrinking of the intervals between doublings
    assert 3.0 < (a2 - a1) / (a4 - a2) < 7.0


@pytest.mark.slow
def test_stability_changes_at_each_period_doubling(cascade):
    for _, b in cascade[:3]:
        pd = _pds(b)[0]
        before = [p for p in b.points if p.param < pd.param - 1e-6 and p.label is None]
        after = [p for p in b.points if p.param > pd.param + 1e-6 and p.label is None]
        assert before[-1].stable and not after[0].stable


@pytest.mark.slow
def test_period_doublings_say_where_the_new_branch_emanates(cascade):
    """Each PD reports the side of the period-2k branch and its stability there; the map says
    the same: just above each doubling its attractor is the period-2k orbit (supercritical)."""
    for k, (_, b) in zip((1, 2, 4), cascade[:3]):
        pd = _pds(b)[0]
        assert f"period-{2 * k} branch emanates towards A > " in pd.info and "stable there (supercritical)" in pd.info
        gamma = GAMMA_PER_A * (pd.param + 2e-4 / k)
        x = np.array([math.acos(2 * math.pi * (1 - E) / 4.0), 2 * math.pi])
        for g in np.linspace(4.0, gamma, 300):
            for _ in range(200):
                x = _F(x, g)
        for _ in range(5000):
            x = _F(x, gamma)
        y2k, _ = _Fk(x, gamma, 2 * k)
        yk, _ = _Fk(x, gamma, k)
        assert abs(y2k[1] - x[1]) < 1e-8 and abs(yk[1] - x[1]) > 1e-4  # period 2k, not k
