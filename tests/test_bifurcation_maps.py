"""Bifurcations of fixed points of maps, continued with the generic core.

u = (x, p) and F(x, p) = f(x, p) - x; the multipliers are the eigenvalues of
the analytic df/dx.  Truths are closed-form bifurcation values.
"""
import math

import numpy as np
import pytest

from hybridcont.core.bifurcation import (
    bifurcation_test_functions,
    fold_test,
    fold_test_function,
    is_stable,
    n_unstable,
    neimark_sacker_test_function,
    nontrivial,
    ns_critical_pair,
    ns_test,
    pd_test,
    period_doubling_test_function,
)
from hybridcont.core.continuation import (
    ContinuationProblem,
    ContinuationSettings,
    Monitor,
    PseudoArclength,
    TestFunction,
    continuation,
)
from hybridcont.errors import InputError

PAL = PseudoArclength()


def map_problem(f, dfdx, dfdp, dim, name):
    """Fixed points of x -> f(x, p) with u = (x_1..x_dim, p)."""

    def residual(u):
        return np.asarray(f(u[:dim], u[dim]), dtype=float) - u[:dim]

    def jacobian(u):
        Jx = np.asarray(dfdx(u[:dim], u[dim]), dtype=float) - np.eye(dim)
        Jp = np.asarray(dfdp(u[:dim], u[dim]), dtype=float).reshape(dim, 1)
        return np.hstack([Jx, Jp])

    def multipliers(pt):
        return np.linalg.eigvals(np.atleast_2d(dfdx(pt.u[:dim], pt.u[dim])))

    monitors = [Monitor.component("p", dim)] + [Monitor.component(f"x{i}", i) for i in range(dim)]
    return ContinuationProblem(residual=residual, jacobian=jacobian, monitors=monitors, name=name), multipliers


def settings(**kw):
    base = dict(ds=0.05, ds_min=1e-8, ds_max=0.1, max_steps=500)
    base.update(kw)
    return ContinuationSettings(**base)


# --------------------------------------------------------------------------
# the test functions themselves
# --------------------------------------------------------------------------
def test_test_function_values():
    mu = np.array([0.5, -2.0, 0.3 + 0.4j, 0.3 - 0.4j])
    assert fold_test(mu) == pytest.approx((0.5 - 1) * (-3.0) * abs(0.3 + 0.4j - 1) ** 2)
    assert pd_test(mu) == pytest.approx(1.5 * (-1.0) * abs(1.3 + 0.4j) ** 2)
    pairs = [mu[i] * mu[j] - 1 for i in range(4) for j in range(i + 1, 4)]
    assert ns_test(mu) == pytest.approx(np.real(np.prod(pairs)))
    assert ns_test([0.5]) == 1.0  # no pair: empty product
    # zeros exactly where the multipliers cross
    assert fold_test([1.0, 0.2]) == 0.0 and pd_test([-1.0, 0.2]) == 0.0
    z = np.exp(0.7j)
    assert ns_test([z, np.conj(z), 0.1]) == pytest.approx(0.0, abs=1e-15)
    assert ns_critical_pair([0.1, z, np.conj(z)]) == pytest.approx((z, np.conj(z)))


def test_trivial_multipliers_and_stability():
    mu = [1.0 + 1e-9, 0.5, -0.8]
    assert list(nontrivial(mu, 1)) == [0.5, -0.8]
    assert fold_test(mu, trivial=1) == pytest.approx(-0.5 * -1.8)
    assert abs(fold_test(mu)) < 1e-8
    assert is_stable(mu, trivial=1) and not is_stable(mu, trivial=0)
    assert is_stable(mu, tol=1e-6)
    assert n_unstable([1.5, -1.2, 0.3j, 2j]) == 3
    assert n_unstable([0.99, 1.0]) == 1 and n_unstable([0.99, 1.0], tol=1e-12) == 0
    with pytest.raises(InputError):
        nontrivial(mu, 5)
    with pytest.raises(InputError):
        nontrivial(mu, -1)


