"""A block on a moving belt with Coulomb friction, driven by a harmonic force: stick-slip.

    x'' + c x' + x = A cos(2 pi t / T) + friction,

the belt moves at ``vb``.  Three modes: ``stick`` (the block moves with the belt, v = vb, an
equality constraint; it holds while the force it needs, |A cos - x - c v|, stays below the static
coefficient ``mus``), ``fwd`` (v < vb: kinetic friction ``muk`` pushes the block forward) and
``bwd`` (v > vb: friction pulls it back).  A slipping block sticks when its velocity reaches the
belt's (reset v -> vb); a block entering ``stick`` with the force already beyond ``mus`` slips on
at once (a zero-duration visit).  The drive's clock ``s`` is reset at the Poincare section.

Units are nondimensional (unit mass, unit stiffness); the names carry SI units for display only.
"""
import casadi as ca

from hybridcont import Coordinate, Parameter, Problem, SystemBuilder


def build_problem(**options):
    b = SystemBuilder("stick_slip", description="forced block on a moving belt (Coulomb friction)")
    x, v, s = b.states("x v s")
    c, mus, muk, vb, A, T = b.parameters(
        Parameter("c", 0.05, bounds=(0, None), description="viscous damping"),
        Parameter("mus", 1.0, bounds=(0, None), description="static friction limit"),
        Parameter("muk", 0.8, bounds=(0, None), description="kinetic friction"),
        Parameter("vb", 0.5, unit="m/s", description="belt velocity"),
        Parameter("A", 2.0, unit="N", description="drive amplitude"),
        Parameter("T", 7.0, unit="s", bounds=(0, None), description="drive period"))
    drive = A * ca.cos(2 * ca.pi * s / T) - x - c * v      # the force friction must balance
    b.mode("stick", [vb, 0 * v, 1])
    b.mode("fwd", [v, drive + muk, 1])
    b.mode("bwd", [v, drive - muk, 1])
    b.domain("stick", v - vb, equality=True)
    b.guard("release_up", drive - mus)
    b.guard("release_down", drive + mus)
    b.guard("rel", v - vb)
    b.transition("release_up", direction=+1, source="stick", target="bwd", name="slip_bwd")
    b.transition("release_down", direction=-1, source="stick", target="fwd", name="slip_fwd")
    b.transition("rel", direction=+1, source="fwd", target="stick", reset={"v": vb + 0 * v}, name="stick")
    b.transition("rel", direction=-1, source="bwd", target="stick", reset={"v": vb + 0 * v}, name="stick")
    b.guard("period", s - T)
    for m in ("stick", "fwd", "bwd"):
        b.transition("period", direction=+1, source=m, target=m, reset={"s": s - T})
    b.poincare_section("period")
    b.forcing_period(T)
    system = b.build()
    return Problem(system, time_unit=1.0,
                   coordinates={"x": Coordinate("x", x, unit="m"),
                                "v": Coordinate("v", v, unit="m/s"),
                                "s": Coordinate("s", s, unit="s", description="drive phase")},
                   initial_coordinates=("x", "v", "s"))
