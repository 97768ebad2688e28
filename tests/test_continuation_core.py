"""Tests of the generic continuation core against closed-form truths."""
import math

import numpy as np
import pytest
import scipy.sparse as sp

from hybridcont.core.continuation import (
    STATUS_BOUNDS,
    STATUS_MAX_STEPS,
    STATUS_RESTART,
    STATUS_STEP_TOO_SMALL,
    STATUS_STOPPED,
    STATUS_TERMINAL_EVENT,
    Branch,
    ContinuationPoint,
    ContinuationProblem,
    ContinuationSettings,
    Event,
    HookAction,
    Monitor,
    NaturalParameter,
    PseudoArclength,
    TestFunction,
    continuation,
    iterate,
    lu_solve_det,
)
from hybridcont.errors import ConvergenceError, InputError

PAL = PseudoArclength()


def scalar_problem(f, fx, fp, **kw):
    """u = (x, p), F = f(x, p); monitors p and x."""
    return ContinuationProblem(
        residual=lambda u: np.array([f(u[0], u[1])]),
        jacobian=lambda u: np.array([[fx(u[0], u[1]), fp(u[0], u[1])]]),
        monitors=[Monitor.component("p", 1), Monitor.component("x", 0)],
        **kw,
    )


def fold_problem():
    return scalar_problem(lambda x, p: x**2 + p, lambda x, p: 2 * x, lambda x, p: 1.0, name="fold")


def circle_problem(**kw):
    return ContinuationProblem(
        residual=lambda u: np.array([u[0] ** 2 + u[1] ** 2 - 1.0]),
        jacobian=lambda u: np.array([[2 * u[0], 2 * u[1]]]),
        monitors=[Monitor.component("y", 1), Monitor.component("x", 0)],
        name="circle",
        **kw,
    )


def settings(**kw):
    base = dict(ds=0.05, ds_min=1e-8, ds_max=0.2, max_steps=200)
    base.update(kw)
    return ContinuationSettings(**base)


def residual_norm(problem, u):
    return float(np.max(np.abs(problem.residual(u))))


# --------------------------------------------------------------------------
# folds
# --------------------------------------------------------------------------
def test_fold_of_quadratic_located_and_passed():
    prob = fold_problem()
    br = continuation(prob, PAL, settings(bounds={"x": (-2.0, 2.0)}), [-1.0, -1.0])
    folds = br.special("FP")
    assert len(folds) == 1
    x_f, p_f = folds[0].u
    assert abs(x_f) < 1e-8 and abs(p_f) < 1e-8
    assert folds[0].located and folds[0].name == "FP:p"
    # p increases up to the fold, then decreases: the branch turned back
    p = br.monitor("p")
    i = folds[0].index
    assert np.all(np.diff(p[: i + 1]) > 0) and np.all(np.diff(p[i:]) < 0)
    # the run ended at the upper x bound on the other half of the parabola
    assert br.status == STATUS_BOUNDS
    assert br.points[-1].label == "EP"
    assert br.points[-1].u == pytest.approx([2.0, -4.0], abs=1e-10)
    assert not br.special("BP")  # a fold is not a branch point
    for pt in br.points:
        assert residual_norm(prob, pt.u) < 1e-9
        assert np.linalg.norm(pt.tangent) == pytest.approx(1.0)


def test_location_trial_points_take_their_tangent_from_the_polishing_factorization(monkeypatch):
    """A fold's trial points are polished until the Newton step is negligible; the tangent there
    comes from that last factorization (at round-off distance) instead of a fresh one: the same
    fold (x = p = 0, tangent (+-1, 0) analytically) with fewer factorizations."""
    from hybridcont.core import continuation as core
    from hybridcont.core.linalg import LINALG_STATS

    def run():
        LINALG_STATS.update(time=0.0, count=0)
        br = continuation(fold_problem(), PAL, settings(bounds={"x": (-2.0, 2.0)}), [-1.0, -1.0])
        return br.special("FP")[0], LINALG_STATS["count"]

    fold, count = run()
    polish = core.ContinuationRun._polish
    monkeypatch.setattr(core.ContinuationRun, "_polish", lambda self, *a, **k: polish(self, *a, **k)[:2] + (None,))
    fresh, count_fresh = run()
    assert abs(fold.u[0]) < 1e-9 and abs(fold.u[1]) < 1e-12
    t, t_fresh = fold.point.tangent, fresh.point.tangent
    assert abs(abs(t[0]) - 1.0) < 1e-12 and abs(t[1]) < 1e-9
    assert np.max(np.abs(fold.u - fresh.u)) < 1e-14 and np.max(np.abs(t - t_fresh)) < 1e-12
    assert count < count_fresh


