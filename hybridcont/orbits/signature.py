"""The continuation problem of one signature: residual, Jacobian, monitors, validity tests
and bifurcation test functions of a signature's hybrid collocation BVP, in the unknowns
``u = [w U, q]`` that the continuation core sees (see :mod:`hybridcont.orbits.driver`)."""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..core.bifurcation import ns_test, pd_test
from ..core.continuation import ContinuationProblem, Monitor, TestFunction
from ..core.linalg import csc_on_pattern, csc_template, declare_blocks
from ..errors import InputError
from .bvp import HybridOrbitBVP, collocation_blocks
from .conditions import Conditions
from .floquet import all_affine, floquet_multipliers
from .validity import ValidityTests

__all__ = ["OrbitSettings", "SignatureProblem", "GR_TOL"]

GR_TOL = 1e-9  # a guard above this inside a long segment makes a signature invalid
#: condense the collocation blocks (core.condensed) also in signatures with affine segments (the
#: capsule): the same points to ~4e-12 and ~4 % less CPU on fig5, but rounding ties between tests
#: vanishing at one corner (GR/MS) then fall the other way, so its reference lists would change
CONDENSE_AFFINE = False


@dataclass(frozen=True, kw_only=True)
class OrbitSettings:
    """Settings of periodic-orbit continuation (the core's settings are separate).

    ntst, ncol: collocation mesh per segment; adapt_mesh: equidistribute the mesh of
    every new signature; max_restarts: mode-sequence changes allowed; restart_step:
    arclength of the step taken beyond a located change; detect_pd, detect_ns;
    profile_every: store the profile every k-th point; check_validity: detect
    mode-sequence changes (switch off when continuing a grazing condition itself)."""

    ntst: int = 10
    ncol: int = 4
    adapt_mesh: bool = False
    max_restarts: int = 60
    restart_step: float = 1e-8
    detect_pd: bool = True
    detect_ns: bool = True
    profile_every: int = 10
    stability_tol: float = 1e-7
    check_validity: bool = True

    def __post_init__(self):
        if self.ntst < 2 or self.ncol < 1 or self.ncol > 8:
            raise InputError("orbit settings: need ntst >= 2 and 1 <= ncol <= 8")
        if self.max_restarts < 0:
            raise InputError("orbit settings: max_restarts must be >= 0")
        if not self.restart_step > 0:
            raise InputError("orbit settings: restart_step must be positive")


