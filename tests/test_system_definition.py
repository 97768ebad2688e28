"""Build-time validation of hybrid systems, the capsule's factor product and mode inference."""
import math

import casadi as ca
import numpy as np
import pytest

from hybridcont import InputError, Parameter, ProblemDefinitionError, State, SystemBuilder, load_problem

import reference_problems as rp

CAPSULE = "/work/main/problems/capsule"


@pytest.fixture(scope="module")
def P():
    return load_problem(CAPSULE)


@pytest.fixture(scope="module")
def pv(P):
    return P.pvec(P.parameter_values("aluminium", {"T": "72.2ms"}))


def two_mode_builder():
    """A valid two-mode system (piecewise-linear oscillator) to be spoiled by the tests."""
    b = SystemBuilder("pwl")
    x, v = b.states("x v")
    d = b.parameters(Parameter("d", 0.5))
    b.mode("soft", [v, -x])
    b.mode("stiff", [v, -4 * x + 3 * d])
    b.guard("switch", x - d)
    return b, (x, v, d)


def add_valid_transitions(b):
    b.transition("switch", direction=+1, source="soft", target="stiff", name="enter")
    b.transition("switch", direction=-1, source="stiff", target="soft", name="leave")


def test_valid_two_mode_system_builds():
    b, _ = two_mode_builder()
    add_valid_transitions(b)
    S = b.build()
    assert S.mode_names == ["soft", "stiff"]
    assert [e.target for e in S.modes["soft"].exits] == ["stiff"]
    assert [e.direction for e in S.modes["stiff"].exits] == [-1]


# --------------------------------------------------------------------------
# build-time errors name the offending item
# --------------------------------------------------------------------------
def test_unknown_target_mode():
    b, _ = two_mode_builder()
    b.transition("switch", direction=+1, source="soft", target="stif", name="enter")
    b.transition("switch", direction=-1, source="stiff", target="soft", name="leave")
    with pytest.raises(ProblemDefinitionError, match="stif'"):
        b.build()


def test_unknown_source_mode():
    b, _ = two_mode_builder()
    add_valid_transitions(b)
    b.transition("switch", direction=+1, source="hard", target="soft", name="other")
    with pytest.raises(ProblemDefinitionError, match="hard"):
        b.build()


def test_unknown_guard_in_transition():
    b, _ = two_mode_builder()
    add_valid_transitions(b)
    b.transition("swich", direction=+1, source="soft", target="stiff", name="typo")
    with pytest.raises(ProblemDefinitionError, match="swich"):
        b.build()


def factor_builder():
    b = SystemBuilder("fac")
    x, v = b.states("x v")
    b.factor("contact", ["free", "wall"])
    b.factor("drive", ["ON", "OFF"])
    b.vector_field(lambda m: [v, -x + (1 if m["drive"] == "ON" else 0) - (5 * x if m["contact"] == "wall" else 0)])
    b.guard("wall", x - 1)
    b.guard("t", v)
    return b


def add_factor_transitions(b):
    b.transition("wall", direction=+1, source={"contact": "free"}, target={"contact": "wall"}, name="hit")
    b.transition("wall", direction=-1, source={"contact": "wall"}, target={"contact": "free"}, name="leave")
    b.transition("t", direction=-1, source={"drive": "ON"}, target={"drive": "OFF"}, name="off")
    b.transition("t", direction=+1, source={"drive": "OFF"}, target={"drive": "ON"}, name="on")


def test_factor_system_builds_product():
    b = factor_builder()
    add_factor_transitions(b)
    S = b.build()
    assert sorted(S.mode_names) == sorted(["free-ON", "free-OFF", "wall-ON", "wall-OFF"])
    assert {e.name: e.target for e in S.modes["free-ON"].exits} == {"hit": "wall-ON", "off": "free-OFF"}


def test_unknown_factor_level():
    b = factor_builder()
    add_factor_transitions(b)
    b.transition("wall", direction=+1, source={"contact": "fre"}, target={"contact": "wall"}, name="bad")
    with pytest.raises(ProblemDefinitionError, match="fre'"):
        b.build()


def test_unknown_factor_level_in_target():
    b = factor_builder()
    add_factor_transitions(b)
    b.transition("wall", direction=+1, source={"contact": "free"}, target={"contact": "wal"}, name="bad")
    with pytest.raises(ProblemDefinitionError, match="wal'"):
        b.build()


def test_unknown_factor_name():
    b = factor_builder()
    add_factor_transitions(b)
    b.transition("wall", direction=+1, source={"contakt": "free"}, target={"contact": "wall"}, name="bad")
    with pytest.raises(ProblemDefinitionError, match="contakt"):
        b.build()