@pytest.mark.parametrize("a", [1.0, 1.7])
def test_cusp_both_folds(a):
    prob = ContinuationProblem(
        residual=lambda u: np.array([u[0] ** 3 - u[1] * u[0] - u[2]]),
        jacobian=lambda u: np.array([[3 * u[0] ** 2 - u[1], -u[0], -1.0]]),
        monitors=[Monitor.component("a", 1), Monitor.component("b", 2), Monitor.component("x", 0)],
        name="cusp",
    )
    # u0 is not on the surface for this a: the initial correction fixes a (active value) and b
    br = continuation(prob, PAL, settings(direction_monitor="b", bounds={"b": (-8.0, 8.0)}),
                      [-2.0, 0.0, -6.0], active={"a": a})
    assert br.status == STATUS_BOUNDS
    assert np.allclose(br.monitor("a"), a, atol=1e-12)
    folds = br.special("FP")
    assert len(folds) == 2
    b_fold = 2.0 * (a / 3.0) ** 1.5
    x_fold = math.sqrt(a / 3.0)
    # first the fold at b = +b_fold (x = -sqrt(a/3)), then at b = -b_fold (x = +sqrt(a/3))
    assert folds[0].monitors["b"] == pytest.approx(b_fold, rel=1e-8, abs=1e-10)
    assert folds[0].monitors["x"] == pytest.approx(-x_fold, rel=1e-8)
    assert folds[1].monitors["b"] == pytest.approx(-b_fold, rel=1e-8, abs=1e-10)
    assert folds[1].monitors["x"] == pytest.approx(x_fold, rel=1e-8)
    x0, _, b0 = br.points[0].u  # initial correction keeps b (direction monitor) and solves for x
    assert b0 == pytest.approx(-6.0, abs=1e-12) and abs(x0**3 - a * x0 - b0) < 1e-10
    assert br.points[-1].monitors["b"] == pytest.approx(8.0, abs=1e-10)


# --------------------------------------------------------------------------
# branch points
# --------------------------------------------------------------------------
@pytest.mark.parametrize("u0", [[0.0, -1.0], [-1.0, -1.0]], ids=["trivial-branch", "diagonal-branch"])
def test_transcritical_branch_point(u0):
    prob = scalar_problem(lambda x, p: x * (p - x), lambda x, p: p - 2 * x, lambda x, p: x, name="transcritical")
    br = continuation(prob, PAL, settings(bounds={"p": (-2.0, 1.0)}), u0)
    bps = br.special("BP")
    assert len(bps) == 1
    assert abs(bps[0].monitors["p"]) < 1e-8 and abs(bps[0].monitors["x"]) < 1e-8
    assert not br.special("FP")
    # stayed on the branch it started on
    x, p = br.monitor("x"), br.monitor("p")
    expected = np.zeros_like(p) if u0[0] == 0.0 else p
    assert np.allclose(x, expected, atol=1e-8)
    assert br.points[-1].monitors["p"] == pytest.approx(1.0, abs=1e-10)


def test_pitchfork_branch_point_and_no_detection_when_disabled():
    prob = scalar_problem(lambda x, p: x * (p - x**2), lambda x, p: p - 3 * x**2, lambda x, p: x)
    br = continuation(prob, PAL, settings(bounds={"p": (-1.0, 0.5)}), [0.0, -0.7])
    assert [s.label for s in br.special_points] == ["BP", "EP"]
    assert abs(br.special("BP")[0].monitors["p"]) < 1e-8
    br2 = continuation(prob, PAL, settings(bounds={"p": (-1.0, 0.5)}, detect_branch_points=False), [0.0, -0.7])
    assert [s.label for s in br2.special_points] == ["EP"]


