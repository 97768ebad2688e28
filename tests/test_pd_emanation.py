"""On which side of a period doubling the period-2k branch emanates, and whether it is stable
there, must not depend on rounding.  At a PD the period-2k problem has a branch point (the
period-k orbit traversed twice crosses the new branch); a continuation step from the branch point
itself can follow either branch, as rounding decides (seen on the README problem at g = 0.7 m: the
verdict flipped with the linear solver, and with a Floquet kernel exact to 1e-14, because the first
step fell back onto the doubled period-1 orbit).  The emanation is measured from a period-2 orbit
pinned at a small amplitude along the critical direction, and a step whose halves coincide is
never read as the new branch.

Independent truth: simulations of the README problem (soft one-sided stop, g = 0.7 m) settle on
period-2 orbits at T = 8.50 and 8.55 s and on period-1 orbits at T = 8.60 and 8.62 s, so the
period-2 branch lives below the PD at T = 8.5646 s and is stable there (supercritical)."""
import numpy as np
import pytest

import hybridcont as hc
import hybridcont.core.linalg as la
from conftest import readme_problem


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return readme_problem(tmp_path_factory, "soft_stop_pd")


@pytest.mark.parametrize("condensation", [True, False], ids=["condensed", "superlu"])
def test_side_and_stability_of_the_period_two_branch(folder, tmp_path, monkeypatch, condensation):
    monkeypatch.setattr(la, "CONDENSATION", condensation)
    monkeypatch.setattr(la, "CONDENSE_MIN", 0)  # condense (when asked) also this small system
    prob = hc.load_problem(folder)
    br = hc.continue_branch(prob, parameter="T", range=["8.45 s", "8.62 s"], fixed={"T": "8.6 s", "g": "0.7 m"},
                            start={"x0": {"x": "100 mm"}, "periods": 600}, settings={"ds": 0.02, "ds_max": 0.05},
                            out=str(tmp_path / "pd.h5"), name="T")
    pds = br.special_points("PD")
    assert len(pds) == 1 and pds[0].param == pytest.approx(8.56459665, abs=1e-7), [(s.name, s.param) for s in pds]
    assert "emanates towards T < 8.56459665 s, stable there (supercritical)" in pds[0].info, pds[0].info
    # the simulations the verdict stands for
    for T, k in ((8.50, 2), (8.55, 2), (8.60, 1), (8.62, 1)):
        res = hc.simulate_problem(prob, T=T, g=0.7, x0={"x": "100 mm"}, periods=600)
        assert res.steady is not None and res.steady.k == k, (T, res.steady)


def test_criticality_from_a_long_step_before_the_pd(folder, tmp_path):
    """The README problem continued in A at T = 8 s, down from A = 0.36 N: period 1 is unstable
    above the PD at A = 0.196604194 N (its multiplier -1.86 at the point before, a long step away,
    next to -0.24, which is the one nearer -1) and the period-2 branch emanates above it, stable:
    supercritical.  Truth: simulations settle on period 2 at A = 0.1985 and 0.2000 N and on
    period 1 at 0.1955 N (explore2's chained sweeps: the same up and down, no hysteresis)."""
    from hybridcont.orbits.switching import _critical_outside_side

    before, at = [-1.8593, -0.2417], [-1.0, -0.45]
    assert _critical_outside_side(0.1966, 0.2003, before, -1.0, at) == 1  # counted beyond -1: above
    assert _critical_outside_side(0.1966, 0.2003, before, -1.0) == -1  # the nearest to -1 alone misleads
    prob = hc.load_problem(folder)
    br = hc.continue_branch(prob, parameter="A", range=["0.19 N", "0.36 N"], fixed={"T": "8 s", "A": "0.36 N"},
                            start={"x0": {"x": "100 mm"}, "periods": 600}, settings={"ds": 0.05, "ds_max": 0.3},
                            out=str(tmp_path / "pdA.h5"), name="A", direction="down")
    pds = [s for s in br.special_points("PD") if abs(s.param - 0.196604194) < 1e-6]
    assert len(pds) == 1, [(s.name, s.param) for s in br.special_points()]
    assert "emanates towards A > 0.196604194 N, stable there (supercritical)" in pds[0].info, pds[0].info
    for A, k in ((0.1985, 2), (0.2000, 2), (0.1955, 1)):
        res = hc.simulate_problem(prob, T=8.0, A=A, x0={"x": "100 mm"}, periods=1500)
        assert res.steady is not None and res.steady.k == k, (A, res.steady)
