"""The paper's Fig. 9 through the run file: period-1 branch in D (intestine, Pd = 275.8 mN,
f = 18.5 Hz) with PD2 at D = 0.4734 and the second period doubling PD1; branch switching at
PD2 onto the period-2 branch, whose Vavg = 0 point V0 the paper puts at D = 0.46514; the
stability of both branches against direct simulation at test points."""
from pathlib import Path

import numpy as np
import pytest

from hybridcont import simulate
from hybridcont.runs.runfile import apply_overrides, execute_run, load_run, prepare_run, switch_run
from orbit_checks import stability_by_simulation

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fig9(tmp_path_factory):
    out = tmp_path_factory.mktemp("fig9") / "fig9.h5"
    run = apply_overrides(load_run(ROOT / "problems" / "capsule" / "runs" / "fig9.toml"),
                          ["continuation.range=[0.46, 0.5]", "settings.profile_every=1"])
    cr1 = prepare_run(run, out=out)
    b1 = execute_run(cr1)
    sw = switch_run(run, out)
    cr2 = prepare_run(sw, out=out)
    b2 = execute_run(cr2, append=True)
    return cr1.problem, b1, b2, out


def _special(branch, label):
    return [s for s in branch.special if s.label == label]


def test_period_doublings_and_v0(fig9):
    _, b1, b2, _ = fig9
    pds = sorted((s.param for s in _special(b1, "PD")), reverse=True)
    assert len(pds) >= 2
    assert pds[0] == pytest.approx(0.4734, abs=2e-4)  # PD2
    assert 0.46 < pds[1] < pds[0] - 1e-3  # PD1, further down
    v0 = [s.param for s in _special(b2, "V0")]
    assert v0 and min(abs(v - 0.46514) for v in v0) < 2e-4
    # the period-2 branch is a period-2 orbit: two forcing periods
    assert b2.points[0].monitors["period"] == pytest.approx(2 * b1.points[0].monitors["period"], rel=0.02)


def _check(problem, branch, k, every=3):
    return stability_by_simulation(problem, [(op, branch.bvps[op.signature_id]) for op in branch.points[1::every]],
                                   periods=100 * k)


def test_stability_agrees_with_simulation(fig9):
    problem, b1, b2, _ = fig9
    c1 = _check(problem, b1, 1)
    c2 = _check(problem, b2, 2)
    assert c1[True] >= 2 and c1[False] >= 1, c1  # stable above PD2 and below PD1, unstable between
    assert c2[True] >= 2, c2


@pytest.fixture(scope="module")
def fig10(fig9, tmp_path_factory):
    from hybridcont.runs.runfile import expand_branches

    _, _, _, out9 = fig9
    run = apply_overrides(load_run(ROOT / "problems" / "capsule" / "runs" / "fig10.toml"),
                          [f"start.file={out9}", "settings.profile_every=1"])
    out = tmp_path_factory.mktemp("fig10") / "fig10.h5"
    return {sub["name"]: execute_run(prepare_run(sub, out=out), append=k > 0)
            for k, sub in enumerate(expand_branches(run))}


def test_fig10_vavg_zero_curve(fig9, fig10):
    """The Vavg = 0 curve of the period-2 orbit in (D, T) covers D from about 0.447 to 0.471, and
    direct simulations a little to either side of it progress forward on one side and backward on
    the other."""
    problem = fig9[0]
    pts = [p for br in fig10.values() for p in br.points if p.U is not None]
    D = np.array([p.param for p in pts])
    assert D.min() < 0.448 and D.max() > 0.470, (D.min(), D.max())
    for p in pts:
        assert abs(p.monitors["Vavg"]) < 1e-9
    iT = problem.system.parameter_names.index("T")
    for Dk in (0.45, 0.46, 0.47):
        p = min(pts, key=lambda q: abs(q.param - Dk) + (0 if q.stable else 1))
        signs = []
        for dT in (-2e-5, 2e-5):  # +-0.02 ms
            pv = p.pvec.copy()
            pv[iT] += dT
            r = simulate(problem.system, pv, problem.initial_state({"Xr": "1mm"}, pv), periods=1500)
            assert r.steady is not None
            v = problem.summarize(r.steady, pv)["Vavg"]
            signs.append(np.sign(v) if abs(v) > 1e-6 else 0.0)
        assert signs[0] * signs[1] < 0, (p.param, signs)


def test_fig10_ends_where_the_period2_orbit_collapses_and_where_the_capsule_stops_sliding(fig10, tmp_path):
    """Both halves of the Vavg = 0 curve end at named ends, none a failure.  V0_down (past its
    fold) ends where the period-2 orbit collapses onto the period-1 orbit: that point is a period
    doubling of the period-1 orbit, which the period-1 branch in D at that forcing period finds
    independently (its PD test).  V0_up ends where Vavg = 0 stops depending on D and T (the
    capsule stops sliding: Vavg is 0 on every orbit of the stuck capsule)."""
    from hybridcont.status import Status

    down, up = fig10["V0_down"], fig10["V0_up"]
    assert [e.status for e in down.ends] == [Status.MERGED], down.message
    assert [e.status for e in up.ends] == [Status.DEGENERATE], up.message
    bp = down.points[-1]
    assert bp.label == "BP"
    D_bp, T_bp = bp.param, bp.monitors["T"]  # T in ms
    assert 0.445 < D_bp < 0.47 and up.points[-1].param > 0.48
    assert min(p.param for p in down.points) < 0.447 and max(p.param for p in up.points) > 0.471  # the paper's span
    # the period-1 branch at that forcing period: its period doubling is the curve's end
    run = apply_overrides(load_run(ROOT / "problems" / "capsule" / "runs" / "fig9.toml"),
                          [f"f={1000.0 / T_bp!r}Hz", f"continuation.range=[{D_bp - 0.002}, 0.5]"])
    b1 = execute_run(prepare_run(run, out=tmp_path / "period1.h5"))
    pds = [s.param for s in _special(b1, "PD")]
    assert min(abs(q - D_bp) for q in pds) < 1e-8, (pds, D_bp)


def test_period2_branch_reaches_its_branch_point_and_no_change_is_listed_twice(fig9):
    """The period-2 branch goes through the corner at D ~ 0.46499 (where it used to turn back)
    down to the point where it merges with the period-1 orbit: its BP there is the period-1
    branch's PD1 (located independently, by the other branch's PD test).  No special point is
    listed twice (same label and event at the same D, as the corner at D = 0.466537678 once
    listed one grazing four times)."""
    _, b1, b2, _ = fig9
    pd1 = min(s.param for s in _special(b1, "PD"))
    assert b2.complete, b2.message
    assert min(s.param for s in _special(b2, "BP")) == pytest.approx(pd1, abs=1e-8)
    for b in (b1, b2):
        span = max(p.param for p in b.points) - min(p.param for p in b.points)
        seen = []
        for s in b.special:
            assert not any(l == s.label and i == s.info and abs(q - s.param) <= 1e-7 * span for l, i, q in seen), \
                (s.label, s.info, s.param)
            seen.append((s.label, s.info, s.param))
