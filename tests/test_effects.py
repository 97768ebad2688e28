"""Effects library: defaults give back the base model exactly; each effect changes the motion;
affine effects keep the fast exact flows; composition and user-defined effects."""
from pathlib import Path

import numpy as np
import pytest

from hybridcont.model.effects import Effect
from hybridcont.errors import InputError
from hybridcont.model.problem import load_problem
from hybridcont.simulation.simulator import SimulationOptions, simulate
from hybridcont.model.system import Parameter

ROOT = Path(__file__).resolve().parents[1]
CAPSULE = str(ROOT / "problems" / "capsule")
COND = {"Pd": 0.1833, "T": 0.0722, "D": 0.5}
NONZERO = {"speed_friction": {"alpha_v": 10.0}, "stribeck": {"stribeck_ratio": 0.3},
           "viscous_drag": {"b_drag": 2.0}, "friction_asymmetry": {"delta_mu": 0.2},
           "contact_damping": {"c_contact": 5.0}, "actuator_lag": {"tau_a": 0.004},
           "solenoid_position": {"beta_x": 100.0}, "spring_preload": {"G1": 0.001},
           "cubic_spring": {"k1_cubic": 3e6}}
FAST = ["speed_friction", "viscous_drag", "friction_asymmetry", "contact_damping", "actuator_lag",
        "solenoid_position", "spring_preload"]


def _run(prob, over=None, periods=30):
    vals = prob.parameter_values("aluminium", {**COND, **(over or {})})
    pv = prob.pvec(vals)
    res = simulate(prob.system, pv, prob.initial_state({}, pv), periods=periods,
                   options=SimulationOptions(rtol=1e-10, atol=1e-12))
    return res


@pytest.fixture(scope="module")
def base():
    prob = load_problem(CAPSULE)
    return prob, _run(prob)


def test_base_unchanged(base):
    prob, _ = base
    assert prob.system.state_names == ["vm", "xr", "vr", "s", "xc"]
    assert len(prob.system.modes) == 18 and "NC-Vc0-ON" in prob.system.modes
    assert prob.system.output_names == ["am", "Fi", "Fc", "Ff", "fe"]
    assert list(prob.coordinates) == ["Xr", "Vr", "Vm", "Vc", "Xc", "Xm", "t"]
    assert prob.options["effects"] == []
    assert set(prob.options["effects_library"]) >= set(NONZERO)


@pytest.mark.parametrize("name", FAST)
def test_affine_effect_default_is_base_and_changes_motion(base, name):
    prob0, r0 = base
    prob = load_problem(CAPSULE, effects=[name])
    assert all(prob.system.is_affine(m) for m in prob.system.mode_names), name
    r = _run(prob)
    assert np.max(np.abs(r.z_final[:5] - r0.z_final)) < 1e-9
    r1 = _run(prob, NONZERO[name])
    assert np.max(np.abs(r1.z_final[:5] - r0.z_final)) > 1e-3


@pytest.mark.parametrize("name", ["stribeck", "cubic_spring"])
def test_nonlinear_effects(base, name):
    prob0, r0 = base
    prob = load_problem(CAPSULE, effects=[name])
    assert not all(prob.system.is_affine(m) for m in prob.system.mode_names)
    r = _run(prob, periods=6)
    r0s = _run(prob0, periods=6)
    assert np.max(np.abs(r.z_final[:5] - r0s.z_final)) < 1e-7
    r1 = _run(prob, NONZERO[name], periods=6)
    assert np.max(np.abs(r1.z_final[:5] - r0s.z_final)) > 1e-3


def test_speed_friction_equals_viscous_drag(base):
    """mu (1 + a |Vc|) while sliding is exactly a drag b Vc with b = a Pf."""
    prob0, _ = base
    vals = prob0.parameter_values("aluminium", COND)
    Pf = vals["mu"] * (vals["Mm"] + vals["Mc"]) * vals["grav"]
    ra = _run(load_problem(CAPSULE, effects=["speed_friction"]), {"alpha_v": 8.0})
    rb = _run(load_problem(CAPSULE, effects=["viscous_drag"]), {"b_drag": 8.0 * Pf})
    assert np.max(np.abs(ra.z_final - rb.z_final)) < 1e-9


def test_compose_and_errors():
    prob = load_problem(CAPSULE, effects=["solenoid_position", "actuator_lag", "speed_friction"])
    assert prob.options["effects"] == ["actuator_lag", "solenoid_position", "speed_friction"]
    assert prob.system.state_names[-1] == "w_lag" and "Wlag" in prob.coordinates
    r = _run(prob, {"tau_a": 0.002, "beta_x": 50.0, "alpha_v": 5.0}, periods=10)
    assert np.all(np.isfinite(r.z_final))
    with pytest.raises(InputError, match="unknown effect 'nope'"):
        load_problem(CAPSULE, effects=["nope"])
    with pytest.raises(InputError, match="given twice"):
        load_problem(CAPSULE, effects=["stribeck", "stribeck"])


def test_user_effect(base):
    """A user-defined effect: a constant force on the shaft (in units of Pf)."""
    prob0, r0 = base

    def apply(t):
        old = t.drive
        t.drive = lambda m: old(m) + t.p["F0"] / t.Pf

    eff = Effect("shaft_bias", apply, parameters=[Parameter("F0", 0.0, unit="N", bounds=(None, None))],
                 ranges={"F0": (-0.05, 0.05)})
    prob = load_problem(CAPSULE, effects=[eff])
    assert np.max(np.abs(_run(prob).z_final - r0.z_final)) < 1e-9
    assert np.max(np.abs(_run(prob, {"F0": 0.02}).z_final - r0.z_final)) > 1e-3


def test_physical_ranges_and_absent_effects():
    """#14: effects declare where they are physical; a fit that ends at the end of the range where
    the effect vanishes reports it as absent (a lag at its 0.1 ms lower limit is no lag)."""

    lib = load_problem(CAPSULE).measurement.effects
    lag = lib["actuator_lag"]
    assert lag.range_of("tau_a") == (1e-4, 0.008) and lag.null_value("tau_a") == 0.0
    assert lag.null_ends() == {"tau_a": 1e-4}
    assert lag.is_absent({"tau_a": 1.0e-4}) and lag.is_absent({"tau_a": 1.5e-4})
    assert not lag.is_absent({"tau_a": 2e-3})
    sol = lib["solenoid_position"]  # two-sided: absent at the null value inside the range
    assert sol.is_absent({"beta_x": 0.5}) and not sol.is_absent({"beta_x": 30.0})
    pre = lib["spring_preload"]  # frees a base parameter: its null is the range's low end
    assert pre.is_absent({"G1": 0.0}) and not pre.is_absent({"G1": 5e-4})
