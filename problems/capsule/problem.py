"""The vibro-impact capsule with two-sided constraint (Liu, Paez Chavez, Guo, Birler 2020).

Nondimensional 18-mode formulation with an embedded time s (see README and
../shared/capsule-model.md).  Parameters are physical (SI) so that users
continue in what they measure (T in ms, Pd in mN, D); the nondimensional
groups are CasADi expressions of them, so every derivative is exact.

States: z = (vm, xr, vr, s, xc), nondimensional with length scale
L = Pf / k1 and time scale 1 / Omega0, Omega0 = sqrt(k1 / Mm),
Pf = mu (Mm + Mc) g.  xc (capsule position) is a drift coordinate: it
never feeds back and is excluded from periodicity and stability.

Modes: contact R in {NC, Ck2, Ck3} x capsule motion D in {Vc0, Vcp, Vcn}
x drive H in {ON, OFF}, named e.g. "NC-Vc0-ON".

Effects (model extensions: speed-dependent friction, actuator lag, ...) compose
with this base model: ``load_problem("problems/capsule", effects=["speed_friction"])``;
the library is in effects.py next to this file.  With no effect the model is
exactly the paper's.
"""
from pathlib import Path

import casadi as ca

from hybridcont import Coordinate, Parameter, Problem, SystemBuilder
from hybridcont.model.problem import parameter_sets_from_toml

HERE = Path(__file__).resolve().parent


_EFFECTS_MODULE = None


def effects_library() -> dict:
    """The capsule's effects library (name -> Effect), from effects.py next to this file."""
    global _EFFECTS_MODULE
    if _EFFECTS_MODULE is None:
        from hybridcont.model.effects import load_module

        _EFFECTS_MODULE = load_module(HERE / "effects.py", "hybridcont_capsule_effects")
    return dict(_EFFECTS_MODULE.LIBRARY)


class CapsuleTerms:
    """The pieces of the capsule model that effects may change (all forces divided by Pf,
    nondimensional states).  ``fmc(m) = drive(m) - spring(m) - damping(m) - contact(m)``
    is Fi / Pf; while the capsule slides in direction h = +-1 the friction on it is
    ``-h * friction(h, |vc|) + drag(m, vc)`` (times Pf); the static limits are
    ``static(h)`` (default ``friction(h, 0)``).  Effects wrap these functions, add
    parameters with ``param(...)`` and states with ``add_state(...)``, and add resets
    to named transitions in ``resets`` (``"drive_on"``, ``"drive_off"``)."""

    def __init__(self, builder, z, p, groups):
        self.b = builder
        self.z = z  # name -> state symbol
        self.p = p  # name -> parameter symbol
        for k, v in groups.items():
            setattr(self, k, v)
        xr, vr = z["xr"], z["vr"]
        g1, g2, g3 = self.g1, self.g2, self.g3
        kap2, kap3 = self.kap2, self.kap3
        self.drive = lambda m: self.a * (1 if m["drive"] == "ON" else 0)
        self.spring = lambda m: xr + g1
        self.damping = lambda m: 2 * self.xi * vr

        def contact(m):
            if m["contact"] == "Ck2":
                return kap2 * (xr - g2)
            if m["contact"] == "Ck3":
                return kap3 * (xr + g3)
            return 0
        self.contact = contact
        self.friction = lambda h, vabs: 1
        self.static = None
        self.drag = lambda m, vc: 0
        self.extra_states = []  # (State, rhs(m), Coordinate)
        self.resets = {"drive_on": {}, "drive_off": {}}
        self.nonaffine = False

    def param(self, q):
        """Declare an effect parameter; returns its symbol."""
        sym = self.b.parameters(q)
        self.p[q.name] = sym
        return sym

    def add_state(self, state, rhs, coordinate):
        """Add a state (after the base states) with vector field ``rhs(m)`` and the
        physical ``coordinate`` that sets its initial value (a Coordinate, or a callable
        symbol -> Coordinate)."""
        sym = self.b.states(state)
        self.z[state.name] = sym
        if callable(coordinate) and not isinstance(coordinate, Coordinate):
            coordinate = coordinate(sym)
        self.extra_states.append((state, rhs, coordinate))
        return sym

    def fmc(self, m):
        f = self.drive(m) - self.spring(m) - self.damping(m)
        c = self.contact(m)
        return f - c if not (isinstance(c, (int, float)) and c == 0) else f

    def static_limit(self, h):
        return self.static(h) if self.static is not None else self.friction(h, 0)


