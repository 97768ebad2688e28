"""Effects library of the capsule problem (see hybridcont/effects.py).

Every effect's parameters default to the value that gives back the base model
exactly.  The equations follow the dimensional model (capsule-model.md):

    Mm Xm'' = Fi,   Mc Xc'' = -Fi + Ff,   Fi = Fe - F1 - c Vr - Fcontact

and are written in the problem's nondimensional units (forces / Pf, lengths
/ L = Pf / k1, velocities / V = L Omega0).  Friction effects change the
friction law while sliding (Ff = -sign(Vc) Pf phi(|Vc|) + Fdrag) *and* the
static limits of the stick phase (slip when Fi < -Pf phi_fwd(0) or
Fi > Pf phi_bwd(0)); the stop guard (Vc reaches 0) is unchanged.

Ranges are where an effect is physical and resolvable: a solenoid's time constant
below 0.1 ms is no lag at 1 kHz sampling (and only makes the flow stiff), so
actuator_lag searches tau_a in [0.1 ms, 8 ms] and a fit that ends at 0.1 ms reports
the effect as absent.

Affine effects (fast exact flows): speed_friction, viscous_drag,
friction_asymmetry, contact_damping, actuator_lag, solenoid_position,
spring_preload.  Nonlinear (general integrator): stribeck, cubic_spring.

Adding your own: build an ``Effect(name, apply, parameters=..., ranges=...)``
whose ``apply(terms)`` wraps the functions of ``CapsuleTerms`` (problem.py)
it changes, and pass it to ``build_problem(effects=[...])`` (see README).
"""
import casadi as ca

from hybridcont.model.effects import Effect
from hybridcont.model.system import Parameter, State
from hybridcont.model.problem import Coordinate


def _speed_friction(t):
    al = t.p["alpha_v"]
    old = t.friction
    t.friction = lambda h, vabs: old(h, vabs) * (1 + al * t.V * vabs)


def _stribeck(t):
    sr = t.p["stribeck_ratio"]
    vs = t.p["stribeck_v"]
    old = t.friction
    t.friction = lambda h, vabs: old(h, vabs) * (1 + sr * ca.exp(-(t.V * vabs / vs) ** 2))
    t.nonaffine = True


def _viscous_drag(t):
    bd = t.p["b_drag"]
    old = t.drag
    t.drag = lambda m, vc: old(m, vc) - bd * t.V / t.Pf * vc


def _friction_asymmetry(t):
    dm = t.p["delta_mu"]
    old = t.friction
    t.friction = lambda h, vabs: old(h, vabs) * (1 + h * dm)


def _contact_damping(t):
    cc = t.p["c_contact"]
    old = t.contact
    vr = t.z["vr"]

    def contact(m):
        f = old(m)
        return f + cc * t.V / t.Pf * vr if m["contact"] != "NC" else f
    t.contact = contact


def _actuator_lag(t):
    tau = t.p["tau_a"]
    on = ca.if_else(tau > 0, 1, 0)
    lam = ca.if_else(tau > 0, 1 / (t.Om * ca.fmax(tau, 1e-12)), 0)
    # w = drive level - actual force level: jumps by +-1 at the drive switches, decays at rate 1/tau
    w = t.add_state(State("w_lag", description="solenoid force deficit (fraction of Pd)"),
                    lambda m: -lam * t.z["w_lag"],
                    lambda sym: Coordinate("Wlag", sym, "", "", "solenoid force deficit (fraction of Pd)"))
    old = t.drive
    t.drive = lambda m: old(m) - t.a * w
    t.resets["drive_on"]["w_lag"] = w + on
    t.resets["drive_off"]["w_lag"] = w - on


def _solenoid_position(t):
    be = t.p["beta_x"]
    old = t.drive
    xr = t.z["xr"]
    t.drive = lambda m: old(m) * (1 + be * t.L * xr)


def _spring_preload(t):
    pass  # frees the base parameter G1 (pre-compression of k1)