@pytest.mark.parametrize("sparse", [False, True])
def test_lu_determinant_sign_matches_numpy(sparse):
    rng = np.random.default_rng(1)
    for n in (1, 2, 5, 12, 80):
        for _ in range(10):
            M = rng.standard_normal((n, n))
            if n > 2:
                M[rng.random((n, n)) < 0.4] = 0.0
                M += np.diag(rng.standard_normal(n) * 0.1)
            det_sign, det_log = np.linalg.slogdet(M)
            if det_sign == 0 or det_log < -20:
                continue
            rhs = rng.standard_normal(n)
            x, sign, logabs = lu_solve_det(sp.csc_matrix(M) if sparse else M, rhs)
            assert sign == det_sign
            assert logabs == pytest.approx(det_log, rel=1e-9, abs=1e-8)
            assert np.allclose(M @ x, rhs)
    with pytest.raises(np.linalg.LinAlgError):
        lu_solve_det(sp.csc_matrix(np.zeros((2, 2))) if sparse else np.zeros((2, 2)), np.ones(2))


def test_sparse_and_dense_jacobians_agree():
    """Chain x_0^2 + p = 0, x_i - x_{i-1} = 0: fold at p = 0 with all x_i = 0."""
    n = 30

    def res(u):
        x, p = u[:n], u[n]
        return np.concatenate([[x[0] ** 2 + p], x[1:] - x[:-1]])

    def jac_sparse(u):
        J = sp.lil_matrix((n, n + 1))
        J[0, 0] = 2 * u[0]
        J[0, n] = 1.0
        for i in range(1, n):
            J[i, i] = 1.0
            J[i, i - 1] = -1.0
        return J.tocsr()

    mons = [Monitor.component("p", n), Monitor.component("x0", 0)]
    u0 = np.concatenate([-np.ones(n), [-1.0]])
    s = settings(bounds={"x0": (-2.0, 1.0)})
    br_s = continuation(ContinuationProblem(residual=res, jacobian=jac_sparse, monitors=mons), PAL, s, u0)
    br_d = continuation(ContinuationProblem(residual=res, jacobian=lambda u: jac_sparse(u).toarray(), monitors=mons),
                        PAL, s, u0)
    assert len(br_s) == len(br_d)
    assert np.allclose(br_s.u, br_d.u, atol=1e-10)
    for br in (br_s, br_d):
        (fold,) = br.special("FP")
        assert np.max(np.abs(fold.u)) < 1e-8
        assert not br.special("BP")
        assert br.points[-1].monitors["x0"] == pytest.approx(1.0, abs=1e-10)


# --------------------------------------------------------------------------
# monitor events and bounds
# --------------------------------------------------------------------------
def test_circle_monitor_event_and_bounds():
    prob = circle_problem()
    br = continuation(prob, PAL, settings(bounds={"y": (-0.9, 0.95)}), [1.0, 0.0], events=[Event("Y05", "y", 0.5)])
    (ev,) = br.special("Y05")
    assert abs(ev.monitors["y"] - 0.5) < 1e-10
    assert ev.monitors["x"] == pytest.approx(math.sqrt(0.75), abs=1e-10)
    assert ev.kind == "event" and br.points[ev.index] is ev.point
    assert br.status == STATUS_BOUNDS
    last = br.points[-1]
    assert last.label == "EP" and last.kind == "terminal"
    assert abs(last.monitors["y"] - 0.95) < 1e-10
    assert residual_norm(prob, last.u) < 1e-10
    assert np.all(br.monitor("y") <= 0.95 + 1e-10)
    assert "y" in br.message and "EP" in br.message
    # arclength order of the points: y increases monotonically on this arc
    assert np.all(np.diff(br.monitor("y")) > 0)


def test_circle_direction_and_tangent0():
    prob = circle_problem()
    down = continuation(prob, PAL, settings(direction=-1, bounds={"y": (-0.9, 0.95)}), [1.0, 0.0])
    assert down.points[-1].monitors["y"] == pytest.approx(-0.9, abs=1e-10)
    # tangent0 overrides direction: start upward even with direction=-1
    up = continuation(prob, PAL, settings(direction=-1, bounds={"y": (-0.9, 0.95)}), [1.0, 0.0], tangent0=[0.0, 1.0])
    assert up.points[-1].monitors["y"] == pytest.approx(0.95, abs=1e-10)