def build_problem(effects=(), **options):
    """The capsule problem; ``effects``: names from :func:`effects_library` or Effect
    objects (see effects.py), composed with the base model.  With no effect this is
    exactly the paper's model."""
    if options:
        from hybridcont.errors import InputError
        raise InputError(f"the capsule problem takes no options except effects (got {', '.join(options)})")
    from hybridcont.model.effects import resolve_effects
    from hybridcont.model.system import State

    library = effects_library()
    chosen = resolve_effects(effects, library)
    desc = "vibro-impact capsule, two-sided constraint, Coulomb friction"
    if chosen:
        desc += " + " + ", ".join(e.name for e in chosen)
    b = SystemBuilder("capsule", description=desc)
    vm, xr, vr, s, xc = b.states("vm", "xr", "vr", "s", State("xc", periodic=False, description="capsule position"))
    Mc, Mm, mu, G1, G2, G3, k1, k2, k3, c, Pd, T, D, grav = b.parameters(
        Parameter("Mc", 0.08242, unit="kg", display_unit="g", bounds=(0, None), description="capsule mass"),
        Parameter("Mm", 0.0152, unit="kg", display_unit="g", bounds=(0, None), description="shaft (inner) mass"),
        Parameter("mu", 0.3117, bounds=(0, None), description="Coulomb friction coefficient"),
        Parameter("G1", 0.0, unit="m", display_unit="mm", bounds=(0, None), strict=False, description="pre-compression of k1"),
        Parameter("G2", 0.0034, unit="m", display_unit="mm", bounds=(0, None), strict=False, description="gap to front constraint k2"),
        Parameter("G3", 0.0, unit="m", display_unit="mm", bounds=(0, None), strict=False, description="gap to back constraint k3"),
        Parameter("k1", 40.0, unit="N/m", display_unit="kN/m", bounds=(0, None), description="helical spring"),
        Parameter("k2", 16350.0, unit="N/m", display_unit="kN/m", bounds=(0, None), description="front constraint stiffness"),
        Parameter("k3", 12270.0, unit="N/m", display_unit="kN/m", bounds=(0, None), description="back constraint stiffness"),
        Parameter("c", 0.53, unit="N*s/m", bounds=(0, None), strict=False, description="damping between shaft and capsule"),
        Parameter("Pd", 0.1724, unit="N", display_unit="mN", bounds=(0, None), strict=False, description="drive force amplitude"),
        Parameter("T", 0.0722, unit="s", display_unit="ms", bounds=(0, None), description="drive period",
                  aliases={"f": ("Hz", lambda f: 1.0 / f)}),
        Parameter("D", 0.5, bounds=(0, 1), description="duty cycle"),
        Parameter("grav", 9.81, unit="m/s^2", bounds=(0, None), description="gravitational acceleration"),
    )
    # nondimensional groups (exact expressions of the physical parameters)
    Pf = mu * (Mm + Mc) * grav
    Om = ca.sqrt(k1 / Mm)
    L = Pf / k1
    gamma = Mc / Mm
    xi = c / (2 * Mm * Om)
    a = Pd / Pf
    g1, g2, g3 = G1 / L, G2 / L, G3 / L
    kap2, kap3 = k2 / k1, k3 / k1
    Tt = Om * T
    V = L * Om

    b.factor("contact", ["NC", "Ck2", "Ck3"])
    b.factor("motion", ["Vc0", "Vcp", "Vcn"])
    b.factor("drive", ["ON", "OFF"])

    H = {"Vc0": 0, "Vcp": 1, "Vcn": -1}

    zsym = {"vm": vm, "xr": xr, "vr": vr, "s": s, "xc": xc}
    psym = dict(zip(["Mc", "Mm", "mu", "G1", "G2", "G3", "k1", "k2", "k3", "c", "Pd", "T", "D", "grav"],
                    [Mc, Mm, mu, G1, G2, G3, k1, k2, k3, c, Pd, T, D, grav]))
    terms = CapsuleTerms(b, zsym, psym, dict(Pf=Pf, Om=Om, L=L, V=V, gamma=gamma, xi=xi, a=a, g1=g1, g2=g2, g3=g3,
                                             kap2=kap2, kap3=kap3, Tt=Tt))
    for eff in chosen:
        for q in eff.parameters:
            terms.param(q)
        eff.apply(terms)

    fmc = terms.fmc

    def sliding_force(m, h):
        """Friction (plus drag) on the sliding capsule, divided by Pf."""
        ff = -h * terms.friction(h, h * (vm - vr))
        d = terms.drag(m, vm - vr)
        return ff + d if not (isinstance(d, (int, float)) and d == 0) else ff

    def rhs(m):
        f = fmc(m)
        h = H[m["motion"]]
        extra = [fn(m) for _, fn, _ in terms.extra_states]
        if not chosen:
            # while stuck vc = vm - vr is identically zero: xc' = 0 exactly (no rounding drift)
            return [f, vr, f + abs(h) * (f + h) / gamma, 1, (vm - vr) if h else ca.SX(0)]
        vrdot = f + (f - sliding_force(m, h)) / gamma if h else f
        return [f, vr, vrdot, 1, (vm - vr) if h else ca.SX(0)] + extra

    b.vector_field(rhs)

    # contact with the front (k2) and back (k3) constraints
    b.guard("k2", xr - g2)
    b.guard("k3", xr + g3)
    b.transition("k2", direction=+1, source={"contact": "NC"}, target={"contact": "Ck2"}, name="k2_on")
    b.transition("k2", direction=-1, source={"contact": "Ck2"}, target={"contact": "NC"}, name="k2_off")
    b.transition("k3", direction=-1, source={"contact": "NC"}, target={"contact": "Ck3"}, name="k3_on")
    b.transition("k3", direction=+1, source={"contact": "Ck3"}, target={"contact": "NC"}, name="k3_off")
    # capsule stops (velocity vc = vm - vr reaches 0; the reset removes rounding so vc == 0 exactly)
    b.guard("vc", vm - vr)
    b.transition("vc", direction=-1, source={"motion": "Vcp"}, target={"motion": "Vc0"}, reset={"vm": vr}, name="stop")
    b.transition("vc", direction=+1, source={"motion": "Vcn"}, target={"motion": "Vc0"}, reset={"vm": vr}, name="stop")
    # stuck capsule starts to slide when |Fi| exceeds the (static) friction limit
    if chosen:
        b.guard("slip_fwd", lambda m: fmc(m) + terms.static_limit(1))
        b.guard("slip_bwd", lambda m: fmc(m) - terms.static_limit(-1))
    else:
        b.guard("slip_fwd", lambda m: fmc(m) + 1)
        b.guard("slip_bwd", lambda m: fmc(m) - 1)
    b.transition("slip_fwd", direction=-1, source={"motion": "Vc0"}, target={"motion": "Vcp"}, name="slip_fwd")
    b.transition("slip_bwd", direction=+1, source={"motion": "Vc0"}, target={"motion": "Vcn"}, name="slip_bwd")
    b.domain({"motion": "Vc0"}, vm - vr, equality=True)
    # rectangular drive: on for s in [0, D T), off for s in [D T, T); s -> s - T at s = T
    b.guard("drive_off", s - D * Tt)
    b.guard("period", s - Tt)
    b.transition("drive_off", direction=+1, source={"drive": "ON"}, target={"drive": "OFF"},
                 reset=dict(terms.resets["drive_off"]) or None, name="drive_off")
    b.transition("period", direction=+1, source={"drive": "OFF"}, target={"drive": "ON"},
                 reset={"s": s - Tt, **terms.resets["drive_on"]}, name="drive_on")
    b.domain({"drive": "OFF"}, s - D * Tt)
    b.domain({"drive": "ON"}, s)
    b.poincare_section("drive_on")
    b.forcing_period(Tt)

    # physical outputs (SI)
    def contact_force(m):
        if not chosen:
            if m["contact"] == "Ck2":
                return Pf * kap2 * (xr - g2)
            if m["contact"] == "Ck3":
                return Pf * kap3 * (xr + g3)
            return ca.SX(0)
        cf = terms.contact(m)
        return Pf * cf if not isinstance(cf, (int, float)) else ca.SX(Pf * cf)

    def friction(m):
        h = H[m["motion"]]
        if not chosen:
            return Pf * fmc(m) if h == 0 else -h * Pf
        return Pf * fmc(m) if h == 0 else Pf * sliding_force(m, h)

    b.output("am", lambda m: fmc(m) * Pf / Mm, unit="m/s^2", display_unit="m/s^2")
    b.output("Fi", lambda m: fmc(m) * Pf, unit="N", display_unit="mN")
    b.output("Fc", contact_force, unit="N", display_unit="mN")
    b.output("Ff", friction, unit="N", display_unit="mN")
    b.output("fe", lambda m: ca.SX(1 if m["drive"] == "ON" else 0), unit="", display_unit="")
    system = b.build()

    coords = {
        "Xr": Coordinate("Xr", L * xr, "m", "mm", "shaft position relative to the capsule"),
        "Vr": Coordinate("Vr", V * vr, "m/s", "mm/s", "shaft velocity relative to the capsule"),
        "Vm": Coordinate("Vm", V * vm, "m/s", "mm/s", "shaft velocity"),
        "Vc": Coordinate("Vc", V * (vm - vr), "m/s", "mm/s", "capsule velocity"),
        "Xc": Coordinate("Xc", L * xc, "m", "mm", "capsule displacement"),
        "Xm": Coordinate("Xm", L * (xc + xr), "m", "mm", "shaft displacement"),
        "t": Coordinate("t", s / Om, "s", "ms", "time within the drive period (phase)"),
    }
    init = ["Xr", "Vr", "Vc", "Xc", "t"]
    for _, _, co in terms.extra_states:
        coords[co.name] = co
        init.append(co.name)
    sets = parameter_sets_from_toml(HERE / "parameters.toml", system)
    return Problem(
        system,
        name="capsule",
        parameter_sets=sets,
        set_label="surface",
        default_set="aluminium",
        time_unit=1 / Om,
        coordinates=coords,
        initial_coordinates=tuple(init),
        mode_tags=lambda mode: dict(zip(("contact", "motion", "drive"), mode.split("-"))),
        orbit_summary=_summary,
        plot_spec={"panels": [("coord", "Xc"), ("output", "am"), ("output", "fe")],
                   "shade": {"contact": {"Ck2": ("front contact (k2)", "tab:red"),
                                         "Ck3": ("back contact (k3)", "tab:blue")}},
                   "phase": ("Xr", "Vr"),
                   "phase_lines": [("x", G2, "front constraint G2", "tab:red"),
                                   ("x", -G3, "back constraint -G3", "tab:blue")],
                   "histories": ("Xc", "Xr"),
                   "diagram": ("Tc", "Vavg"),
                   # plot --regions progression: the direction the capsule moves in
                   "regions": {"progression": {"quantity": "Vavg", "positive": "forward", "negative": "backward",
                                               "zero": "none", "both": "both", "tol": 1e-3}}},
        summary_keys=("Vavg", "Tc"),
        user_parameters=("Pd", "T", "D"),
        options={"effects": [e.name for e in chosen], "effects_library": library,
                 "effect_objects": chosen},
        measurement=_measurement(library),
    )


