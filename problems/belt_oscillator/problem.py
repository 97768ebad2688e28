"""Self-excited stick-slip: a block on a spring, dragged by a belt moving at speed vb (autonomous,
no forcing).

    x'' + c x' + x = f(vb - x'),   f(w) = m0 / (1 + a w)   (slip, v < vb; velocity weakening for a > 0),

stick (v = vb, an equality constraint) while the spring and damper force stays below the static
limit mus.  Two modes: ``stick`` (x' = vb) and ``slip``; the block sticks when its velocity comes
back to the belt's (reset v -> vb) and slips when x + c vb reaches mus.  The Poincare section is
the slip transition: the orbit's period is free (an autonomous limit cycle).  The classic
friction-oscillator model (Popp & Stelter, Phil. Trans. R. Soc. A 332 (1990); Leine, van Campen,
de Kraker & van den Steen, Nonlinear Dyn. 16 (1998): a belt-driven oscillator).

Independent truth (c = 0, a = 0: constant kinetic friction m0): the slip phase is a circle about
(x, v) = (m0, 0) from (mus, vb) clockwise to (2 m0 - mus, vb), the stick phase runs back at speed vb,
so with delta = mus - m0 > 0 the period is exactly

    P = pi + 2 atan(vb / delta) + 2 delta / vb.

Nondimensional; the names carry SI units for display only.
"""
import casadi as ca

from hybridcont import Coordinate, Parameter, Problem, SystemBuilder


def build_problem(**options):
    if options:
        from hybridcont.errors import InputError

        raise InputError(f"the belt_oscillator problem takes no options (got {', '.join(options)})")
    b = SystemBuilder("belt_oscillator", description="self-excited stick-slip of a block on a moving belt")
    x, v = b.states("x v")
    c, mus, m0, a, vb = b.parameters(
        Parameter("c", 0.0, bounds=(0, None), strict=False, description="viscous damping"),
        Parameter("mus", 1.5, unit="N", bounds=(0, None), description="static friction limit"),
        Parameter("m0", 1.0, unit="N", bounds=(0, None), description="kinetic friction at zero slip speed"),
        Parameter("a", 0.0, unit="s/m", bounds=(0, None), strict=False,
                  description="velocity weakening of the kinetic friction"),
        Parameter("vb", 0.5, unit="m/s", bounds=(0, None), description="belt speed"))
    friction = m0 / (1 + a * (vb - v))
    b.mode("stick", [vb, 0 * v])
    b.mode("slip", [v, -x - c * v + friction])
    b.domain("stick", v - vb, equality=True)
    b.guard("release", x + c * vb - mus)
    b.guard("rel", v - vb)
    b.transition("release", direction=+1, source="stick", target="slip", name="slip")
    b.transition("rel", direction=+1, source="slip", target="stick", reset={"v": vb + 0 * v}, name="stick")
    b.poincare_section("slip")
    system = b.build()
    return Problem(system, time_unit=1.0,
                   coordinates={"x": Coordinate("x", x, unit="m"), "v": Coordinate("v", v, unit="m/s")},
                   initial_coordinates=("x", "v"))
