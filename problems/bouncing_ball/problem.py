"""A ball bouncing on a sinusoidally vibrating table, in Holmes' high-bounce form.

P. J. Holmes, "The dynamics of repeated impacts with a sinusoidally vibrating table",
J. Sound Vib. 84(2) (1982) 173-189; J. Guckenheimer & P. Holmes, "Nonlinear Oscillations,
Dynamical Systems, and Bifurcations of Vector Fields" (Springer 1983), Section 2.4.  The table
moves so little that the impacts happen at a fixed height (y = 0) but with the table's velocity
A w cos(theta) at the impact::

    y' = v,   v' = -g,   theta' = w                       (flight)
    impact at y = 0 (y decreasing):  v -> -e v + (1 + e) A w cos(theta)
    phase reset at theta = pi:       theta -> theta - 2 pi  (the Poincare section)

Between impacts the flight is exact (a parabola of duration 2 v / g), so the impact map is
explicit: with phi the phase of an impact and V = 2 w v / g its scaled take-off velocity,

    phi' = phi + V,     V' = e V + gamma cos(phi'),     gamma = 2 w^2 (1 + e) A / g.

Its period-one orbits (one bounce per forcing period, V = 2 pi) have cos(phi) = 2 pi (1 - e) /
gamma and are stable between gamma = 2 pi (1 - e) (saddle-node) and the period doubling at
gamma^2 = (2 pi (1 - e))^2 + 4 (1 + e)^2; beyond it a period-doubling cascade leads to chaos
(Holmes 1982, Fig. 5; Guckenheimer & Holmes 1983, Fig. 2.4.4).  With the default set (g = 1,
w = 1, e = 0.5: gamma = 3 A) the first period doubling is at A = sqrt(pi^2 + 9) / 3 = 1.448;
tests/test_cascade.py checks it and the next two (from the explicit map) against the
continuation.
"""
from __future__ import annotations

from pathlib import Path

import casadi as ca

from hybridcont.model.problem import Coordinate, Problem, parameter_sets_from_toml
from hybridcont.model.system import Parameter, SystemBuilder

HERE = Path(__file__).resolve().parent


def build_problem(**options):
    """The bouncing-ball problem (no options)."""
    if options:
        from hybridcont.errors import InputError

        raise InputError(f"the bouncing_ball problem takes no options (got {', '.join(options)})")
    b = SystemBuilder("bouncing_ball", description="ball on a sinusoidally vibrating table, high-bounce "
                      "approximation (Holmes 1982)")
    y, v, th = b.states("y v theta")
    g, w, A, e = b.parameters(
        Parameter("g", 1.0, bounds=(0, None), description="gravity"),
        Parameter("w", 1.0, bounds=(0, None), description="table frequency"),
        Parameter("A", 1.2, bounds=(0, None), description="table amplitude"),
        Parameter("e", 0.5, bounds=(0, 1), strict=False, description="coefficient of restitution"),
    )
    b.mode("flight", [v, -g, w])
    b.guard("table", y)
    b.guard("phase", th - ca.pi)
    b.transition("table", direction=-1, source="flight", target="flight",
                 reset={"v": -e * v + (1 + e) * A * w * ca.cos(th)}, name="impact")
    b.transition("phase", direction=+1, source="flight", target="flight", reset={"theta": th - 2 * ca.pi},
                 name="phase")
    b.poincare_section("phase")
    b.forcing_period(2 * ca.pi / w)
    system = b.build()
    coords = {
        "y": Coordinate("y", y, description="height above the table's mean position"),
        "v": Coordinate("v", v, description="velocity"),
        "theta": Coordinate("theta", th, description="table phase in [-pi, pi)"),
    }
    return Problem(
        system,
        name="bouncing_ball",
        parameter_sets=parameter_sets_from_toml(HERE / "parameters.toml", system),
        set_label="parameter set",
        default_set="holmes",
        time_unit=1.0,
        coordinates=coords,
        initial_coordinates=("y", "v", "theta"),
        initial_defaults={"y": 4.804, "v": 0.5107, "theta": -3.141592653589793},  # on the period-one orbit at A = 1.2
        mode_tags=lambda mode: {"mode": mode},
        orbit_summary=_summary,
        user_parameters=("A", "e", "w"),
    )


def _summary(problem, steady, pvec):
    """Number of impacts and their take-off velocities."""
    sys_ = problem.system
    iv = sys_.state_index("v")
    impacts = [sg for sg in steady.segments if sg.exit == "impact"]
    return {
        "impacts": len(impacts),
        "v_takeoff": [float(sg2.z0[iv]) for sg, sg2 in zip(steady.segments, steady.segments[1:]) if sg.exit == "impact"],
        "description": f"{len(impacts)} impact(s) in {steady.k} forcing period(s)",
        "units": {},
    }