def test_terminal_event_and_event_inside_full_loop():
    prob = circle_problem()
    br = continuation(prob, PAL, settings(max_steps=1000), [1.0, 0.0],
                      events=[Event("XNEG", "x", -0.5), Event("STOP", "y", -0.25, terminal=True)])
    assert br.status == STATUS_TERMINAL_EVENT
    # went up through y = 1 (fold in y), over to x = -0.5, down to y = -0.25 (x < 0)
    assert [s.label for s in br.special_points] == ["FP", "XNEG", "STOP"]
    fp = br.special("FP")[0]
    assert fp.u == pytest.approx([0.0, 1.0], abs=1e-9)
    stop = br.points[-1]
    assert stop.u == pytest.approx([-math.sqrt(1 - 0.0625), -0.25], abs=1e-10)


def test_start_outside_bounds_is_an_input_error():
    with pytest.raises(InputError, match="outside bounds"):
        continuation(circle_problem(), PAL, settings(bounds={"y": (0.2, 0.9)}), [1.0, 0.0])


def test_unknown_names_are_input_errors():
    prob = circle_problem()
    with pytest.raises(InputError, match="no monitor|not a monitor|unknown monitor"):
        continuation(prob, PAL, settings(bounds={"z": (0, 1)}), [1.0, 0.0])
    with pytest.raises(InputError, match="unknown monitor 'z'"):
        continuation(prob, PAL, settings(), [1.0, 0.0], events=[Event("E", "z", 0.0)])
    with pytest.raises(InputError, match="direction_monitor 'z'"):
        continuation(prob, PAL, settings(direction_monitor="z"), [1.0, 0.0])
    with pytest.raises(InputError, match="duplicate"):
        continuation(prob, PAL, settings(), [1.0, 0.0], events=[Event("E", "y", 0.1), Event("E", "y", 0.2)])


# --------------------------------------------------------------------------
# active / inactive monitors, deficit check
# --------------------------------------------------------------------------
def sphere_problem():
    """x^2 + y^2 + z^2 = 1 with monitors x, y, z and the nonlinear s = x*y."""
    return ContinuationProblem(
        residual=lambda u: np.array([u @ u - 1.0]),
        jacobian=lambda u: 2.0 * u[None, :],
        monitors=[Monitor.component("x", 0), Monitor.component("y", 1), Monitor.component("z", 2),
                  Monitor("s", lambda u: u[0] * u[1], lambda u: np.array([u[1], u[0], 0.0]))],
        name="sphere",
    )


def test_deficit_check_messages():
    prob = sphere_problem()
    u0 = np.array([1.0, 0.0, 0.0])
    with pytest.raises(InputError) as info:
        continuation(prob, PAL, settings(), u0)
    msg = str(info.value)
    assert "3 unknowns, 1 equations and 0 active" in msg and "fix 1 more" in msg and "\n" not in msg
    with pytest.raises(InputError) as info:
        continuation(prob, PAL, settings(), u0, active=["x", "y"])
    assert "release 1 more" in str(info.value)
    with pytest.raises(InputError, match="not a monitor"):
        continuation(prob, PAL, settings(), u0, active=["w"])
    with pytest.raises(InputError, match="is active"):
        continuation(prob, PAL, settings(direction_monitor="z"), u0, active=["z"])


