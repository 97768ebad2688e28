"""A harmonically forced oscillator in a symmetric clearance: soft stops on both sides.

    x'' + c x' + x + k2 (x - d - g)_+ + k2 (x - d + g)_- = A cos(2 pi s / T),   s' = 1,

with (y)_+ = max(y, 0), (y)_- = min(y, 0): a linear oscillator that meets a spring of stiffness k2
on either side of a gap of half-width g centred at d (the piecewise-linear "clearance" or "backlash" oscillator:
Shaw & Holmes, J. Sound Vib. 90 (1983), one-sided; Natsiavas, J. Sound Vib. 134 (1989) and
Kahraman & Singh, J. Sound Vib. 146 (1991), two-sided).  Three modes, every one affine in the state
(exact flows): ``free`` (|x - d| < g), ``right`` (x > d + g) and ``left`` (x < d - g).  The clock s is reset at
the Poincare section s = T.

Independent truths (d = 0; with d != 0 the two grazings separate: |d| + amplitude = g): inside the gap the orbit is the linear oscillator's,
x = Re(A e^{i w s} / (1 - w^2 + i c w)), w = 2 pi / T, symmetric under (x, s) -> (-x, s + T/2);
its amplitude reaches g, and it grazes BOTH stops at once, where

    (1 - w^2)^2 + (c w)^2 = (A / g)^2.

Beyond it the orbit has two contacts per period (right and left, by symmetry); in every mode the
flow is a linear oscillator (natural frequency 1 inside, sqrt(1 + k2) in contact), so each
segment has a closed-form solution.  Nondimensional; the names carry SI units for display only.
"""
import casadi as ca

from hybridcont import Coordinate, Parameter, Problem, SystemBuilder


def build_problem(**options):
    if options:
        from hybridcont.errors import InputError

        raise InputError(f"the clearance problem takes no options (got {', '.join(options)})")
    b = SystemBuilder("clearance", description="forced oscillator in a symmetric clearance (soft stops both sides)")
    x, v, s = b.states("x v s")
    c, k2, g, d, A, T = b.parameters(
        Parameter("c", 0.1, bounds=(0, None), strict=False, description="viscous damping"),
        Parameter("k2", 4.0, unit="N/m", bounds=(0, None), description="stiffness of the stops"),
        Parameter("g", 1.0, unit="m", bounds=(0, None), description="half-width of the gap"),
        Parameter("d", 0.0, unit="m", description="offset of the gap's centre (0: symmetric)"),
        Parameter("A", 0.3, unit="N", bounds=(0, None), strict=False, description="drive amplitude"),
        Parameter("T", 6.0, unit="s", bounds=(0, None), description="drive period"))
    force = A * ca.cos(2 * ca.pi * s / T)
    b.mode("free", [v, -c * v - x + force, 1])
    b.mode("right", [v, -c * v - x - k2 * (x - d - g) + force, 1])
    b.mode("left", [v, -c * v - x - k2 * (x - d + g) + force, 1])
    b.guard("right_stop", x - d - g)
    b.guard("left_stop", x - d + g)
    b.transition("right_stop", direction=+1, source="free", target="right", name="hit_right")
    b.transition("right_stop", direction=-1, source="right", target="free", name="leave_right")
    b.transition("left_stop", direction=-1, source="free", target="left", name="hit_left")
    b.transition("left_stop", direction=+1, source="left", target="free", name="leave_left")
    b.guard("period", s - T)
    for m in ("free", "right", "left"):
        b.transition("period", direction=+1, source=m, target=m, reset={"s": s - T})
    b.poincare_section("period")
    b.forcing_period(T)
    system = b.build()
    return Problem(system, time_unit=1.0,
                   coordinates={"x": Coordinate("x", x, unit="m"),
                                "v": Coordinate("v", v, unit="m/s"),
                                "s": Coordinate("s", s, unit="s", description="drive phase")},
                   initial_coordinates=("x", "v", "s"),
                   parameter_sets={"soft": {"k2": 4.0}, "stiff": {"k2": 50.0}})
