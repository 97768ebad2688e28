"""The harmonically forced linear oscillator with a rigid stop.

Worked example of Dankowicz & Schilder, "Recipes for Continuation" (SIAM 2013),
Example 15.2 (COCO's ``hspo`` demo ``impact``)::

    x1' = x2
    x2' = A cos(x3) - c x2 - k x1
    x3' = w

x1 is the position, x2 the velocity and x3 the forcing phase, kept in
[-pi, pi).  Two transitions leave the single mode ``free``:

* ``impact``: x1 reaches the stop d from below (guard x1 - d, direction +1);
  the velocity is reversed and scaled, x2 -> -e x2 (a non-identity reset);
* ``phase``: x3 reaches pi (guard x3 - pi, direction +1), x3 -> x3 - 2 pi.
  This is the Poincare section, and the forcing period is 2 pi / w.

A period-one impacting orbit has two segments (free flight from the phase
reset to the impact, free flight from the impact to the next phase reset); a
non-impacting orbit has one.  The mode is not affine (cos x3), so the
simulator takes its general (DOP853) path and the Floquet module integrates
the variational equation.

**Measurement model** (see the README, "Measurement model"): a rig with a displacement
sensor ``x`` (x1), a velocity sensor ``v`` (x2, a laser vibrometer) and the shaker's drive
voltage ``u`` = cos(x3), sampled at 20 samples per time unit; each record sets A and w.
**Effects library** (effects.py next to this file): a hardening spring, quadratic (air)
damping, an impact law whose restitution falls with the impact velocity, a phase lag of
the shaker force and a second harmonic in it.  ``build_problem(effects=[...])`` composes
them with this model; without effects it is exactly Example 15.2.

Reference values (``recipes`` set: k = 1, c = 0.1, w = 1, d = 1, e = 0.8):
the non-impacting orbit has amplitude A / sqrt((k - w^2)^2 + (c w)^2) = 10 A,
so it grazes the stop at A = 0.1 exactly; the grazing curve in (w, A) is
A = d sqrt((k - w^2)^2 + (c w)^2).  The impacting orbit continued from A = 1
downwards folds near A = 0.09997 and ends at the grazing orbit (post-impact
velocity zero, monitor ``v_post`` in monitors.py).
"""
from __future__ import annotations

from pathlib import Path

import casadi as ca

from hybridcont.model.problem import Coordinate, Problem, parameter_sets_from_toml
from hybridcont.model.system import Parameter, SystemBuilder

HERE = Path(__file__).resolve().parent


_EFFECTS_MODULE = None


def effects_library() -> dict:
    """The oscillator's effects library (name -> Effect), from effects.py next to this file."""
    global _EFFECTS_MODULE
    if _EFFECTS_MODULE is None:
        from hybridcont.model.effects import load_module

        _EFFECTS_MODULE = load_module(HERE / "effects.py", "hybridcont_impact_oscillator_effects")
    return dict(_EFFECTS_MODULE.LIBRARY)


class OscillatorTerms:
    """The pieces of the model that effects may change: ``x2' = forcing() - damping() -
    spring()`` and the impact reset ``x2 -> -restitution() * x2``.  Effects wrap these
    functions and add parameters with ``param(...)``."""

    def __init__(self, builder, z, p):
        self.b, self.z, self.p = builder, z, p
        x1, x2, x3 = z["x1"], z["x2"], z["x3"]
        self.spring = lambda: p["k"] * x1
        self.damping = lambda: p["c"] * x2
        self.forcing = lambda: p["A"] * ca.cos(x3)
        self.restitution = lambda: p["e"]

    def param(self, q):
        sym = self.b.parameters(q)
        self.p[q.name] = sym
        return sym