def test_active_monitors_are_held_fixed_and_inactive_are_recorded():
    prob = sphere_problem()
    u0 = np.array([0.6, 0.0, 0.8])
    # z fixed at 0.8: circle of radius 0.6 in (x, y)
    br = continuation(prob, PAL, settings(max_steps=15, direction_monitor="y"), u0, active=["z"])
    assert br.status == STATUS_MAX_STEPS and len(br) == 16 + len(br.special_points)
    assert np.allclose(br.monitor("z"), 0.8, atol=1e-12)
    assert np.allclose(br.monitor("x") ** 2 + br.monitor("y") ** 2, 0.36, atol=1e-10)
    assert np.allclose(br.monitor("s"), br.monitor("x") * br.monitor("y"))
    assert br.active == {"z": 0.8}
    # nonlinear active monitor s = x*y = 0.1 with value given explicitly (u0 off the constraint)
    br = continuation(prob, PAL, settings(max_steps=10, direction_monitor="z"), [0.8, 0.2, 0.5], active={"s": 0.1})
    assert np.allclose(br.monitor("s"), 0.1, atol=1e-10)
    u = br.u
    assert np.allclose(np.sum(u**2, axis=1), 1.0, atol=1e-10)
    assert br.points[0].monitors["z"] == pytest.approx(0.5, abs=1e-12)  # initial correction kept z
    assert br.points[0].u[:2] == pytest.approx([math.sqrt(0.375 + math.sqrt(0.375**2 - 0.01)),
                                                math.sqrt(0.375 - math.sqrt(0.375**2 - 0.01))], abs=1e-10)
    assert np.all(np.diff(br.monitor("z")[:3]) > 0)


# --------------------------------------------------------------------------
# settings validation
# --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw, fragment",
    [
        (dict(ds=0.0), "ds=0.0 must be > 0"),
        (dict(ds=-1.0), "ds=-1.0 must be > 0"),
        (dict(ds=0.01, ds_min=0.1), "ds_min=0.1 is larger than ds"),
        (dict(ds=1.0, ds_max=0.5), "ds=1.0 is larger than ds_max"),
        (dict(max_steps=0), "max_steps=0"),
        (dict(max_steps=2.5), "not an integer"),
        (dict(newton_tol=0.0), "newton_tol"),
        (dict(newton_max_iter=0), "newton_max_iter"),
        (dict(step_grow=0.9), "step_grow"),
        (dict(step_shrink=1.0), "step_shrink"),
        (dict(max_angle=4.0), "max_angle"),
        (dict(direction=0), "direction"),
        (dict(direction=True), "direction"),
        (dict(event_tol=0.0), "event_tol"),
        (dict(event_tol=2.0), "event_tol"),
        (dict(bounds={"p": (1.0, 0.0)}), "lo < hi"),
        (dict(bounds={"p": 3.0}), "pair"),
        (dict(bounds=[("p", 0, 1)]), "dict"),
        (dict(ds=float("nan")), "not finite"),
        (dict(ds="0.1"), "not a number"),
        (dict(detect_folds="yes"), "detect_folds"),
    ],
)
def test_settings_validation(kw, fragment):
    with pytest.raises(InputError) as info:
        ContinuationSettings(**kw)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


def test_settings_defaults_and_replace():
    s = ContinuationSettings()
    assert s.ds_min <= s.ds <= s.ds_max and s.event_tol == 1e-10
    s2 = s.replace(ds=0.05, bounds={"p": (0, 1)})
    assert s2.ds == 0.05 and s2.bounds == {"p": (0.0, 1.0)} and s.ds != 0.05
    with pytest.raises(InputError):
        s.replace(ds=10.0)
    with pytest.raises(TypeError):
        ContinuationSettings(0.1)  # keyword-only


def test_problem_validation():
    with pytest.raises(InputError, match="duplicate monitor"):
        ContinuationProblem(residual=lambda u: u, jacobian=lambda u: u,
                            monitors=[Monitor.component("p", 0), Monitor.component("p", 1)])
    with pytest.raises(InputError, match="callable"):
        ContinuationProblem(residual=1, jacobian=lambda u: u)
    bad_jac = ContinuationProblem(residual=lambda u: np.array([u[0]]), jacobian=lambda u: np.ones((2, 2)))
    with pytest.raises(InputError, match="shape"):
        continuation(bad_jac, PAL, settings(), [1.0, 0.0])


# --------------------------------------------------------------------------
# failures: step size too small, initial correction
# --------------------------------------------------------------------------
def test_natural_parameter_fails_at_fold_and_keeps_points():
    prob = fold_problem()
    br = continuation(prob, NaturalParameter(), settings(ds=0.1, ds_min=1e-4, ds_max=0.1), [-1.0, -1.0])
    assert br.status == STATUS_STEP_TOO_SMALL and not br.success
    assert "ds_min" in br.message and "points kept" in br.message
    p = br.monitor("p")
    assert len(br) > 5
    assert np.all(np.diff(p) > 0) and p[-1] < 0 and p[-1] > -0.05  # got close to the fold at p = 0
    for pt in br.points:
        assert residual_norm(prob, pt.u) < 1e-9
    with pytest.raises(ConvergenceError, match="ds_min"):
        br.raise_for_status()