def test_guard_with_undeclared_symbol():
    b, (x, v, d) = two_mode_builder()
    q = ca.SX.sym("qstray")
    b.guard("stray", x - q)
    add_valid_transitions(b)
    b.transition("stray", direction=+1, source="soft", target="stiff", name="stray")
    with pytest.raises(ProblemDefinitionError, match="qstray"):
        b.build()


def test_guard_with_foreign_symbol_of_same_name():
    """A symbol named like a state but not the builder's own is still undeclared."""
    b, (x, v, d) = two_mode_builder()
    other_x = ca.SX.sym("x")
    b.guard("fake", other_x - d)
    add_valid_transitions(b)
    b.transition("fake", direction=+1, source="soft", target="stiff", name="fake")
    with pytest.raises(ProblemDefinitionError, match="symbol 'x'"):
        b.build()


def test_vector_field_wrong_dimension():
    b = SystemBuilder("bad")
    x, v = b.states("x v")
    b.mode("only", [v, -x, 0])
    b.guard("g", x)
    b.transition("g", direction=1, source="only", target="only", reset={"v": -v})
    with pytest.raises(ProblemDefinitionError, match="vector field of mode only"):
        b.build()


def test_vector_field_undeclared_symbol():
    b = SystemBuilder("bad")
    x, v = b.states("x v")
    w = ca.SX.sym("omega_undeclared")
    b.mode("only", [v, -w * x])
    b.terminal("only")
    with pytest.raises(ProblemDefinitionError, match="omega_undeclared"):
        b.build()


def test_non_scalar_guard():
    b, (x, v, d) = two_mode_builder()
    b.guard("vec", ca.vertcat(x - d, v))
    add_valid_transitions(b)
    b.transition("vec", direction=+1, source="soft", target="stiff", name="vec")
    with pytest.raises(ProblemDefinitionError, match="guard 'vec'"):
        b.build()


def test_mode_with_no_way_out():
    b, (x, v, d) = two_mode_builder()
    b.mode("trap", [v, -x])
    add_valid_transitions(b)
    with pytest.raises(ProblemDefinitionError, match="mode trap has no way out"):
        b.build()


def test_terminal_mode_is_allowed():
    b, (x, v, d) = two_mode_builder()
    b.mode("trap", [v, -x])
    b.terminal("trap")
    add_valid_transitions(b)
    S = b.build()
    assert S.modes["trap"].terminal and not S.modes["trap"].exits


def test_reset_of_unknown_state():
    b, (x, v, d) = two_mode_builder()
    b.transition("switch", direction=+1, source="soft", target="stiff", name="enter", reset={"vv": -v})
    b.transition("switch", direction=-1, source="stiff", target="soft", name="leave")
    with pytest.raises(ProblemDefinitionError, match="vv"):
        b.build()


def test_duplicate_state_name():
    b = SystemBuilder("dup")
    b.states("x v")
    with pytest.raises(ProblemDefinitionError, match="'x' declared twice"):
        b.states("x")


def test_duplicate_state_parameter_name():
    b = SystemBuilder("dup")
    b.states("x v")
    with pytest.raises(ProblemDefinitionError, match="'v' declared twice"):
        b.parameters(Parameter("v", 1.0))


def test_duplicate_parameter_name():
    b = SystemBuilder("dup")
    b.states("x")
    b.parameters(Parameter("k", 1.0))
    with pytest.raises(ProblemDefinitionError, match="'k' declared twice"):
        b.parameters(Parameter("k", 2.0))


def test_duplicate_mode_guard_output_factor():
    b, (x, v, d) = two_mode_builder()
    with pytest.raises(ProblemDefinitionError, match="mode 'soft' declared twice"):
        b.mode("soft", [v, -x])
    with pytest.raises(ProblemDefinitionError, match="guard 'switch' declared twice"):
        b.guard("switch", x)
    b.output("E", x**2 + v**2)
    with pytest.raises(ProblemDefinitionError, match="output 'E' declared twice"):
        b.output("E", x)
    f = SystemBuilder("f")
    f.states("x")
    f.factor("a", ["p", "q"])
    with pytest.raises(ProblemDefinitionError, match="factor 'a' declared twice"):
        f.factor("a", ["r"])
    with pytest.raises(ProblemDefinitionError, match="factor 'b'"):
        f.factor("b", ["r", "r"])


def test_duplicate_transition_names_from_one_mode():
    b, (x, v, d) = two_mode_builder()
    add_valid_transitions(b)
    b.guard("other", v)
    b.transition("other", direction=-1, source="soft", target="stiff", name="enter")
    with pytest.raises(ProblemDefinitionError, match="two transitions named 'enter'"):
        b.build()