# synth's default runs: six drive periods and duty cycles at Pd = 183.3 mN
DEFAULT_RUNS = [{"Pd": 0.1833, "T": T, "D": D} for T, D in ((0.06, 0.5), (0.09, 0.5), (0.12, 0.5), (0.08, 0.4),
                                                               (0.10, 0.3), (0.07, 0.6))]


def _drive_signal(u, p):
    """The solenoid drive fe at u seconds after switch-on (the Poincare section): on for D T."""
    import numpy as np

    return (np.mod(u, p["T"]) < p["D"] * p["T"]).astype(float)


def _rest(u, p):
    """The rig at rest at drive phase u (s): capsule still, shaft at Xr = 0 (the spring's rest
    length).  With the drive off and no gap G3 that is exactly on the back constraint, an
    equilibrium on a guard; the shaft then starts 1 um in front of it."""
    u = float(u % p["T"])
    if u < p["D"] * p["T"] or p["G3"] > 0:
        return {"t": u}
    return {"t": u, "Xr": 1e-6}


def _measurement(library):
    """What the rig records: the capsule displacement xc (LVDT), the shaft acceleration am
    (accelerometer) and the drive signal fe, at 1 kHz; each record's sidecar gives the surface
    and the conditions Pd, T (or f) and D."""
    from hybridcont.model.measurement import Channel, Drive, Impacts, Measurement, SweepQuantity

    inf = float("inf")
    return Measurement(
        channels=[
            Channel("xc", source="Xc", unit="m", display_unit="um", description="capsule displacement (LVDT)",
                    noise=1e-5, offset=2e-3, rate="Vavg", rate_unit="mm/s"),
            Channel("am", source="am", unit="m/s^2", description="shaft acceleration (accelerometer)",
                    noise=0.3, offset=0.2),
            Channel("fe", source="fe", unit="", description="drive signal", levels=(0, 1), in_error=False),
        ],
        conditions=("Pd", "T", "D"),
        set_key="surface",
        set_required=True,
        drive=Drive("fe", _drive_signal, rest=_rest, switch_window=0.005),
        sampling_hz=1000.0,
        duration=3.0,
        default_runs=DEFAULT_RUNS,
        fit_parameters=("mu", "k1", "k2", "k3", "c"),
        fit_bounds=0.25,
        effects=library,
        classes={"stick": {"motion": "Vc0"}, "slide_fwd": {"motion": "Vcp"}, "slide_bwd": {"motion": "Vcn"},
                 "no_contact": {"contact": "NC"}, "contact_k2": {"contact": "Ck2"}, "contact_k3": {"contact": "Ck3"},
                 "drive_on": {"drive": "ON"}, "drive_off": {"drive": "OFF"}},
        bins={"Vc": (0.0, 1e-9, 5e-3, 20e-3, 50e-3, inf)},
        groups={"sliding": (("slide_fwd", "slide_bwd"), "sliding phases: look at the friction law"),
                "contact": (("contact_k2", "contact_k3"), "contact phases: look at the contact model"),
                "after_switch": (("after_switch",), "right after the drive switches: look at the actuator")},
        amplifying_group="contact",
        families={"friction": "the friction law (sliding phases)", "contact": "the contact model",
                  "actuator": "the actuator (drive force)"},
        impacts=Impacts(events=("k2_on", "k3_on"), channel="am", sign={"k2_on": -1.0, "k3_on": 1.0},
                        classes=("contact_k2", "contact_k3"), window=(0.002, 0.006), max_shift=0.005),
        sweep=SweepQuantity(column="vavg", unit="m/s", monitor="Vavg", monitor_unit="mm/s"),
    )