def test_branch_ending_in_domain_of_definition_sets_status():
    """x = sqrt(0.5 - p): the solution curve ends at p = 0.5, beyond it the residual is NaN."""
    prob = scalar_problem(lambda x, p: x - math.sqrt(0.5 - p) if p <= 0.5 else float("nan"),
                          lambda x, p: 1.0, lambda x, p: 0.5 / math.sqrt(0.5 - p) if p < 0.5 else float("nan"))
    br = continuation(prob, PAL, settings(ds=0.1, ds_min=1e-6), [1.0, -0.5])
    assert br.status == STATUS_STEP_TOO_SMALL
    p = br.monitor("p")
    assert len(br) >= 5 and np.all(np.diff(p) > 0) and 0.45 < p[-1] <= 0.5
    assert np.allclose(br.monitor("x"), np.sqrt(0.5 - p), atol=1e-9)


def test_natural_parameter_traces_monotone_branch_with_events():
    prob = scalar_problem(lambda x, p: x**3 + x - p, lambda x, p: 3 * x**2 + 1, lambda x, p: -1.0)
    br = continuation(prob, NaturalParameter(monitor="p"), settings(ds=0.1, ds_max=0.1, max_steps=20), [0.0, 0.0],
                      events=[Event("P1", "p", 1.0)])
    assert br.status == STATUS_MAX_STEPS
    p = br.monitor("p")
    assert np.allclose(np.diff([pt.monitors["p"] for pt in br if pt.label is None]), 0.1)
    assert np.allclose(br.monitor("x") ** 3 + br.monitor("x"), p, atol=1e-10)
    (ev,) = br.special("P1")
    assert abs(ev.monitors["p"] - 1.0) < 1e-10
    assert ev.monitors["x"] == pytest.approx(0.6823278038280193, abs=1e-10)


def test_initial_correction():
    prob = circle_problem()
    # off the circle: corrected with the direction monitor y fixed
    br = continuation(prob, PAL, settings(max_steps=1), [1.1, 0.3])
    assert br.points[0].u == pytest.approx([math.sqrt(0.91), 0.3], abs=1e-12)
    # at the fold of y the direction monitor cannot be fixed: falls back to the tangent hyperplane
    br = continuation(prob, PAL, settings(max_steps=3), [0.05, 1.02])
    assert residual_norm(prob, br.points[0].u) < 1e-10
    # no solution at all: clear ConvergenceError
    nosol = scalar_problem(lambda x, p: x**2 + 1.0, lambda x, p: 2 * x, lambda x, p: 0.0)
    with pytest.raises(ConvergenceError, match="initial correction"):
        continuation(nosol, PAL, settings(), [0.3, 0.0])


# --------------------------------------------------------------------------
# iterator, hooks, stop and restart
# --------------------------------------------------------------------------
def test_iterate_yields_points_as_computed():
    prob = circle_problem()
    seen = []
    run = iterate(prob, PAL, settings(max_steps=12), [1.0, 0.0], events=[Event("Y05", "y", 0.5)])
    for pt in run:
        assert isinstance(pt, ContinuationPoint)
        assert pt.index == len(seen)
        seen.append(pt)
    br = run.branch
    assert isinstance(br, Branch) and run.status == STATUS_MAX_STEPS
    assert [p.index for p in br.points] == list(range(len(br)))
    assert all(a is b for a, b in zip(seen, br.points))
    labels = [p.label for p in seen if p.label]
    assert labels[0] == "Y05" and set(labels) <= {"Y05", "FP"}
    assert len(seen) == 13 + len(labels)  # start + 12 steps + the located special points
    # a generator consumer may stop early: the branch holds what was produced
    run = iterate(prob, PAL, settings(max_steps=50), [1.0, 0.0])
    for k, pt in enumerate(run):
        if k == 3:
            break
    assert len(run.branch) == 4