def test_invalid_direction_and_default_out_of_bounds():
    b, _ = two_mode_builder()
    with pytest.raises(ProblemDefinitionError, match="direction"):
        b.transition("switch", direction=2, source="soft", target="stiff")
    with pytest.raises(ProblemDefinitionError, match="e"):
        b.parameters(Parameter("e", 1.5, bounds=(0, 1)))


def test_poincare_section_must_be_a_transition():
    b, _ = two_mode_builder()
    add_valid_transitions(b)
    b.poincare_section("nosuch")
    with pytest.raises(ProblemDefinitionError, match="nosuch"):
        b.build()


def test_period_must_not_depend_on_states():
    b, (x, v, d) = two_mode_builder()
    add_valid_transitions(b)
    b.forcing_period(2 * d + x)
    with pytest.raises(ProblemDefinitionError, match="period"):
        b.build()


# --------------------------------------------------------------------------
# the capsule's factor product
# --------------------------------------------------------------------------
def test_capsule_has_18_product_modes(P):
    S = P.system
    expected = {f"{c}-{m}-{d}" for c in ("NC", "Ck2", "Ck3") for m in ("Vc0", "Vcp", "Vcn") for d in ("ON", "OFF")}
    assert len(S.modes) == 18
    assert set(S.mode_names) == expected
    for nm, md in S.modes.items():
        assert dict(md.levels) == dict(zip(("contact", "motion", "drive"), nm.split("-")))


def test_capsule_transition_targets_exist_and_change_one_factor(P):
    S = P.system
    expected_exits = {
        "NC": {"k2_on": ("contact", "Ck2"), "k3_on": ("contact", "Ck3")},
        "Ck2": {"k2_off": ("contact", "NC")},
        "Ck3": {"k3_off": ("contact", "NC")},
        "Vc0": {"slip_fwd": ("motion", "Vcp"), "slip_bwd": ("motion", "Vcn")},
        "Vcp": {"stop": ("motion", "Vc0")},
        "Vcn": {"stop": ("motion", "Vc0")},
        "ON": {"drive_off": ("drive", "OFF")},
        "OFF": {"drive_on": ("drive", "ON")},
    }
    idx = {"contact": 0, "motion": 1, "drive": 2}
    for nm, md in S.modes.items():
        levels = nm.split("-")
        want = {}
        for lv in levels:
            want.update(expected_exits[lv])
        got = {e.name: e.target for e in md.exits}
        assert set(got) == set(want), nm
        for ename, tgt in got.items():
            assert tgt in S.modes
            fac, new = want[ename]
            lv2 = list(levels)
            lv2[idx[fac]] = new
            assert tgt == "-".join(lv2), (nm, ename, tgt)
        assert S.modes[nm].exits  # no mode without a way out
    assert S.poincare == "drive_on"


def test_one_mode_smooth_forced_ode_is_expressible():
    S = rp.forced_harmonic()
    assert S.mode_names == ["run"]
    assert [e.name for e in S.modes["run"].exits] == ["period"]
    assert S.poincare == "period"
    pv = S.param_vector()
    T = float(S.period_function()(pv))
    assert T == pytest.approx(2 * math.pi / 1.7, rel=1e-15)
    r = S.reset_function("run", 0)(np.array([0.1, 0.2, T]), pv)
    assert np.allclose(np.array(r).ravel(), [0.1, 0.2, 0.0], atol=1e-15)
    assert not S.is_affine("run")
    assert rp.forced_harmonic(affine=True).is_affine("run")
    assert S.infer_mode([0.0, 0.0, 1.0], pv) == "run"


# --------------------------------------------------------------------------
# mode inference on the capsule
# --------------------------------------------------------------------------
def capsule_groups(P, pv):
    v = P.system.param_dict(pv)
    Pf = v["mu"] * (v["Mm"] + v["Mc"]) * v["grav"]
    Om = math.sqrt(v["k1"] / v["Mm"])
    L = Pf / v["k1"]
    return dict(Pf=Pf, Om=Om, L=L, a=v["Pd"] / Pf, xi=v["c"] / (2 * v["Mm"] * Om), g1=v["G1"] / L, g2=v["G2"] / L,
                g3=v["G3"] / L, k2=v["k2"] / v["k1"], k3=v["k3"] / v["k1"], Tt=Om * v["T"], D=v["D"])


def stuck_state(q, xr, s, force):
    """State with vc = 0 whose interaction force fmc equals ``force`` (NC contact, drive by s)."""
    fe = 1.0 if s < q["D"] * q["Tt"] else 0.0
    contact = q["k2"] * (xr - q["g2"]) if xr > q["g2"] else (q["k3"] * (xr + q["g3"]) if xr < -q["g3"] else 0.0)
    vr = (q["a"] * fe - (xr + q["g1"]) - contact - force) / (2 * q["xi"])
    return np.array([vr, xr, vr, s, 0.3])


