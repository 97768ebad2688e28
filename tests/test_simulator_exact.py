"""The event-driven simulator against independent truths.

Every check here compares the library with something computed independently
in this file with plain numpy/scipy: closed-form solutions, scipy
``solve_ivp`` integrations of right-hand sides written out here from the
dimensional equations of the capsule (Mm Xm'' = Fi, Mc Xc'' = -Fi + Ff,
Coulomb friction), an event-driven simulation in SI units with its own mode
logic, and bracketing + bisection of guards on dense output.
"""
import math
import threading
import time

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from hybridcont import Parameter, SimulationOptions, SystemBuilder, ZenoError, load_problem, simulate
from hybridcont.simulation.simulator import flow_exact

import reference_problems as rp

CAPSULE = "/work/main/problems/capsule"


# --------------------------------------------------------------------------
# fixtures and independent model of the capsule
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def P():
    return load_problem(CAPSULE)


def alu_values(P, **over):
    o = {"T": "72.2ms"}
    o.update(over)
    return P.parameter_values("aluminium", o)


class Groups:
    """Nondimensional groups computed here from the SI values (shared model, section 'Nondimensional form')."""

    def __init__(self, v):
        self.v = v
        self.Mm, self.Mc = v["Mm"], v["Mc"]
        self.Pf = v["mu"] * (v["Mm"] + v["Mc"]) * v["grav"]
        self.Om = math.sqrt(v["k1"] / v["Mm"])
        self.L = self.Pf / v["k1"]
        self.gamma = v["Mc"] / v["Mm"]
        self.xi = v["c"] / (2 * v["Mm"] * self.Om)
        self.a = v["Pd"] / self.Pf
        self.g1, self.g2, self.g3 = v["G1"] / self.L, v["G2"] / self.L, v["G3"] / self.L
        self.k2, self.k3 = v["k2"] / v["k1"], v["k3"] / v["k1"]
        self.Tt = self.Om * v["T"]
        self.D = v["D"]

    # dimensional interaction force Fi (SI) in a given contact/drive configuration
    def Fi(self, contact, on, Xr, Vr):
        v = self.v
        F = (v["Pd"] if on else 0.0) - v["k1"] * (Xr + v["G1"]) - v["c"] * Vr
        if contact == "Ck2":
            F -= v["k2"] * (Xr - v["G2"])
        if contact == "Ck3":
            F -= v["k3"] * (Xr + v["G3"])
        return F

    def fmc(self, mode, z):
        c, _, d = mode.split("-")
        vm, xr, vr = z[0], z[1], z[2]
        f = self.a * (d == "ON") - (xr + self.g1) - 2 * self.xi * vr
        if c == "Ck2":
            f -= self.k2 * (xr - self.g2)
        if c == "Ck3":
            f -= self.k3 * (xr + self.g3)
        return f

    def rhs(self, mode, z):
        """Nondimensional rhs derived here: vm' = f, gamma vc' = -f + ff with ff = Ff/Pf."""
        motion = mode.split("-")[1]
        f = self.fmc(mode, z)
        ff = f if motion == "Vc0" else (-1.0 if motion == "Vcp" else 1.0)
        dvm = f
        dvc = (-f + ff) / self.gamma
        # stuck: Vc = 0 and Xc' = Vc = 0 (the sticking mode holds the capsule)
        dxc = 0.0 if motion == "Vc0" else z[0] - z[2]
        return np.array([dvm, z[2], dvm - dvc, 1.0, dxc])

    def guards(self, mode):
        """Exit guards of a capsule mode written from the model text: list of (exit name, phi(z), direction)."""
        c, m, d = mode.split("-")
        out = []
        if c == "NC":
            out += [("k2_on", lambda z: z[1] - self.g2, +1), ("k3_on", lambda z: z[1] + self.g3, -1)]
        elif c == "Ck2":
            out += [("k2_off", lambda z: z[1] - self.g2, -1)]
        else:
            out += [("k3_off", lambda z: z[1] + self.g3, +1)]
        if m == "Vc0":
            out += [("slip_fwd", lambda z: self.fmc(mode, z) + 1, -1), ("slip_bwd", lambda z: self.fmc(mode, z) - 1, +1)]
        else:
            out += [("stop", lambda z: z[0] - z[2], -1 if m == "Vcp" else +1)]
        if d == "ON":
            out += [("drive_off", lambda z: z[3] - self.D * self.Tt, +1)]
        else:
            out += [("drive_on", lambda z: z[3] - self.Tt, +1)]
        return out

    def state_in_mode(self, mode, rng):
        """A state strictly inside the domain of ``mode``."""
        c, m, d = mode.split("-")
        if c == "NC":
            xr = rng.uniform(0.1, 0.9) * self.g2
        elif c == "Ck2":
            xr = self.g2 + rng.uniform(0.002, 0.01)
        else:
            xr = -self.g3 - rng.uniform(0.002, 0.01)
        s = (rng.uniform(0.1, 0.9) * self.D if d == "ON" else self.D + rng.uniform(0.1, 0.9) * (1 - self.D)) * self.Tt
        xc = rng.uniform(-1, 1)
        if m == "Vc0":
            target = rng.uniform(-0.8, 0.8)
            z = np.array([0.0, xr, 0.0, s, xc])
            f0 = self.fmc(mode, z)  # with vr = 0
            vr = (f0 - target) / (2 * self.xi)
            return np.array([vr, xr, vr, s, xc])
        vr = rng.uniform(-1, 1)
        vc = rng.uniform(0.05, 0.5) * (1 if m == "Vcp" else -1)
        return np.array([vr + vc, xr, vr, s, xc])


