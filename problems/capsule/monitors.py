"""Monitor functions of the capsule's periodic orbits (named continuation parameters).

``orbit_monitors(ctx)`` returns ``{name: (CasADi expression, display unit)}`` of
the BVP unknowns (``ctx.start(i)``, ``ctx.end(i)``, ``ctx.T(i)``,
``ctx.values(i)``) and the parameters (``ctx.param(name)``), in display units:

- ``Vavg`` [mm/s]: average capsule velocity over the orbit's whole period;
- ``Tc`` [ms]: total time in contact with k2 or k3 over the orbit's period;
- ``Tc_k2``, ``Tc_k3`` [ms]; ``T_stick`` [ms]: total sticking time;
- ``Xr_max`` [mm]: the largest relative displacement at the basis points.
"""
import casadi as ca


def orbit_monitors(ctx):
    p = ctx.param
    Pf = p("mu") * (p("Mm") + p("Mc")) * p("grav")
    Om = ca.sqrt(p("k1") / p("Mm"))
    L = Pf / p("k1")
    ix = ctx.index("xc")
    ixr = ctx.index("xr")
    total = ctx.total_time
    vavg = (ctx.end(ctx.S - 1)[ix] - ctx.start(0)[ix]) / total * L * Om * 1e3
    tc2 = sum(ctx.T(i) for i, m in enumerate(ctx.modes) if m.startswith("Ck2")) / Om * 1e3
    tc3 = sum(ctx.T(i) for i, m in enumerate(ctx.modes) if m.startswith("Ck3")) / Om * 1e3
    stick = sum(ctx.T(i) for i, m in enumerate(ctx.modes) if "-Vc0-" in m) / Om * 1e3
    xr_max = ca.mmax(ca.horzcat(*[ca.mmax(ctx.values(i)[ixr, :]) for i in range(ctx.S)])) * L * 1e3
    zero = 0 * total
    return {
        "Vavg": (vavg, "mm/s"),
        "Tc": (tc2 + tc3 + zero, "ms"),
        "Tc_k2": (tc2 + zero, "ms"),
        "Tc_k3": (tc3 + zero, "ms"),
        "T_stick": (stick + zero, "ms"),
        "Xr_max": (xr_max, "mm"),
        "period": (total / Om * 1e3, "ms"),
    }