# --------------------------------------------------------------------------
# logistic map: period doubling at r = 3
# --------------------------------------------------------------------------
def logistic():
    return map_problem(lambda x, r: r * x * (1 - x), lambda x, r: [[r * (1 - 2 * x[0])]],
                       lambda x, r: [x[0] * (1 - x[0])], 1, "logistic")


def test_logistic_period_doubling():
    prob, mult = logistic()
    r0 = 2.5
    br = continuation(prob, PAL, settings(bounds={"p": (2.0, 3.5)}), [1 - 1 / r0, r0],
                      test_functions=bifurcation_test_functions(mult))
    assert br.status == 1
    labels = [s.label for s in br.special_points]
    assert labels == ["PD", "EP"]
    (pd,) = br.special("PD")
    assert pd.monitors["p"] == pytest.approx(3.0, rel=1e-8)
    assert pd.monitors["x0"] == pytest.approx(2.0 / 3.0, rel=1e-8)
    assert mult(pd.point) == pytest.approx([-1.0], abs=1e-8)
    # stable before, unstable after; multiplier 2 - r along the branch
    for pt in br.points:
        mu = mult(pt)
        assert mu == pytest.approx([2 - pt.monitors["p"]], abs=1e-9)
        if pt.monitors["p"] < 3 - 1e-6:
            assert is_stable(mu)
        elif pt.monitors["p"] > 3 + 1e-6:
            assert n_unstable(mu) == 1


def test_logistic_transcritical_is_a_branch_point_not_a_fold():
    """At r = 1 the fixed points x = 0 and x = 1 - 1/r exchange stability (mu = 1)."""
    prob, mult = logistic()
    br = continuation(prob, PAL, settings(bounds={"p": (0.5, 1.5)}), [1 - 1 / 0.7, 0.7],
                      test_functions=[fold_test_function(mult)])
    assert [s.label for s in br.special_points] in (["BP", "SN", "EP"], ["SN", "BP", "EP"])
    for s in br.special_points[:2]:
        assert s.monitors["p"] == pytest.approx(1.0, rel=1e-8)
    assert not br.special("FP")


# --------------------------------------------------------------------------
# quadratic map x -> a - x^2: fold at a = -1/4 and period doubling at a = 3/4
# --------------------------------------------------------------------------
def test_quadratic_map_fold_and_period_doubling():
    prob, mult = map_problem(lambda x, a: a - x**2, lambda x, a: [[-2 * x[0]]], lambda x, a: [1.0], 1, "quadratic")
    # start at x = 1 (a = 2, mu = -2), decrease a
    br = continuation(prob, PAL, settings(direction=-1, bounds={"p": (-1.0, 2.5)}), [1.0, 2.0],
                      test_functions=[fold_test_function(mult), period_doubling_test_function(mult)])
    assert [s.label for s in br.special_points][:2] == ["PD", "FP"] or \
        [s.label for s in br.special_points][:3] in (["PD", "FP", "SN"], ["PD", "SN", "FP"])
    (pd,) = br.special("PD")
    assert pd.monitors["p"] == pytest.approx(0.75, rel=1e-8)
    assert pd.monitors["x0"] == pytest.approx(0.5, rel=1e-8)
    (sn,) = br.special("SN")
    (fp,) = br.special("FP")  # the core's geometric fold coincides with the multiplier test
    for s in (sn, fp):
        assert s.monitors["p"] == pytest.approx(-0.25, rel=1e-8)
        assert s.monitors["x0"] == pytest.approx(-0.5, rel=1e-8)
    assert mult(sn.point) == pytest.approx([1.0], abs=1e-8)
    # after the fold the branch x = (-1 - sqrt(1 + 4a))/2 is unstable and a increases again
    last = br.points[-1]
    assert last.label == "EP" and last.monitors["p"] == pytest.approx(2.5, abs=1e-10)
    assert last.monitors["x0"] == pytest.approx((-1 - math.sqrt(11.0)) / 2, abs=1e-9)
    assert n_unstable(mult(last)) == 1


