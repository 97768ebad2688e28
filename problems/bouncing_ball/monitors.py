"""Monitor functions of the bouncing ball's periodic orbits.

- ``v_takeoff``: the velocity just after the first impact of the orbit (after the Poincare
  section); ``V1 = 2 w v_takeoff / g`` is the scaled velocity of Holmes' impact map.
- ``phi_impact``: the table phase at that impact (in [-pi, pi)).
- ``y_max``: the largest height at the collocation basis points.
- ``period`` is added by the BVP.
"""
import casadi as ca


def orbit_monitors(ctx):
    iv, ith, iy = ctx.index("v"), ctx.index("theta"), ctx.index("y")
    sig = ctx.bvp.signature
    zero = 0 * ctx.total_time
    impact = [i for i, sg in enumerate(sig) if sg.exit == "impact"]
    if impact:
        i = impact[0]
        j = (i + 1) % ctx.S
        v_up = ctx.start(j)[iv] + zero
        phi = ctx.end(i)[ith] + zero
    else:
        v_up, phi = zero, zero
    y_max = ca.mmax(ca.horzcat(*[ca.mmax(ctx.values(i)[iy, :]) for i in range(ctx.S)]))
    return {"v_takeoff": (v_up, ""), "phi_impact": (phi, ""), "y_max": (y_max, "")}
