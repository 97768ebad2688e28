"""Monitor functions of the impact oscillator's periodic orbits.

``orbit_monitors(ctx)`` returns ``{name: (CasADi expression, display unit)}`` of
the BVP unknowns and the parameters (see :class:`hybridcont.orbits.bvp.MonitorContext`):

- ``v_post``: the velocity x2 just after the impact reset, i.e. at the start of
  the segment that follows the segment ending in ``impact``.  It equals
  ``-e x2(impact-)``: negative for a true impact, zero at grazing (the orbit
  touches the stop with zero velocity), positive for the virtual orbits beyond
  grazing (the trajectory would cross x1 = d from above).  An orbit without
  impact (one segment) has ``v_post = 0``: there is no impact velocity.  With
  several impacts per period the first one (after the Poincare section) counts.
- ``v_impact``: the velocity just before that impact, ``x2(impact-)`` (0 without impact).
- ``x1_max``: the largest position at the collocation basis points (a discrete
  approximation of the amplitude: exact to rounding for an impacting orbit, whose
  largest position is the stop d at the impact; within the collocation error
  otherwise).
- ``x1_start``, ``x2_start``: the state at the Poincare section (just after the
  phase reset, x3 = -pi), which for the non-impacting orbit with w = k = 1 is
  (0, -A / c) exactly.
- ``period`` is added by the BVP (2 pi / w for a period-one orbit).
"""
import casadi as ca


def orbit_monitors(ctx):
    i1, i2 = ctx.index("x1"), ctx.index("x2")
    sig = ctx.bvp.signature
    zero = 0 * ctx.total_time
    impact = [i for i, sg in enumerate(sig) if sg.exit == "impact"]
    if impact:
        i = impact[0]
        j = (i + 1) % ctx.S
        v_post = ctx.start(j)[i2] + zero
        v_imp = ctx.end(i)[i2] + zero
    else:
        v_post = zero
        v_imp = zero
    x1_max = ca.mmax(ca.horzcat(*[ca.mmax(ctx.values(i)[i1, :]) for i in range(ctx.S)]))
    return {
        "v_post": (v_post, ""),
        "v_impact": (v_imp, ""),
        "x1_max": (x1_max, ""),
        "x1_start": (ctx.start(0)[i1] + zero, ""),
        "x2_start": (ctx.start(0)[i2] + zero, ""),
    }