def ivp(fun, z0, t1, rtol=1e-12, atol=1e-14, method="DOP853"):
    return solve_ivp(fun, (0.0, t1), np.asarray(z0, float), method=method, rtol=rtol, atol=atol, dense_output=True)


def first_event(sol, guards, t1, z0, dt=1e-3):
    """First root of the guards on the dense output ``sol`` in (0, t1]: bracket on a fine grid, then bisect.

    Guards that vanish at t = 0 (the one just crossed) are deflated there."""
    n = max(400, int(math.ceil(t1 / dt)))
    ts = np.linspace(0.0, t1, n + 1)
    Z = sol.sol(ts)
    best = None
    for name, g, direc in guards:
        phi = direc * np.asarray(g(Z), float) * np.ones(n + 1)  # guards are written to work on columns too
        if abs(g(z0)) < 1e-12:
            phi[0] = -np.inf
        hit = np.nonzero((phi[:-1] < 0) & (phi[1:] >= 0))[0]
        if hit.size == 0:
            continue
        j = hit[0]
        fn = lambda t: direc * g(sol.sol(t))
        tr = ts[j + 1] if fn(ts[j + 1]) == 0 else brentq(fn, ts[j] if j > 0 else 1e-300, ts[j + 1], xtol=1e-15, rtol=1e-15)
        if best is None or tr < best[0]:
            best = (tr, name)
    return best


