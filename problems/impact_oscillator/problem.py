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


def build_problem(**options):
    """The impact oscillator problem (no options)."""
    if options:
        from hybridcont.errors import InputError

        raise InputError(f"the impact_oscillator problem takes no options (got {', '.join(options)})")
    b = SystemBuilder("impact_oscillator", description="forced linear oscillator with a rigid stop "
                      "(Recipes for Continuation, Example 15.2)")
    x1, x2, x3 = b.states("x1 x2 x3")
    k, c, A, w, d, e = b.parameters(
        Parameter("k", 1.0, bounds=(0, None), description="spring stiffness"),
        Parameter("c", 0.1, bounds=(0, None), strict=False, description="viscous damping"),
        Parameter("A", 1.0, bounds=(0, None), description="forcing amplitude"),
        Parameter("w", 1.0, bounds=(0, None), description="forcing frequency"),
        Parameter("d", 1.0, description="position of the stop"),
        Parameter("e", 0.8, bounds=(0, 1), strict=False, description="coefficient of restitution"),
    )
    b.mode("free", [x2, A * ca.cos(x3) - c * x2 - k * x1, w])
    b.guard("stop", x1 - d)
    b.guard("phase", x3 - ca.pi)
    b.transition("stop", direction=+1, source="free", target="free", reset={"x2": -e * x2}, name="impact")
    b.transition("phase", direction=+1, source="free", target="free", reset={"x3": x3 - 2 * ca.pi}, name="phase")
    b.poincare_section("phase")
    b.forcing_period(2 * ca.pi / w)
    system = b.build()

    coords = {
        "x1": Coordinate("x1", x1, description="position"),
        "x2": Coordinate("x2", x2, description="velocity"),
        "x3": Coordinate("x3", x3, description="forcing phase in [-pi, pi)"),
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
        summary_keys=("impacts", "x1_max_segment_ends"),
        plot_spec={"phase_lines": [("x", d, "stop x1 = d", "tab:red")]},
        user_parameters=("A", "w"),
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
