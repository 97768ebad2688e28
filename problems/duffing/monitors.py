"""Monitor functions of the forced Duffing oscillator's periodic orbits.

``orbit_monitors(ctx)`` returns ``{name: (CasADi expression, display unit)}``
(see :class:`hybridcont.orbits.bvp.MonitorContext`):

- ``x1_start``, ``x2_start``: the state at the Poincare section (just after the
  phase reset, x3 = -pi, i.e. forcing phase 0 modulo 2 pi);
- ``x1_max``: the largest position at the collocation basis points (the
  amplitude, to within the collocation error);
- ``period`` is added by the BVP (2 pi / w for a period-one orbit).
"""
import casadi as ca


def orbit_monitors(ctx):
    i1, i2 = ctx.index("x1"), ctx.index("x2")
    zero = 0 * ctx.total_time
    x1_max = ca.mmax(ca.horzcat(*[ca.mmax(ctx.values(i)[i1, :]) for i in range(ctx.S)]))
    return {
        "x1_start": (ctx.start(0)[i1] + zero, ""),
        "x2_start": (ctx.start(0)[i2] + zero, ""),
        "x1_max": (x1_max, ""),
    }