def _cubic_spring(t):
    kc = t.p["k1_cubic"]
    old = t.spring
    xr = t.z["xr"]
    t.spring = lambda m: old(m) + kc * t.L ** 2 / t.p["k1"] * (xr + t.g1) ** 3
    t.nonaffine = True


LIBRARY = {e.name: e for e in [
    Effect("speed_friction", _speed_friction, parameters=[Parameter("alpha_v", 0.0, unit="s/m", bounds=(0, None), strict=False,
                           description="mu(Vc) = mu (1 + alpha_v |Vc|)")], ranges={"alpha_v": (0.0, 20.0)}, scale={"alpha_v": 10.0},
           description="Coulomb coefficient growing linearly with |Vc|", family="friction", order=30, equivalent=("viscous_drag",)),
    Effect("stribeck", _stribeck, parameters=[Parameter("stribeck_ratio", 0.0, bounds=(0, None), strict=False,
                           description="(mu_static - mu) / mu, mu(Vc) = mu (1 + ratio exp(-(Vc/vs)^2))"), Parameter("stribeck_v", 0.01, unit="m/s", display_unit="mm/s", bounds=(0, None),
                           description="Stribeck velocity")], ranges={"stribeck_ratio": (0.0, 0.6), "stribeck_v": (0.002, 0.03)},
           scale={"stribeck_ratio": 0.3, "stribeck_v": 0.01}, description="static friction above kinetic, Stribeck decay",
           family="friction", order=31, affine=False),
    Effect("viscous_drag", _viscous_drag, parameters=[Parameter("b_drag", 0.0, unit="N*s/m", bounds=(0, None), strict=False,
                           description="capsule drag force -b_drag Vc while sliding")], ranges={"b_drag": (0.0, 5.0)}, scale={"b_drag": 2.0},
           description="capsule drag proportional to Vc while sliding", family="friction", order=32, equivalent=("speed_friction",)),
    Effect("friction_asymmetry", _friction_asymmetry, parameters=[Parameter("delta_mu", 0.0, bounds=(-1, 1), description="mu_fwd = mu (1 + d), mu_bwd = mu (1 - d)")], ranges={"delta_mu": (-0.3, 0.3)}, scale={"delta_mu": 0.2},
           description="different friction coefficients forward and backward", family="friction", order=33),
    Effect("contact_damping", _contact_damping, parameters=[Parameter("c_contact", 0.0, unit="N*s/m", bounds=(0, None), strict=False,
                           description="extra damping while in contact with k2 or k3")], ranges={"c_contact": (0.0, 10.0)}, scale={"c_contact": 5.0},
           description="damping while in contact with k2 or k3", family="contact", order=20),
    Effect("actuator_lag", _actuator_lag, parameters=[Parameter("tau_a", 0.0, unit="s", display_unit="ms", bounds=(0, None), strict=False,
                            description="time constant of the solenoid force (first-order rise and decay)")], ranges={"tau_a": (1e-4, 0.008)}, scale={"tau_a": 0.004},
           description="first-order rise and decay of the solenoid force (extra state)", family="actuator", order=10),
    Effect("solenoid_position", _solenoid_position, parameters=[Parameter("beta_x", 0.0, unit="1/m", bounds=(None, None),
                           description="Fe = Pd fe (1 + beta_x Xr)")], ranges={"beta_x": (-150.0, 150.0)}, scale={"beta_x": 100.0},
           description="solenoid force depending linearly on the shaft position", family="actuator", order=11),
    Effect("spring_preload", _spring_preload, uses=("G1",), ranges={"G1": (0.0, 0.002)}, scale={"G1": 0.001},
           description="pre-compression G1 of the helical spring k1 (frees G1)", order=12),
    Effect("cubic_spring", _cubic_spring, parameters=[Parameter("k1_cubic", 0.0, unit="N/m^3", bounds=(0, None), strict=False,
                           description="hardening of k1: F1 = k1 (Xr + G1) + k1_cubic (Xr + G1)^3")], ranges={"k1_cubic": (0.0, 5e6)}, scale={"k1_cubic": 2e6},
           description="hardening helical spring (cubic term)", order=13, affine=False),
]}
