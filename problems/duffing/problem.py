"""The harmonically forced Duffing oscillator (a smooth benchmark against AUTO-07p)::

    x1' = x2
    x2' = F cos(x3) - c x2 - k x1 - b x1^3
    x3' = w

x1 is the position, x2 the velocity and x3 the forcing phase, kept in [-pi, pi).
There is one mode, ``free``, and one transition, ``phase``: x3 reaches pi (guard
x3 - pi, direction +1), x3 -> x3 - 2 pi.  It is the Poincare section, and the
forcing period is 2 pi / w.  A period-one orbit is one segment from the section to
the section; the problem is smooth (no impacts), so the hybrid machinery reduces to
a plain periodic-orbit BVP of a forced system, which is what makes it a fair
side-by-side with AUTO-07p (see benchmarks/bench_duffing_auto.py).

Reference values (``benchmark`` set: c = 0.2, k = 1, b = 1, F = 2.5), from AUTO-07p
on the equivalent autonomous system with the forcing written as an appended
oscillator: the hardening resonance curve in w has folds at w = 3.3787224302 (the
large-amplitude orbit loses stability) and w = 2.0332952689; continued in (w, F),
the two fold curves meet at a cusp near (w, F) = (1.1873, 0.1647).
"""
from __future__ import annotations

from pathlib import Path

import casadi as ca

from hybridcont.model.problem import Coordinate, Problem, parameter_sets_from_toml
from hybridcont.model.system import Parameter, SystemBuilder

HERE = Path(__file__).resolve().parent


def build_problem(**options):
    """The forced Duffing oscillator (no options)."""
    if options:
        from hybridcont.errors import InputError

        raise InputError(f"the duffing problem takes no options (got {', '.join(options)})")
    b = SystemBuilder("duffing", description="harmonically forced Duffing oscillator x'' + c x' + k x + b x^3 = "
                      "F cos(w t)")
    x1, x2, x3 = b.states("x1 x2 x3")
    c, k, beta, F, w = b.parameters(
        Parameter("c", 0.2, bounds=(0, None), strict=False, description="viscous damping"),
        Parameter("k", 1.0, description="linear stiffness"),
        Parameter("b", 1.0, description="cubic stiffness"),
        Parameter("F", 2.5, bounds=(0, None), strict=False, description="forcing amplitude"),
        Parameter("w", 1.0, bounds=(0, None), description="forcing frequency"),
    )
    b.mode("free", [x2, F * ca.cos(x3) - c * x2 - k * x1 - beta * x1 ** 3, w])
    b.guard("phase", x3 - ca.pi)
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
        name="duffing",
        parameter_sets=sets,
        set_label="parameter set",
        default_set="benchmark",
        time_unit=1.0,
        coordinates=coords,
        initial_coordinates=("x1", "x2", "x3"),
        initial_defaults={"x3": -3.141592653589793},
        mode_tags=lambda mode: {"mode": mode},
        user_parameters=("F", "w"),
    )