class SignatureProblem:
    """The continuation problem of one signature's BVP in the unknowns ``u = [w U, q]``: the
    scaling (:meth:`split`, :meth:`join`), one compiled evaluation per point kept in a small
    cache, and the pieces built on it: monitors, conditions (:mod:`~hybridcont.orbits.conditions`),
    validity tests (:mod:`~hybridcont.orbits.validity`), multipliers (:mod:`~hybridcont.orbits.floquet`)."""

    _CACHE_SIZE = 48

    def __init__(self, problem, bvp: HybridOrbitBVP, pvec, params, factors, settings: OrbitSettings):
        self.problem = problem
        self.bvp = bvp
        self.system = bvp.system
        self.p0 = np.array(pvec, float)
        self.params = list(params)  # free parameters, the first is the main one
        self.ips = [self.system.parameter_names.index(q) for q in self.params]
        self.ip = self.ips[0]
        self.param = self.params[0]
        self.factors = np.asarray(factors, float)  # SI per display unit of each free parameter
        self.nf = len(self.params)
        self.w = 1.0 / math.sqrt(bvp.n_unknowns)
        self.N = bvp.n_unknowns + self.nf
        self.settings = settings
        self.fold_condition = False
        self.pd_condition = False
        self.graze = []  # transitions whose grazing condition is held (monitors "graze:<exit>")
        self._cache = OrderedDict()
        self._last = None  # (array, its copy, dict) of the last u asked
        # the multipliers of a signature with a non-affine segment read the Jacobian at every
        # corrected point, and Newton reads it at every other iterate: there the residual comes
        # with it, from the one compiled call (the separate residual call would be extra)
        self._residual_with_jacobian = not all_affine(bvp)
        self.conditions = Conditions(self)
        self.validity_tests = ValidityTests(bvp)
        self.tests = self.validity_tests.tests
        self._jac_layout = self._jacobian_layout()
        # Newton and tangent systems condense the collocation blocks (AUTO's condensation)
        self._blocks = collocation_blocks(bvp) if CONDENSE_AFFINE or not any(
            self.system.is_affine(sg.mode) for sg in bvp.signature) else None

    # ---- coordinates ------------------------------------------------------
    def split(self, u):
        u = np.asarray(u, float)
        U = u[:-self.nf] / self.w
        p = self.p0.copy()
        p[self.ips] = u[-self.nf:] * self.factors
        return U, p

    def join(self, U, pvec):
        return np.concatenate([np.asarray(U, float) * self.w, np.asarray(pvec)[self.ips] / self.factors])

    # ---- evaluation cache --------------------------------------------------------
    def cached(self, u) -> dict:
        """The dict of everything computed at u (compiled outputs, conditions, tests)."""
        last = self._last
        if last is not None and u is last[0] and np.array_equal(u, last[1]):
            return last[2]  # the same array again (and unchanged): the core asks many things at one u
        key = np.asarray(u, float).tobytes()
        d = self._cache.get(key)
        if d is None:
            d = self._cache[key] = {}
            if len(self._cache) > self._CACHE_SIZE:
                self._cache.popitem(last=False)
        if isinstance(u, np.ndarray) and u.dtype == float:
            self._last = (u, u.copy(), d)
        return d

    def full(self, u) -> dict:
        """The compiled full evaluation at u (residual, Jacobians, monitors, guards, Floquet parts)."""
        d = self.cached(u)
        if "jnz" not in d:
            U, p = self.split(u)
            d.update(self.bvp.compiled.full(U, p))
        return d

    def point(self, u) -> dict:
        """The compiled outputs at u without the Jacobians (or with them where at hand)."""
        d = self.cached(u)
        if "floquet" not in d:
            U, p = self.split(u)
            d.update(self.bvp.compiled.point(U, p))
        return d

    def residual(self, u):
        d = self.cached(u)
        r = d.get("r")
        if r is None:
            if self._residual_with_jacobian:
                return self.full(u)["r"]
            U, p = self.split(u)
            r = d["r"] = self.bvp.compiled.residual(U, p)
        return r

    def jacobian_U(self, u):
        """dF/dU (unscaled) at u, csc (its collocation blocks declared for condensation)."""
        J = self.bvp.compiled.jacobian_U(self.full(u)["jnz"])
        if self._blocks is not None:
            declare_blocks(J, self._blocks)
        return J

    def _jacobian_layout(self):
        """The pattern of dF/du = [dF/dU / w, dF/dq * factors] and where its values come from:
        (csc template, gather index into [jnz, jpnz], scale of each csc entry)."""
        ev = self.bvp.compiled
        # per evaluator (shared by the problems posed on one signature: restarts pose a candidate
        # several times, pieces of a run meet a signature again) and free parameters
        key = ("jacobian_layout", tuple(self.ips), self.factors.tobytes())
        lay = ev.memo.get(key)
        if lay is None:
            lay = ev.memo[key] = self._build_jacobian_layout()
        return lay

    def _build_jacobian_layout(self):
        from .compiled import CscLayout

        ev = self.bvp.compiled
        N_U = self.bvp.n_unknowns
        col_of = {ip: N_U + j for j, ip in enumerate(self.ips)}
        psel = np.flatnonzero(np.isin(ev.pjac_cols, self.ips))
        rows = np.concatenate([ev.jac_rows, ev.pjac_rows[psel]])
        cols = np.concatenate([ev.jac_cols, np.array([col_of[c] for c in ev.pjac_cols[psel]], dtype=np.int64)])
        fac = dict(zip(self.ips, self.factors))
        scale = np.concatenate([np.full(len(ev.jac_rows), 1.0 / self.w), [fac[c] for c in ev.pjac_cols[psel]]])
        lay = CscLayout(rows, cols, (ev.n_equations, self.N))
        gather = np.concatenate([np.arange(len(ev.jac_rows)), len(ev.jac_rows) + psel])[lay.order]
        return csc_template(lay.indices, lay.indptr, lay.shape), gather, scale[lay.order]

    def jacobian(self, u):
        d = self.full(u)
        template, gather, scale = self._jac_layout
        J = csc_on_pattern(template, np.concatenate([d["jnz"], d["jpnz"]])[gather] * scale)
        if self._blocks is not None:
            declare_blocks(J, self._blocks)
        return J

    # ---- monitors --------------------------------------------------------------------
    def _monitor_value(self, u, k):
        return float(self.point(u)["m"][k])

    def _monitor_gradient(self, u, k):
        d = self.cached(u)
        g = d.get("mgrad")
        if g is None:
            mU, mp = self.bvp.compiled.monitor_gradients(*self.split(u))
            g = d["mgrad"] = np.hstack([mU / self.w, mp[:, self.ips] * self.factors[None, :]])
        return g[k]

    def monitors(self):
        mons = [Monitor.component(q, j - self.nf) for j, q in enumerate(self.params)]
        c = self.conditions
        if self.fold_condition:
            mons.append(Monitor("fold", lambda u: c.fold(u)[0], lambda u: c.fold(u)[1]))
        if self.pd_condition:
            mons.append(Monitor("pd", lambda u: c.pd(u)[0], lambda u: c.pd(u)[1]))
        for name in self.graze:
            mons.append(Monitor(f"graze:{name}", lambda u, name=name: c.graze(u, name)[0],
                                lambda u, name=name: c.graze(u, name)[1]))
        for k, name in enumerate(self.bvp.monitor_names):
            if name in self.params:
                continue
            mons.append(Monitor(name, lambda u, k=k: self._monitor_value(u, k),
                                lambda u, k=k: self._monitor_gradient(u, k)))
        return mons

    # ---- stability -------------------------------------------------------
    def multipliers(self, u):
        d = self.cached(u)
        mu = d.get("mu")
        if mu is None:
            U, p = self.split(u)
            data = self.full(u) if not all_affine(self.bvp) else self.point(u)
            mu = d["mu"] = floquet_multipliers(self.bvp, U, p, data=data)
        return mu

    # ---- validity tests ----------------------------------------------------
    def set_reference(self, U, p):
        self.validity_tests.set_reference(U, p)

    def validity(self, u, labels=None) -> dict:
        """Validity test values at u (all, or the ``labels`` asked)."""
        d = self.cached(u)
        vals = d.setdefault("validity", {})
        want = self.validity_tests.labels if labels is None else labels
        missing = [k for k in want if k not in vals]
        if missing:
            U, p = self.split(u)
            data = self.point(u)
            if "parts" not in data:
                data["parts"] = self.bvp.unpack(U)
            vals.update(self.validity_tests.values(U, p, data, missing))
        return vals if labels is None else {k: vals[k] for k in want}

    def _validity_value(self, u, label) -> float:
        """One validity test at u (the others of the point, once computed, are looked up)."""
        vals = self.cached(u).get("validity")
        v = None if vals is None else vals.get(label)
        return float(self.validity(u, (label,))[label] if v is None else v)

    def test_functions(self):
        tfs = []
        for label, *_ in (self.tests if self.settings.check_validity else ()):
            if label.kind == "guard" and label.exit in self.graze:
                continue  # held at zero: its own grazing is the curve, not a change of sequence
            tfs.append(TestFunction(label, lambda pt, label=label: self._validity_value(pt.u, label),
                                    uses_tangent=False))
        if self.settings.detect_pd:
            tfs.append(TestFunction("PD", lambda pt: float(np.real(pd_test(self.multipliers(pt.u)))),
                                    uses_tangent=False))
        if self.settings.detect_pd and not self.fold_condition:
            # a real multiplier through +1 where the parameter does not turn: a branch point, e.g.
            # where a period-2 branch merges with the doubled period-1 orbit at the other PD
            def bp_valid(pt):
                t = np.asarray(pt.tangent, float)
                return abs(t[-self.nf]) > 1e-2 * np.linalg.norm(t)

            tfs.append(TestFunction("BP", lambda pt: float(np.real(np.prod(self.multipliers(pt.u) - 1.0))),
                                    validate=bp_valid, uses_tangent=False))
        if self.settings.detect_ns:
            def ns_valid(pt):
                mu = self.multipliers(pt.u)
                return bool(np.any((np.abs(np.abs(mu) - 1.0) < 1e-4) & (np.abs(np.imag(mu)) > 1e-6)))

            tfs.append(TestFunction("NS", lambda pt: float(np.real(ns_test(self.multipliers(pt.u)))), validate=ns_valid,
                                    uses_tangent=False))
        if self.fold_condition:
            tfs.append(TestFunction("CP", lambda pt: float(self.conditions.cusp(pt.u)), uses_tangent=False))
        return tfs

    def continuation_problem(self):
        return ContinuationProblem(residual=self.residual, jacobian=self.jacobian, monitors=self.monitors(),
                                   name=f"orbits:{self.bvp.signature.describe()[:60]}")