def test_point_hooks_and_callback_stop():
    log = []
    prob = circle_problem(point_hooks=[lambda pt: log.append(pt.index)])
    br = continuation(prob, PAL, settings(max_steps=50), [1.0, 0.0],
                      callback=lambda pt: HookAction.STOP if pt.index == 4 else None)
    assert br.status == STATUS_STOPPED and len(br) == 5
    assert log == [0, 1, 2, 3, 4]
    assert "point 4" in br.message
    br = continuation(circle_problem(), PAL, settings(max_steps=50), [1.0, 0.0], callback=lambda pt: pt.index == 2)
    assert br.status == STATUS_STOPPED and len(br) == 3
    with pytest.raises(InputError, match="hook returned"):
        continuation(circle_problem(), PAL, settings(), [1.0, 0.0], callback=lambda pt: 42)


def test_restart_at_user_test_function():
    """Validity domain x > 0 (as for a hybrid mode sequence): restart where x = 0."""
    domain = TestFunction("X0", lambda pt: pt.u[0])

    def callback(pt):
        return HookAction.RESTART if pt.label == "X0" else None

    prob = circle_problem()
    br = continuation(prob, PAL, settings(max_steps=100), [1.0, 0.0], test_functions=[domain], callback=callback)
    assert br.status == STATUS_RESTART
    rp = br.restart_point
    assert rp is br.points[-1] and rp.label == "X0"
    assert rp.u == pytest.approx([0.0, 1.0], abs=1e-10)
    assert rp.tangent == pytest.approx([-1.0, 0.0], abs=1e-6)
    # restart a new problem (here: the same circle) from the located point
    br2 = continuation(prob, PAL, settings(max_steps=5), rp.u, tangent0=rp.tangent)
    assert np.all(br2.monitor("x")[1:] < 0)
    assert br2.points[0].u == pytest.approx(rp.u, abs=1e-12)


def test_user_test_function_with_validate():
    prob = circle_problem()
    # zeros of sin(4 theta)-like function x*y at the axes; reject the ones with y > 0.5
    tf = TestFunction("XY", lambda pt: pt.u[0] * pt.u[1], validate=lambda pt: pt.u[1] < 0.5)
    br = continuation(prob, PAL, settings(max_steps=400, detect_folds=False), [math.sqrt(0.5), math.sqrt(0.5)],
                      test_functions=[tf], events=[Event("END", "x", 0.9, terminal=True)])
    # start at 45 deg going up (y increasing): zero at (0, 1) rejected, at (-1, 0) and (0, -1) accepted
    xy = [tuple(np.round(s.u, 8)) for s in br.special("XY")]
    assert xy == [(-1.0, 0.0), (0.0, -1.0)]
    assert br.status == STATUS_TERMINAL_EVENT


def test_newton_predicted_convergence_saves_the_verifying_step():
    """predict_converged stops one step earlier on a quadratically converging iteration, at the
    same root (here sqrt(2) and sqrt(3), exact), and hands back the last factorization with the
    distance from where it was computed."""
    from hybridcont.core.newton import newton

    # scaled so that the residual's rounding floor (1e-13) stays above tol * 1e-3: the step test decides
    fun = lambda x: 1e3 * np.array([x[0] ** 2 - 2.0, x[1] ** 2 - 3.0])  # noqa: E731
    jac = lambda x: sp.csc_matrix(np.diag(2e3 * x))  # noqa: E731
    full = newton(fun, jac, [1.0, 1.0], tol=1e-10)
    short = newton(fun, jac, [1.0, 1.0], tol=1e-10, predict_converged=True)
    exact = np.sqrt([2.0, 3.0])
    assert full.converged and short.converged
    assert np.max(np.abs(full.x - exact)) < 1e-15 and np.max(np.abs(short.x - exact)) < 1e-15
    assert short.iterations == full.iterations - 1
    assert short.lu is not None and 0 < short.lu_distance < 1e-6
    # the factorization is diag(2 x_prev) of the iterate before the last step: lu_distance away
    x_prev = 0.5e-3 / short.lu.solve(np.array([1.0, 1.0]))
    assert abs(np.max(np.abs(x_prev - short.x)) - short.lu_distance) <= 1e-15


