"""How a curve (several free parameters, monitors held fixed) of hybrid periodic orbits ends.

Two ends that are no failure, each checked against an independent truth:

* **the period-k orbit collapses onto the lower-period orbit**: a curve of period-2 orbits on
  which a quantity that does not change under the shift by one forcing period is held fixed
  (here the mean impact phase) reaches the period-doubling curve of the period-1 orbit.  There
  the period-2 orbits end, and the continuation would go on along the phase-shifted copies (the
  same curve again, a re-trace) or along the period-1 orbit traversed twice.  On the bouncing
  ball of Holmes (1982) the end is in closed form: the period-one orbit (V = 2 pi,
  ``cos(phi) = 2 pi (1 - e) / gamma``) doubles at ``gamma^2 = (2 pi (1 - e))^2 + 4 (1 + e)^2``,
  so the curve ``phi_mean = c`` ends at ``(1 + e) / (pi (1 - e)) = tan(c)`` (tests/test_cascade.py
  checks the map and the closed form);
* **the held conditions degenerate**: where the held monitors stop depending on the free
  parameters along the orbits (fig10's Vavg = 0 where the capsule stops sliding: Vavg is 0 on
  every orbit of the stuck capsule), :func:`~hybridcont.orbits.restarts.held_sensitivity` is 0;
  it is checked here on algebraic problems with the value in closed form.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sps

from hybridcont.core.continuation import ContinuationProblem, ContinuationSettings, Monitor
from hybridcont.model.problem import load_problem
from hybridcont.orbits.bvp import HybridOrbitBVP
from hybridcont.orbits.driver import continue_orbits, orbit_from_simulation
from hybridcont.orbits.restarts import held_sensitivity
from hybridcont.orbits.signature import OrbitSettings
from hybridcont.status import Status

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------
# the sensitivity of held conditions, in closed form
# --------------------------------------------------------------------------
class _Algebraic:
    """Stands for a signature's problem: F(x, a, b) = x - a b = 0 and the given monitors."""

    def __init__(self, monitors):
        self.mons = monitors

    def continuation_problem(self):
        def residual(u):
            return np.array([u[0] - u[1] * u[2]])

        def jacobian(u):
            return sps.csr_matrix(np.array([[1.0, -u[2], -u[1]]]))

        mons = [Monitor(name, f, g) for name, (f, g) in self.mons.items()]
        return ContinuationProblem(residual=residual, jacobian=jacobian, monitors=mons, name="algebraic")