# --------------------------------------------------------------------------
# delayed logistic map: Neimark-Sacker at r = 2
# --------------------------------------------------------------------------
def delayed_logistic():
    return map_problem(
        lambda x, r: [r * x[0] * (1 - x[1]), x[0]],
        lambda x, r: [[r * (1 - x[1]), -r * x[0]], [1.0, 0.0]],
        lambda x, r: [x[0] * (1 - x[1]), 0.0],
        2,
        "delayed logistic",
    )


def test_delayed_logistic_neimark_sacker():
    prob, mult = delayed_logistic()
    r0 = 1.5
    br = continuation(prob, PAL, settings(bounds={"p": (1.2, 2.5)}), [1 - 1 / r0, 1 - 1 / r0, r0],
                      test_functions=bifurcation_test_functions(mult))
    assert [s.label for s in br.special_points] == ["NS", "EP"]
    (ns,) = br.special("NS")
    assert ns.monitors["p"] == pytest.approx(2.0, rel=1e-8)
    assert ns.monitors["x0"] == pytest.approx(0.5, rel=1e-8)
    assert ns.monitors["x1"] == pytest.approx(0.5, rel=1e-8)
    mu = mult(ns.point)
    assert np.abs(mu) == pytest.approx([1.0, 1.0], abs=1e-8)
    assert sorted(np.abs(np.angle(mu))) == pytest.approx([math.pi / 3] * 2, abs=1e-7)  # lambda = (1 +- i sqrt 3)/2
    # stable focus before, unstable after
    before = [pt for pt in br.points if pt.monitors["p"] < 2 - 1e-6]
    after = [pt for pt in br.points if pt.monitors["p"] > 2 + 1e-6]
    assert before and after
    assert all(is_stable(mult(pt)) for pt in before)
    assert all(n_unstable(mult(pt)) == 2 for pt in after)


def test_neutral_saddle_is_not_reported_as_neimark_sacker():
    """Fixed point 0 of (x, y) -> (2x + x^2, (1+p)/2 y + y^2): multipliers 2 and (1+p)/2 are
    real with product 1 at p = 0 -- a neutral saddle, not a Neimark-Sacker point."""
    prob, mult = map_problem(
        lambda x, p: [2 * x[0] + x[0] ** 2, 0.5 * (1 + p) * x[1] + x[1] ** 2],
        lambda x, p: [[2 + 2 * x[0], 0.0], [0.0, 0.5 * (1 + p) + 2 * x[1]]],
        lambda x, p: [0.0, 0.5 * x[1]],
        2,
        "neutral saddle",
    )
    s = settings(bounds={"p": (-0.5, 0.5)})
    u0 = [0.0, 0.0, -0.4]
    br = continuation(prob, PAL, s, u0, test_functions=[neimark_sacker_test_function(mult)])
    assert br.status == 1 and [sp.label for sp in br.special_points] == ["EP"]
    # the raw ns_test does vanish there: the validation is what rejects it
    raw = TestFunction("RAW", lambda pt: ns_test(mult(pt)))
    br = continuation(prob, PAL, s, u0, test_functions=[raw])
    (hit,) = br.special("RAW")
    assert hit.monitors["p"] == pytest.approx(0.0, abs=1e-10)
    assert np.sort(mult(hit.point).real) == pytest.approx([0.5, 2.0], abs=1e-9)


def test_shared_multiplier_cache():
    prob, mult = delayed_logistic()
    calls = {"n": 0}

    def counting(pt):
        calls["n"] += 1
        return mult(pt)

    u0 = [1 / 3, 1 / 3, 1.5]
    s = settings(bounds={"p": (1.2, 2.5)})
    continuation(prob, PAL, s, u0, test_functions=bifurcation_test_functions(counting))
    shared = calls["n"]
    calls["n"] = 0
    continuation(prob, PAL, s, u0, test_functions=[fold_test_function(counting), period_doubling_test_function(counting),
                                                   neimark_sacker_test_function(counting)])
    separate = calls["n"]
    assert shared > 0 and separate >= 2.5 * shared
    with pytest.raises(InputError):
        bifurcation_test_functions(mult, kinds=("HOPF",))