def test_bordered_solve_sparse_matches_dense_solution():
    """[J b; c^T 0][v; g] = [0; 1] and its transpose on a sparse J (cached layouts, reused
    ordering) against numpy's dense solve, twice on one pattern."""
    from hybridcont.core.bordered import bordered_solve

    rng = np.random.default_rng(3)
    J0 = sp.random(40, 40, density=0.1, random_state=4, format="csc") + 4.0 * sp.eye(40, format="csc")
    J0.sort_indices()
    b, c = rng.standard_normal(40), rng.standard_normal(40)
    for scale in (1.0, 2.5):
        J = J0.copy()
        J.data = J.data * scale
        M = np.block([[J.toarray(), b[:, None]], [c[None, :], np.zeros((1, 1))]])
        e = np.zeros(41)
        e[-1] = 1.0
        x, y = np.linalg.solve(M, e), np.linalg.solve(M.T, e)
        v, g, w = bordered_solve(J, b, c)
        assert np.max(np.abs(v - x[:40])) < 1e-12 and abs(g - x[40]) < 1e-12 and np.max(np.abs(w - y[:40])) < 1e-12


def test_matrices_on_a_shared_pattern_are_the_matrices_scipy_builds():
    """core.linalg builds the bordered matrices of continuation on one pattern without scipy's
    constructor (csc_on_pattern): they equal scipy's own [J; rows], and their factorization
    solves a random system to rounding (checked against LAPACK on the dense matrix)."""
    import scipy.sparse as sp_

    from hybridcont.core.linalg import augment, csc_on_pattern, csc_template, factorize

    rng = np.random.default_rng(3)
    n = 40
    J = sp_.random(n - 1, n, density=0.15, format="csc", random_state=4) + sp_.eye(n - 1, n, format="csc") * 5.0
    J = J.tocsc()
    J.sort_indices()
    template = csc_template(J.indices, J.indptr, J.shape)
    for _ in range(3):
        vals = rng.standard_normal(J.nnz)
        A = csc_on_pattern(template, vals)
        ref = sp_.csc_matrix((vals, J.indices, J.indptr), shape=J.shape)
        assert A.has_sorted_indices and abs(A - ref).max() == 0.0
        row = rng.standard_normal((1, n))
        M = augment(A, row)
        dense = np.vstack([ref.toarray(), row])
        assert np.array_equal(M.toarray(), dense)
        b = rng.standard_normal(n)
        x = factorize(M).solve(b)
        assert np.max(np.abs(x - np.linalg.solve(dense, b))) < 1e-10 * (1.0 + np.max(np.abs(x)))


# --------------------------------------------------------------------------
# several zeros in one step
# --------------------------------------------------------------------------
@pytest.mark.parametrize("x_event", [0.05, 0.0])
def test_one_step_across_two_folds_and_an_event(x_event):
    """p = x^3/3 - a^2 x has folds at x = -a and x = +a (p extremal); a step of 0.3 from x = -0.2
    crosses both, so the fold test has the same sign at its ends.  An event at x = +a (a zero at
    the second fold itself, as a grazing where a segment's duration vanishes is a fold of the old
    sequence's branch) or between the folds is located on that step: the fold hidden before it
    must be found too, and listed first (arclength order).  Truth: x = -a, +a exactly."""
    a = 0.05
    prob = scalar_problem(lambda x, p: p - (x**3 / 3 - a * a * x), lambda x, p: -(x * x - a * a), lambda x, p: 1.0)
    p0 = -0.2**3 / 3 + a * a * 0.2
    st = settings(ds=0.3, ds_max=0.3, ds_min=1e-6, bounds={"x": (-1.0, 0.4)}, direction_monitor="x",
                  fold_monitors=("p",))
    br = continuation(prob, PAL, st, [-0.2, p0], events=[Event("E", "x", x_event)])
    folds = br.special("FP")
    xs = [s.u[0] for s in folds]
    assert xs == pytest.approx([-a, a], abs=1e-8)
    x_path = br.monitor("x")
    assert np.all(np.diff(x_path) > -1e-12)  # the branch is a graph over x: never goes back
    i_e = next(s.index for s in br.special_points if s.label == "E")
    assert folds[0].index < i_e
    assert br.points[i_e].u[0] == pytest.approx(x_event, abs=1e-9)