@pytest.mark.parametrize("force,s,expected", [
    (0.5, 0.3, "NC-Vc0-ON"),
    (-0.99, 0.3, "NC-Vc0-ON"),
    (0.99, 2.5, "NC-Vc0-OFF"),
    (-1.5, 0.3, "NC-Vcp-ON"),   # capsule pushed forward by -Fi > Pf
    (1.5, 0.3, "NC-Vcn-ON"),
    (-3.0, 2.5, "NC-Vcp-OFF"),
    (2.0, 2.5, "NC-Vcn-OFF"),
])
def test_infer_mode_stuck_or_sliding_at_vc_zero(P, pv, force, s, expected):
    q = capsule_groups(P, pv)
    z = stuck_state(q, 0.2, s, force)
    assert P.system.infer_mode(z, pv) == expected


def test_infer_mode_in_contact_and_moving(P, pv):
    q = capsule_groups(P, pv)
    S = P.system
    z = stuck_state(q, q["g2"] + 0.01, 0.3, 0.2)
    assert S.infer_mode(z, pv) == "Ck2-Vc0-ON"
    z = stuck_state(q, -q["g3"] - 0.01, 2.5, -0.2)
    assert S.infer_mode(z, pv) == "Ck3-Vc0-OFF"
    z = np.array([0.4, 0.2, 0.1, 0.3, 0.0])  # vc = 0.3 > 0
    assert S.infer_mode(z, pv) == "NC-Vcp-ON"
    z = np.array([-0.4, 0.2, 0.1, 2.5, 0.0])  # vc < 0
    assert S.infer_mode(z, pv) == "NC-Vcn-OFF"
    z = np.array([0.4, q["g2"] + 0.05, 0.1, 2.5, 0.0])
    assert S.infer_mode(z, pv) == "Ck2-Vcp-OFF"
    # the capsule initial state used everywhere: shaft 1 mm ahead, all at rest, drive switching on
    z0 = P.initial_state({"Xr": "1mm"}, pv)
    assert z0[1] == pytest.approx(1e-3 / q["L"], rel=1e-14)
    assert S.infer_mode(z0, pv) == "NC-Vc0-ON"


@pytest.mark.parametrize("s", [-0.5, 1e3])
def test_infer_mode_rejects_impossible_phase(P, pv, s):
    q = capsule_groups(P, pv)
    z = stuck_state(q, 0.2, 0.3, 0.0)
    z[3] = s  # outside [0, T~): no drive mode contains it
    with pytest.raises(InputError, match="no mode"):
        P.system.infer_mode(z, pv)


def test_infer_mode_ambiguous_without_conditions():
    b = SystemBuilder("twins")
    x, v = b.states("x v")
    b.mode("a", [v, -x])
    b.mode("b", [v, -x])
    b.terminal("a", "b")
    S = b.build()
    with pytest.raises(InputError, match="several modes"):
        S.infer_mode([0.0, 1.0], S.param_vector())


# --------------------------------------------------------------------------
# parameter bounds
# --------------------------------------------------------------------------
@pytest.mark.parametrize("D", [0.0, 1.0, -0.2, 1.3, float("nan")])
def test_duty_cycle_outside_open_unit_interval(P, D):
    with pytest.raises(InputError, match="D"):
        P.parameter_values("aluminium", {"D": D})


def test_parameter_bounds_check():
    p = Parameter("D", 0.5, bounds=(0, 1))
    assert p.check(0.3) == 0.3
    for bad in (0.0, 1.0, 1.5, math.inf):
        with pytest.raises(InputError, match="parameter D"):
            p.check(bad)
    closed = Parameter("G1", 0.0, unit="m", display_unit="mm", bounds=(0, None), strict=False)
    assert closed.check(0.0) == 0.0
    with pytest.raises(InputError, match="G1"):
        closed.check(-1e-3)


def test_capsule_values_in_bounds_and_units(P):
    v = P.parameter_values("intestine", {"Pd": "275.8mN", "f": "18.5Hz", "D": 0.5})
    assert v["T"] == pytest.approx(1 / 18.5, rel=1e-14)
    assert v["Pd"] == pytest.approx(0.2758, rel=1e-14)
    assert v["k1"] == pytest.approx(52.0, rel=1e-14)
    with pytest.raises(InputError):
        P.parameter_values("aluminium", {"T": "-5ms"})
    with pytest.raises(InputError, match="unknown"):
        P.parameter_values("aluminium", {"Tx": "5ms"})
    with pytest.raises(InputError, match="unknown"):
        P.parameter_values("granite")