def test_held_sensitivity_is_the_conditions_slope_along_the_solutions():
    """At u = (2, 1, 2) the solutions of x = a b have the normal n = (1, -2, -1) / sqrt(6).  Held
    m = x + a (gradient g = (1, 1, 0)): its slope along the solutions is the part of g orthogonal
    to n, |g - (g.n) n| / |g| = sqrt(11/12).  Held m = x - a b + 3 is constant on the solutions:
    0.  Two held monitors: the smallest singular value of their slopes."""
    u = np.array([2.0, 1.0, 2.0])
    live = Monitor("m", lambda u: u[0] + u[1], lambda u: np.array([1.0, 1.0, 0.0]))
    dead = Monitor("d", lambda u: u[0] - u[1] * u[2] + 3.0, lambda u: np.array([1.0, -u[2], -u[1]]))
    sp = _Algebraic({"m": (live.fun, live.grad), "d": (dead.fun, dead.grad)})
    assert held_sensitivity(sp, u, ["m"]) == pytest.approx(math.sqrt(11.0 / 12.0), rel=1e-12)
    assert held_sensitivity(sp, u, ["d"]) <= 1e-14
    # m and x + b: slopes (g_m - (g_m.n) n) and (g_x+b, orthogonal to n) span the tangent plane
    both = _Algebraic({"m": (live.fun, live.grad), "s": (lambda u: u[0] + u[2], lambda u: np.array([1.0, 0.0, 1.0]))})
    Q = np.linalg.qr(np.array([[2.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))[0]  # basis of the null space of (1, -2, -1)
    G = np.array([[1.0, 1.0, 0.0], [1.0, 0.0, 1.0]])
    expect = np.linalg.svd(G @ Q, compute_uv=False)[-1] / math.sqrt(2.0)
    assert held_sensitivity(both, u, ["m", "s"]) == pytest.approx(expect, rel=1e-12)
    assert held_sensitivity(_Algebraic({"m": (live.fun, live.grad), "d": (dead.fun, dead.grad)}), u,
                            ["m", "d"]) <= 1e-14


# --------------------------------------------------------------------------
# a curve of period-2 orbits that ends at the period doubling of the period-1 orbit
# --------------------------------------------------------------------------
def _ball_with_mean_phase():
    """The bouncing ball with one more monitor: the mean table phase of the orbit's impacts
    (unchanged by the shift of a period-2 orbit by one forcing period)."""
    prob = load_problem(ROOT / "problems" / "bouncing_ball")
    base = prob.orbit_monitors

    def monitors(ctx):
        out = dict(base(ctx))
        ith = ctx.index("theta")
        impacts = [i for i, sg in enumerate(ctx.bvp.signature) if sg.exit == "impact"]
        out["phi_mean"] = (sum(ctx.end(i)[ith] for i in impacts) / len(impacts) + 0 * ctx.total_time, "")
        return out

    return dataclasses.replace(prob, orbit_monitors=monitors)


def _period2_start(prob, gamma):
    """The period-2 orbit at e = 0.5 from the explicit impact map's attractor (gamma = 3 A)."""
    pvec = prob.pvec(prob.parameter_values("holmes", {"A": gamma / 3.0}))
    x = np.array([math.acos(2 * math.pi * 0.5 / gamma), 2 * math.pi])
    for _ in range(2000):
        phi = x[0] + x[1]
        x = np.array([phi, 0.5 * x[1] + gamma * math.cos(phi)])
    phase = (x[0] + math.pi) % (2 * math.pi) - math.pi
    res = orbit_from_simulation(prob, pvec, np.array([1e-9, x[1] / 2, phase]), periods=100)  # just after an impact
    assert res.steady.k == 2
    return pvec, res


def test_period_two_curve_ends_where_it_collapses_onto_the_period_one_orbit():
    prob = _ball_with_mean_phase()
    pvec, res = _period2_start(prob, 4.41)
    os_ = OrbitSettings(ntst=4, ncol=4, detect_ns=False)
    bvp, U0 = HybridOrbitBVP.from_simulation(res, ntst=4, ncol=4, monitors=prob.orbit_monitors)
    U = bvp.solve(U0, pvec)
    c = float(bvp.monitor_values(U, pvec)["phi_mean"])
    st = ContinuationSettings(ds=0.01, ds_max=0.05, max_steps=200, direction=1)
    br = continue_orbits(prob, pvec, (bvp, U), parameter="e", settings=st, orbit_settings=os_, bounds=(0.2, 0.8),
                         extra_parameters=["A"], active={"phi_mean": c}, directions="both")
    # closed form: the period-one orbit with phase c at its period doubling
    e_end = (math.pi * math.tan(c) - 1.0) / (math.pi * math.tan(c) + 1.0)
    A_end = math.sqrt((2 * math.pi * (1 - e_end)) ** 2 + 4 * (1 + e_end) ** 2) / (2 * (1 + e_end))
    ends = {e.direction: e for e in br.ends}
    assert ends[1].status == Status.BOUNDS and ends[-1].status == Status.MERGED, [e.as_dict() for e in br.ends]
    assert ends[-1].param == pytest.approx(e_end, abs=1e-9)
    bp = [op for op in br.special if op.label == "BP"]
    assert len(bp) == 1 and bp[0].monitors["A"] == pytest.approx(A_end, abs=1e-9)
    # the period-2 orbit's multiplier is +1 there: the period-1 orbit's -1, twice
    assert np.min(np.abs(np.asarray(bp[0].multipliers) - 1.0)) < 1e-6
    # no re-trace: the down half never goes below the end, nor comes back up along itself
    down = [op.param for op in br.points if op.half == 1]
    assert min(down) >= e_end - 1e-9
    assert np.all(np.diff([op.param for op in br.points]) > 0)  # ordered along the arclength: one way
    assert br.complete and not br.failed