def build_problem(effects=(), **options):
    """The impact oscillator problem; ``effects``: names from :func:`effects_library` or Effect
    objects, composed with the base model (without effects: exactly Example 15.2)."""
    if options:
        from hybridcont.errors import InputError

        raise InputError(f"the impact_oscillator problem takes no options except effects (got {', '.join(options)})")
    from hybridcont.model.effects import resolve_effects

    library = effects_library()
    chosen = resolve_effects(effects, library)
    desc = "forced linear oscillator with a rigid stop (Recipes for Continuation, Example 15.2)"
    if chosen:
        desc += " + " + ", ".join(e.name for e in chosen)
    b = SystemBuilder("impact_oscillator", description=desc)
    x1, x2, x3 = b.states("x1 x2 x3")
    k, c, A, w, d, e = b.parameters(
        Parameter("k", 1.0, bounds=(0, None), description="spring stiffness"),
        Parameter("c", 0.1, bounds=(0, None), strict=False, description="viscous damping"),
        Parameter("A", 1.0, bounds=(0, None), description="forcing amplitude"),
        Parameter("w", 1.0, bounds=(0, None), description="forcing frequency"),
        Parameter("d", 1.0, description="position of the stop"),
        Parameter("e", 0.8, bounds=(0, 1), strict=False, description="coefficient of restitution"),
    )
    if not chosen:
        b.mode("free", [x2, A * ca.cos(x3) - c * x2 - k * x1, w])
        restitution = e
    else:
        terms = OscillatorTerms(b, {"x1": x1, "x2": x2, "x3": x3}, {"k": k, "c": c, "A": A, "w": w, "d": d, "e": e})
        for eff in chosen:
            for q in eff.parameters:
                terms.param(q)
            eff.apply(terms)
        b.mode("free", [x2, terms.forcing() - terms.damping() - terms.spring(), w])
        restitution = terms.restitution()
    b.guard("stop", x1 - d)
    b.guard("phase", x3 - ca.pi)
    b.transition("stop", direction=+1, source="free", target="free", reset={"x2": -restitution * x2}, name="impact")
    b.transition("phase", direction=+1, source="free", target="free", reset={"x3": x3 - 2 * ca.pi}, name="phase")
    b.poincare_section("phase")
    b.forcing_period(2 * ca.pi / w)
    system = b.build()

    coords = {
        "x1": Coordinate("x1", x1, description="position"),
        "x2": Coordinate("x2", x2, description="velocity"),
        "x3": Coordinate("x3", x3, description="forcing phase in [-pi, pi)"),
        "u": Coordinate("u", ca.cos(x3), description="drive signal cos(x3) (the shaker voltage, normalised)"),
    }
    sets = parameter_sets_from_toml(HERE / "parameters.toml", system)
    return Problem(
        system,
        name="impact_oscillator",
        parameter_sets=sets,
        set_label="parameter set",
        default_set="recipes",
        time_unit=1.0,
        coordinates=coords,
        initial_coordinates=("x1", "x2", "x3"),
        initial_defaults={"x3": -3.141592653589793},
        mode_tags=lambda mode: {"mode": mode},
        orbit_summary=_summary,
        user_parameters=("A", "w"),
        options={"effects": [eff.name for eff in chosen], "effects_library": library},
        measurement=_measurement(library),
    )


# the default runs of synth: six (A, w) on impacting period-one orbits
DEFAULT_RUNS = [{"A": A, "w": w} for A, w in ((0.6, 0.8), (1.0, 1.0), (0.8, 1.2), (1.5, 0.9), (0.4, 1.1),
                                            (1.2, 0.7))]


def _drive(u, p):
    """The drive voltage cos(x3) at u time units after the phase reset (x3 = -pi there)."""
    import numpy as np

    return -np.cos(p["w"] * np.asarray(u, float))


def _rest(u, p):
    """The oscillator at rest at x1 = 0 at drive phase u (x3 = -pi + w u, kept in [-pi, pi))."""
    import math

    ph = (-math.pi + p["w"] * u + math.pi) % (2 * math.pi) - math.pi
    return {"x1": 0.0, "x2": 0.0, "x3": ph}


def _measurement(library):
    """A displacement sensor x, a velocity sensor v and the drive voltage u (continuous: the
    phase is fitted by least squares), 20 samples per time unit, records of 100 time units
    (16 forcing periods at w = 1); each record sets A and w."""
    from hybridcont.model.measurement import Channel, Drive, Impacts, Measurement

    inf = float("inf")
    return Measurement(
        channels=[Channel("x", source="x1", description="displacement sensor", noise=0.005, offset=0.05),
                  Channel("v", source="x2", description="velocity sensor (laser vibrometer)", noise=0.01,
                          offset=0.02),
                  Channel("u", source="u", description="drive voltage (normalised)", in_error=False)],
        conditions=("A", "w"),
        set_key="set",
        drive=Drive("u", _drive, rest=_rest),
        sampling_hz=20.0,
        duration=100.0,
        default_runs=DEFAULT_RUNS,
        fit_parameters=("k", "c", "d", "e"),
        fit_bounds=0.25,
        effects=library,
        bins={"x2": (0.0, 0.5, 1.0, 2.0, inf), "x1": (0.0, 0.5, 0.9, inf)},
        families={"spring": "the spring law", "damping": "the damping law", "impact": "the impact law (restitution)",
                  "drive": "the shaker force (drive)"},
        impacts=Impacts(events=("impact",), channel="v", sign={"impact": -1.0}, window=(0.3, 0.6), max_shift=0.3,
                        step=0.02),
    )


def _summary(problem, steady, pvec):
    """Number of impacts, the impact velocities and the largest position of a periodic orbit."""
    import numpy as np

    sys_ = problem.system
    i1, i2 = sys_.state_index("x1"), sys_.state_index("x2")
    pv = sys_.param_dict(pvec)
    impacts = [sg for sg in steady.segments if sg.exit == "impact"]
    x1 = [sg.z0[i1] for sg in steady.segments] + [sg.z1[i1] for sg in steady.segments]
    return {
        "impacts": len(impacts),
        "v_post": [float(-pv["e"] * sg.z1[i2]) for sg in impacts],
        "x1_max_segment_ends": float(np.max(x1)) if x1 else None,
        "description": f"{len(impacts)} impact(s) per period" if impacts else "no impact",
        "units": {},
    }