def _summary(problem, steady, pvec):
    """Vavg (mm/s), total contact time Tc (ms) and impact counts of a periodic orbit."""
    import numpy as np

    sys_ = problem.system
    ix = sys_.state_index("xc")
    pv = sys_.param_dict(pvec)
    Pf = pv["mu"] * (pv["Mm"] + pv["Mc"]) * pv["grav"]
    Om = (pv["k1"] / pv["Mm"]) ** 0.5
    L = Pf / pv["k1"]
    vavg = (steady.z_end[ix] - steady.z_start[ix]) / steady.period * L * Om
    tc2 = sum(sg.duration for sg in steady.segments if sg.mode.startswith("Ck2")) / Om
    tc3 = sum(sg.duration for sg in steady.segments if sg.mode.startswith("Ck3")) / Om
    tstick = sum(sg.duration for sg in steady.segments if "-Vc0-" in sg.mode) / Om
    n2 = sum(1 for sg in steady.segments if sg.exit == "k2_on")
    n3 = sum(1 for sg in steady.segments if sg.exit == "k3_on")
    ixr = sys_.state_index("xr")
    xr = [sg.z0[ixr] for sg in steady.segments] + [sg.z1[ixr] for sg in steady.segments]
    kind = ("front and back contacts" if n2 and n3 else "front contacts only" if n2 else
            "back contacts only" if n3 else "no contact")
    motion = ("forward progression" if vavg > 1e-9 else "backward progression" if vavg < -1e-9 else "capsule stationary")
    return {
        "Vavg": vavg * 1e3,
        "Tc": (tc2 + tc3) * 1e3,
        "Tc_k2": tc2 * 1e3,
        "Tc_k3": tc3 * 1e3,
        "T_stick": tstick * 1e3,
        "front_impacts": n2,
        "back_impacts": n3,
        "Xr_max_segment_ends": float(np.max(xr) * L * 1e3) if xr else None,
        "description": f"{kind}, {motion}",
        "units": {"Vavg": "mm/s", "Tc": "ms", "Tc_k2": "ms", "Tc_k3": "ms", "T_stick": "ms",
                  "Xr_max_segment_ends": "mm"},
    }
