"""Checks of computed periodic orbits against direct simulation, shared by the orbit tests."""
from __future__ import annotations

import numpy as np

from hybridcont import simulate


def stability_by_simulation(problem, points, periods, eps=1e-7):
    """For each ``(OrbitPoint, bvp)`` with a stored profile, away from special points and from
    multipliers near the unit circle: perturb the orbit's initial state (xr, vr, vm by ``eps``) and
    simulate ``periods`` forcing periods; a stable orbit is returned to within 1e-6, an unstable
    one is left by more than 1e-4 (asserted).  Returns the number of points checked per stability."""
    per = problem.system.periodic_mask
    checked = {True: 0, False: 0}
    for op, bvp in points:
        if op.U is None or op.label:
            continue
        mu = np.max(np.abs(op.multipliers))
        if abs(mu - 1) < 0.05:  # too close to a bifurcation to tell in a few hundred periods
            continue
        X0, _ = bvp.unpack(op.U)[0]
        z0 = X0[0].copy()
        zp = z0.copy()
        for name in ("xr", "vr", "vm"):
            zp[problem.system.state_index(name)] += eps  # a small perturbation at the section
        sim = simulate(problem.system, op.pvec, zp, periods=periods, mode0=bvp.signature[0].mode)
        dev = np.max(np.abs(sim.poincare_z[-1][per] - z0[per]))
        if op.stable:
            assert dev < 1e-6, (op.param, dev)
        else:
            assert dev > 1e-4, (op.param, dev)
        checked[op.stable] += 1
    return checked