def rel_err(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


# --------------------------------------------------------------------------
# exact flows in every capsule mode
# --------------------------------------------------------------------------
def test_affine_data_match_independent_rhs(P):
    """A z + b of every mode equals the rhs derived here from the dimensional equations."""
    vals = alu_values(P)
    pv = P.pvec(vals)
    q = Groups(vals)
    rng = np.random.default_rng(1)
    for mode in P.system.mode_names:
        A, b, C, d = P.system.affine_numeric(mode, pv)
        f = P.system.rhs_function(mode)
        for _ in range(5):
            z = rng.normal(size=5)
            mine = q.rhs(mode, z)
            assert rel_err(A @ z + b, mine) < 1e-13, mode
            assert rel_err(np.array(f(z, pv)).ravel(), mine) < 1e-13, mode
            g = C @ z + d
            ex = P.system.modes[mode].exits
            mine_g = {nm: gf(z) for nm, gf, _ in q.guards(mode)}
            assert {e.name for e in ex} == set(mine_g), mode
            for e, gv in zip(ex, g):
                assert abs(gv - mine_g[e.name]) < 1e-12 * (1 + abs(gv)), (mode, e.name)
                assert e.direction == {nm: dr for nm, _, dr in q.guards(mode)}[e.name], (mode, e.name)


@pytest.mark.parametrize("surface,n_states", [
    ("aluminium", 1), ("intestine", 1),
    pytest.param("aluminium", 4, marks=pytest.mark.slow), pytest.param("intestine", 4, marks=pytest.mark.slow)])
def test_exact_flow_every_mode_against_solve_ivp(P, surface, n_states):
    """flow_exact, the simulator's Taylor-grid flow (segment end state) and SimulationResult.sample
    against DOP853 integrations of the CasADi rhs, in all 18 modes; the first event of each mode
    against bracketing/bisection on the independent dense output."""
    vals = alu_values(P) if surface == "aluminium" else P.parameter_values("intestine", {"Pd": "275.8mN", "f": "18.5Hz"})
    pv = P.pvec(vals)
    q = Groups(vals)
    S = P.system
    rng = np.random.default_rng(7 + n_states)
    t_span = 1.0
    ts = np.linspace(0, t_span, 5)
    for mode in S.mode_names:
        A, b, _, _ = S.affine_numeric(mode, pv)
        f = S.rhs_function(mode)
        pvdm = ca.DM(pv)
        for _ in range(n_states):
            z0 = q.state_in_mode(mode, rng)
            assert S.infer_mode(z0, pv) == mode
            ref = ivp(lambda t, z: np.array(f(z, pvdm)).ravel(), z0, t_span)
            assert ref.success
            Zref = ref.sol(ts).T
            assert rel_err(flow_exact(A, b, z0, ts), Zref) < 1e-9, mode
            # the simulator in this mode until its first event
            r = simulate(S, pv, z0, t_end=t_span, mode0=mode)
            seg = r.segments[0]
            assert seg.mode == mode and seg.t0 == 0.0 and seg.t1 > 0
            assert rel_err(seg.z1, ref.sol(seg.t1)) < 1e-9, mode
            tin = np.linspace(0, seg.t1, 4)
            Zs, modes = r.sample(tin[:-1])
            assert all(m == mode for m in modes)
            assert rel_err(Zs, ref.sol(tin[:-1]).T) < 1e-9, mode
            mine = first_event(ivp(lambda t, z: q.rhs(mode, z), z0, t_span), q.guards(mode), t_span, z0)
            if mine is None:
                assert seg.exit is None and seg.t1 == pytest.approx(t_span, abs=1e-15), mode
            else:
                assert seg.exit == mine[1], mode
                assert abs(seg.t1 - mine[0]) < 1e-9, (mode, seg.t1, mine)


# --------------------------------------------------------------------------
# event times in a capsule run
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def alu_run(P):
    vals = alu_values(P)
    pv = P.pvec(vals)
    z0 = P.initial_state({"Xr": "1mm"}, pv)
    r = simulate(P.system, pv, z0, periods=15)
    return vals, pv, r


def test_event_times_first_100_events(alu_run):
    """Every one of the first 100 events: re-integrate the segment from its start state with an
    independent rhs (rtol 1e-12) and locate the first guard root by bracketing and bisection."""
    vals, pv, r = alu_run
    q = Groups(vals)
    segs = [s for s in r.segments if s.exit is not None][:100]
    assert len(segs) == 100
    worst = 0.0
    for sg in segs:
        if sg.duration == 0.0:
            # an immediate transition: the exit's guard must be at zero or beyond at the start state
            g = {nm: (gf, dr) for nm, gf, dr in q.guards(sg.mode)}[sg.exit]
            assert g[1] * g[0](sg.z0) > -1e-12
            continue
        span = 1.2 * sg.duration + 0.05
        sol = ivp(lambda t, z: q.rhs(sg.mode, z), sg.z0, span)
        ev = first_event(sol, q.guards(sg.mode), span, sg.z0, dt=min(1e-3, sg.duration / 50))
        assert ev is not None, sg
        assert ev[1] == sg.exit, (sg.mode, sg.t0, ev, sg.exit)
        worst = max(worst, abs(ev[0] - sg.duration))
        assert rel_err(sg.z1, sol.sol(sg.duration)) < 1e-9
    assert worst < 1e-9, worst
    # the run visits contacts on both sides, sticking and sliding both ways
    exits = {s.exit for s in segs}
    assert {"k2_on", "k2_off", "k3_on", "k3_off", "stop", "slip_fwd", "slip_bwd", "drive_on", "drive_off"} <= exits


def test_stick_condition_exact_while_stuck(alu_run):
    vals, pv, r = alu_run
    n = 0
    for k, sg in enumerate(r.segments):
        if "-Vc0-" not in sg.mode:
            continue
        assert sg.z0[0] - sg.z0[2] == 0.0 or abs(sg.z0[0] - sg.z0[2]) < 1e-14
        assert abs(sg.z1[0] - sg.z1[2]) < 1e-14
        if sg.duration > 0:
            ts = np.linspace(sg.t0, sg.t1, 12)[1:-1]
            Z, modes = r.sample(ts)
            assert np.all(modes == sg.mode)
            assert np.max(np.abs(Z[:, 0] - Z[:, 2])) < 1e-14
            assert np.max(np.abs(Z[:, 4] - sg.z0[4])) < 1e-14  # capsule does not move
            n += 1
    assert n > 20


def test_momentum_changes_only_by_friction_impulse(alu_run):
    """Mm Vm' + Mc Vc' = Ff, so d/dtau (vm + gamma vc) = Ff/Pf = -H while sliding."""
    vals, pv, r = alu_run
    q = Groups(vals)
    n = 0
    for sg in r.segments:
        motion = sg.mode.split("-")[1]
        if motion == "Vc0" or sg.duration == 0:
            continue
        H = 1 if motion == "Vcp" else -1
        m0 = sg.z0[0] + q.gamma * (sg.z0[0] - sg.z0[2])
        m1 = sg.z1[0] + q.gamma * (sg.z1[0] - sg.z1[2])
        assert abs((m1 - m0) - (-H * sg.duration)) < 1e-10, sg
        # and the sliding direction is consistent with the sign of vc inside the segment
        Z, _ = r.sample(np.linspace(sg.t0, sg.t1, 7)[1:-1])
        assert np.all(H * (Z[:, 0] - Z[:, 2]) > 0)
        n += 1
    assert n > 20


# --------------------------------------------------------------------------
# sign conventions against the dimensional equations
# --------------------------------------------------------------------------
@pytest.mark.parametrize("surface", ["aluminium", "intestine"])
def test_sign_conventions_against_dimensional_equations(P, surface):
    vals = alu_values(P) if surface == "aluminium" else P.parameter_values("intestine")
    pv = P.pvec(vals)
    q = Groups(vals)
    S = P.system
    Mm, Mc, Pf, Om, L = q.Mm, q.Mc, q.Pf, q.Om, q.L
    V, Acc = L * Om, L * Om**2
    rng = np.random.default_rng(3)
    for mode in S.mode_names:
        contact, motion, drive = mode.split("-")
        f = S.rhs_function(mode)
        out = S.output_function(mode)
        for _ in range(4):
            # dimensional state
            Xr = rng.uniform(-2e-3, 6e-3)
            Xc = rng.uniform(-0.05, 0.05)
            Vm = rng.uniform(-0.3, 0.3)
            Vc = 0.0 if motion == "Vc0" else rng.uniform(0.0, 0.1) * (1 if motion == "Vcp" else -1)
            t = rng.uniform(0, vals["T"])
            Vr = Vm - Vc
            Fi = q.Fi(contact, drive == "ON", Xr, Vr)
            Ff = Fi if motion == "Vc0" else -np.sign(Vc) * Pf
            dVm = Fi / Mm
            dVc = (-Fi + Ff) / Mc
            # map to the nondimensional state and compare derivatives d/dtau = (1/Om) d/dt
            z = np.array([Vm / V, Xr / L, Vr / V, Om * t, Xc / L])
            zdot = np.array(f(z, pv)).ravel()
            want = np.array([dVm / Acc, Vr / V, (dVm - dVc) / Acc, 1.0, Vc / V])
            assert rel_err(zdot, want) < 1e-12, mode
            # outputs in SI
            o = dict(zip(S.output_names, np.array(out(z, pv)).ravel()))
            Fc = {"NC": 0.0, "Ck2": vals["k2"] * (Xr - vals["G2"]), "Ck3": vals["k3"] * (Xr + vals["G3"])}[contact]
            assert o["Fi"] == pytest.approx(Fi, rel=1e-12, abs=1e-15)
            assert o["Ff"] == pytest.approx(Ff, rel=1e-12, abs=1e-15)
            assert o["Fc"] == pytest.approx(Fc, rel=1e-12, abs=1e-15)
            assert o["am"] == pytest.approx(dVm, rel=1e-12, abs=1e-12)
            assert o["fe"] == (1.0 if drive == "ON" else 0.0)
    # at rest with |Fi| > Pf the capsule slides in the direction of -Fi (the force it feels)
    for sign in (+1, -1):
        Fi_target = sign * 1.3 * Pf
        Xr = 1e-3
        Vr = ((vals["Pd"] - vals["k1"] * Xr) - Fi_target) / vals["c"]
        z = np.array([Vr / V, Xr / L, Vr / V, 0.3, 0.0])
        md = S.infer_mode(z, pv)
        assert md.split("-")[1] == ("Vcn" if sign > 0 else "Vcp")
        vc_dot = (np.array(S.rhs_function(md)(z, pv)).ravel()[0] - np.array(S.rhs_function(md)(z, pv)).ravel()[2])
        assert np.sign(vc_dot) == np.sign(-Fi_target)


# --------------------------------------------------------------------------
# an independent dimensional simulation (SI units, own mode logic)
# --------------------------------------------------------------------------
def dimensional_simulation(vals, Xr0, Vr0, t_end, Xc0=0.0, Vc0=0.0, t0=0.0, rtol=1e-12):
    """Event-driven solve_ivp in SI units.  State Y = (Xm, Vm, Xc, Vc); drive on for t mod T < D T.

    Returns (events, pieces): events = [(t, name)], pieces = [(t_a, t_b, dense, contact, H)]."""
    T, D = vals["T"], vals["D"]
    Mm, Mc = vals["Mm"], vals["Mc"]
    Pf = vals["mu"] * (Mm + Mc) * vals["grav"]
    q = Groups(vals)
    atol = np.array([1e-17, 1e-15, 1e-17, 1e-15])

    def drive_on(t):
        ph = t - T * math.floor(t / T + 1e-12)
        return ph < D * T * (1 - 1e-12)

    def forces(Y, contact, on, H):
        Xr, Vr = Y[0] - Y[2], Y[1] - Y[3]
        Fi = q.Fi(contact, on, Xr, Vr)
        Ff = Fi if H == 0 else -H * Pf
        return Fi, Ff

    events, pieces = [], []
    Y = np.array([Xc0 + Xr0, Vc0 + Vr0, Xc0, Vc0], float)
    t = t0
    Xr = Y[0] - Y[2]
    contact = "Ck2" if Xr > vals["G2"] else ("Ck3" if Xr < -vals["G3"] else "NC")
    H = 0 if Vc0 == 0 else int(np.sign(Vc0))

    def check_stick(Y, on):
        Fi, _ = forces(Y, contact, on, 0)
        return 0 if abs(Fi) <= Pf else (1 if Fi < 0 else -1)

    if H == 0:
        H = check_stick(Y, drive_on(t))
    n_iter = 0
    while t < t_end * (1 - 1e-15):
        # next drive switch
        n = math.floor(t / T + 1e-12)
        cands = [n * T + D * T, (n + 1) * T]
        t_sw = min(c for c in cands if c > t * (1 + 1e-14) + 1e-300)
        t_b = min(t_sw, t_end)
        on = drive_on(0.5 * (t + t_b))

        def rhs(tt, Y, contact=contact, on=on, H=H):
            Fi, Ff = forces(Y, contact, on, H)
            dVm = Fi / Mm
            dVc = 0.0 if H == 0 else (-Fi + Ff) / Mc
            return [Y[1], dVm, Y[3] if H != 0 else 0.0, dVc]

        evs, names = [], []

        def mk(fun, direction, name):
            fun.terminal = True
            fun.direction = direction
            evs.append(fun)
            names.append(name)

        G2, G3 = vals["G2"], vals["G3"]
        if contact == "NC":
            mk(lambda tt, Y: (Y[0] - Y[2]) - G2, +1, "k2_on")
            mk(lambda tt, Y: (Y[0] - Y[2]) + G3, -1, "k3_on")
        elif contact == "Ck2":
            mk(lambda tt, Y: (Y[0] - Y[2]) - G2, -1, "k2_off")
        else:
            mk(lambda tt, Y: (Y[0] - Y[2]) + G3, +1, "k3_off")
        if H == 0:
            mk(lambda tt, Y, c=contact, o=on: forces(Y, c, o, 0)[0] + Pf, -1, "slip_fwd")
            mk(lambda tt, Y, c=contact, o=on: forces(Y, c, o, 0)[0] - Pf, +1, "slip_bwd")
        else:
            mk(lambda tt, Y: Y[3], -H, "stop")
        # a first step of reasonable size: a guard that starts at zero (the one just crossed, or
        # vc = 0 at the onset of sliding) must not be seen as crossed again by a step of length ~0
        sol = solve_ivp(rhs, (t, t_b), Y, method="DOP853", rtol=rtol, atol=atol, events=evs, dense_output=True,
                        first_step=min(1e-7, 0.5 * (t_b - t)))
        assert sol.success
        n_iter += 1
        assert n_iter < 100 * (t_end - t0) / T + 100, "reference simulation does not advance"
        hit = [(sol.t_events[i][0], i) for i in range(len(evs)) if len(sol.t_events[i])]
        if hit:
            te, i = min(hit)
            Y = sol.sol(te)
            pieces.append((t, te, sol.sol, contact, H))
            t = te
            nm = names[i]
            events.append((t, nm))
            if nm == "k2_on":
                contact = "Ck2"
            elif nm == "k3_on":
                contact = "Ck3"
            elif nm in ("k2_off", "k3_off"):
                contact = "NC"
            elif nm == "slip_fwd":
                H = 1
            elif nm == "slip_bwd":
                H = -1
            elif nm == "stop":
                Y[3] = 0.0
                H = check_stick(Y, on)
                if H != 0:
                    events.append((t, "slip_fwd" if H > 0 else "slip_bwd"))
        else:
            Y = sol.y[:, -1]
            pieces.append((t, t_b, sol.sol, contact, H))
            t = t_b
            if t_b == t_sw:
                events.append((t, "drive_off" if on else "drive_on"))
                if H == 0:
                    H = check_stick(Y, not on)
                    if H != 0:
                        events.append((t, "slip_fwd" if H > 0 else "slip_bwd"))
    return events, pieces


def eval_pieces(pieces, ts):
    out = np.empty((len(ts), 4))
    starts = np.array([p[0] for p in pieces])
    idx = np.clip(np.searchsorted(starts, ts, side="right") - 1, 0, len(pieces) - 1)
    for k in np.unique(idx):
        sel = idx == k
        out[sel] = pieces[k][2](ts[sel]).T
    return out


@pytest.mark.parametrize("case", ["aluminium", "intestine"])
def test_nondimensional_model_reproduces_dimensional_simulation(P, case):
    if case == "aluminium":
        vals = alu_values(P)
    else:
        vals = P.parameter_values("intestine", {"Pd": "275.8mN", "f": "18.5Hz", "D": 0.5})
    pv = P.pvec(vals)
    q = Groups(vals)
    n_per = 6
    t_end = n_per * vals["T"]
    events, pieces = dimensional_simulation(vals, 1e-3, 0.0, t_end)
    z0 = P.initial_state({"Xr": "1mm"}, pv)
    r = simulate(P.system, pv, z0, periods=n_per)
    # event sequences (names and times in seconds)
    lib = [(t / q.Om, nm) for (t, _, nm, _) in r.events]
    assert [nm for _, nm in lib] == [nm for _, nm in events]
    dt = max(abs(a[0] - b[0]) for a, b in zip(lib, events))
    assert dt < 1e-9 * vals["T"], dt
    # trajectories: capsule displacement and relative shaft position
    ts = np.linspace(0, t_end, 3001)
    Y = eval_pieces(pieces, ts)
    Z, _ = r.sample(ts * q.Om)
    Xc_lib, Xr_lib = q.L * Z[:, 4], q.L * Z[:, 1]
    Xc_me, Xr_me = Y[:, 2], Y[:, 0] - Y[:, 2]
    assert np.max(np.abs(Xc_lib - Xc_me)) < 1e-6 * np.max(np.abs(Xc_me))
    assert np.max(np.abs(Xr_lib - Xr_me)) < 1e-6 * np.max(np.abs(Xr_me))
    assert np.max(np.abs(Xc_me)) > 1e-5  # the capsule does move in both cases


# --------------------------------------------------------------------------
# grazing between samples
# --------------------------------------------------------------------------
@pytest.mark.parametrize("eps", [1e-6, 1e-10])
def test_grazing_tangency_not_missed(eps):
    th = 1 - eps
    S = rp.threshold_oscillator(th)
    r = simulate(S, S.param_vector(), [0.0, 1.0], t_end=3.0)
    t_up = math.pi / 2 - math.acos(th)
    t_down = math.pi / 2 + math.acos(th)
    assert [e[2] for e in r.events] == ["up", "down"]
    assert abs(r.events[0][0] - t_up) < 1e-9
    assert abs(r.events[1][0] - t_down) < 1e-9


@pytest.mark.parametrize("eps", [1e-6, 1e-10])
def test_no_event_just_above_amplitude(eps):
    S = rp.threshold_oscillator(1 + eps)
    r = simulate(S, S.param_vector(), [0.0, 1.0], t_end=20.0)
    assert r.events == []
    assert r.mode_final == "below"
    assert r.z_final[0] == pytest.approx(math.sin(20.0), abs=1e-12)


@pytest.mark.parametrize("eps", [1e-6, 1e-10])
def test_grazing_tangency_general_path(eps):
    th = 1 - eps
    S = rp.threshold_oscillator(th, affine=False)
    r = simulate(S, S.param_vector(), [0.0, 1.0, 0.0], t_end=3.0)
    assert [e[2] for e in r.events] == ["up", "down"]
    # event times on a 1e-12 integration are conditioned by 1 / |x'| ~ eps^-1/2 at the crossing
    tol = 1e-8 if eps > 1e-8 else 1e-6
    assert abs(r.events[0][0] - (math.pi / 2 - math.acos(th))) < tol
    assert abs(r.events[1][0] - (math.pi / 2 + math.acos(th))) < tol


def test_piecewise_linear_oscillator_exact_times():
    d, kappa, v0 = 0.5, 3.0, 1.0
    S = rp.piecewise_linear_oscillator(d, kappa)
    r = simulate(S, S.param_vector(), [0.0, v0], t_end=30.0)
    t1, t_stiff, period = rp.piecewise_linear_exact(v0, d, kappa)
    want = []
    k = 0
    while t1 + k * period < 30:
        want += [(t1 + k * period, "enter"), (t1 + t_stiff + k * period, "leave")]
        k += 1
    want = [w for w in want if w[0] < 30]
    assert [e[2] for e in r.events] == [w[1] for w in want]
    assert max(abs(e[0] - w[0]) for e, w in zip(r.events, want)) < 1e-11


def test_forced_harmonic_poincare_exact():
    S = rp.forced_harmonic(affine=True)
    r = simulate(S, S.param_vector(), [0.3, 0.0, 0.0, 1.0, 0.0], periods=8)
    T = 2 * math.pi / 1.7
    assert np.allclose(r.poincare_t, T * np.arange(1, 9), rtol=0, atol=1e-12)
    x, v = rp.forced_harmonic_exact(r.poincare_t, [0.3, 0.0])
    assert np.max(np.abs(r.poincare_z[:, 0] - x)) < 1e-11
    assert np.max(np.abs(r.poincare_z[:, 1] - v)) < 1e-11
    assert np.max(np.abs(r.poincare_z[:, 2])) < 1e-12


def test_forced_harmonic_general_path_poincare_exact():
    S = rp.forced_harmonic()
    r = simulate(S, S.param_vector(), [0.3, 0.0, 0.0], periods=5)
    x, v = rp.forced_harmonic_exact(r.poincare_t, [0.3, 0.0])
    assert np.allclose(r.poincare_t, 2 * math.pi / 1.7 * np.arange(1, 6), rtol=0, atol=1e-10)
    assert np.max(np.abs(r.poincare_z[:, 0] - x)) < 1e-9
    assert np.max(np.abs(r.poincare_z[:, 1] - v)) < 1e-9


# --------------------------------------------------------------------------
# Zeno
# --------------------------------------------------------------------------
def run_with_timeout(fn, timeout):
    box = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001
            box["error"] = exc

    th = threading.Thread(target=target, daemon=True)
    th.start()
    th.join(timeout)
    assert not th.is_alive(), f"simulation did not return within {timeout} s (hangs)"
    return box


def _zeno_check(affine):
    x0, v0 = 1.0, 0.0
    S = rp.bouncing_ball(affine=affine)
    z0 = [x0, v0] if affine else [x0, v0, 0.0]
    box = run_with_timeout(lambda: simulate(S, S.param_vector(), z0, t_end=100.0), 60)
    assert "error" in box, "no ZenoError raised"
    err = box["error"]
    if not isinstance(err, ZenoError):
        raise err
    _, _, t_inf = rp.bouncing_ball_accumulation(x0, v0)
    assert err.t_accumulation is not None
    assert abs(err.t_accumulation - t_inf) < 1e-6, (err.t_accumulation, t_inf)


def test_zeno_bouncing_ball():
    _zeno_check(True)


def test_zeno_bouncing_ball_general_path():
    _zeno_check(False)


def test_bouncing_ball_impact_times_before_accumulation():
    g, e = 9.81, 0.8
    S = rp.bouncing_ball(g, e)
    r = simulate(S, S.param_vector(), [1.0, 0.0], t_end=3.0)
    t1, v1, _ = rp.bouncing_ball_accumulation(1.0, 0.0, g, e)
    want = [t1]
    v = v1
    while True:
        v *= e
        nxt = want[-1] + 2 * v / g
        if nxt > 3.0:
            break
        want.append(nxt)
    got = [ev[0] for ev in r.events]
    assert len(got) == len(want)
    assert np.max(np.abs(np.array(got) - want)) < 1e-12


# --------------------------------------------------------------------------
# coexisting attractors at T = 72.2 ms (Poincare / steady state)
# --------------------------------------------------------------------------
ATTRACTOR_ICS = {
    # (Xr, Vr) at the drive's switch-on, capsule at rest; found by scanning Xr in [-1, 5] mm, Vr in [-150, 150] mm/s
    "no contact": ("1.0mm", "-130mm/s"),
    "front contacts only": ("2.0mm", "-150mm/s"),
    "front and back contacts": ("0mm", "0mm/s"),
}


def test_three_coexisting_attractors(P):
    vals = P.parameter_values("aluminium", {"T": "72.2ms", "Pd": "172.4mN", "D": 0.5})
    pv = P.pvec(vals)
    q = Groups(vals)
    opts = SimulationOptions(stop_at_steady=True, min_periods=20, steady_tol=1e-10)
    results = {}
    for kind, (Xr, Vr) in ATTRACTOR_ICS.items():
        z0 = P.initial_state({"Xr": Xr, "Vr": Vr}, pv)
        r = simulate(P.system, pv, z0, periods=1000, options=opts)
        assert r.steady is not None and r.steady.k == 1, kind
        st = r.steady
        summ = P.summarize(st, pv)
        assert summ["description"].startswith(kind), (kind, summ["description"])
        # independent estimates from a fine sampling of the last period
        ts = np.linspace(st.t_start, st.t_end, 40001)
        Z, _ = r.sample(ts)
        Xr_s = q.L * Z[:, 1]
        period_s = (st.t_end - st.t_start) / q.Om
        assert period_s == pytest.approx(vals["T"], rel=1e-12)
        vavg_s = q.L * (Z[-1, 4] - Z[0, 4]) / period_s * 1e3
        contact = ((Xr_s >= vals["G2"]) | (Xr_s <= -vals["G3"])).astype(float)
        dts = np.diff(ts) / q.Om
        tc_s = np.sum(dts * 0.5 * (contact[1:] + contact[:-1])) * 1e3
        n_switch = int(np.sum(contact[1:] != contact[:-1]))
        assert summ["Vavg"] == pytest.approx(vavg_s, rel=1e-9, abs=1e-12)
        assert abs(summ["Tc"] - tc_s) <= (n_switch + 1) * dts[0] * 1e3
        # an independent dimensional simulation over one period from the steady state reproduces both
        zs = st.z_start
        ev, pieces = dimensional_simulation(vals, q.L * zs[1], q.L * q.Om * zs[2], st.t_end / q.Om,
                                            Xc0=q.L * zs[4], Vc0=q.L * q.Om * (zs[0] - zs[2]), t0=st.t_start / q.Om)
        Y_end = eval_pieces(pieces, np.array([st.t_end / q.Om]))[0]
        vavg_dim = (Y_end[2] - q.L * zs[4]) / vals["T"] * 1e3
        assert vavg_dim == pytest.approx(summ["Vavg"], rel=1e-6, abs=1e-9)
        tc_dim, t_in = 0.0, None
        for t, nm in ev:
            if nm in ("k2_on", "k3_on"):
                t_in = t
            elif nm in ("k2_off", "k3_off"):
                tc_dim += t - (t_in if t_in is not None else st.t_start / q.Om)
                t_in = None
        if t_in is not None:
            tc_dim += st.t_end / q.Om - t_in
        assert tc_dim * 1e3 == pytest.approx(summ["Tc"], rel=1e-6, abs=1e-9)
        results[kind] = summ
    nc = results["no contact"]
    assert nc["Vavg"] == 0.0 and nc["Tc"] == 0.0
    assert nc["front_impacts"] == 0 and nc["back_impacts"] == 0
    fo = results["front contacts only"]
    assert fo["Vavg"] > 0 and fo["Tc_k2"] > 0 and fo["Tc_k3"] == 0 and fo["back_impacts"] == 0
    fb = results["front and back contacts"]
    assert fb["Vavg"] > fo["Vavg"] > 0 and fb["Tc_k2"] > 0 and fb["Tc_k3"] > 0


# --------------------------------------------------------------------------
# general (non-affine) integration path: the impact oscillator
# --------------------------------------------------------------------------
def impact_oscillator_reference(p, z0, t_end):
    A, c, k, w, d, e = (p[n] for n in ("A", "c", "k", "w", "d", "e"))

    def rhs(t, z):
        return [z[1], A * math.cos(z[2]) - c * z[1] - k * z[0], w]

    def wall(t, z):
        return z[0] - d
    wall.terminal, wall.direction = True, 1

    def phase(t, z):
        return z[2] - math.pi
    phase.terminal, phase.direction = True, 1

    t, z, events = 0.0, np.array(z0, float), []
    while t < t_end:
        sol = solve_ivp(rhs, (t, t_end), z, method="DOP853", rtol=1e-13, atol=1e-15, events=[wall, phase])
        hits = [(sol.t_events[i][0], i) for i in range(2) if len(sol.t_events[i])]
        if not hits:
            break
        t, i = min(hits)
        z = sol.y_events[i][0].copy()
        if i == 0:
            z[1] = -e * z[1]
            events.append((t, "impact"))
        else:
            z[2] -= 2 * math.pi
            events.append((t, "phase"))
    return events


def test_impact_oscillator_general_path_event_times():
    S = rp.impact_oscillator()
    assert not S.is_affine("free")
    pv = S.param_vector()
    z0 = [0.0, 0.0, -math.pi]
    t_end = 60.0
    r = simulate(S, pv, z0, t_end=t_end)
    ref = impact_oscillator_reference(rp.IMPACT_DEFAULTS, z0, t_end)
    got = [(ev[0], ev[2]) for ev in r.events]
    assert len(ref) > 10 and sum(1 for _, nm in ref if nm == "impact") > 5
    assert [nm for _, nm in got] == [nm for _, nm in ref]
    assert max(abs(a[0] - b[0]) for a, b in zip(got, ref)) < 1e-8


# --------------------------------------------------------------------------
# period detection: a multiplier near -1 is no period doubling
# --------------------------------------------------------------------------
def alternating_map(mu, c=0.02):
    """x -> mu x + c once per unit time (s' = 1, s -> 0 at s = 1): the fixed point c / (1 - mu)
    is approached with alternating deviations when mu < 0."""
    b = SystemBuilder("alternating_map")
    x, s = b.states("x s")
    m, cc = b.parameters(Parameter("mu", mu), Parameter("c", c))
    b.mode("run", [0 * x, 1 + 0 * s])
    b.guard("tick", s - 1)
    b.transition("tick", direction=1, source="run", target="run", reset={"x": m * x + cc, "s": 0 * s}, name="tick")
    b.poincare_section("tick")
    b.forcing_period(1 + 0 * m)
    return b.build()


@pytest.mark.parametrize("mu", [-0.99, -0.9, 0.5])
def test_slow_alternating_convergence_is_period_one(mu):
    S = alternating_map(mu)
    opts = SimulationOptions(stop_at_steady=True, steady_tol=1e-9, min_periods=10)
    r = simulate(S, S.param_vector(), [0.5, 0.0], periods=20000, options=opts)
    assert r.steady is not None and r.steady.k == 1, (r.message, r.steady and r.steady.k)
    xs = 0.02 / (1 - mu)
    assert abs(r.steady.z_start[0] - xs) < 1e-9 / (1 - abs(mu)) + 1e-12
    # the same samples read afterwards (detect_period on the Poincare samples): period one as well
    from hybridcont import detect_period

    k, _ = detect_period(r.poincare_z, tol=1e-9)
    assert k == 1


def test_period_two_orbit_stays_period_two():
    """Samples alternating between two values are period two, however long they run."""
    from hybridcont import detect_period

    P = np.array([[0.3 if n % 2 else -0.2, 1.0] for n in range(40)])
    assert detect_period(P, tol=1e-9)[0] == 2
    # converging to the 2-cycle with deviations shrinking by 0.5 per period: still period two
    Q = np.array([[(0.3 if n % 2 else -0.2) + 0.5 ** n, 1.0] for n in range(80)])
    assert detect_period(Q, tol=1e-9)[0] == 2
