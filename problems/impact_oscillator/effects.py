"""Effects library of the impact oscillator (see hybridcont/model/effects.py).

Each effect's parameters default to the value that gives back Example 15.2 exactly; their
ranges are where the effect is physical and resolvable by the declared rig (records of
16 forcing periods, 20 samples per time unit, sensor noise 0.005 / 0.01):

- ``cubic_stiffness`` (k3): a hardening spring, k x1 + k3 x1^3;
- ``quadratic_damping`` (c2): air drag, c x2 + c2 x2 |x2|;
- ``velocity_restitution`` (alpha_e): the restitution falls with the impact velocity,
  e / (1 + alpha_e |x2|);
- ``forcing_lag`` (phi_f): the shaker force lags the drive voltage, A cos(x3 - phi_f);
- ``forcing_harmonic`` (h2): a second harmonic in the shaker force, A (cos x3 + h2 cos 2 x3).

The field is not affine in the base model (cos x3), so every effect uses the general integrator.
"""
import casadi as ca

from hybridcont.model.effects import Effect
from hybridcont.model.system import Parameter


def _cubic_stiffness(t):
    k3 = t.p["k3"]
    old = t.spring
    x1 = t.z["x1"]
    t.spring = lambda: old() + k3 * x1 ** 3


def _quadratic_damping(t):
    c2 = t.p["c2"]
    old = t.damping
    x2 = t.z["x2"]
    t.damping = lambda: old() + c2 * x2 * ca.fabs(x2)


def _velocity_restitution(t):
    al = t.p["alpha_e"]
    old = t.restitution
    x2 = t.z["x2"]
    t.restitution = lambda: old() / (1 + al * ca.fabs(x2))


def _forcing_lag(t):
    ph = t.p["phi_f"]
    x3 = t.z["x3"]
    A = t.p["A"]
    t.forcing = lambda: A * ca.cos(x3 - ph)


def _forcing_harmonic(t):
    h2 = t.p["h2"]
    old = t.forcing
    x3 = t.z["x3"]
    A = t.p["A"]
    t.forcing = lambda: old() + A * h2 * ca.cos(2 * x3)


LIBRARY = {e.name: e for e in [
    Effect("cubic_stiffness", _cubic_stiffness,
           parameters=[Parameter("k3", 0.0, bounds=(0, None), strict=False, description="cubic spring coefficient")],
           ranges={"k3": (0.01, 0.3)}, scale={"k3": 0.1}, description="hardening spring k x1 + k3 x1^3",
           family="spring", affine=False, order=10),
    Effect("quadratic_damping", _quadratic_damping,
           parameters=[Parameter("c2", 0.0, bounds=(0, None), strict=False, description="quadratic damping")],
           ranges={"c2": (0.005, 0.1)}, scale={"c2": 0.05}, description="air drag c2 x2 |x2|",
           family="damping", affine=False, order=11),
    Effect("velocity_restitution", _velocity_restitution,
           parameters=[Parameter("alpha_e", 0.0, bounds=(0, None), strict=False,
                                 description="restitution e / (1 + alpha_e |v|)")],
           ranges={"alpha_e": (0.02, 0.5)}, scale={"alpha_e": 0.2},
           description="restitution falling with the impact velocity", family="impact", affine=False, order=20),
    Effect("forcing_lag", _forcing_lag,
           parameters=[Parameter("phi_f", 0.0, bounds=(-3.2, 3.2), description="phase lag of the shaker force (rad)")],
           ranges={"phi_f": (0.05, 0.6)}, scale={"phi_f": 0.3}, description="shaker force lagging the drive voltage",
           family="drive", affine=False, order=30),
    Effect("forcing_harmonic", _forcing_harmonic,
           parameters=[Parameter("h2", 0.0, bounds=(-1, 1), description="second harmonic of the shaker force")],
           ranges={"h2": (0.03, 0.3)}, scale={"h2": 0.1}, description="second harmonic in the shaker force",
           family="drive", affine=False, order=31),
]}
